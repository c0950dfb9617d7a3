//! `gymwire`: serve envs over gRPC, check servers against the protocol, benchmark transports.

mod bench;
mod bench_pool;
mod robot;
mod zenoh_cmd;

use std::net::SocketAddr;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand, ValueEnum};

use gymwire_bridge::{Address, ServerConfig};
use gymwire_conformance::SuiteOptions;
use gymwire_proto::validate::ActionBounds;

#[derive(Parser)]
#[command(name = "gymwire", version, about = "Gymnasium envs over the network: serve, check, bench")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
enum Bounds {
    /// Out-of-bounds actions get INVALID_ARGUMENT.
    Reject,
    /// Out-of-bounds actions are clipped into the Box.
    Clip,
}

#[derive(Subcommand)]
enum Command {
    /// Serve a native env over gRPC until Ctrl-C or SIGTERM.
    Serve {
        /// Env id, e.g. PointMass-v0 or Nav2D-v0 (`gymwire envs` lists them).
        env_id: String,
        /// Address to listen on; port 0 picks a free port (printed on start).
        #[arg(long, default_value = "127.0.0.1:50051")]
        listen: SocketAddr,
        /// Env instances per session by default.
        #[arg(long, default_value_t = 1)]
        num_envs: u32,
        /// Most env instances one session may ask for.
        #[arg(long, default_value_t = 256)]
        max_num_envs: u32,
        /// What per-step calls do with out-of-bounds actions.
        #[arg(long, value_enum, default_value_t = Bounds::Reject)]
        action_bounds: Bounds,
        /// Largest message accepted, in bytes.
        #[arg(long, default_value_t = 64 << 20)]
        max_message_bytes: usize,
        /// Sleep this many milliseconds in every step: a stand-in for a slower simulator when
        /// testing or benchmarking distribution.
        #[arg(long, default_value_t = 0.0)]
        step_delay_ms: f64,
        /// Async worker threads. One gives the lowest per-step latency; long env calls (rollouts,
        /// batches, renders) leave the worker while they run, so other sessions go on meanwhile.
        #[arg(long, default_value_t = 1)]
        threads: usize,
        #[command(flatten)]
        auth: robot::ServerAuthArgs,
        /// Serve as a zenoh worker (liveliness token gymwire/<namespace>/<env>/<worker>) instead
        /// of on a gRPC port.
        #[arg(long)]
        zenoh: bool,
        /// Also serve the framed fast path on tcp://HOST:PORT, tls://HOST:PORT (with --tls-cert/--tls-key)
        /// or unix:PATH (repeatable), from
        /// the same sessions and limits as the gRPC port.
        #[arg(long)]
        framed: Vec<String>,
        #[command(flatten)]
        worker: zenoh_cmd::WorkerArgs,
        #[command(flatten)]
        zenoh_args: zenoh_cmd::ZenohArgs,
    },
    /// Put a gRPC-only server on the zenoh network, or relay any server (zenoh, gRPC, framed) on a
    /// loopback gRPC port that also answers dm_env_rpc.
    Bridge(zenoh_cmd::BridgeArgs),
    /// A zenoh router: the rendezvous that workers and agents on several hosts connect to.
    Router(zenoh_cmd::RouterArgs),
    /// Serve a robot (the simulated arm of a robot config) and control its e-stop.
    #[command(subcommand)]
    Robot(robot::RobotCommand),
    /// Development certificates and tokens for TLS, mutual TLS and bearer-token servers.
    #[command(subcommand)]
    Tls(robot::TlsCommand),
    /// Run the protocol conformance suite against a server; exits non-zero on a failure.
    Check {
        /// grpc://HOST:PORT, grpcs://HOST:PORT (TLS and token from GYMWIRE_TLS_CA/_CERT/_KEY and
        /// GYMWIRE_TOKEN[_FILE]), zenoh:KEYEXPR (a zenoh worker, through an in-process bridge),
        /// local:ENV_ID to check an in-process server, or spawn:ENV_ID to check a gymwire-serve
        /// started for the purpose.
        address: String,
        /// Env to check on a multi-env server (default: the server's default env).
        #[arg(long, default_value = "")]
        env: String,
        /// Run only checks whose name contains this.
        #[arg(long)]
        filter: Option<String>,
        /// Seed for every seeded reset.
        #[arg(long, default_value_t = 1234)]
        seed: u64,
        /// Deadline per call, in seconds.
        #[arg(long, default_value_t = 30.0)]
        timeout: f64,
        #[command(flatten)]
        zenoh: zenoh_cmd::ZenohArgs,
    },
    /// Benchmark per-step round trips, batched steps and rollouts against in-process stepping
    /// and a raw TCP ping-pong of the same payload sizes.
    Bench(bench::BenchArgs),
    /// Time the worker pool: rollout throughput with 1 and 2 worker processes, and the dispatch
    /// overhead with many simulated (sleeping) workers, side by side.
    BenchPool(bench_pool::BenchPoolArgs),
    /// List the native env ids.
    Envs,
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    // `serve` runs the server on a multi-threaded runtime with `--threads` workers; the client
    // commands run on the current thread, which measured fastest for one connection (see
    // docs/bench.md).
    let runtime = match &cli.command {
        Command::Serve { threads, .. } => {
            tokio::runtime::Builder::new_multi_thread().worker_threads((*threads).max(1)).enable_all().build()
        }
        // A trial blocks its call for seconds; the e-stop must still get through meanwhile.
        Command::Robot(robot::RobotCommand::Serve { .. }) => {
            tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()
        }
        // zenoh's session blocks in place while it opens, which needs a multi-threaded runtime.
        Command::Bridge(_) | Command::Router(_) | Command::BenchPool(_) => {
            tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()
        }
        Command::Bench(a) if a.wants_zenoh() => {
            tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()
        }
        Command::Check { address, .. } if address.starts_with("zenoh:") => {
            tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()
        }
        _ => tokio::runtime::Builder::new_current_thread().enable_all().build(),
    };
    let runtime = match runtime {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: cannot start the async runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    match runtime.block_on(run(cli.command)) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

async fn run(cmd: Command) -> Result<ExitCode> {
    match cmd {
        Command::Serve {
            env_id,
            listen,
            num_envs,
            max_num_envs,
            action_bounds,
            max_message_bytes,
            step_delay_ms,
            threads: _,
            auth,
            zenoh,
            framed,
            worker,
            zenoh_args,
        } => {
            let mut registry = gymwire_envs::registry().only(&env_id)?;
            if step_delay_ms != 0.0 {
                registry = delayed(&registry, step_delay_ms)?;
            }
            let mut config = auth
                .apply(ServerConfig::default())?
                .with_action_bounds(match action_bounds {
                    Bounds::Reject => ActionBounds::Reject,
                    Bounds::Clip => ActionBounds::Clip,
                })
                .with_max_message_bytes(max_message_bytes);
            config.max_num_envs = max_num_envs;
            config = config.with_num_envs(num_envs);
            if zenoh {
                if config.tls.is_some() || config.token.is_some() {
                    anyhow::bail!(
                        "--tls-*/--token-file secure the gRPC port; a zenoh worker's links are secured by \
                         zenoh's own TLS and access control (--zenoh-config)"
                    );
                }
                let ids = registry.ids();
                let server = gymwire_bridge::Service::new(registry, config);
                zenoh_cmd::serve_worker(std::sync::Arc::new(server), &ids, &worker, &zenoh_args).await?;
                return Ok(ExitCode::SUCCESS);
            }
            gymwire_bridge::auth::check_listen(listen, config.tls.is_some(), config.insecure)?;
            let scheme = if config.tls.is_some() { "grpcs" } else { "grpc" };
            let listener =
                tokio::net::TcpListener::bind(listen).await.with_context(|| format!("cannot listen on {listen}"))?;
            let addr = listener.local_addr()?;
            // Tests and scripts read this line to learn the port.
            println!("gymwire: serving {env_id} on {scheme}://{addr}");
            let service = gymwire_bridge::Service::new(registry, config);
            let mut framed_servers = Vec::new();
            for f in &framed {
                let endpoint = gymwire_bridge::framed::Endpoint::parse(f)?;
                let server = gymwire_bridge::framed::spawn(service.clone(), &endpoint).await?;
                println!("gymwire: serving {env_id} on {}", server.endpoint());
                framed_servers.push(server);
            }
            gymwire_bridge::grpc_server::serve_service(service, listener, shutdown_signal()).await?;
            for s in framed_servers {
                s.shutdown().await;
            }
            eprintln!("gymwire: stopped");
            Ok(ExitCode::SUCCESS)
        }
        Command::Check { address, env, filter, seed, timeout, zenoh } => {
            let opts = SuiteOptions { env_id: env, seed, timeout: Duration::from_secs_f64(timeout), filter };
            let (report, target) = with_server(&address, &zenoh, async |authority: String| {
                let r = gymwire_conformance::run(&authority, opts).await;
                Ok(r)
            })
            .await?;
            println!("gymwire check {target}");
            print!("{}", report.table());
            Ok(if report.passed() { ExitCode::SUCCESS } else { ExitCode::FAILURE })
        }
        Command::Bench(args) => {
            bench::run(args).await?;
            Ok(ExitCode::SUCCESS)
        }
        Command::BenchPool(args) => {
            bench_pool::run(args).await?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Bridge(args) => {
            zenoh_cmd::bridge(args).await?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Router(args) => {
            zenoh_cmd::router(args).await?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Robot(cmd) => {
            robot::run(cmd).await?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Tls(cmd) => {
            robot::tls(cmd)?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Envs => {
            for id in gymwire_envs::registry().ids() {
                println!("{id}");
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}

/// Runs `f` against the server at `address`; a `local:` address gets an in-process server on a
/// free loopback port for the duration.
pub(crate) async fn with_server<T>(
    address: &str,
    zenoh: &zenoh_cmd::ZenohArgs,
    f: impl AsyncFnOnce(String) -> Result<T>,
) -> Result<(T, String)> {
    match Address::parse(address)? {
        Address::Zenoh { keyexpr } => zenoh_cmd::with_zenoh(&keyexpr, zenoh, f).await,
        Address::DmEnv { .. } => anyhow::bail!(
            "{address} speaks dm_env_rpc, not the gymwire protocol this command checks; DeepMind's compliance \
             suite (dm_env_rpc.v1.compliance) checks dm_env_rpc servers (docs/protocol.md, \"dm_env_rpc\")"
        ),
        a @ Address::Grpc { .. } => Ok((f(a.to_string()).await?, address.to_string())),
        Address::Framed { endpoint } => {
            // The suite speaks gRPC: an in-process relay turns each of its sessions into a
            // framed connection (streams become one call per request, as through zenoh).
            let config = gymwire_bridge::ClientConfig::default().with_env_auth()?;
            let backend = std::sync::Arc::new(gymwire_bridge::framed::FramedBackend::new(endpoint.clone(), config));
            let (out, addr) = through_relay(backend, f).await?;
            Ok((out?, format!("{endpoint} (through an in-process relay on grpc://{addr})")))
        }
        Address::Spawn { env_id } => {
            let server = tokio::task::spawn_blocking(move || {
                gymwire_bridge::SpawnedServer::start(&env_id, &gymwire_bridge::SpawnOptions::default())
            })
            .await??;
            let authority = server.authority().to_string();
            let out = f(authority.clone()).await;
            drop(server);
            Ok((out?, format!("{address} (gymwire-serve on grpc://{authority})")))
        }
        Address::Local { env_id } => {
            let registry = gymwire_envs::registry().only(&env_id)?;
            // The in-process server gets a runtime of its own, as a separate server process
            // would have, so client and server do not share one thread.
            let rt = server_runtime()?;
            let server =
                rt.spawn(gymwire_bridge::spawn(registry, ServerConfig::default(), "127.0.0.1:0".parse()?)).await??;
            let authority = server.local_addr.to_string();
            let out = f(authority.clone()).await;
            server.shutdown().await?;
            rt.shutdown_background();
            Ok((out?, format!("{address} (in-process server on grpc://{authority})")))
        }
    }
}

/// Runs `f` against an in-process gRPC relay (on a runtime of its own, as a separate process
/// would have) in front of `backend`; returns its result and the relay's address.
pub(crate) async fn through_relay<T>(
    backend: std::sync::Arc<dyn gymwire_bridge::relay::Backend>,
    f: impl AsyncFnOnce(String) -> Result<T>,
) -> Result<(Result<T>, std::net::SocketAddr)> {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let addr = listener.local_addr()?;
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let rt = server_runtime()?;
    let served = rt.spawn(gymwire_bridge::relay::serve_backend_grpc(backend, listener, 64 << 20, async move {
        let _ = rx.await;
    }));
    let out = f(format!("grpc://{addr}")).await;
    let _ = tx.send(());
    let _ = served.await;
    rt.shutdown_background();
    Ok((out, addr))
}

/// A one-worker runtime for in-process servers (`local:` addresses, the raw TCP echo).
pub(crate) fn server_runtime() -> Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .thread_name("gymwire-local-server")
        .enable_all()
        .build()?)
}

/// `registry` with every env's steps delayed by `ms` milliseconds.
fn delayed(registry: &gymwire_proto::Registry, ms: f64) -> Result<gymwire_proto::Registry> {
    if !(ms.is_finite() && (0.0..=60_000.0).contains(&ms)) {
        anyhow::bail!("--step-delay-ms {ms}: expected a number of milliseconds in 0..=60000");
    }
    let delay = std::time::Duration::from_secs_f64(ms / 1000.0);
    let mut out = gymwire_proto::Registry::new();
    for id in registry.ids() {
        let factory = registry.get(&id)?.clone();
        out.register(std::sync::Arc::new((factory.spec(), move |mode: Option<&str>| {
            Ok(Box::new(gymwire_proto::wrappers::StepDelay::new(factory.make(mode)?, delay))
                as Box<dyn gymwire_proto::Env>)
        })));
    }
    Ok(out)
}

pub(crate) async fn shutdown_signal() {
    #[cfg(unix)]
    {
        let mut term = match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(s) => s,
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
                return;
            }
        };
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = term.recv() => {}
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}
