//! The zenoh side of the `gymwire` command: the flags that join a zenoh network, serving a
//! native env as a zenoh worker, and `gymwire bridge` between gRPC and zenoh.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::Args;

use gymwire_bridge::zenoh_transport::{self, Backend, ZenohClient, ZenohOptions};
use gymwire_bridge::{Address, Client, ClientConfig};

/// How to join the zenoh network (every command that speaks zenoh takes these).
#[derive(Args, Clone, Debug, Default)]
pub(crate) struct ZenohArgs {
    /// A zenoh config file (JSON5); the flags below apply on top of it.
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// A zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable). With endpoints and
    /// no config file, multicast scouting is off.
    #[arg(long)]
    pub connect: Vec<String>,
    /// A zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable).
    #[arg(long)]
    pub zenoh_listen: Vec<String>,
    /// peer (default), client or router.
    #[arg(long)]
    pub zenoh_mode: Option<String>,
}

impl ZenohArgs {
    /// The options; where no flag is given, `GYMWIRE_ZENOH_*` as the library tools read them.
    pub(crate) fn options(&self) -> ZenohOptions {
        ZenohOptions {
            config_file: self.zenoh_config.clone(),
            connect: self.connect.clone(),
            listen: self.zenoh_listen.clone(),
            mode: self.zenoh_mode.clone(),
        }
        .or_env()
    }
}

/// Which worker this is: `gymwire/<namespace>/<env>/<worker>`.
#[derive(Args, Clone, Debug)]
pub(crate) struct WorkerArgs {
    /// The key space's namespace (one per lab, cluster or experiment).
    #[arg(long, default_value = "default")]
    pub namespace: String,
    /// This worker's id (default: host name and process id).
    #[arg(long)]
    pub worker_id: Option<String>,
}

impl WorkerArgs {
    pub(crate) fn worker_id(&self) -> String {
        self.worker_id.clone().unwrap_or_else(|| {
            let host = std::fs::read_to_string("/etc/hostname").map(|h| h.trim().to_string()).unwrap_or_default();
            let host = if host.is_empty() { "host".to_string() } else { host.replace(['/', '*', '$', '?', '#'], "_") };
            format!("{host}-{}", std::process::id())
        })
    }
}

/// Serves `backend`'s envs as a zenoh worker until Ctrl-C or SIGTERM, printing its keys.
pub(crate) async fn serve_worker(
    backend: Arc<dyn Backend>,
    env_ids: &[String],
    worker: &WorkerArgs,
    z: &ZenohArgs,
) -> Result<()> {
    let id = worker.worker_id();
    zenoh_transport::serve_zenoh(
        backend,
        env_ids,
        &worker.namespace,
        &id,
        &z.options(),
        |keys| {
            // Tests and scripts read these lines to learn the keys.
            for k in &keys.keys {
                println!("gymwire: serving on zenoh:{k}");
            }
        },
        crate::shutdown_signal(),
    )
    .await?;
    eprintln!("gymwire: stopped");
    Ok(())
}

/// `gymwire bridge`.
#[derive(Args)]
pub(crate) struct BridgeArgs {
    /// What to bridge from: grpc://HOST:PORT / grpcs://HOST:PORT (a gRPC-only server to put on
    /// zenoh, with --to), or with --listen any of zenoh:KEYEXPR, grpc(s)://, tcp://, unix: to
    /// offer over gRPC and dm_env_rpc on a loopback port (a Python server gets dm_env_rpc so).
    #[arg(long)]
    from: String,
    /// zenoh:gymwire/<namespace>: declare the gRPC server's envs as a worker in that namespace.
    #[arg(long, conflicts_with = "listen")]
    to: Option<String>,
    /// HOST:PORT to serve --from on over gRPC and dm_env_rpc (port 0 picks one; printed on start).
    #[arg(long)]
    listen: Option<SocketAddr>,
    /// The worker id under --to (default: host name and process id).
    #[arg(long)]
    worker_id: Option<String>,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

pub(crate) async fn bridge(args: BridgeArgs) -> Result<()> {
    match (Address::parse(&args.from)?, &args.to, args.listen) {
        (a @ Address::Grpc { .. }, Some(to), None) => {
            let ns = to
                .strip_prefix("zenoh:")
                .and_then(|k| k.strip_prefix(&format!("{}/", zenoh_transport::KEY_ROOT)))
                .filter(|ns| !ns.is_empty() && !ns.contains('/'))
                .with_context(|| format!("--to {to:?}: expected zenoh:gymwire/<namespace>"))?
                .to_string();
            let client = Client::connect(&a.to_string(), ClientConfig::from_env()?).await?;
            let hs = client.handshake("").await.context("handshake with the gRPC server")?;
            let env_ids = if hs.env_ids.is_empty() { vec![hs.spec.id.clone()] } else { hs.env_ids.clone() };
            let worker = WorkerArgs { namespace: ns, worker_id: args.worker_id };
            serve_worker(Arc::new(client), &env_ids, &worker, &args.zenoh).await
        }
        (from, None, Some(listen)) => {
            gymwire_bridge::auth::check_listen(listen, false, false)?;
            let (backend, what): (Arc<dyn Backend>, String) = match from {
                Address::Zenoh { keyexpr } => {
                    let client = ZenohClient::connect(&keyexpr, &args.zenoh.options(), Duration::from_secs(10)).await?;
                    let what = format!("zenoh:{}", client.worker());
                    (Arc::new(client), what)
                }
                a @ Address::Grpc { .. } => {
                    (Arc::new(Client::connect(&a.to_string(), ClientConfig::from_env()?).await?), a.to_string())
                }
                Address::Framed { endpoint } => {
                    let config = ClientConfig::default().with_env_auth()?;
                    (
                        Arc::new(gymwire_bridge::framed::FramedBackend::new(endpoint.clone(), config)),
                        endpoint.to_string(),
                    )
                }
                other => {
                    bail!("--from {other}: expected grpc://, grpcs://, tcp://, unix: or zenoh: to relay with --listen")
                }
            };
            let listener =
                tokio::net::TcpListener::bind(listen).await.with_context(|| format!("cannot listen on {listen}"))?;
            let addr = listener.local_addr()?;
            // Tests and scripts read this line to learn the port.
            println!("gymwire: bridging {what} on grpc://{addr}");
            zenoh_transport::serve_backend_grpc(backend, listener, 64 << 20, crate::shutdown_signal()).await?;
            eprintln!("gymwire: stopped");
            Ok(())
        }
        _ => bail!(
            "expected --from grpc://HOST:PORT --to zenoh:gymwire/<namespace>, or --from ADDRESS --listen HOST:PORT \
             (ADDRESS: zenoh:KEYEXPR, grpc://, grpcs://, tcp:// or unix:)"
        ),
    }
}

/// Runs `f` against a zenoh worker offered on a loopback gRPC port for the duration.
pub(crate) async fn with_zenoh<T>(
    keyexpr: &str,
    z: &ZenohArgs,
    f: impl AsyncFnOnce(String) -> Result<T>,
) -> Result<(T, String)> {
    let client = ZenohClient::connect(keyexpr, &z.options(), Duration::from_secs(10)).await?;
    let worker = client.worker().to_string();
    let (out, addr) = crate::through_relay(Arc::new(client), f).await?;
    Ok((out?, format!("zenoh:{worker} (through an in-process bridge on grpc://{addr})")))
}

/// `gymwire router`.
#[derive(Args)]
pub(crate) struct RouterArgs {
    /// An endpoint to listen on (repeatable), e.g. tcp/0.0.0.0:7447 or tls/0.0.0.0:7447;
    /// replaces the config file's. Default: the config file's, else tcp/127.0.0.1:7447.
    #[arg(long = "listen")]
    listen: Vec<String>,
    /// Other routers to connect to (repeatable).
    #[arg(long)]
    connect: Vec<String>,
    /// A zenoh config file (JSON5): TLS links and access control go here; the flags apply on
    /// top of it.
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
}

/// Runs a zenoh router until Ctrl-C or SIGTERM. Workers (`gymwire serve --zenoh --connect`)
/// and agents (`GYMWIRE_ZENOH_CONNECT`) on any host reach each other through it; peers then
/// also link directly where they can.
pub(crate) async fn router(mut args: RouterArgs) -> Result<()> {
    if args.listen.is_empty() && args.zenoh_config.is_none() {
        args.listen.push("tcp/127.0.0.1:7447".into());
    }
    let opts = ZenohOptions {
        config_file: args.zenoh_config.clone(),
        connect: args.connect.clone(),
        listen: args.listen.clone(),
        mode: Some("router".into()),
    };
    let session = opts.open().await?;
    if args.zenoh_config.is_none() && args.listen.iter().any(|l| !is_loopback_endpoint(l)) {
        eprintln!(
            "gymwire: warning: this router accepts anyone who reaches {}; secure it with TLS links and \
             access control in --zenoh-config (docs/zenoh.md)",
            args.listen.join(", ")
        );
    }
    // Tests and scripts read this line to know the router is up.
    let on =
        if args.listen.is_empty() { "the endpoints of its config file".to_string() } else { args.listen.join(", ") };
    println!("gymwire: zenoh router on {on}");
    crate::shutdown_signal().await;
    session.close().await.map_err(|e| anyhow::anyhow!("closing the router: {e}"))?;
    eprintln!("gymwire: stopped");
    Ok(())
}

/// Whether a zenoh endpoint (`tcp/HOST:PORT`) names a loopback host.
fn is_loopback_endpoint(endpoint: &str) -> bool {
    let addr = endpoint.split_once('/').map_or(endpoint, |(_, a)| a);
    let host = addr.rsplit_once(':').map_or(addr, |(h, _)| h).trim_matches(['[', ']']);
    host == "localhost" || host.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback())
}
