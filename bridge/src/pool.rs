//! The worker pool: one batch of rollouts spread over many env servers, each result kept
//! exactly once, whatever workers die, stall or join on the way.
//!
//! # Model
//! - A **worker** is one env server: a zenoh worker found by its liveliness token (it joins
//!   when its token appears and leaves when it disappears) or a gRPC address (retried while it
//!   is unreachable). Every worker must serve the same spaces as the first one; others are
//!   refused, with the reason reported.
//! - A **job** is one rollout of the batch. Its id (a pool-wide counter) travels as the
//!   request id of its `Rollout` call, and the reply must echo it. A job runs on one
//!   one-instance session of a worker; a worker holds at most
//!   [`PoolConfig::max_in_flight`] jobs at once (fewer when its handshake allows fewer
//!   instances, or its session limit is reached).
//! - A job whose worker fails (transport error, no reply within
//!   [`PoolConfig::rollout_timeout`], its token gone) goes back to the queue, to another
//!   worker where there is one; its result slot is filled once, by the first reply that
//!   arrives, so a run that loses workers ends with the same number of samples, none lost,
//!   none twice. Env errors (a bad controller, an env that raised) are not retried: they would
//!   fail anywhere, and the batch fails with the worker named.
//! - Specs carry their seeds (reset and noise), so a re-dispatched rollout on a deterministic
//!   env gives the trajectory the first worker would have given.
//!
//! The pool is async; [`WorkerPool::rollout`] is one batch. [`PoolProgress`] and [`PoolEvent`]
//! reach an optional hook (the agent's progress bar).

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use gymwire_proto::Code;
use tokio::sync::watch;
use tokio::task::JoinSet;

use gymwire_proto::controller::LinearGaussianController;
use gymwire_proto::pb::{self, session_request::Kind as Req, session_response::Kind as Resp};
use gymwire_proto::rollout::{RolloutSpec, Trajectory};
use gymwire_proto::{EnvSpec, Error, PROTOCOL_VERSION};

use crate::config::ClientConfig;
use crate::error::BridgeError;
use crate::grpc_client::{Client, Handshake, OpenOptions, rollout_request};
use crate::zenoh_transport::{Backend, KEY_ROOT, ZenohClient, ZenohOptions, env_from_chunk};

/// Where workers come from.
#[derive(Clone)]
pub enum WorkerSource {
    /// Every zenoh worker whose liveliness token matches `keyexpr`, as tokens come and go.
    Zenoh {
        /// E.g. `gymwire/lab/**`.
        keyexpr: String,
        /// How to join the zenoh network.
        options: ZenohOptions,
    },
    /// One gRPC server, `grpc://HOST:PORT` or `grpcs://HOST:PORT`.
    Grpc {
        /// The address.
        address: String,
    },
    /// Any [`Backend`] in this process (a [`crate::Service`], a test double), under `name`.
    Backend {
        /// How events and stats name it.
        name: String,
        /// What answers its calls.
        backend: Arc<dyn Backend>,
    },
}

impl std::fmt::Debug for WorkerSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            WorkerSource::Zenoh { keyexpr, options } => {
                f.debug_struct("Zenoh").field("keyexpr", keyexpr).field("options", options).finish()
            }
            WorkerSource::Grpc { address } => f.debug_struct("Grpc").field("address", address).finish(),
            WorkerSource::Backend { name, .. } => f.debug_struct("Backend").field("name", name).finish(),
        }
    }
}

/// How the pool dispatches.
#[derive(Clone, Debug)]
pub struct PoolConfig {
    /// Jobs in flight per worker at most, each on its own one-instance session.
    pub max_in_flight: usize,
    /// A job without a reply after this long goes to another worker.
    pub rollout_timeout: Duration,
    /// Tries per job over all workers before the batch fails.
    pub max_attempts: u32,
    /// How long [`WorkerPool::connect`] waits for a first worker.
    pub connect_wait: Duration,
    /// How long a batch waits for any worker while none is alive (all dead, or all links
    /// cut) before it fails; also how long a worker's handshake is retried.
    pub worker_wait: Duration,
    /// How long a worker that failed rests before it gets a job again; doubled per failure in
    /// a row, up to 16×.
    pub retry_after: Duration,
    /// The gRPC clients' settings (TLS, token, message size); their call deadline is raised
    /// to `rollout_timeout`.
    pub client: ClientConfig,
}

impl Default for PoolConfig {
    fn default() -> Self {
        PoolConfig {
            max_in_flight: 2,
            rollout_timeout: Duration::from_secs(60),
            max_attempts: 5,
            connect_wait: Duration::from_secs(10),
            worker_wait: Duration::from_secs(60),
            retry_after: Duration::from_secs(1),
            client: ClientConfig::default(),
        }
    }
}

/// A snapshot of the pool, for progress displays.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct PoolProgress {
    /// Workers that can take jobs now.
    pub workers_alive: usize,
    /// Workers ever admitted.
    pub workers_known: usize,
    /// Jobs running now.
    pub in_flight: usize,
    /// Jobs of the current batch done.
    pub done: usize,
    /// Jobs in the current batch.
    pub total: usize,
}

/// Something that happened to a worker or a job.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum PoolEvent {
    /// A worker was admitted (or came back).
    Joined {
        /// Its key or address.
        worker: String,
    },
    /// A worker left: its token went, or it failed.
    Left {
        /// Its key or address.
        worker: String,
        /// Why.
        reason: String,
    },
    /// A worker was not admitted.
    Refused {
        /// Its key or address.
        worker: String,
        /// Why.
        reason: String,
    },
    /// A job went back to the queue.
    Redispatched {
        /// The job's index in its batch.
        job: usize,
        /// The worker it left.
        worker: String,
        /// Why.
        reason: String,
    },
}

impl std::fmt::Display for PoolEvent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PoolEvent::Joined { worker } => write!(f, "worker {worker} joined"),
            PoolEvent::Left { worker, reason } => write!(f, "worker {worker} left: {reason}"),
            PoolEvent::Refused { worker, reason } => write!(f, "worker {worker} refused: {reason}"),
            PoolEvent::Redispatched { job, worker, reason } => {
                write!(f, "rollout {job} re-dispatched from {worker}: {reason}")
            }
        }
    }
}

/// Totals over the pool's life.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct PoolStats {
    /// Results kept.
    pub rollouts: u64,
    /// Jobs sent again after a failure.
    pub redispatched: u64,
    /// Replies dropped because their job already had a result.
    pub duplicates_dropped: u64,
    /// Results kept per worker, sorted by worker.
    pub per_worker: Vec<(String, u64)>,
    /// Workers not admitted, with the latest reason, sorted by worker.
    pub refused: Vec<(String, String)>,
}

/// The hook that sees progress and events.
pub type ProgressHook = Arc<dyn Fn(&PoolProgress, Option<&PoolEvent>) + Send + Sync>;

struct WorkerState {
    alive: bool,
    in_flight: usize,
    slots: usize,
    idle_sessions: Vec<String>,
    failures_in_a_row: u32,
    resting_until: Option<Instant>,
    rollouts: u64,
}

struct Worker {
    name: String,
    backend: Arc<dyn Backend>,
    env_id: String,
    state: Mutex<WorkerState>,
}

impl Worker {
    fn lock(&self) -> std::sync::MutexGuard<'_, WorkerState> {
        // A poisoned lock means a panic elsewhere; the state itself is plain counters.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }
}

struct Shared {
    config: PoolConfig,
    /// The spaces every worker must have: the first worker's.
    spec: Mutex<Option<EnvSpec>>,
    /// The env id workers must serve (`None`: the first worker's).
    env_id: Mutex<Option<String>>,
    workers: Mutex<Vec<Arc<Worker>>>,
    /// Bumped whenever a worker joins, leaves or comes back: the dispatcher looks again.
    changed: watch::Sender<u64>,
    hook: Mutex<Option<ProgressHook>>,
    progress: Mutex<PoolProgress>,
    redispatched: AtomicU64,
    duplicates_dropped: AtomicU64,
    refused: Mutex<std::collections::BTreeMap<String, String>>,
    /// Tokens that went while their worker's handshake was still being tried.
    gone: Mutex<std::collections::HashSet<String>>,
}

impl Shared {
    fn workers(&self) -> Vec<Arc<Worker>> {
        self.workers.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    fn bump(&self) {
        self.changed.send_modify(|n| *n += 1);
    }

    /// Recounts the workers and tells the hook, with `event` if any.
    fn report(&self, event: Option<PoolEvent>) {
        let workers = self.workers();
        let (alive, in_flight) = workers.iter().fold((0, 0), |(a, f), w| {
            let s = w.lock();
            let rested = s.resting_until.is_none_or(|t| t <= Instant::now());
            (a + usize::from(s.alive && rested), f + s.in_flight)
        });
        let snapshot = {
            let mut p = self.progress.lock().unwrap_or_else(|e| e.into_inner());
            p.workers_alive = alive;
            p.workers_known = workers.len();
            p.in_flight = in_flight;
            p.clone()
        };
        if let Some(e) = &event {
            tracing::info!("{e}");
            if let PoolEvent::Refused { worker, reason } = e {
                self.refused.lock().unwrap_or_else(|e| e.into_inner()).insert(worker.clone(), reason.clone());
            }
        }
        let hook = self.hook.lock().unwrap_or_else(|e| e.into_inner()).clone();
        if let Some(h) = hook {
            h(&snapshot, event.as_ref());
        }
    }

    fn set_batch(&self, done: usize, total: usize) {
        let mut p = self.progress.lock().unwrap_or_else(|e| e.into_inner());
        p.done = done;
        p.total = total;
    }

    /// Admits a worker after its handshake, or refuses it. A known name comes back to life.
    async fn admit(self: &Arc<Self>, name: String, backend: Arc<dyn Backend>, env_id: String) {
        if let Some(w) = self.workers().into_iter().find(|w| w.name == name) {
            let mut s = w.lock();
            if s.alive {
                return;
            }
            // It may have restarted: its old sessions are gone with it.
            s.alive = true;
            s.idle_sessions.clear();
            s.failures_in_a_row = 0;
            s.resting_until = None;
            drop(s);
            self.bump();
            self.report(Some(PoolEvent::Joined { worker: name }));
            return;
        }
        let refuse = |reason: String| self.report(Some(PoolEvent::Refused { worker: name.clone(), reason }));
        // A token can arrive before a route to its worker does (peers gossip): a handshake that
        // finds no worker is tried again while the token stays, up to `worker_wait`.
        let started = Instant::now();
        let h = loop {
            let req = pb::HandshakeRequest { protocol_version: PROTOCOL_VERSION, env_id: env_id.clone() };
            let why = match tokio::time::timeout(self.config.rollout_timeout, backend.handshake(req)).await {
                Ok(Ok(h)) => break h,
                Ok(Err(s)) if !unreachable(s.code()) => return refuse(format!("handshake failed: {}", s.message())),
                Ok(Err(s)) => format!("handshake failed: {}", s.message()),
                Err(_) => "no handshake reply in time".to_string(),
            };
            let gone = self.gone.lock().unwrap_or_else(|e| e.into_inner()).remove(&name);
            if gone || started.elapsed() >= self.config.worker_wait {
                return refuse(why);
            }
            tokio::time::sleep(self.config.retry_after).await;
        };
        let h = match Handshake::from_pb(h) {
            Ok(h) => h,
            Err(e) => return refuse(format!("bad handshake: {e}")),
        };
        {
            let mut want = self.env_id.lock().unwrap_or_else(|e| e.into_inner());
            match want.as_deref() {
                Some(id) if !id.is_empty() && id != h.spec.id => {
                    return refuse(format!("it serves {}, the pool runs {id}", h.spec.id));
                }
                _ => *want = Some(h.spec.id.clone()),
            }
            let mut spec = self.spec.lock().unwrap_or_else(|e| e.into_inner());
            match spec.as_ref() {
                Some(s) if s.observation_space != h.spec.observation_space || s.action_space != h.spec.action_space => {
                    return refuse(format!(
                        "its spaces ({} → {}) differ from the pool's ({} → {})",
                        h.spec.observation_space, h.spec.action_space, s.observation_space, s.action_space
                    ));
                }
                Some(_) => {}
                None => *spec = Some(h.spec.clone()),
            }
        }
        let cap = if h.max_num_envs > 0 { h.max_num_envs as usize } else { usize::MAX };
        // One instance per session: a server allowing more instances than sessions is
        // discovered at open time (RESOURCE_EXHAUSTED lowers the slots).
        let slots = self.config.max_in_flight.max(1).min(cap.max(1));
        let env_id = if env_id.is_empty() { h.spec.id.clone() } else { env_id };
        let worker = Arc::new(Worker {
            name: name.clone(),
            backend,
            env_id,
            state: Mutex::new(WorkerState {
                alive: true,
                in_flight: 0,
                slots,
                idle_sessions: Vec::new(),
                failures_in_a_row: 0,
                resting_until: None,
                rollouts: 0,
            }),
        });
        self.workers.lock().unwrap_or_else(|e| e.into_inner()).push(worker);
        self.bump();
        self.report(Some(PoolEvent::Joined { worker: name }));
    }

    /// Marks a worker gone (its token left); its running jobs are re-dispatched.
    fn leave(&self, name: &str, reason: &str) {
        let Some(w) = self.workers().into_iter().find(|w| w.name == name) else {
            // Not admitted yet: a handshake still trying gives up.
            self.gone.lock().unwrap_or_else(|e| e.into_inner()).insert(name.to_string());
            return;
        };
        let was = std::mem::replace(&mut w.lock().alive, false);
        if was {
            self.bump();
            self.report(Some(PoolEvent::Left { worker: name.to_string(), reason: reason.to_string() }));
        }
    }

    /// The worker for the next job: alive, rested, with a free slot, least loaded; `avoid`
    /// (where the job last failed) only when no other qualifies.
    fn pick(&self, avoid: Option<&str>) -> Option<Arc<Worker>> {
        let now = Instant::now();
        let mut best: Option<(bool, usize, usize, Arc<Worker>)> = None;
        for w in self.workers() {
            let s = w.lock();
            if !s.alive || s.in_flight >= s.slots || s.resting_until.is_some_and(|t| t > now) {
                continue;
            }
            let key = (avoid == Some(w.name.as_str()), s.in_flight * 1000 / s.slots.max(1), s.in_flight);
            drop(s);
            if best.as_ref().is_none_or(|b| key < (b.0, b.1, b.2)) {
                best = Some((key.0, key.1, key.2, w));
            }
        }
        best.map(|b| b.3)
    }

    /// The earliest time a resting worker is back, if any is resting.
    fn next_rest_end(&self) -> Option<Instant> {
        self.workers()
            .iter()
            .filter_map(|w| {
                let s = w.lock();
                if s.alive { s.resting_until } else { None }
            })
            .min()
    }

    fn any_alive(&self) -> bool {
        self.workers().iter().any(|w| w.lock().alive)
    }
}

/// A job's end, as its task reports it.
enum Outcome {
    Done(Box<Trajectory>),
    /// The worker failed; the job may run elsewhere.
    Retry(String),
    /// The env failed; retrying would fail again.
    Fatal(Error),
}

/// Whether a failure is the worker's (the job may succeed elsewhere) rather than the env's.
fn retryable(code: Code) -> bool {
    matches!(
        code,
        Code::Unavailable
            | Code::DeadlineExceeded
            | Code::Cancelled
            | Code::Aborted
            | Code::Unknown
            | Code::ResourceExhausted
            | Code::NotFound
    )
}

/// Whether a failure says the worker could not be reached (rather than that it answered no).
fn unreachable(code: Code) -> bool {
    matches!(code, Code::Unavailable | Code::DeadlineExceeded | Code::Cancelled | Code::Aborted)
}

/// A pool of workers: see the module docs.
pub struct WorkerPool {
    shared: Arc<Shared>,
    next_job: AtomicU64,
    tasks: Vec<tokio::task::JoinHandle<()>>,
    sources: String,
}

impl WorkerPool {
    /// Starts discovery from `sources` and waits (up to [`PoolConfig::connect_wait`]) for a
    /// first worker, whose spec becomes the pool's. `env_id` picks the env on servers that
    /// serve several (and filters zenoh workers); `None` takes the first worker's. Call from
    /// within a tokio runtime; discovery runs on it until the pool is dropped.
    pub async fn connect(
        sources: &[WorkerSource],
        env_id: Option<String>,
        config: PoolConfig,
    ) -> Result<WorkerPool, BridgeError> {
        if sources.is_empty() {
            return Err(BridgeError::Address {
                address: String::new(),
                reason: "a worker pool needs at least one zenoh: or grpc:// address".into(),
            });
        }
        let described = sources
            .iter()
            .map(|s| match s {
                WorkerSource::Zenoh { keyexpr, .. } => format!("zenoh:{keyexpr}"),
                WorkerSource::Grpc { address } => address.clone(),
                WorkerSource::Backend { name, .. } => name.clone(),
            })
            .collect::<Vec<_>>()
            .join(",");
        let shared = Arc::new(Shared {
            config,
            spec: Mutex::new(None),
            env_id: Mutex::new(env_id.clone()),
            workers: Mutex::new(Vec::new()),
            changed: watch::channel(0).0,
            hook: Mutex::new(None),
            progress: Mutex::new(PoolProgress::default()),
            redispatched: AtomicU64::new(0),
            duplicates_dropped: AtomicU64::new(0),
            refused: Mutex::new(Default::default()),
            gone: Mutex::new(Default::default()),
        });
        let mut tasks = Vec::new();
        for s in sources {
            tasks.push(match s {
                WorkerSource::Zenoh { keyexpr, options } => {
                    let session = options.open().await?;
                    let sub = session
                        .liveliness()
                        .declare_subscriber(keyexpr.as_str())
                        .history(true)
                        .await
                        .map_err(|e| BridgeError::Zenoh(format!("liveliness subscriber on {keyexpr:?}: {e}")))?;
                    tokio::spawn(discover_zenoh(shared.clone(), session, sub))
                }
                WorkerSource::Grpc { address } => tokio::spawn(keep_grpc(shared.clone(), address.clone())),
                WorkerSource::Backend { name, backend } => {
                    let (shared, name, backend) = (shared.clone(), name.clone(), backend.clone());
                    tokio::spawn(async move {
                        let env_id =
                            shared.env_id.lock().unwrap_or_else(|e| e.into_inner()).clone().unwrap_or_default();
                        shared.admit(name, backend, env_id).await;
                    })
                }
            });
        }
        let pool = WorkerPool { shared, next_job: AtomicU64::new(1), tasks, sources: described };
        let deadline = Instant::now() + pool.shared.config.connect_wait;
        let mut changed = pool.shared.changed.subscribe();
        while !pool.shared.any_alive() {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(BridgeError::Connect {
                    addr: pool.sources.clone(),
                    reason: format!(
                        "no worker was admitted within {:?} (zenoh workers declare \
                         gymwire/<namespace>/<env>/<worker>; check the key, --connect, the addresses, \
                         and the refusals logged above)",
                        pool.shared.config.connect_wait
                    ),
                });
            }
            let _ = tokio::time::timeout(left, changed.changed()).await;
        }
        Ok(pool)
    }

    /// The env's spec, from the first worker.
    pub fn spec(&self) -> EnvSpec {
        self.shared.spec.lock().unwrap_or_else(|e| e.into_inner()).clone().expect("connect waits for a first worker")
    }

    /// What the pool was made from, as addresses.
    pub fn sources(&self) -> &str {
        &self.sources
    }

    /// Sets the hook that sees progress and events.
    pub fn set_progress_hook(&self, hook: ProgressHook) {
        *self.shared.hook.lock().unwrap_or_else(|e| e.into_inner()) = Some(hook);
    }

    /// The pool now.
    pub fn progress(&self) -> PoolProgress {
        self.shared.report(None);
        self.shared.progress.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// Totals over the pool's life.
    pub fn stats(&self) -> PoolStats {
        let mut per_worker: Vec<_> =
            self.shared.workers().iter().map(|w| (w.name.clone(), w.lock().rollouts)).collect();
        per_worker.sort();
        PoolStats {
            rollouts: per_worker.iter().map(|p| p.1).sum(),
            redispatched: self.shared.redispatched.load(Ordering::Relaxed),
            duplicates_dropped: self.shared.duplicates_dropped.load(Ordering::Relaxed),
            per_worker,
            refused: self.shared.refused.lock().unwrap_or_else(|e| e.into_inner()).clone().into_iter().collect(),
        }
    }

    /// Runs every `(spec, controller)` for `horizon` steps on the workers; trajectories come
    /// back in batch order, `index` set to the position in the batch.
    ///
    /// Fails when a job failed [`PoolConfig::max_attempts`] times, when an env error comes
    /// back, or when no worker is alive for [`PoolConfig::worker_wait`].
    pub async fn rollout(
        &self,
        horizon: usize,
        batch: &[(RolloutSpec, &LinearGaussianController)],
    ) -> Result<Vec<Trajectory>, Error> {
        let n = batch.len();
        let spec = self.spec();
        let (dx, du) = (spec.observation_space.flatdim(), spec.action_space.flatdim());
        let base = self.next_job.fetch_add(n as u64, Ordering::Relaxed);
        let requests: Vec<Arc<pb::RolloutRequest>> =
            batch.iter().map(|(s, c)| Arc::new(rollout_request(horizon, None, &[(s.clone(), Some(*c))]))).collect();
        let shared = &self.shared;
        let config = &shared.config;
        let mut results: Vec<Option<Trajectory>> = vec![None; n];
        let mut attempts = vec![0u32; n];
        let mut failed_on: Vec<Option<String>> = vec![None; n];
        let mut queue: VecDeque<usize> = (0..n).collect();
        let mut tasks: JoinSet<Outcome> = JoinSet::new();
        let mut running: HashMap<tokio::task::Id, (usize, Arc<Worker>, tokio::task::AbortHandle)> = HashMap::new();
        let mut remaining = n;
        let mut changed = shared.changed.subscribe();
        let mut lonely_since: Option<Instant> = None;
        shared.set_batch(0, n);
        shared.report(None);

        let fail = |tasks: &mut JoinSet<Outcome>, e: Error| {
            tasks.abort_all();
            Err(e)
        };
        while remaining > 0 {
            // Hand out every queued job a worker can take now.
            while let Some(&job) = queue.front() {
                let Some(w) = shared.pick(failed_on[job].as_deref()) else { break };
                queue.pop_front();
                w.lock().in_flight += 1;
                let h = tasks.spawn(run_job(
                    w.clone(),
                    base + job as u64,
                    requests[job].clone(),
                    (dx, du),
                    config.rollout_timeout,
                ));
                running.insert(h.id(), (job, w, h));
            }
            shared.report(None);
            if tasks.is_empty() {
                // Jobs wait and no worker can take them: wait for one to join or rest out.
                if shared.any_alive() {
                    lonely_since = None;
                } else {
                    let since = *lonely_since.get_or_insert_with(Instant::now);
                    if since.elapsed() >= config.worker_wait {
                        return fail(
                            &mut tasks,
                            unavailable(format!(
                                "no live worker at {} for {:?}; {} of {n} rollouts done",
                                self.sources,
                                config.worker_wait,
                                n - remaining
                            )),
                        );
                    }
                }
                let wake = shared
                    .next_rest_end()
                    .map_or(config.retry_after, |t| t.saturating_duration_since(Instant::now()))
                    .max(Duration::from_millis(5));
                let _ = tokio::time::timeout(wake, changed.changed()).await;
                continue;
            }
            tokio::select! {
                joined = tasks.join_next_with_id() => {
                    let Some(joined) = joined else { continue };
                    let (id, outcome) = match joined {
                        Ok((id, o)) => (id, Some(o)),
                        // Aborted: its job was requeued when it was aborted.
                        Err(e) => (e.id(), None),
                    };
                    let Some((job, w, _)) = running.remove(&id) else { continue };
                    w.lock().in_flight -= 1;
                    match outcome {
                        None => {}
                        Some(Outcome::Done(mut t)) => {
                            if results[job].is_some() {
                                // Its copy ran too (it finished as it was being aborted).
                                shared.duplicates_dropped.fetch_add(1, Ordering::Relaxed);
                            } else {
                                // Requeued as it finished: the copy need not run.
                                queue.retain(|&j| j != job);
                                t.index = job;
                                results[job] = Some(*t);
                                remaining -= 1;
                                let mut s = w.lock();
                                s.rollouts += 1;
                                s.failures_in_a_row = 0;
                                s.resting_until = None;
                            }
                            shared.set_batch(n - remaining, n);
                        }
                        Some(Outcome::Retry(reason)) => {
                            attempts[job] += 1;
                            {
                                let mut s = w.lock();
                                s.failures_in_a_row = s.failures_in_a_row.saturating_add(1);
                                let rest = config.retry_after * (1u32 << (s.failures_in_a_row - 1).min(4));
                                s.resting_until = Some(Instant::now() + rest);
                            }
                            if attempts[job] >= config.max_attempts {
                                return fail(&mut tasks, unavailable(format!(
                                    "rollout {job} failed {} times; the last, on {}: {reason}",
                                    attempts[job], w.name
                                )));
                            }
                            self.requeue(&mut queue, &mut failed_on, job, &w, reason);
                        }
                        Some(Outcome::Fatal(e)) => {
                            return fail(&mut tasks, prefix_error(e, &format!("rollout {job} on worker {}", w.name)));
                        }
                    }
                }
                _ = changed.changed() => {
                    // A worker left: its jobs go elsewhere now rather than at their timeout.
                    let gone: Vec<_> = running
                        .iter()
                        .filter(|(_, (_, w, _))| !w.lock().alive)
                        .map(|(id, (job, w, h))| (*id, *job, w.clone(), h.clone()))
                        .collect();
                    for (_, job, w, h) in gone {
                        h.abort();
                        self.requeue(&mut queue, &mut failed_on, job, &w, "its worker left".into());
                    }
                }
            }
        }
        shared.report(None);
        Ok(results.into_iter().map(|r| r.expect("every job has a result when none remain")).collect())
    }

    fn requeue(
        &self,
        queue: &mut VecDeque<usize>,
        failed_on: &mut [Option<String>],
        job: usize,
        w: &Worker,
        reason: String,
    ) {
        // To the front: the batch finishes when its last job does.
        queue.push_front(job);
        failed_on[job] = Some(w.name.clone());
        self.shared.redispatched.fetch_add(1, Ordering::Relaxed);
        self.shared.report(Some(PoolEvent::Redispatched { job, worker: w.name.clone(), reason }));
    }

    /// Closes the idle sessions on the workers (best effort; workers expire idle sessions
    /// anyway).
    pub async fn close(&self) {
        for w in self.shared.workers() {
            let sessions = std::mem::take(&mut w.lock().idle_sessions);
            for session_id in sessions {
                let _ = tokio::time::timeout(
                    Duration::from_secs(2),
                    w.backend.close(pb::CloseSessionRequest { session_id }),
                )
                .await;
            }
        }
    }
}

impl Drop for WorkerPool {
    fn drop(&mut self) {
        for t in &self.tasks {
            t.abort();
        }
    }
}

fn prefix_error(e: Error, what: &str) -> Error {
    Error::Remote { code: e.code(), message: format!("{what}: {}", e.message()) }
}

fn unavailable(message: String) -> Error {
    Error::Remote { code: Code::Unavailable, message }
}

/// One job on one worker: a session (an idle one, or a new one), one `Rollout` call.
async fn run_job(
    w: Arc<Worker>,
    job_id: u64,
    req: Arc<pb::RolloutRequest>,
    (dx, du): (usize, usize),
    timeout: Duration,
) -> Outcome {
    let idle = w.lock().idle_sessions.pop();
    let session_id = match idle {
        Some(s) => s,
        None => {
            let open = OpenOptions::env(w.env_id.clone()).num_envs(1).to_pb();
            match tokio::time::timeout(timeout, w.backend.open(open)).await {
                Ok(Ok(o)) => o.session_id,
                Ok(Err(s)) if s.code() == Code::ResourceExhausted => {
                    // Its session limit: hold no more jobs than sessions it gave us.
                    let mut st = w.lock();
                    st.slots = st.in_flight.saturating_sub(1).max(1);
                    return Outcome::Retry(format!("no session free: {}", s.message()));
                }
                Ok(Err(s)) if retryable(s.code()) => return Outcome::Retry(format!("open failed: {}", s.message())),
                Ok(Err(s)) => return Outcome::Fatal(s),
                Err(_) => return Outcome::Retry(format!("no reply to open within {timeout:?}")),
            }
        }
    };
    let call = pb::CallRequest {
        session_id: session_id.clone(),
        request: Some(pb::SessionRequest { id: job_id, kind: Some(Req::Rollout((*req).clone())) }),
    };
    let reply = match tokio::time::timeout(timeout, w.backend.call(call)).await {
        Err(_) => return Outcome::Retry(format!("no reply within {timeout:?}")),
        Ok(Err(s)) if retryable(s.code()) => return Outcome::Retry(s.message().to_string()),
        Ok(Err(s)) => return Outcome::Fatal(s),
        Ok(Ok(r)) => r,
    };
    if reply.id != job_id {
        return Outcome::Retry(format!("the reply is for request {}, not job {job_id}", reply.id));
    }
    match reply.kind {
        Some(Resp::Rollout(r)) => {
            let Some(t) = r.trajectories.into_iter().next() else {
                return Outcome::Fatal(Error::Env("the rollout reply holds no trajectory".into()));
            };
            match gymwire_proto::convert::trajectory_from_pb(t, dx, du) {
                Ok(t) => {
                    w.lock().idle_sessions.push(session_id);
                    Outcome::Done(Box::new(t))
                }
                Err(e) => Outcome::Fatal(e),
            }
        }
        Some(Resp::Error(s)) => {
            let code = Code::from_i32(s.code);
            if retryable(code) {
                Outcome::Retry(s.message)
            } else {
                // The session survives an env error; the batch fails anyway.
                Outcome::Fatal(Error::remote(s.code, s.message))
            }
        }
        _ => Outcome::Fatal(Error::InvalidArgument("the worker answered a rollout with another kind".into())),
    }
}

/// Follows liveliness tokens: a token that appears is a worker to admit, one that goes is a
/// worker gone.
async fn discover_zenoh(
    shared: Arc<Shared>,
    session: zenoh::Session,
    sub: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
) {
    while let Ok(sample) = sub.recv_async().await {
        let key = sample.key_expr().as_str().to_string();
        let chunks: Vec<&str> = key.split('/').collect();
        if chunks.len() != 4 || chunks[0] != KEY_ROOT {
            continue;
        }
        match sample.kind() {
            zenoh::sample::SampleKind::Put => {
                let env_id = env_from_chunk(chunks[2]);
                let wanted = shared.env_id.lock().unwrap_or_else(|e| e.into_inner()).clone();
                if wanted.as_ref().is_some_and(|w| !w.is_empty() && *w != env_id) {
                    continue;
                }
                shared.gone.lock().unwrap_or_else(|e| e.into_inner()).remove(&key);
                let client = ZenohClient::attach(session.clone(), &key, shared.config.rollout_timeout);
                let shared = shared.clone();
                tokio::spawn(async move { shared.admit(key, Arc::new(client), env_id).await });
            }
            zenoh::sample::SampleKind::Delete => shared.leave(&key, "its liveliness token is gone"),
        }
    }
}

/// Connects to a gRPC worker, retrying while it is unreachable.
async fn keep_grpc(shared: Arc<Shared>, address: String) {
    let config =
        shared.config.client.clone().with_timeout(shared.config.rollout_timeout.max(shared.config.client.timeout));
    let mut wait = shared.config.retry_after;
    let mut reported = false;
    loop {
        match Client::connect(&address, config.clone()).await {
            Ok(client) => {
                let env_id = shared.env_id.lock().unwrap_or_else(|e| e.into_inner()).clone().unwrap_or_default();
                shared.admit(address.clone(), Arc::new(client), env_id).await;
                return;
            }
            Err(e) => {
                if !reported {
                    shared
                        .report(Some(PoolEvent::Refused { worker: address.clone(), reason: format!("{e}; retrying") }));
                    reported = true;
                }
                tokio::time::sleep(wait).await;
                wait = (wait * 2).min(shared.config.retry_after * 16);
            }
        }
    }
}

/// Parses a comma-separated list of `grpc://`, `grpcs://` and `zenoh:` addresses into pool
/// sources; zenoh ones join with `zenoh`.
pub fn sources_from_addresses(list: &str, zenoh: &ZenohOptions) -> Result<Vec<WorkerSource>, BridgeError> {
    list.split(',')
        .map(str::trim)
        .filter(|a| !a.is_empty())
        .map(|a| match crate::Address::parse(a)? {
            g @ crate::Address::Grpc { .. } => Ok(WorkerSource::Grpc { address: g.to_string() }),
            crate::Address::Zenoh { keyexpr } => Ok(WorkerSource::Zenoh { keyexpr, options: zenoh.clone() }),
            _ => Err(BridgeError::Address {
                address: a.to_string(),
                reason: "a worker pool takes grpc://, grpcs:// and zenoh: addresses".into(),
            }),
        })
        .collect()
}
