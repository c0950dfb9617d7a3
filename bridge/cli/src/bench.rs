//! `gymwire bench`: per-step round trips (unary and session stream), batched steps, and T = 100
//! server-side rollouts, each beside in-process stepping of the same env and a raw TCP
//! ping-pong of the same payload sizes (the floor), all in one run.

use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use prost::Message;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};

use gymwire_bridge::{Client, ClientConfig, OpenOptions};
use gymwire_proto::controller::LinearGaussianController;
use gymwire_proto::pb;
use gymwire_proto::rollout::{Noise, RolloutSpec};
use gymwire_proto::{Dict, Env, Space, Value};

/// Arguments of `gymwire bench`.
#[derive(clap::Args)]
pub(crate) struct BenchArgs {
    /// grpc://HOST:PORT, local:ENV_ID for an in-process server, or spawn:ENV_ID for a
    /// gymwire-serve started for the purpose.
    address: String,
    /// Timed per-step round trips per measurement (at least 10: the first tenth is warm-up).
    #[arg(long, default_value_t = 3000, value_parser = clap::value_parser!(u32).range(10..))]
    steps: u32,
    /// Timed rollouts (at least 10).
    #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u32).range(10..))]
    rollouts: u32,
    /// Batch sizes for batched stepping.
    #[arg(long, value_delimiter = ',', default_value = "1,8,64")]
    batch: Vec<u32>,
    /// Also print the results as one JSON object on the last line.
    #[arg(long)]
    json: bool,
    /// Also serve the env (a native one) as a zenoh worker in this process and time its
    /// per-step round trip (query/reply over loopback TCP) beside gRPC's.
    #[arg(long)]
    zenoh: bool,
    /// A zenoh config file (JSON5) for both ends of --zenoh, e.g. one turning on
    /// `transport.unicast.lowlatency` (which needs `transport.unicast.qos.enabled: false`).
    #[arg(long, requires = "zenoh")]
    zenoh_config: Option<std::path::PathBuf>,
}

impl BenchArgs {
    /// Whether the run includes the zenoh worker (which needs a multi-threaded runtime).
    pub(crate) fn wants_zenoh(&self) -> bool {
        self.zenoh
    }
}

struct Stats {
    name: String,
    p50: f64,
    p99: f64,
    mean: f64,
    n: usize,
}

fn stats(name: impl Into<String>, mut d: Vec<Duration>) -> Stats {
    // The first tenth warms caches, connections and the allocator; it is not reported.
    let warm = d.len() / 10;
    d.drain(..warm);
    d.sort();
    let us = |x: Duration| x.as_secs_f64() * 1e6;
    let n = d.len().max(1);
    Stats {
        name: name.into(),
        p50: us(d[n / 2]),
        p99: us(d[(n * 99 / 100).min(n - 1)]),
        mean: d.iter().map(|x| us(*x)).sum::<f64>() / n as f64,
        n,
    }
}

pub(crate) async fn run(args: BenchArgs) -> Result<()> {
    let ((rows, targets), target) =
        crate::with_server(&args.address, &crate::zenoh_cmd::ZenohArgs::default(), async |authority: String| {
            bench(&authority, &args).await
        })
        .await?;
    println!("gymwire bench {target}");
    println!("machine: {}", machine());
    println!();
    println!("| measurement | n | p50 µs | p99 µs | mean µs | p50 / raw TCP p50 |");
    println!("|---|---:|---:|---:|---:|---:|");
    let floor = rows.iter().find(|r| r.name.starts_with("raw TCP")).map(|r| r.p50).unwrap_or(f64::NAN);
    for r in &rows {
        println!("| {} | {} | {:.1} | {:.1} | {:.2} | {:.2} |", r.name, r.n, r.p50, r.p99, r.mean, r.p50 / floor);
    }
    println!();
    for t in &targets {
        println!("{t}");
    }
    if args.json {
        let j: Vec<_> = rows
            .iter()
            .map(|r| serde_json::json!({"name": r.name, "n": r.n, "p50_us": r.p50, "p99_us": r.p99, "mean_us": r.mean}))
            .collect();
        println!("{}", serde_json::json!({"target": target, "machine": machine(), "rows": j, "targets": targets}));
    }
    Ok(())
}

pub(crate) fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0);
    format!("{cpu}, {cores} cores, {} {}", std::env::consts::OS, std::env::consts::ARCH)
}

async fn bench(authority: &str, args: &BenchArgs) -> Result<(Vec<Stats>, Vec<String>)> {
    let client = Client::connect(authority, ClientConfig::from_env()?).await?;
    let hs = client.handshake("").await?;
    let spec = hs.spec.clone();
    let mut rows = Vec::new();
    let action = spec.action_space.sample(&mut rand::rng());

    // In-process stepping of the same env, when it is a native one: the limit.
    let local = gymwire_envs::registry().make(&spec.id, None).ok();
    let inproc_mean = match local {
        Some(mut env) => {
            let d = time_local(env.as_mut(), &action, args.steps as usize * 10)?;
            let s = stats(format!("in-process step ({})", spec.id), d);
            let m = s.mean;
            rows.push(s);
            Some(m)
        }
        None => None,
    };

    // Payload sizes of one step on the wire, for the raw TCP floor.
    let mut s = client.open(&OpenOptions::env(spec.id.clone())).await?;
    s.reset(0, Some(0), &Dict::new()).await?;
    let st = s.step(0, &action).await?;
    let req_len =
        (pb::SessionRequest { id: 1, kind: Some(gymwire_bridge::grpc_client::step_request(0, &action)) }).encoded_len();
    let resp_len = pb::SessionResponse {
        id: 1,
        kind: Some(pb::session_response::Kind::Step(pb::StepResponse {
            observation: Some(gymwire_proto::convert::value_to_pb(st.observation.clone())),
            reward: st.reward,
            terminated: false,
            truncated: false,
            info: Some(gymwire_proto::convert::dict_to_pb(st.info.clone())),
        })),
    }
    .encoded_len();
    // Per-step round trips on every path, taking turns. On this 2-core VM a cross-thread
    // wake-up costs 5–90 µs depending on whether the other core sleeps, and series timed one
    // after another disagreed by up to 10× from run to run.
    let n = args.steps as usize;
    let echo_rt = crate::server_runtime()?;
    let mut framed = start_framed(&spec.id).await?;
    let timed = async {
        let mut tcp_echo = echo_tcp(&echo_rt, req_len, resp_len).await?;
        let mut unix_echo = echo_unix(&echo_rt, req_len, resp_len).await?;
        let out = vec![1u8; req_len];
        let mut inb = vec![0u8; resp_len];
        let spin = ClientConfig::default().reply_spin;
        let paths = 4 + framed.as_ref().map_or(0, |f| f.sessions.len());
        let mut d: Vec<Vec<Duration>> = vec![Vec::with_capacity(n); paths];
        // Blocks of BLOCK consecutive round trips per path, the paths taking turns: within a block
        // a path runs warm, as it does in use; across blocks every path samples the same machine.
        const BLOCK: usize = 100;
        for _ in 0..n.div_ceil(BLOCK) {
            for (k, (_, fs)) in framed.iter_mut().flat_map(|f| f.sessions.iter_mut()).enumerate() {
                for _ in 0..BLOCK {
                    let t0 = Instant::now();
                    let st = fs.step(0, &action).await?;
                    d[4 + k].push(t0.elapsed());
                    if st.terminated || st.truncated {
                        fs.reset(0, None, &Dict::new()).await?;
                    }
                }
            }
            for _ in 0..BLOCK {
                let t0 = Instant::now();
                tcp_echo.write_all(&out).await?;
                tcp_echo.read_exact(&mut inb).await?;
                d[0].push(t0.elapsed());
            }
            // The same floor with the client polling for its reply as the framed client does.
            for _ in 0..BLOCK {
                let t0 = Instant::now();
                tcp_echo.write_all(&out).await?;
                gymwire_bridge::framed::poll_briefly(tcp_echo.read_exact(&mut inb), spin).await?;
                d[3].push(t0.elapsed());
            }
            for _ in 0..BLOCK {
                let t0 = Instant::now();
                unix_echo.1.write_all(&out).await?;
                unix_echo.1.read_exact(&mut inb).await?;
                d[1].push(t0.elapsed());
            }
            for _ in 0..BLOCK {
                let t0 = Instant::now();
                let st = s.step(0, &action).await?;
                d[2].push(t0.elapsed());
                if st.terminated || st.truncated {
                    s.reset(0, None, &Dict::new()).await?;
                }
            }
        }
        let _ = std::fs::remove_file(&unix_echo.0);
        Ok::<_, anyhow::Error>(d)
    }
    .await;
    echo_rt.shutdown_background();
    let mut d = timed?.into_iter();
    let raw = stats(format!("raw TCP ping-pong ({req_len} B → {resp_len} B)"), d.next().unwrap_or_default());
    let raw_unix =
        stats(format!("raw Unix-socket ping-pong ({req_len} B → {resp_len} B)"), d.next().unwrap_or_default());
    let stream = stats("gRPC session stream step", d.next().unwrap_or_default());
    let raw_polling = stats(
        format!("raw TCP ping-pong, the client polling {:?} before parking", ClientConfig::default().reply_spin),
        d.next().unwrap_or_default(),
    );
    let (raw_p50, raw_unix_p50, stream_p50, raw_polling_p50) = (raw.p50, raw_unix.p50, stream.p50, raw_polling.p50);
    rows.extend([raw, raw_unix, raw_polling, stream]);
    let names: Vec<String> = framed.iter().flat_map(|f| f.sessions.iter().map(|(n, _)| n.clone())).collect();
    let mut framed_p50 = Vec::new();
    for (name, series) in names.into_iter().zip(d) {
        let r = stats(format!("framed step ({name})"), series);
        framed_p50.push(r.p50);
        rows.push(r);
    }

    let mut targets_early = Vec::new();
    // Unary calls on a server-held session.
    let mut u = client.open_unary(&OpenOptions::env(spec.id.clone())).await?;
    u.reset(0, Some(0), &Dict::new()).await?;
    let mut d = Vec::with_capacity(args.steps as usize);
    for _ in 0..args.steps {
        let t0 = Instant::now();
        let st = u.step(0, &action).await?;
        d.push(t0.elapsed());
        if st.terminated || st.truncated {
            u.reset(0, None, &Dict::new()).await?;
        }
    }
    let unary = stats("gRPC unary step", d);
    let unary_p50 = unary.p50;
    rows.push(unary);
    u.close().await?;
    // dm_env_rpc on the same port, from the agent's dm_env_rpc client (timed after the
    // interleaved paths, so compare it with them only loosely). Python servers do not answer it.
    let dm_authority = authority.trim_start_matches("grpc://").to_string();
    let (dm_action, dm_n) = (action.clone(), args.steps as usize);
    let dm_row = tokio::task::spawn_blocking(move || time_dm_env_rpc(&dm_authority, &dm_action, dm_n)).await?;
    match dm_row {
        Ok(r) => {
            targets_early.push(format!("dm_env_rpc step p50 / gRPC stream step p50 = {:.2}", r.p50 / stream_p50));
            rows.push(r);
        }
        Err(e) => targets_early.push(format!("dm_env_rpc: not timed ({e})")),
    }
    let zenoh_row = if args.zenoh {
        Some(time_zenoh(&spec.id, &action, args.steps as usize, args.zenoh_config.as_deref()).await?)
    } else {
        None
    };

    // Batched steps (NEXT_STEP autoreset keeps every instance running).
    for &n in &args.batch {
        let mut b = client
            .open(&OpenOptions::env(spec.id.clone()).num_envs(n))
            .await
            .with_context(|| format!("opening {n} instances"))?;
        b.reset_batch(Some(0), vec![], &Dict::new(), vec![]).await?;
        let acts: Vec<&Value> = (0..n).map(|_| &action).collect();
        let batched = spec.action_space.concatenate(&acts)?;
        let iters = (args.steps as usize / (n as usize).max(1)).max(200);
        let mut d = Vec::with_capacity(iters);
        for _ in 0..iters {
            let t0 = Instant::now();
            b.step_batch(&batched).await?;
            d.push(t0.elapsed());
        }
        rows.push(stats(format!("gRPC batched step, N = {n} (per batch)"), d));
    }

    // Server-side rollout of T = 100 (or the episode limit).
    let horizon = spec.max_episode_steps.map_or(100, |m| (m as usize).min(100));
    let mut targets =
        vec![format!("session-stream step p50 / raw TCP p50 = {:.2} (target ≤ 1.3)", stream_p50 / raw_p50)];
    targets.append(&mut targets_early);
    if let Some(z) = zenoh_row {
        targets.push(format!(
            "zenoh step p50 / gRPC unary step p50 = {:.2}, / gRPC stream step p50 = {:.2} (target ≤ 1)",
            z.p50 / unary_p50,
            z.p50 / stream_p50
        ));
        rows.push(z);
    }
    if let Space::Box(bx) = &spec.action_space {
        let (dx, du) = (spec.observation_space.flatdim(), bx.numel());
        let ctrl = LinearGaussianController::constant(horizon, dx, &vec![0.0; du], 0.01)?;
        let mut d = Vec::with_capacity(args.rollouts as usize);
        for k in 0..args.rollouts {
            let spec_k =
                RolloutSpec { reset_seed: Some(k as u64), reset_options: Dict::new(), noise: Noise::Seed(k as u64) };
            let t0 = Instant::now();
            s.rollout(horizon, Some(&ctrl), &[(spec_k, None)]).await?;
            d.push(t0.elapsed());
        }
        let r = stats(format!("server-side rollout, T = {horizon}"), d);
        if let Some(m) = inproc_mean {
            let budget = 2.0 * stream_p50 + horizon as f64 * m;
            targets.push(format!(
                "rollout p50 = {:.1} µs vs budget 2 × stream p50 + {horizon} × in-process step = {budget:.1} µs: {:.2} of budget (target ≤ 1)",
                r.p50,
                r.p50 / budget
            ));
        }
        rows.push(r);
        match framed.as_mut() {
            Some(f) => {
                let (tcp, unix) = (framed_p50[0], framed_p50[1]);
                targets.push(format!(
                    "framed TCP step p50 / raw TCP p50 = {:.2} (target ≤ 1.3), / raw TCP with the client polling = {:.2}; \
                     framed Unix step p50 / raw Unix p50 = {:.2}; framed Unix / framed TCP p50 = {:.2} (target < 1)",
                    tcp / raw_p50,
                    tcp / raw_polling_p50,
                    unix / raw_unix_p50,
                    unix / tcp
                ));
                let fs = &mut f.sessions[0].1;
                let mut d = Vec::with_capacity(args.rollouts as usize);
                for k in 0..args.rollouts {
                    let spec_k = RolloutSpec {
                        reset_seed: Some(k as u64),
                        reset_options: Dict::new(),
                        noise: Noise::Seed(k as u64),
                    };
                    let t0 = Instant::now();
                    fs.rollout(horizon, Some(&ctrl), &[(spec_k, None)]).await?;
                    d.push(t0.elapsed());
                }
                let r = stats(format!("framed server-side rollout, T = {horizon} (TCP)"), d);
                if let Some(m) = inproc_mean {
                    let fastest = tcp.min(unix).min(stream_p50);
                    let budget = 2.0 * fastest + horizon as f64 * m;
                    targets.push(format!(
                        "framed rollout p50 = {:.1} µs vs budget 2 × fastest step p50 + {horizon} × in-process step = {budget:.1} µs: {:.2} of budget (target ≤ 1)",
                        r.p50,
                        r.p50 / budget
                    ));
                }
                rows.push(r);
            }
            None => {
                targets.push(format!("framed path: not timed ({} is not a native env served in this process)", spec.id))
            }
        }
    }
    s.close().await?;
    if let Some(f) = framed {
        f.stop().await;
    }
    Ok((rows, targets))
}

/// Per-step round trips of dm_env_rpc `Step`s (every observation requested) on a world of the
/// server at `authority`, through [`gymwire_bridge::dm_env_rpc::DmEnvRemote`].
fn time_dm_env_rpc(authority: &str, action: &Value, n: usize) -> Result<Stats> {
    let mut env = gymwire_bridge::dm_env_rpc::DmEnvRemote::connect(authority, None, ClientConfig::from_env()?)?;
    let d = time_local(&mut env, action, n)?;
    Ok(stats("dm_env_rpc step (the agent's dmenv:// client)", d))
}

/// Per-step round trips to `env_id` served as a zenoh worker in this process, over loopback
/// TCP: the same unary session machinery as gRPC's `Call`, carried by a zenoh query.
async fn time_zenoh(env_id: &str, action: &Value, n: usize, config: Option<&std::path::Path>) -> Result<Stats> {
    use gymwire_bridge::zenoh_transport::{Backend, ZenohClient, ZenohOptions, serve_zenoh};
    let registry = gymwire_envs::registry()
        .only(env_id)
        .with_context(|| format!("--zenoh serves a native env; {env_id} is not one"))?;
    let port = std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let ids = registry.ids();
    let backend = std::sync::Arc::new(gymwire_bridge::Service::new(registry, gymwire_bridge::ServerConfig::default()));
    let config_file = config.map(std::path::Path::to_path_buf);
    let listen =
        ZenohOptions { listen: vec![endpoint.clone()], config_file: config_file.clone(), ..ZenohOptions::default() };
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    // The worker gets a runtime of its own, as a separate process would have.
    let rt = crate::server_runtime()?;
    let worker = rt.spawn(async move {
        serve_zenoh(backend, &ids, "bench", "w", &listen, |_| {}, async move {
            let _ = stop_rx.await;
        })
        .await
    });
    let connect = ZenohOptions { connect: vec![endpoint], config_file, ..ZenohOptions::default() };
    let client = ZenohClient::connect("gymwire/bench/**", &connect, Duration::from_secs(10)).await?;
    let open = client
        .open(pb::OpenRequest { env_id: String::new(), num_envs: 1, autoreset_mode: 0, render_mode: String::new() })
        .await?;
    let call = |kind| pb::CallRequest {
        session_id: open.session_id.clone(),
        request: Some(pb::SessionRequest { id: 0, kind: Some(kind) }),
    };
    let reset = || {
        pb::session_request::Kind::Reset(pb::ResetRequest {
            index: 0,
            seed: Some(0),
            options: None,
            wide_seed: Vec::new(),
        })
    };
    client.call(call(reset())).await?;
    let step = gymwire_bridge::grpc_client::step_request(0, action);
    let mut d = Vec::with_capacity(n);
    for _ in 0..n {
        let t0 = Instant::now();
        let r = client.call(call(step.clone())).await?;
        d.push(t0.elapsed());
        if let Some(pb::session_response::Kind::Step(s)) = r.kind
            && (s.terminated || s.truncated)
        {
            client.call(call(reset())).await?;
        }
    }
    let _ = client.close(pb::CloseSessionRequest { session_id: open.session_id.clone() }).await;
    let _ = stop_tx.send(());
    let _ = worker.await;
    rt.shutdown_background();
    let name = match config {
        Some(c) => format!("zenoh step (query/reply, loopback TCP, config {})", c.display()),
        None => "zenoh step (query/reply, loopback TCP)".to_string(),
    };
    Ok(stats(name, d))
}

/// The framed fast path to an env served in this process (a runtime of its own, as a server
/// process would have) on loopback TCP and on a Unix socket, a session open on each.
struct FramedBench {
    rt: tokio::runtime::Runtime,
    servers: Vec<gymwire_bridge::framed::FramedServer>,
    sessions: Vec<(String, gymwire_bridge::grpc_client::Session)>,
    dir: std::path::PathBuf,
}

impl FramedBench {
    async fn stop(self) {
        for (_, s) in self.sessions {
            let _ = s.close().await;
        }
        for server in self.servers {
            let _ = self.rt.spawn(server.shutdown()).await;
        }
        self.rt.shutdown_background();
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

/// [`FramedBench`] for `env_id`; `None` when it is not a native env.
async fn start_framed(env_id: &str) -> Result<Option<FramedBench>> {
    use gymwire_bridge::framed::{self, Endpoint};
    let Ok(registry) = gymwire_envs::registry().only(env_id) else { return Ok(None) };
    let service = gymwire_bridge::Service::new(registry, gymwire_bridge::ServerConfig::default());
    let dir = std::env::temp_dir().join(format!("gymwire-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let mut f = FramedBench { rt: crate::server_runtime()?, servers: Vec::new(), sessions: Vec::new(), dir };
    let endpoints =
        [("TCP", Endpoint::Tcp("127.0.0.1:0".into())), ("Unix socket", Endpoint::Unix(f.dir.join("env.sock")))];
    for (name, ep) in endpoints {
        let svc = service.clone();
        let opened = async {
            let server = f.rt.spawn(async move { framed::spawn(svc, &ep).await }).await??;
            let config = ClientConfig::from_env()?;
            let s =
                gymwire_bridge::grpc_client::Session::open_framed(server.endpoint(), &OpenOptions::default(), &config)
                    .await;
            Ok::<_, anyhow::Error>((server, s))
        }
        .await;
        match opened {
            Ok((server, Ok(mut s))) => {
                f.servers.push(server);
                s.reset(0, Some(0), &Dict::new()).await?;
                f.sessions.push((name.to_string(), s));
            }
            Ok((server, Err(e))) => {
                f.servers.push(server);
                f.stop().await;
                return Err(e.into());
            }
            Err(e) => {
                f.stop().await;
                return Err(e);
            }
        }
    }
    Ok(Some(f))
}

/// A loopback TCP echo on `rt` (the floor: it crosses threads and the kernel as a transport's
/// round trip does, with no framing), `req` bytes in and `resp` bytes out per round.
async fn echo_tcp(rt: &tokio::runtime::Runtime, req: usize, resp: usize) -> Result<TcpStream> {
    let listener = std::net::TcpListener::bind("127.0.0.1:0")?;
    listener.set_nonblocking(true)?;
    let addr = listener.local_addr()?;
    rt.spawn(async move {
        let listener = TcpListener::from_std(listener)?;
        let (sock, _) = listener.accept().await?;
        sock.set_nodelay(true)?;
        echo(sock, req, resp).await
    });
    let sock = TcpStream::connect(addr).await?;
    sock.set_nodelay(true)?;
    Ok(sock)
}

/// Answers every `req` bytes read with `resp` bytes until the peer goes.
async fn echo(mut sock: impl AsyncReadExt + AsyncWriteExt + Unpin, req: usize, resp: usize) -> std::io::Result<()> {
    let mut inb = vec![0u8; req];
    let out = vec![7u8; resp];
    loop {
        if sock.read_exact(&mut inb).await.is_err() {
            return Ok(());
        }
        sock.write_all(&out).await?;
    }
}

/// [`echo_tcp`] over a Unix socket; returns its path with the connection.
async fn echo_unix(
    rt: &tokio::runtime::Runtime,
    req: usize,
    resp: usize,
) -> Result<(std::path::PathBuf, tokio::net::UnixStream)> {
    let path = std::env::temp_dir().join(format!("gymwire-bench-echo-{}.sock", std::process::id()));
    let _ = std::fs::remove_file(&path);
    let listener = std::os::unix::net::UnixListener::bind(&path)?;
    listener.set_nonblocking(true)?;
    rt.spawn(async move {
        let listener = tokio::net::UnixListener::from_std(listener)?;
        echo(listener.accept().await?.0, req, resp).await
    });
    let sock = tokio::net::UnixStream::connect(&path).await?;
    Ok((path, sock))
}

fn time_local(env: &mut dyn Env, action: &Value, n: usize) -> Result<Vec<Duration>> {
    env.reset(Some(0), &Dict::new())?;
    let mut d = Vec::with_capacity(n);
    for _ in 0..n {
        let t0 = Instant::now();
        let st = env.step(action)?;
        d.push(t0.elapsed());
        if st.terminated || st.truncated {
            env.reset(None, &Dict::new())?;
        }
    }
    Ok(d)
}
