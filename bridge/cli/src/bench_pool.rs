//! `gymwire bench-pool`: the worker pool's throughput and overhead, side by side in one run.
//!
//! 1. **Scaling**: rollouts per second through the pool with 1, then 2 (…) worker processes on
//!    this machine, each a zenoh worker (the Python server for a Gymnasium/MuJoCo env, or
//!    `gymwire serve --zenoh` for a native one) listening on loopback; the pool connects to
//!    all of them. Scaling = throughput(W) / (W · throughput(1)).
//! 2. **Dispatch overhead**: N simulated workers in another process (a native env whose every
//!    step sleeps, so they need threads, not cores) behind a zenoh router in that process, all
//!    busy at once: the agent process's CPU time per rollout (the pool's cost), set against
//!    the T-step rollout of part 1, and the wall time each rollout took beyond the bare one.

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;

use gymwire_bridge::pool::{PoolConfig, WorkerPool, WorkerSource};
use gymwire_bridge::zenoh_transport::{ZenohOptions, serve_zenoh};
use gymwire_bridge::{ServerConfig, Service};
use gymwire_proto::controller::LinearGaussianController;
use gymwire_proto::rollout::{Noise, RolloutSpec};
use gymwire_proto::{Dict, Registry};

/// `gymwire bench-pool`.
#[derive(Args)]
pub(crate) struct BenchPoolArgs {
    /// The env of the scaling part: a Gymnasium id served by the Python server (e.g.
    /// gymwire/Reacher3Link-v0), or a native id (PointMass-v0) served by gymwire itself.
    #[arg(long, default_value = "gymwire/Reacher3Link-v0")]
    env: String,
    /// The Python server's command, for a non-native env.
    #[arg(long, default_value = ".venv/bin/gymwire-serve")]
    python_server: PathBuf,
    /// Worker process counts to time.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    workers: Vec<usize>,
    /// Timed rollouts per worker count.
    #[arg(long, default_value_t = 60)]
    rollouts: usize,
    /// Rollout length.
    #[arg(long, default_value_t = 100)]
    horizon: usize,
    /// Simulated workers of the overhead part (0 skips it).
    #[arg(long, default_value_t = 64)]
    sim_workers: usize,
    /// Each simulated step sleeps this long, in milliseconds.
    #[arg(long, default_value_t = 1.0)]
    sim_step_ms: f64,
    /// Rollouts per simulated worker.
    #[arg(long, default_value_t = 4)]
    sim_rounds: usize,
    /// Also print the results as one JSON object on the last line.
    #[arg(long)]
    json: bool,
    /// Internal: run the simulated workers and their router (listening here) in this process,
    /// for the benchmark that started it, until stdin closes.
    #[arg(long, hide = true)]
    sim_host: Option<String>,
    /// Internal: the simulated workers' namespace.
    #[arg(long, hide = true, default_value = "sim")]
    sim_namespace: String,
    /// Internal: the simulated workers are gRPC servers on loopback ports instead.
    #[arg(long, hide = true)]
    sim_grpc: bool,
}

fn free_port() -> Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

/// Worker processes, killed on drop.
struct Workers(Vec<Child>);

impl Drop for Workers {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Starts `n` worker processes for `env` in `namespace`, each listening on its own loopback
/// port; returns them and their endpoints.
fn start_workers(args: &BenchPoolArgs, namespace: &str, n: usize) -> Result<(Workers, Vec<String>)> {
    let native = gymwire_envs::registry().get(&args.env).is_ok();
    let mut children = Workers(Vec::new());
    let mut endpoints = Vec::new();
    for i in 0..n {
        let endpoint = format!("tcp/127.0.0.1:{}", free_port()?);
        let id = format!("w{i}");
        let mut cmd = if native {
            let mut c = Command::new(std::env::current_exe()?);
            c.args(["serve", &args.env, "--zenoh", "--zenoh-listen", &endpoint]);
            c
        } else {
            if !args.python_server.exists() {
                bail!(
                    "{} not found: run ./scripts/test.sh once (it creates .venv), or pass --python-server",
                    args.python_server.display()
                );
            }
            let mut c = Command::new(&args.python_server);
            c.args([&args.env, "--transport", "zenoh", "--listen", &endpoint]);
            c
        };
        cmd.args(["--namespace", namespace, "--worker-id", &id]).stdin(Stdio::null()).stderr(Stdio::null());
        let mut child = cmd.stdout(Stdio::piped()).spawn().with_context(|| format!("starting worker {id}"))?;
        // The ready line names the worker's key.
        let out = child.stdout.take().context("worker stdout")?;
        children.0.push(child);
        let mut lines = std::io::BufRead::lines(std::io::BufReader::new(out));
        let ready = lines.find(|l| l.as_ref().is_ok_and(|l| l.contains("zenoh:gymwire/")));
        if ready.is_none() {
            bail!("worker {id} ({}) exited before declaring its key", args.env);
        }
        std::thread::spawn(move || lines.for_each(drop));
        endpoints.push(endpoint);
    }
    Ok((children, endpoints))
}

fn batch(n: usize, seed: u64) -> Vec<RolloutSpec> {
    (0..n)
        .map(|i| RolloutSpec {
            reset_seed: Some(seed + i as u64),
            reset_options: Dict::new(),
            noise: Noise::Seed(seed * 1000 + i as u64),
        })
        .collect()
}

/// Times `rollouts` rollouts through a pool over `sources`: rollouts per second, the wall
/// time and this process's CPU time of the timed batch.
async fn time_pool(
    sources: &[WorkerSource],
    expect_workers: usize,
    config: PoolConfig,
    horizon: usize,
    rollouts: usize,
) -> Result<(f64, Duration, Duration)> {
    let pool = WorkerPool::connect(sources, None, config).await?;
    let deadline = Instant::now() + Duration::from_secs(60);
    while pool.progress().workers_alive < expect_workers {
        if Instant::now() > deadline {
            bail!("{} of {expect_workers} workers joined the pool", pool.progress().workers_alive);
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let spec = pool.spec();
    let (dx, du) = (spec.observation_space.flatdim(), spec.action_space.flatdim());
    let c = LinearGaussianController::constant(horizon, dx, &vec![0.0; du], 0.01)?;
    // Warm-up: every worker opens its sessions and runs once.
    let warm: Vec<_> = batch(expect_workers * 2, 1).into_iter().map(|s| (s, &c)).collect();
    pool.rollout(horizon, &warm).await?;
    let jobs: Vec<_> = batch(rollouts, 10_000).into_iter().map(|s| (s, &c)).collect();
    let (t0, cpu0) = (Instant::now(), cpu_time());
    let out = pool.rollout(horizon, &jobs).await?;
    let (wall, cpu) = (t0.elapsed(), cpu_time().saturating_sub(cpu0));
    if out.len() != rollouts || out.iter().any(|t| t.length != horizon) {
        bail!("the pool returned {} trajectories for {rollouts} rollouts of {horizon} steps", out.len());
    }
    let stats = pool.stats();
    if stats.redispatched > 0 {
        eprintln!("gymwire bench-pool: note: {} rollouts re-dispatched during the run", stats.redispatched);
    }
    pool.close().await;
    Ok((rollouts as f64 / wall.as_secs_f64(), wall, cpu))
}

pub(crate) async fn run(args: BenchPoolArgs) -> Result<()> {
    if let Some(router) = &args.sim_host {
        return sim_host(&args, router).await;
    }
    if args.workers.is_empty() || args.workers.contains(&0) || args.rollouts == 0 || args.horizon == 0 {
        bail!("--workers needs counts ≥ 1, --rollouts and --horizon ≥ 1");
    }
    println!(
        "gymwire bench-pool: {} rollouts of T = {} per worker count, env {}",
        args.rollouts, args.horizon, args.env
    );
    println!("machine: {}", crate::bench::machine());
    println!();
    // One in flight per worker: a worker process runs one rollout at a time (the Python server
    // holds the GIL), so a second would only queue.
    let config = PoolConfig { max_in_flight: 1, ..PoolConfig::default() };
    let mut scaling = Vec::new();
    println!("| worker processes | rollouts/s | s per rollout (wall / n) | scaling vs 1 worker |");
    println!("|---:|---:|---:|---:|");
    for &w in &args.workers {
        let ns = format!("bench{}-{w}", std::process::id());
        let (procs, endpoints) = start_workers(&args, &ns, w)?;
        let options = ZenohOptions { connect: endpoints, ..Default::default() };
        let sources = [WorkerSource::Zenoh { keyexpr: format!("gymwire/{ns}/**"), options }];
        let (thr, wall, _) = time_pool(&sources, w, config.clone(), args.horizon, args.rollouts).await?;
        drop(procs);
        let base = scaling.first().map_or(thr, |(_, t, _): &(usize, f64, Duration)| *t);
        let eff = thr / (w as f64 * base);
        println!("| {w} | {thr:.1} | {:.4} | {eff:.2} |", wall.as_secs_f64() / args.rollouts as f64);
        scaling.push((w, thr, wall));
    }
    // One worker, one in flight: a rollout's time through the pool, transport included.
    let rollout_s = scaling.first().map(|(_, t, _)| 1.0 / t).unwrap_or(f64::NAN);
    println!();

    let mut overhead = Vec::new();
    if args.sim_workers > 0 {
        println!(
            "| simulated workers (another process) | transport | rollouts | bare rollout s | wall s | wall added per rollout ms | agent CPU per rollout µs | CPU vs a T = {} {} rollout |",
            args.horizon, args.env
        );
        println!("|---:|---|---:|---:|---:|---:|---:|---:|");
        for (transport, name) in
            [(Sim::Zenoh, "zenoh"), (Sim::Grpc, "gRPC"), (Sim::InProcess, "none (in-process replay)")]
        {
            let d = dispatch_overhead(&args, transport).await?;
            println!(
                "| {} | {name} | {} | {:.4} | {:.3} | {:.2} | {:.1} | {:.2} % |",
                args.sim_workers,
                args.sim_workers * args.sim_rounds,
                d.bare_s,
                d.wall_s,
                d.extra_per_round_s * 1e3,
                d.cpu_per_rollout_s * 1e6,
                100.0 * d.cpu_per_rollout_s / rollout_s
            );
            overhead.push((name, d));
        }
        println!();
    }
    let mut targets = Vec::new();
    if let Some((w, thr, _)) = scaling.iter().find(|(w, _, _)| *w == 2) {
        let eff = thr / (*w as f64 * scaling[0].1);
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        targets.push(format!(
            "target: ≥ 0.8× linear scaling from 1 to 2 workers while cores remain ({cores} cores, the agent on them too): {eff:.2}× — {}",
            if eff >= 0.8 { "met" } else { "MISSED" }
        ));
    }
    for (name, d) in &overhead {
        let pct = 100.0 * d.cpu_per_rollout_s / rollout_s;
        targets.push(format!(
            "target: pool overhead (agent CPU) per rollout < 1 % of a T = {} rollout of {}, over {name}: {pct:.2} % — {}",
            args.horizon,
            args.env,
            if pct < 1.0 { "met" } else { "MISSED" }
        ));
    }
    for t in &targets {
        println!("{t}");
    }
    if args.json {
        let j = serde_json::json!({
            "env": args.env,
            "horizon": args.horizon,
            "machine": crate::bench::machine(),
            "scaling": scaling.iter().map(|(w, t, wall)| serde_json::json!({
                "workers": w, "rollouts_per_s": t, "wall_s": wall.as_secs_f64()
            })).collect::<Vec<_>>(),
            "rollout_s": rollout_s,
            "dispatch": overhead.iter().map(|(name, d)| serde_json::json!({
                "transport": name,
                "sim_workers": args.sim_workers, "rollouts": args.sim_workers * args.sim_rounds,
                "bare_rollout_s": d.bare_s, "wall_s": d.wall_s, "wall_added_per_rollout_s": d.extra_per_round_s,
                "agent_cpu_per_rollout_s": d.cpu_per_rollout_s,
            })).collect::<Vec<_>>(),
            "targets": targets,
        });
        println!("{j}");
    }
    Ok(())
}

/// The sleeping PointMass the simulated workers serve.
fn sleeping_registry(step_ms: f64) -> Result<Registry> {
    let delay = Duration::from_secs_f64(step_ms / 1000.0);
    let native = gymwire_envs::registry();
    let factory = native.get("PointMass-v0")?.clone();
    let mut registry = Registry::new();
    registry.register(Arc::new((factory.spec(), move |mode: Option<&str>| {
        Ok(Box::new(gymwire_proto::wrappers::StepDelay::new(factory.make(mode)?, delay)) as Box<dyn gymwire_proto::Env>)
    })));
    Ok(registry)
}

/// The simulated host (`--sim-host ROUTER`): a zenoh router and N sleeping workers, its
/// clients, in this process, until stdin closes.
pub(crate) async fn sim_host(args: &BenchPoolArgs, router_ep: &str) -> Result<()> {
    if args.sim_grpc {
        return sim_host_grpc(args).await;
    }
    let router = ZenohOptions { listen: vec![router_ep.into()], mode: Some("router".into()), ..Default::default() }
        .open()
        .await?;
    let client = ZenohOptions { connect: vec![router_ep.into()], mode: Some("client".into()), ..Default::default() };
    // The sleeping steps leave the async workers (the server does so for slow calls): the
    // workers need threads, not cores.
    let server = Arc::new(Service::new(sleeping_registry(args.sim_step_ms)?, ServerConfig::default()));
    let mut stops = Vec::new();
    let mut tasks = Vec::new();
    for i in 0..args.sim_workers {
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let (ready_tx, ready_rx) = tokio::sync::oneshot::channel::<()>();
        let (server, client, ns) = (server.clone(), client.clone(), args.sim_namespace.clone());
        tasks.push(tokio::spawn(async move {
            let ready = |_: &gymwire_bridge::zenoh_transport::WorkerKeys| {
                let _ = ready_tx.send(());
            };
            let stop = async move {
                let _ = rx.await;
            };
            if let Err(e) =
                serve_zenoh(server, &["PointMass-v0".into()], &ns, &format!("s{i}"), &client, ready, stop).await
            {
                eprintln!("gymwire bench-pool: simulated worker s{i}: {e}");
            }
        }));
        tokio::time::timeout(Duration::from_secs(30), ready_rx).await.context("a simulated worker did not start")??;
        stops.push(tx);
    }
    println!("gymwire: {} simulated workers ready", args.sim_workers);
    // Until the benchmark closes our stdin (or dies).
    tokio::task::spawn_blocking(|| std::io::Read::read_to_end(&mut std::io::stdin(), &mut Vec::new())).await??;
    for s in stops {
        let _ = s.send(());
    }
    for t in tasks {
        let _ = t.await;
    }
    let _ = router.close().await;
    Ok(())
}

/// The simulated host over gRPC: N servers on loopback ports, printed, until stdin closes.
async fn sim_host_grpc(args: &BenchPoolArgs) -> Result<()> {
    let registry = sleeping_registry(args.sim_step_ms)?;
    let (tx, rx) = tokio::sync::watch::channel(false);
    let mut addresses = Vec::new();
    let mut tasks = Vec::new();
    for _ in 0..args.sim_workers {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        addresses.push(format!("grpc://{}", listener.local_addr()?));
        let mut rx = rx.clone();
        let stop = async move {
            let _ = rx.wait_for(|s| *s).await;
        };
        tasks.push(tokio::spawn(gymwire_bridge::grpc_server::serve_listener(
            registry.clone(),
            ServerConfig::default(),
            listener,
            stop,
        )));
    }
    println!("gymwire: grpc {}", addresses.join(","));
    println!("gymwire: {} simulated workers ready", args.sim_workers);
    tokio::task::spawn_blocking(|| std::io::Read::read_to_end(&mut std::io::stdin(), &mut Vec::new())).await??;
    let _ = tx.send(true);
    for t in tasks {
        let _ = t.await;
    }
    Ok(())
}

/// CPU time this process's threads have run so far (the first field of each thread's
/// `/proc/self/task/*/schedstat`, nanoseconds; threads that already ended are not counted).
fn cpu_time() -> Duration {
    let Ok(tasks) = std::fs::read_dir("/proc/self/task") else { return Duration::ZERO };
    let ns: u64 = tasks
        .filter_map(|t| std::fs::read_to_string(t.ok()?.path().join("schedstat")).ok())
        .filter_map(|s| s.split_whitespace().next()?.parse::<u64>().ok())
        .sum();
    Duration::from_nanos(ns)
}

/// What the pool costs per rollout when N sleeping workers on another process are all busy.
struct Dispatch {
    bare_s: f64,
    wall_s: f64,
    /// This process's CPU time per rollout: the agent side of dispatch.
    cpu_per_rollout_s: f64,
    /// Wall time each rollout took beyond the bare rollout, all N busy.
    extra_per_round_s: f64,
}

/// A worker without an env: answers every rollout after `delay` with the reply of one real
/// rollout, recorded at start, its request id replaced.
struct Recorded {
    handshake: gymwire_proto::pb::HandshakeResponse,
    open: gymwire_proto::pb::OpenResponse,
    reply: gymwire_proto::pb::SessionResponse,
    delay: Duration,
}

impl Recorded {
    async fn new(args: &BenchPoolArgs, delay_s: f64) -> Result<Recorded> {
        use gymwire_proto::pb;
        let server = Service::new(gymwire_envs::registry().only("PointMass-v0")?, ServerConfig::default());
        let handshake = server.handshake(&pb::HandshakeRequest {
            protocol_version: gymwire_proto::PROTOCOL_VERSION,
            env_id: String::new(),
        })?;
        let open = server.open(&gymwire_bridge::OpenOptions::env("PointMass-v0").num_envs(1).to_pb())?;
        let c = LinearGaussianController::constant(args.horizon, 4, &[0.0, 0.0], 0.01)?;
        let spec = batch(1, 3).remove(0);
        let req = gymwire_bridge::grpc_client::rollout_request(args.horizon, None, &[(spec, Some(&c))]);
        let kind = gymwire_proto::pb::session_request::Kind::Rollout(req);
        let call = pb::CallRequest {
            session_id: open.session_id.clone(),
            request: Some(pb::SessionRequest { id: 1, kind: Some(kind) }),
        };
        let reply = server.call(call).await?;
        Ok(Recorded { handshake, open, reply, delay: Duration::from_secs_f64(delay_s) })
    }
}

#[tonic::async_trait]
impl gymwire_bridge::zenoh_transport::Backend for Recorded {
    async fn handshake(
        &self,
        _: gymwire_proto::pb::HandshakeRequest,
    ) -> Result<gymwire_proto::pb::HandshakeResponse, gymwire_proto::Error> {
        Ok(self.handshake.clone())
    }
    async fn open(
        &self,
        _: gymwire_proto::pb::OpenRequest,
    ) -> Result<gymwire_proto::pb::OpenResponse, gymwire_proto::Error> {
        Ok(self.open.clone())
    }
    async fn call(
        &self,
        req: gymwire_proto::pb::CallRequest,
    ) -> Result<gymwire_proto::pb::SessionResponse, gymwire_proto::Error> {
        tokio::time::sleep(self.delay).await;
        let mut r = self.reply.clone();
        r.id = req.request.map_or(0, |r| r.id);
        Ok(r)
    }
    async fn close(
        &self,
        _: gymwire_proto::pb::CloseSessionRequest,
    ) -> Result<gymwire_proto::pb::CloseSessionResponse, gymwire_proto::Error> {
        Ok(gymwire_proto::pb::CloseSessionResponse::default())
    }
}

/// How the pool reaches the simulated workers.
#[derive(Clone, Copy, PartialEq)]
enum Sim {
    /// zenoh clients of a router, in another process.
    Zenoh,
    /// gRPC servers on loopback ports, in another process.
    Grpc,
    /// Workers in this process that replay a recorded reply after the bare rollout's time:
    /// the pool's own cost, no env, no transport.
    InProcess,
}

async fn dispatch_overhead(args: &BenchPoolArgs, sim: Sim) -> Result<Dispatch> {
    let grpc = sim == Sim::Grpc;
    // The bare rollout: the same env, stepped here, with its sleeps; its CPU time (the steps
    // and the sleeps' system calls) is the env's, not the pool's.
    let (bare_s, _bare_cpu_s) = {
        let mut env = sleeping_registry(args.sim_step_ms)?.make("PointMass-v0", None)?;
        let c = LinearGaussianController::constant(args.horizon, 4, &[0.0, 0.0], 0.01)?;
        let n = 5;
        let (t0, cpu0) = (Instant::now(), cpu_time());
        for s in batch(n, 7) {
            gymwire_proto::rollout::rollout(env.as_mut(), &c, &s, args.horizon)?;
        }
        (t0.elapsed().as_secs_f64() / n as f64, cpu_time().saturating_sub(cpu0).as_secs_f64() / n as f64)
    };
    let config = PoolConfig { max_in_flight: 1, ..PoolConfig::default() };
    let n = args.sim_workers * args.sim_rounds;
    if sim == Sim::InProcess {
        // Workers that answer each rollout after sleeping the bare rollout's time, with a
        // reply recorded from a real one: no env and no transport in this process, so the CPU
        // counted is the pool's own (its dispatch, bookkeeping, decoding, timers).
        let recorded = Arc::new(Recorded::new(args, bare_s).await?);
        let sources: Vec<WorkerSource> = (0..args.sim_workers)
            .map(|i| WorkerSource::Backend { name: format!("s{i}"), backend: recorded.clone() })
            .collect();
        let (_, wall, cpu) = time_pool(&sources, args.sim_workers, config, args.horizon, n).await?;
        let wall_s = wall.as_secs_f64();
        return Ok(Dispatch {
            bare_s,
            wall_s,
            cpu_per_rollout_s: cpu.as_secs_f64() / n as f64,
            extra_per_round_s: (wall_s - args.sim_rounds as f64 * bare_s) / args.sim_rounds as f64,
        });
    }
    let router_ep = format!("tcp/127.0.0.1:{}", free_port()?);
    let ns = format!("sim{}", std::process::id());
    let mut cmd = Command::new(std::env::current_exe()?);
    cmd.args(["bench-pool", "--sim-host", &router_ep, "--sim-namespace", &ns]).args([
        "--sim-workers",
        &args.sim_workers.to_string(),
        "--sim-step-ms",
        &args.sim_step_ms.to_string(),
    ]);
    if grpc {
        cmd.arg("--sim-grpc");
    }
    let mut host =
        cmd.stdin(Stdio::piped()).stdout(Stdio::piped()).spawn().context("starting the simulated workers' process")?;
    let out = host.stdout.take().context("simulated host stdout")?;
    let mut grpc_addresses = Vec::new();
    let mut ready = false;
    for l in std::io::BufRead::lines(std::io::BufReader::new(out)).map_while(Result::ok) {
        if let Some(a) = l.strip_prefix("gymwire: grpc ") {
            grpc_addresses = a.split(',').map(String::from).collect();
        }
        if l.contains("simulated workers ready") {
            ready = true;
            break;
        }
    }
    if !ready {
        let _ = host.kill();
        bail!("the simulated workers' process exited before it was ready");
    }
    let sources: Vec<WorkerSource> = if grpc {
        grpc_addresses.into_iter().map(|address| WorkerSource::Grpc { address }).collect()
    } else {
        let client = ZenohOptions { connect: vec![router_ep], mode: Some("client".into()), ..Default::default() };
        vec![WorkerSource::Zenoh { keyexpr: format!("gymwire/{ns}/**"), options: client }]
    };
    let timed = time_pool(&sources, args.sim_workers, config, args.horizon, n).await;
    drop(host.stdin.take());
    let _ = host.wait();
    let (_, wall, cpu) = timed?;
    let wall_s = wall.as_secs_f64();
    Ok(Dispatch {
        bare_s,
        wall_s,
        cpu_per_rollout_s: cpu.as_secs_f64() / n as f64,
        // Every worker runs `sim_rounds` rollouts back to back: the ideal wall time is that
        // many bare rollouts; what is left, per round, is what the pool added to each.
        extra_per_round_s: (wall_s - args.sim_rounds as f64 * bare_s) / args.sim_rounds as f64,
    })
}
