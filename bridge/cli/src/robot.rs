//! `gymwire robot …`: serve a robot (the simulated arm of a `robot.toml`) over gRPC with its
//! e-stop service, and the client commands that pull the e-stop, re-arm and read the heartbeat.
//! `gymwire tls init` writes the development certificates these commands use.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use tonic::service::interceptor::InterceptedService;
use tonic::{Request, Response, Status};

use gymwire_bridge::auth::TokenCheck;
use gymwire_bridge::{Address, Client, ClientConfig, ServerConfig, ServerTls, Token};
use gymwire_proto::pb;
use gymwire_proto::pb::robot_service_client::RobotServiceClient;
use gymwire_proto::pb::robot_service_server::{RobotService, RobotServiceServer};
use gymwire_proto::{Registry, validate::ActionBounds};
use gymwire_robot::config::RobotConfig;
use gymwire_robot::control::{ControlLoop, Events, Mode, RobotHandle};
use gymwire_robot::env::{ROBOT_ENV_ID, RobotEnvFactory};

/// The server-side security flags, shared by `gymwire serve` and `gymwire robot serve`.
#[derive(Args, Clone, Debug, Default)]
pub(crate) struct ServerAuthArgs {
    /// PEM certificate chain: serve over TLS (clients use grpcs://).
    #[arg(long, requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert.
    #[arg(long, requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// PEM CA: also require client certificates it signed (mutual TLS).
    #[arg(long, requires = "tls_cert")]
    pub tls_client_ca: Option<PathBuf>,
    /// File holding the bearer token every call must carry (authorization: Bearer <token>).
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// Allow plaintext on a non-loopback address.
    #[arg(long)]
    pub insecure: bool,
}

impl ServerAuthArgs {
    /// Applies the flags to `config`, reading and checking every file.
    pub(crate) fn apply(&self, mut config: ServerConfig) -> Result<ServerConfig> {
        if let (Some(cert), Some(key)) = (&self.tls_cert, &self.tls_key) {
            config.tls = Some(ServerTls::load(cert, key, self.tls_client_ca.as_deref())?);
        }
        config.token = self.token_file.as_deref().map(Token::read).transpose()?;
        config.insecure = self.insecure;
        Ok(config)
    }

    fn scheme(&self) -> &'static str {
        if self.tls_cert.is_some() { "grpcs" } else { "grpc" }
    }
}

#[derive(Subcommand)]
pub(crate) enum RobotCommand {
    /// Serve the simulated arm of a robot config (its control loop on its own thread) as env
    /// gymwire/Robot-v0, with the e-stop service beside it, until Ctrl-C or SIGTERM. SIGUSR1
    /// pulls the e-stop.
    Serve {
        /// The robot config (see configs/robot.toml).
        #[arg(long)]
        config: PathBuf,
        /// Address to listen on; port 0 picks a free port (printed on start).
        #[arg(long, default_value = "127.0.0.1:50061")]
        listen: SocketAddr,
        #[command(flatten)]
        auth: ServerAuthArgs,
    },
    /// Pull the e-stop: the arm goes to its safe mode within one control period and every motion
    /// is refused until `gymwire robot rearm`.
    Estop {
        /// grpc://HOST:PORT or grpcs://HOST:PORT (TLS and token from GYMWIRE_TLS_*, GYMWIRE_TOKEN[_FILE]).
        address: String,
        /// Why, for the robot's log.
        #[arg(long, default_value = "gymwire robot estop")]
        reason: String,
    },
    /// Release a latched e-stop (refused while the hardware e-stop is pressed).
    Rearm {
        /// As for `estop`.
        address: String,
    },
    /// Print the heartbeat: mode, e-stop, joint state, safety events, loop timing.
    Status {
        /// As for `estop`.
        address: String,
        /// One JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Subcommand)]
pub(crate) enum TlsCommand {
    /// Write a development CA, a server certificate, a client certificate and a bearer token
    /// into DIR (ca.pem, server.pem/.key, client.pem/.key, token); never overwrites.
    Init {
        /// Folder to write into (created).
        dir: PathBuf,
        /// Names the server certificate is valid for (DNS names or IP addresses).
        #[arg(long = "host", default_values = ["localhost", "127.0.0.1"])]
        hosts: Vec<String>,
    },
}

pub(crate) fn tls(cmd: TlsCommand) -> Result<()> {
    match cmd {
        TlsCommand::Init { dir, hosts } => {
            gymwire_bridge::auth::write_dev_pki(&dir, &hosts)?;
            println!(
                "gymwire: wrote ca.pem, ca.key, server.pem, server.key, client.pem, client.key and token to {}",
                dir.display()
            );
            println!(
                "serve with:   --tls-cert {0}/server.pem --tls-key {0}/server.key --tls-client-ca {0}/ca.pem --token-file {0}/token",
                dir.display()
            );
            println!(
                "clients use:  GYMWIRE_TLS_CA={0}/ca.pem GYMWIRE_TLS_CERT={0}/client.pem GYMWIRE_TLS_KEY={0}/client.key GYMWIRE_TOKEN_FILE={0}/token",
                dir.display()
            );
            Ok(())
        }
    }
}

pub(crate) async fn run(cmd: RobotCommand) -> Result<()> {
    match cmd {
        RobotCommand::Serve { config, listen, auth } => serve(config, listen, auth).await,
        RobotCommand::Estop { address, reason } => {
            let s = client(&address).await?.e_stop(pb::EStopRequest { reason }).await?.into_inner();
            println!("gymwire: e-stop latched; mode {}; re-arm with `gymwire robot rearm {address}`", s.mode);
            Ok(())
        }
        RobotCommand::Rearm { address } => {
            let s = client(&address).await?.rearm(pb::RearmRequest {}).await?.into_inner();
            println!("gymwire: re-armed; mode {}", s.mode);
            Ok(())
        }
        RobotCommand::Status { address, json } => {
            let s = client(&address).await?.status(pb::StatusRequest {}).await?.into_inner();
            if json {
                println!("{}", status_json(&s));
            } else {
                print!("{}", status_text(&s));
            }
            Ok(())
        }
    }
}

async fn client(
    address: &str,
) -> Result<RobotServiceClient<InterceptedService<tonic::transport::Channel, gymwire_bridge::auth::Authorization>>> {
    let Address::Grpc { .. } = Address::parse(address)? else {
        bail!("the robot commands take grpc://HOST:PORT or grpcs://HOST:PORT, got {address}");
    };
    let c = Client::connect(address, ClientConfig::from_env()?.with_timeout(Duration::from_secs(10))).await?;
    Ok(RobotServiceClient::with_interceptor(c.channel(), c.authorization().clone()))
}

fn status_json(s: &pb::RobotStatus) -> serde_json::Value {
    let e = s.events.unwrap_or_default();
    let t = s.timing.unwrap_or_default();
    serde_json::json!({
        "mode": s.mode, "estop_latched": s.estop_latched, "tick": s.tick, "q": s.q, "qd": s.qd, "torque": s.torque,
        "trials_done": s.trials_done, "last_trial_end": s.last_trial_end, "last_trial_steps": s.last_trial_steps,
        "events": {"watchdog": e.watchdog, "estops": e.estops, "aborted_trials": e.aborted_trials,
            "driver_faults": e.driver_faults, "refused": e.refused, "position_limit": e.position_limit,
            "velocity_limit": e.velocity_limit, "torque_clamped": e.torque_clamped},
        "timing": {"ticks": t.ticks, "overruns": t.overruns, "jitter_p50_us": t.jitter_p50_us,
            "jitter_p99_us": t.jitter_p99_us, "jitter_max_us": t.jitter_max_us},
    })
}

fn status_text(s: &pb::RobotStatus) -> String {
    let e = s.events.unwrap_or_default();
    let t = s.timing.unwrap_or_default();
    let v = |x: &[f64]| x.iter().map(|v| format!("{v:+.3}")).collect::<Vec<_>>().join(" ");
    format!(
        "mode           {}\ne-stop         {}\ntick           {}\nq (rad)        {}\nqd (rad/s)     {}\ntorque (N·m)   {}\n\
         trials         {} (last: {} after {} steps)\nevents         watchdog {}, e-stops {}, aborted trials {}, driver faults {}, \
         refused {}, position limit {}, velocity limit {}, torque clamped {}\n\
         loop           {} periods, {} overruns, jitter p50 {:.0} µs, p99 {:.0} µs, max {:.0} µs\n",
        s.mode,
        if s.estop_latched { "LATCHED" } else { "armed" },
        s.tick,
        v(&s.q),
        v(&s.qd),
        v(&s.torque),
        s.trials_done,
        if s.last_trial_end.is_empty() { "-" } else { &s.last_trial_end },
        s.last_trial_steps,
        e.watchdog,
        e.estops,
        e.aborted_trials,
        e.driver_faults,
        e.refused,
        e.position_limit,
        e.velocity_limit,
        e.torque_clamped,
        t.ticks,
        t.overruns,
        t.jitter_p50_us,
        t.jitter_p99_us,
        t.jitter_max_us,
    )
}

/// The e-stop service over one robot.
#[derive(Clone)]
struct RobotSvc {
    handle: Arc<RobotHandle>,
}

fn mode_name(m: Mode) -> &'static str {
    match m {
        Mode::Safe => "safe",
        Mode::Reset => "reset",
        Mode::Trial => "trial",
        Mode::PerStep => "per_step",
    }
}

fn status_of(h: &RobotHandle) -> pb::RobotStatus {
    let (state, torque) = h.heartbeat();
    let n = h.dof();
    let e = h.events();
    let t = h.timing();
    let last = h.last_trial();
    pb::RobotStatus {
        mode: mode_name(h.mode()).into(),
        estop_latched: h.estop_latched(),
        tick: h.tick(),
        q: state.q[..n].to_vec(),
        qd: state.qd[..n].to_vec(),
        torque: torque[..n].to_vec(),
        events: Some(pb::RobotEvents {
            watchdog: e.watchdog,
            estops: e.estops,
            aborted_trials: e.aborted_trials,
            driver_faults: e.driver_faults,
            refused: e.safety.refused,
            position_limit: e.safety.position_limit,
            velocity_limit: e.safety.velocity_limit,
            torque_clamped: e.safety.torque_clamped,
        }),
        timing: Some(pb::LoopTiming {
            ticks: t.ticks,
            overruns: t.overruns,
            jitter_p50_us: t.jitter_p50_us,
            jitter_p99_us: t.jitter_p99_us,
            jitter_max_us: t.jitter_max_us,
        }),
        trials_done: h.trials_done(),
        last_trial_end: last.as_ref().map(|r| r.end.name().to_string()).unwrap_or_default(),
        last_trial_steps: last.map_or(0, |r| r.steps_run as u64),
    }
}

/// Waits up to `limit` for `done`, polling every ms.
async fn wait_for(limit: Duration, done: impl Fn() -> bool) -> bool {
    let until = tokio::time::Instant::now() + limit;
    while !done() {
        if tokio::time::Instant::now() > until {
            return false;
        }
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
    true
}

#[tonic::async_trait]
impl RobotService for RobotSvc {
    async fn e_stop(&self, request: Request<pb::EStopRequest>) -> Result<Response<pb::RobotStatus>, Status> {
        let h = &self.handle;
        h.estop();
        tracing::warn!(reason = %request.get_ref().reason, "e-stop requested over the network");
        // The loop takes it within a period; answer once it has.
        if !wait_for(Duration::from_secs(1), || h.estop_latched()).await {
            return Err(Status::internal("the control loop did not latch the e-stop within 1 s; is it running?"));
        }
        Ok(Response::new(status_of(h)))
    }

    async fn rearm(&self, _request: Request<pb::RearmRequest>) -> Result<Response<pb::RobotStatus>, Status> {
        let h = &self.handle;
        h.rearm();
        if !wait_for(Duration::from_millis(200), || !h.estop_latched()).await {
            return Err(Status::failed_precondition("the e-stop stays latched: the hardware e-stop input is pressed"));
        }
        tracing::info!("e-stop re-armed");
        Ok(Response::new(status_of(h)))
    }

    async fn status(&self, _request: Request<pb::StatusRequest>) -> Result<Response<pb::RobotStatus>, Status> {
        Ok(Response::new(status_of(&self.handle)))
    }
}

/// Logs every new safety event (the loop counts them; this reports them).
async fn log_events(handle: Arc<RobotHandle>) {
    let mut seen = Events::default();
    loop {
        tokio::time::sleep(Duration::from_millis(100)).await;
        let e = handle.events();
        let s = (e.safety, seen.safety);
        for (what, now, before) in [
            ("e-stop latched", e.estops, seen.estops),
            ("watchdog fired: no per-step command in time, arm in safe mode", e.watchdog, seen.watchdog),
            ("trial ended early", e.aborted_trials, seen.aborted_trials),
            ("driver fault", e.driver_faults, seen.driver_faults),
            ("command refused", s.0.refused, s.1.refused),
            ("pushed back at a soft position limit (periods)", s.0.position_limit, s.1.position_limit),
            ("braked at a velocity limit (periods)", s.0.velocity_limit, s.1.velocity_limit),
            ("torque clamped to its limit (periods)", s.0.torque_clamped, s.1.torque_clamped),
        ] {
            if now > before {
                tracing::warn!(count = now - before, total = now, "safety: {what}");
            }
        }
        seen = e;
    }
}

async fn serve(config_path: PathBuf, listen: SocketAddr, auth: ServerAuthArgs) -> Result<()> {
    let config = RobotConfig::load_sim(&config_path)?;
    let (loop_hz, trial_hz) = (config.loop_rate_hz, config.trial_rate_hz);
    let mut server_config = auth.apply(ServerConfig::default().with_action_bounds(ActionBounds::Reject))?;
    server_config.max_num_envs = 1;
    server_config.exclusive = true;
    server_config = server_config.with_num_envs(1);
    // The listen rule first: nothing starts moving for a server that would be refused.
    gymwire_bridge::auth::check_listen(listen, server_config.tls.is_some(), server_config.insecure)?;
    let handle = Arc::new(ControlLoop::spawn_sim(config).context("starting the simulated arm")?);
    let mut registry = Registry::new();
    registry.register(Arc::new(RobotEnvFactory::new(handle.clone())?));
    let listener = tokio::net::TcpListener::bind(listen).await.with_context(|| format!("cannot listen on {listen}"))?;
    let addr = listener.local_addr()?;
    let robot = InterceptedService::new(
        RobotServiceServer::new(RobotSvc { handle: handle.clone() }),
        TokenCheck::new(server_config.token.clone()),
    );
    let logger = tokio::spawn(log_events(handle.clone()));
    let estop_on_signal = tokio::spawn(estop_on_sigusr1(handle.clone()));
    // Tests and scripts read this line to learn the port.
    println!(
        "gymwire: serving {ROBOT_ENV_ID} (simulated arm, loop {loop_hz} Hz, trials {trial_hz} Hz) on {}://{addr}",
        auth.scheme()
    );
    let served = gymwire_bridge::grpc_server::serve_listener_with(
        registry,
        server_config,
        listener,
        crate::shutdown_signal(),
        |r| r.add_service(robot),
    )
    .await;
    logger.abort();
    estop_on_signal.abort();
    served?;
    // The loop thread stops (in safe mode) when the last handle goes.
    drop(handle);
    eprintln!("gymwire: stopped (arm left in safe mode)");
    Ok(())
}

/// SIGUSR1 pulls the e-stop: a way to stop the arm from a shell or a watchdog script.
async fn estop_on_sigusr1(handle: Arc<RobotHandle>) {
    #[cfg(unix)]
    {
        let Ok(mut sig) = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::user_defined1()) else { return };
        while sig.recv().await.is_some() {
            handle.estop();
            tracing::warn!("e-stop requested by SIGUSR1");
        }
    }
    #[cfg(not(unix))]
    let _ = handle;
}
