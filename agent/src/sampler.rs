//! Trajectories from any env address, through server-side rollouts.
//!
//! The policy step needs N samples per condition from time-varying linear-Gaussian controllers.
//! A [`Sampler`] takes a batch of `(controller, rollout spec)` pairs and returns one
//! [`Trajectory`] each, in order, whatever the address:
//! - `local:ENV_ID`: envs of the native registry in this process, one per worker thread, the
//!   batch spread over the threads (conditions in parallel);
//! - `grpc://HOST:PORT`: one session with several env instances on the server and one
//!   `Rollout` request for the whole batch, each spec carrying its own controller; the server
//!   runs the controllers next to the physics and spreads the specs over its instances.
//! - `spawn:ENV_ID`: as `grpc://`, against a `gymwire-serve ENV_ID` (the Python server) that
//!   the sampler starts on a free loopback port and stops when it is dropped.
//! - `zenoh:KEYEXPR`, or several addresses separated by commas (`grpc://a:50051,grpc://b:50051`,
//!   `zenoh:gymwire/lab/**,grpc://robot:50061`): a [`WorkerPool`] over every worker matching,
//!   one rollout per job, re-dispatched when a worker fails, workers joining as they appear
//!   (zenoh options from [`SamplerOptions::zenoh`], the `gcl` flags `--connect`,
//!   `--zenoh-config`, `--zenoh-mode`, over `GYMWIRE_ZENOH_CONNECT`/`_CONFIG`/`_MODE`).
//!
//! The sampler checks once, at connect time, that the env has flat Box spaces (the state is
//! the flattened observation, the action a vector), so the hot path only moves numbers.

use std::num::NonZeroUsize;

use gymwire_bridge::pool::{PoolConfig, PoolProgress, PoolStats, WorkerPool, sources_from_addresses};
use gymwire_bridge::zenoh_transport::ZenohOptions;
use gymwire_bridge::{Address, BridgeError, Client, ClientConfig, OpenOptions, Session, SpawnOptions, SpawnedServer};
use gymwire_proto::controller::LinearGaussianController;
use gymwire_proto::rollout::{RolloutSpec, Trajectory, rollout};
use gymwire_proto::{Env, EnvSpec, Space};

use crate::error::{Error, Result};

/// How to reach the env.
#[derive(Clone, Debug, Default)]
pub struct SamplerOptions {
    /// Env id on a server that serves several; `None` for the server's default.
    pub env_id: Option<String>,
    /// Env instances (threads for `local:`, server instances for `grpc://`); 0 picks one per
    /// core here, and the server's default number remotely.
    pub parallel: usize,
    /// Timeouts and message sizes of the gRPC client.
    pub client: ClientConfig,
    /// Dispatch of a worker pool (`zenoh:` and comma-separated addresses); its client settings
    /// and, where `parallel` > 0, its rollouts in flight per worker come from the fields above.
    pub pool: PoolConfig,
    /// The zenoh network of `zenoh:` addresses (the `gcl` flags `--connect`, `--zenoh-config`,
    /// `--zenoh-mode`); each field left empty falls back to `GYMWIRE_ZENOH_*`.
    pub zenoh: ZenohOptions,
}

/// A source of trajectories: see the module docs.
pub struct Sampler {
    address: String,
    spec: EnvSpec,
    dx: usize,
    du: usize,
    backend: Backend,
}

enum Backend {
    Local {
        envs: Vec<Box<dyn Env>>,
    },
    /// Fields drop in order: the server of a `spawn:` address (held only to keep it running)
    /// stops after the session.
    Grpc {
        runtime: tokio::runtime::Runtime,
        session: Box<Option<Session>>,
        _server: Option<SpawnedServer>,
    },
    /// Dropped inside its runtime (zenoh sessions close from within one): see `Drop`.
    Pool {
        pool: Option<Box<WorkerPool>>,
        runtime: tokio::runtime::Runtime,
    },
}

impl Sampler {
    /// Connects to `address` (`local:ENV_ID`, `grpc://HOST:PORT`, `tcp://`, `unix:`, `zenoh:`,
    /// `dmenv://HOST:PORT[/WORLD]` or `spawn:ENV_ID`) and checks the
    /// env's spaces.
    pub fn connect(address: &str, opts: &SamplerOptions) -> Result<Sampler> {
        let env_err = |reason: String| Error::Env { address: address.to_string(), reason };
        let bridge_err = |e: BridgeError| env_err(e.to_string());
        let pooled = address.contains(',') || matches!(Address::parse(address), Ok(Address::Zenoh { .. }));
        let (spec, backend) =
            if pooled { connect_pool(address, opts).map_err(bridge_err)? } else { Self::connect_one(address, opts)? };
        let (dx, du) = flat_box_dims(&spec)?;
        Ok(Sampler { address: address.to_string(), spec, dx, du, backend })
    }

    fn connect_one(address: &str, opts: &SamplerOptions) -> Result<(EnvSpec, Backend)> {
        let env_err = |reason: String| Error::Env { address: address.to_string(), reason };
        let bridge_err = |e: BridgeError| env_err(e.to_string());
        Ok(match Address::parse(address).map_err(bridge_err)? {
            Address::Local { env_id } => {
                if let Some(id) = &opts.env_id
                    && id != &env_id
                {
                    return Err(env_err(format!("--env-id {id} disagrees with the address's env {env_id}")));
                }
                let n = match opts.parallel {
                    0 => std::thread::available_parallelism().map_or(1, NonZeroUsize::get),
                    n => n,
                };
                let registry = gymwire_envs::registry();
                let envs = (0..n).map(|_| registry.make(&env_id, None)).collect::<gymwire_proto::Result<Vec<_>>>()?;
                (envs[0].spec().clone(), Backend::Local { envs })
            }
            a @ Address::Grpc { .. } => connect_grpc(&a.to_string(), opts, None).map_err(bridge_err)?,
            Address::Framed { endpoint } => connect_framed(&endpoint, opts).map_err(bridge_err)?,
            Address::Spawn { env_id } => {
                let spawn = SpawnOptions {
                    max_num_envs: (opts.parallel > 0).then(|| u32::try_from(opts.parallel).unwrap_or(u32::MAX)),
                    ..SpawnOptions::default()
                };
                let server = SpawnedServer::start(&env_id, &spawn).map_err(bridge_err)?;
                let authority = server.authority().to_string();
                connect_grpc(&authority, opts, Some(server)).map_err(bridge_err)?
            }
            Address::DmEnv { authority, world } => {
                // Stepped here like local envs; without a world named, one world per parallel
                // rollout, each on its own connection.
                let n = match (&world, opts.parallel) {
                    (Some(_), _) => 1,
                    (None, 0) => std::thread::available_parallelism().map_or(1, NonZeroUsize::get),
                    (None, n) => n,
                };
                let config = gymwire_bridge::ClientConfig::from_env().map_err(bridge_err)?;
                let envs = (0..n)
                    .map(|_| {
                        gymwire_bridge::dm_env_rpc::DmEnvRemote::connect(&authority, world.as_deref(), config.clone())
                            .map(|e| Box::new(e) as Box<dyn gymwire_proto::Env>)
                    })
                    .collect::<Result<Vec<_>, BridgeError>>()
                    .map_err(bridge_err)?;
                (envs[0].spec().clone(), Backend::Local { envs })
            }
            Address::Zenoh { .. } => unreachable!("zenoh: addresses go to the pool"),
        })
    }

    /// The env's spec (spaces, time limit, metadata with the task's cost and conditions).
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// (dX, dU): the flattened observation and action sizes.
    pub fn dims(&self) -> (usize, usize) {
        (self.dx, self.du)
    }

    /// The pool's totals (results per worker, re-dispatches, duplicates dropped).
    pub fn pool_stats(&self) -> Option<PoolStats> {
        match &self.backend {
            Backend::Pool { pool: Some(p), .. } => Some(p.stats()),
            _ => None,
        }
    }

    /// Shows a pool's workers and rollouts in flight as `bar`'s prefix, and its events (a
    /// worker joining or leaving, a rollout re-dispatched) as lines above it; no-op otherwise.
    pub fn show_pool_progress(&self, bar: &indicatif::ProgressBar) {
        let Backend::Pool { pool: Some(p), .. } = &self.backend else { return };
        let bar = bar.clone();
        p.set_progress_hook(std::sync::Arc::new(move |p: &PoolProgress, event| {
            bar.set_prefix(format!(
                "workers {} · in flight {} · rollouts {}/{}",
                p.workers_alive, p.in_flight, p.done, p.total
            ));
            if let Some(e) = event {
                if bar.is_hidden() {
                    eprintln!("gcl: {e}");
                } else {
                    bar.println(format!("gcl: {e}"));
                }
            }
        }));
    }

    /// The address this sampler was connected with.
    pub fn address(&self) -> &str {
        &self.address
    }

    /// Runs every `(controller, spec)` for `horizon` steps; trajectories come back in order.
    ///
    /// Fails when a controller does not fit the env, or the env fails; then no trajectory of
    /// the batch is returned (the caller's state is unchanged).
    pub fn sample(
        &mut self,
        horizon: usize,
        batch: &[(&LinearGaussianController, RolloutSpec)],
    ) -> Result<Vec<Trajectory>> {
        for (i, (c, _)) in batch.iter().enumerate() {
            if (c.dx(), c.du()) != (self.dx, self.du) || c.horizon() < horizon {
                return Err(Error::InvalidArgument(format!(
                    "controller {i} is for (T, dX, dU) = ({}, {}, {}); the env needs dX = {}, dU = {} and T ≥ {horizon}",
                    c.horizon(),
                    c.dx(),
                    c.du(),
                    self.dx,
                    self.du
                )));
            }
        }
        let address = &self.address;
        let out = match &mut self.backend {
            Backend::Local { envs } => sample_local(envs, horizon, batch)?,
            Backend::Grpc { runtime, session, .. } => {
                let session = session
                    .as_mut()
                    .as_mut()
                    .ok_or_else(|| Error::Env { address: address.clone(), reason: "the session is closed".into() })?;
                let specs: Vec<_> = batch.iter().map(|(c, s)| (s.clone(), Some(*c))).collect();
                runtime.block_on(session.rollout(horizon, None, &specs))?
            }
            Backend::Pool { pool, runtime } => {
                let pool = pool.as_ref().expect("the pool lives until drop");
                let jobs: Vec<_> = batch.iter().map(|(c, s)| (s.clone(), *c)).collect();
                runtime.block_on(pool.rollout(horizon, &jobs))?
            }
        };
        if out.len() != batch.len() {
            return Err(Error::Env {
                address: self.address.clone(),
                reason: format!("returned {} trajectories for {} rollouts", out.len(), batch.len()),
            });
        }
        if let Some((i, t)) = out.iter().enumerate().find(|(_, t)| t.length != horizon) {
            // A robot's trial says why it ended early (limit_hit, estop, ...).
            let why = match t.final_info.get("end_reason") {
                Some(gymwire_proto::Value::Text(r)) => format!(", end_reason = {r}"),
                _ => String::new(),
            };
            return Err(Error::Env {
                address: self.address.clone(),
                reason: format!(
                    "rollout {i} ended after {} of {horizon} steps (terminated = {}, truncated = {}{why}); \
                     the policy step needs fixed-length episodes: lower --horizon or use an env that does not terminate",
                    t.length, t.terminated, t.truncated
                ),
            });
        }
        Ok(out)
    }
}

impl Drop for Sampler {
    fn drop(&mut self) {
        match &mut self.backend {
            Backend::Grpc { runtime, session, .. } => {
                if let Some(s) = session.take() {
                    // Best effort: the server closes the instances when the stream ends anyway.
                    let _ = runtime.block_on(s.close());
                }
            }
            Backend::Pool { pool, runtime } => {
                if let Some(p) = pool.take() {
                    runtime.block_on(async move {
                        p.close().await;
                        drop(p);
                    });
                }
            }
            Backend::Local { .. } => {}
        }
    }
}

/// The runtime that drives a sampler's calls to `address`: `threads` workers keep its
/// connections serviced between batches.
fn client_runtime(
    threads: usize,
    name: &str,
    address: &str,
) -> std::result::Result<tokio::runtime::Runtime, BridgeError> {
    tokio::runtime::Builder::new_multi_thread().worker_threads(threads).thread_name(name).enable_all().build().map_err(
        |e| BridgeError::Connect { addr: address.to_string(), reason: format!("cannot start the client runtime: {e}") },
    )
}

/// A worker pool over `address` (a `zenoh:` key expression and/or comma-separated addresses).
fn connect_pool(address: &str, opts: &SamplerOptions) -> std::result::Result<(EnvSpec, Backend), BridgeError> {
    let sources = sources_from_addresses(address, &opts.zenoh.clone().or_env())?;
    let runtime = client_runtime(2, "gcl-pool", address)?;
    let mut config = opts.pool.clone();
    config.client = opts.client.clone().with_env_auth()?;
    if opts.parallel > 0 {
        config.max_in_flight = opts.parallel;
    }
    let pool = runtime.block_on(WorkerPool::connect(&sources, opts.env_id.clone(), config))?;
    Ok((pool.spec(), Backend::Pool { pool: Some(Box::new(pool)), runtime }))
}

/// One session on the server at `authority`, with as many instances as `opts.parallel` asks
/// (at most the server's limit).
fn connect_grpc(
    authority: &str,
    opts: &SamplerOptions,
    server: Option<SpawnedServer>,
) -> std::result::Result<(EnvSpec, Backend), BridgeError> {
    let runtime = client_runtime(1, "gcl-sampler", authority)?;
    let mut options = OpenOptions::env(opts.env_id.clone().unwrap_or_default());
    options.num_envs = u32::try_from(opts.parallel).unwrap_or(u32::MAX);
    let session = runtime.block_on(async {
        let client = Client::connect(authority, opts.client.clone().with_env_auth()?).await?;
        if opts.parallel > 0 {
            let h = client.handshake(&options.env_id).await?;
            options.num_envs = options.num_envs.min(h.max_num_envs.max(1));
        }
        Ok::<_, BridgeError>(client.open(&options).await?)
    })?;
    Ok((session.spec().clone(), Backend::Grpc { runtime, session: Box::new(Some(session)), _server: server }))
}

/// The framed fast path: one session on one socket, `opts.parallel` instances in it (capped
/// by the server's `max_num_envs`, asked on a handshake first).
fn connect_framed(
    endpoint: &gymwire_bridge::framed::Endpoint,
    opts: &SamplerOptions,
) -> std::result::Result<(EnvSpec, Backend), BridgeError> {
    let runtime = client_runtime(1, "gcl-sampler", &endpoint.to_string())?;
    let mut options = OpenOptions::env(opts.env_id.clone().unwrap_or_default());
    options.num_envs = u32::try_from(opts.parallel).unwrap_or(u32::MAX);
    let config = opts.client.clone().with_env_auth()?;
    let session = runtime.block_on(async {
        if opts.parallel > 0 {
            let mut link = gymwire_bridge::framed::FramedLink::connect(endpoint, &config).await?;
            let h = link.handshake(&options.env_id).await?;
            options.num_envs = options.num_envs.min(h.max_num_envs.max(1));
        }
        gymwire_bridge::grpc_client::Session::open_framed(endpoint, &options, &config).await
    })?;
    Ok((session.spec().clone(), Backend::Grpc { runtime, session: Box::new(Some(session)), _server: None }))
}

/// Splits the batch into contiguous chunks, one per env, run on scoped threads.
fn sample_local(
    envs: &mut [Box<dyn Env>],
    horizon: usize,
    batch: &[(&LinearGaussianController, RolloutSpec)],
) -> Result<Vec<Trajectory>> {
    if batch.is_empty() {
        return Ok(Vec::new());
    }
    let chunk = batch.len().div_ceil(envs.len());
    let run = |env: &mut Box<dyn Env>, part: &[(&LinearGaussianController, RolloutSpec)]| {
        part.iter().map(|(c, s)| rollout(env.as_mut(), c, s, horizon)).collect::<gymwire_proto::Result<Vec<_>>>()
    };
    if envs.len() == 1 || batch.len() == 1 {
        return Ok(run(&mut envs[0], batch)?);
    }
    let parts: Vec<gymwire_proto::Result<Vec<Trajectory>>> = std::thread::scope(|scope| {
        let handles: Vec<_> =
            envs.iter_mut().zip(batch.chunks(chunk)).map(|(env, part)| scope.spawn(move || run(env, part))).collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or_else(|_| Err(gymwire_proto::Error::Env("a sampler thread panicked".into()))))
            .collect()
    });
    let mut out = Vec::with_capacity(batch.len());
    for p in parts {
        out.extend(p?);
    }
    Ok(out)
}

/// (dX, dU) of an env whose observation and action spaces are 1-D Boxes.
pub fn flat_box_dims(spec: &EnvSpec) -> Result<(usize, usize)> {
    let flat = |what: &str, s: &Space| -> Result<usize> {
        match s.as_box() {
            Some(b) if b.shape().len() == 1 => Ok(b.numel()),
            _ => Err(Error::UnsupportedEnv {
                env_id: spec.id.clone(),
                reason: format!(
                    "its {what} space is {s}; the policy step needs a 1-D Box (a flat vector) — \
                     wrap the env in gymnasium.wrappers.FlattenObservation or similar"
                ),
            }),
        }
    };
    Ok((flat("observation", &spec.observation_space)?, flat("action", &spec.action_space)?))
}
