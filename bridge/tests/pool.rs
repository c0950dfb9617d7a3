//! The worker pool against real workers in this process (zenoh workers on loopback TCP, gRPC
//! servers on port 0): results are the trajectories a local env gives for the same seeds,
//! each exactly once, when workers die, stall, join late, or are refused.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use gymwire_bridge::pool::{PoolConfig, PoolEvent, WorkerPool, WorkerSource};
use gymwire_bridge::zenoh_transport::{ZenohOptions, serve_zenoh};
use gymwire_bridge::{ServerConfig, Service};
use gymwire_proto::controller::LinearGaussianController;
use gymwire_proto::rollout::{Noise, RolloutSpec, Trajectory, rollout};
use gymwire_proto::{Dict, Env, EnvSpec, Registry, Step, Value};

const T: usize = 30;

/// PointMass with a delay per step, and a switch that makes every step hang (a stalled host).
struct Slow {
    inner: Box<dyn Env>,
    delay: Duration,
    stall: Arc<AtomicBool>,
}

impl Env for Slow {
    fn spec(&self) -> &EnvSpec {
        self.inner.spec()
    }
    fn reset(&mut self, seed: Option<u64>, options: &Dict) -> gymwire_proto::Result<(Value, Dict)> {
        self.inner.reset(seed, options)
    }
    fn step(&mut self, action: &Value) -> gymwire_proto::Result<Step> {
        std::thread::sleep(self.delay);
        while self.stall.load(Ordering::Relaxed) {
            std::thread::sleep(Duration::from_millis(20));
        }
        self.inner.step(action)
    }
}

fn registry(delay: Duration, stall: Arc<AtomicBool>) -> Registry {
    let native = gymwire_envs::registry();
    let spec = native.get("PointMass-v0").unwrap().spec();
    let mut r = Registry::new();
    r.register(Arc::new((spec, move |_: Option<&str>| {
        let inner = gymwire_envs::registry().make("PointMass-v0", None)?;
        Ok(Box::new(Slow { inner, delay, stall: stall.clone() }) as Box<dyn Env>)
    })));
    r
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A zenoh worker in this process, on a runtime of its own (as a host has): a stalled env
/// blocks its threads, not the pool's. Sending on `stop` ends it (its token goes).
struct ZWorker {
    endpoint: String,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    stall: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl ZWorker {
    async fn start(ns: &str, name: &str, delay: Duration) -> ZWorker {
        Self::start_with(ns, name, delay, &[]).await
    }

    async fn start_with(ns: &str, name: &str, delay: Duration, connect: &[String]) -> ZWorker {
        let stall = Arc::new(AtomicBool::new(false));
        let endpoint = format!("tcp/127.0.0.1:{}", free_port());
        let server = Service::new(registry(delay, stall.clone()), ServerConfig::default());
        let opts = ZenohOptions { listen: vec![endpoint.clone()], connect: connect.to_vec(), ..Default::default() };
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let (ready_tx, ready_rx) = tokio::sync::oneshot::channel::<()>();
        let (ns, name) = (ns.to_string(), name.to_string());
        let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
        let thread = std::thread::spawn(move || {
            runtime.block_on(async move {
                serve_zenoh(
                    Arc::new(server),
                    &["PointMass-v0".to_string()],
                    &ns,
                    &name,
                    &opts,
                    |_| {
                        let _ = ready_tx.send(());
                    },
                    async move {
                        let _ = rx.await;
                    },
                )
                .await
                .unwrap();
            })
        });
        tokio::time::timeout(Duration::from_secs(20), ready_rx).await.unwrap().unwrap();
        ZWorker { endpoint, stop: Some(tx), stall, thread: Some(thread) }
    }

    /// Stops the worker as a host dies: its running rollouts never reply, its token goes.
    fn kill(&mut self) {
        self.stall.store(true, Ordering::Relaxed);
        let _ = self.stop.take().unwrap().send(());
    }
}

impl Drop for ZWorker {
    fn drop(&mut self) {
        self.stall.store(false, Ordering::Relaxed);
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        // The runtime ends with its thread; a stalled step ends within 20 ms of the release.
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn controller() -> LinearGaussianController {
    LinearGaussianController::constant(T, 4, &[0.3, -0.2], 0.1).unwrap()
}

fn specs(n: usize) -> Vec<RolloutSpec> {
    (0..n)
        .map(|i| RolloutSpec {
            reset_seed: Some(100 + i as u64),
            reset_options: Dict::new(),
            noise: Noise::Seed(7 * i as u64),
        })
        .collect()
}

/// What an env in this process gives for the same specs: the results a pool must reproduce.
fn reference(specs: &[RolloutSpec]) -> Vec<Trajectory> {
    let mut env = gymwire_envs::registry().make("PointMass-v0", None).unwrap();
    let c = controller();
    specs
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let mut t = rollout(env.as_mut(), &c, s, T).unwrap();
            t.index = i;
            t
        })
        .collect()
}

fn config() -> PoolConfig {
    PoolConfig {
        rollout_timeout: Duration::from_secs(2),
        worker_wait: Duration::from_secs(20),
        retry_after: Duration::from_millis(100),
        ..PoolConfig::default()
    }
}

async fn pool(
    ns: &str,
    endpoints: &[&ZWorker],
    config: PoolConfig,
) -> (WorkerPool, Arc<std::sync::Mutex<Vec<PoolEvent>>>) {
    let options =
        ZenohOptions { connect: endpoints.iter().map(|w| w.endpoint.clone()).collect(), ..Default::default() };
    let sources = [WorkerSource::Zenoh { keyexpr: format!("gymwire/{ns}/**"), options }];
    let pool = WorkerPool::connect(&sources, None, config).await.unwrap();
    let events = Arc::new(std::sync::Mutex::new(Vec::new()));
    let e = events.clone();
    pool.set_progress_hook(Arc::new(move |_, ev| {
        if let Some(ev) = ev {
            e.lock().unwrap().push(ev.clone());
        }
    }));
    (pool, events)
}

async fn wait_for_workers(pool: &WorkerPool, n: usize) {
    for _ in 0..200 {
        if pool.progress().workers_alive >= n {
            return;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    panic!("{} of {n} workers joined: {:?}", pool.progress().workers_alive, pool.stats());
}

fn batch<'a>(
    specs: &[RolloutSpec],
    c: &'a LinearGaussianController,
) -> Vec<(RolloutSpec, &'a LinearGaussianController)> {
    specs.iter().map(|s| (s.clone(), c)).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rollouts_spread_over_every_worker_and_match_a_local_env() {
    let ws = [
        ZWorker::start("spread", "a", Duration::from_millis(1)).await,
        ZWorker::start("spread", "b", Duration::from_millis(1)).await,
        ZWorker::start("spread", "c", Duration::from_millis(1)).await,
    ];
    let (pool, _) = pool("spread", &ws.iter().collect::<Vec<_>>(), config()).await;
    wait_for_workers(&pool, 3).await;
    assert_eq!(pool.spec().id, "PointMass-v0");
    let s = specs(24);
    let c = controller();
    let got = pool.rollout(T, &batch(&s, &c)).await.unwrap();
    assert_eq!(got, reference(&s));
    let stats = pool.stats();
    assert_eq!(stats.rollouts, 24);
    assert_eq!(stats.per_worker.len(), 3);
    assert!(stats.per_worker.iter().all(|(_, n)| *n > 0), "every worker is used: {stats:?}");
    assert_eq!((stats.redispatched, stats.duplicates_dropped), (0, 0));
    assert_eq!(pool.progress().done, 24);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_killed_mid_batch_loses_and_duplicates_nothing() {
    let a = ZWorker::start("kill", "a", Duration::from_millis(3)).await;
    let mut b = ZWorker::start("kill", "b", Duration::from_millis(3)).await;
    let (pool, events) = pool("kill", &[&a, &b], config()).await;
    wait_for_workers(&pool, 2).await;
    let s = specs(20);
    let c = controller();
    let killer = async {
        // A rollout takes ~90 ms here: b dies with its first jobs running.
        tokio::time::sleep(Duration::from_millis(150)).await;
        b.kill();
    };
    let jobs = batch(&s, &c);
    let (got, ()) = tokio::join!(pool.rollout(T, &jobs), killer);
    assert_eq!(got.unwrap(), reference(&s), "the same samples as without the failure");
    let stats = pool.stats();
    assert_eq!(stats.rollouts, 20, "{stats:?}");
    assert!(stats.redispatched >= 1, "b's running jobs went to a: {stats:?}");
    // A job of b's that finished as b left may have run twice; only one result is kept.
    assert!(stats.duplicates_dropped <= stats.redispatched, "{stats:?}");
    let ev = events.lock().unwrap().clone();
    assert!(ev.iter().any(|e| matches!(e, PoolEvent::Left { worker, .. } if worker.ends_with("/b"))), "{ev:?}");
    assert_eq!(pool.progress().workers_alive, 1);
    drop(a);
    drop(b);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_worker_times_out_and_its_jobs_run_elsewhere() {
    let a = ZWorker::start("stall", "a", Duration::from_millis(1)).await;
    let b = ZWorker::start("stall", "b", Duration::from_millis(1)).await;
    b.stall.store(true, Ordering::Relaxed);
    let cfg = PoolConfig { rollout_timeout: Duration::from_millis(800), ..config() };
    let (pool, events) = pool("stall", &[&a, &b], cfg).await;
    wait_for_workers(&pool, 2).await;
    let s = specs(12);
    let c = controller();
    let got = pool.rollout(T, &batch(&s, &c)).await.unwrap();
    assert_eq!(got, reference(&s));
    let stats = pool.stats();
    assert!(stats.redispatched >= 1, "{stats:?}");
    assert!(stats.per_worker.iter().any(|(w, n)| w.ends_with("/a") && *n == 12), "a ran them all: {stats:?}");
    let ev = events.lock().unwrap().clone();
    assert!(
        ev.iter().any(|e| matches!(e, PoolEvent::Redispatched { reason, .. } if reason.contains("no reply"))),
        "{ev:?}"
    );
    b.stall.store(false, Ordering::Relaxed);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_that_joins_mid_batch_gets_jobs() {
    let a = ZWorker::start("join", "a", Duration::from_millis(4)).await;
    let options = ZenohOptions { connect: vec![a.endpoint.clone()], ..Default::default() };
    let sources = [WorkerSource::Zenoh { keyexpr: "gymwire/join/**".into(), options }];
    let cfg = PoolConfig { max_in_flight: 1, ..config() };
    let pool = WorkerPool::connect(&sources, None, cfg).await.unwrap();
    let s = specs(16);
    let c = controller();
    let joiner = async {
        tokio::time::sleep(Duration::from_millis(200)).await;
        // b reaches the pool through a: peers gossip, so connecting to a is enough.
        ZWorker::start_with("join", "b", Duration::from_millis(4), std::slice::from_ref(&a.endpoint)).await
    };
    let jobs = batch(&s, &c);
    let (got, b) = tokio::join!(pool.rollout(T, &jobs), joiner);
    assert_eq!(got.unwrap(), reference(&s));
    let stats = pool.stats();
    assert!(stats.per_worker.iter().any(|(w, n)| w.ends_with("/b") && *n > 0), "the late worker took jobs: {stats:?}");
    drop(b);
}

async fn grpc_server(env: &str) -> gymwire_bridge::RunningServer {
    let registry = gymwire_envs::registry().only(env).unwrap();
    gymwire_bridge::spawn(registry, ServerConfig::default(), "127.0.0.1:0".parse().unwrap()).await.unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_workers_join_the_pool_and_a_foreign_env_is_refused() {
    let good = grpc_server("PointMass-v0").await;
    let other = grpc_server("Nav2D-v0").await;
    let dead = format!("grpc://127.0.0.1:{}", free_port());
    let sources = [good.address(), dead.clone(), other.address()]
        .into_iter()
        .map(|address| WorkerSource::Grpc { address })
        .collect::<Vec<_>>();
    let pool = WorkerPool::connect(&sources, Some("PointMass-v0".into()), config()).await.unwrap();
    let s = specs(6);
    let c = controller();
    assert_eq!(pool.rollout(T, &batch(&s, &c)).await.unwrap(), reference(&s));
    let stats = pool.stats();
    assert_eq!(stats.per_worker.len(), 1, "only the PointMass server: {stats:?}");
    let refused = stats.refused;
    assert!(refused.iter().any(|(w, r)| *w == other.address() && r.contains("Nav2D-v0")), "{refused:?}");
    assert!(refused.iter().any(|(w, r)| *w == dead && r.contains("retrying")), "{refused:?}");
    // An env error is the batch's error, not a reason to retry: a controller of the wrong size.
    let wrong = LinearGaussianController::constant(T, 3, &[0.0, 0.0], 1.0).unwrap();
    let err = pool.rollout(T, &batch(&s[..1], &wrong)).await.unwrap_err().to_string();
    assert!(err.contains("rollout 0 on worker grpc://") && err.contains("controller gain K"), "{err}");
    assert_eq!(pool.stats().redispatched, 0);
    pool.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn no_worker_is_a_clear_error() {
    let cfg = PoolConfig { connect_wait: Duration::from_millis(700), ..config() };
    let options = ZenohOptions { listen: vec![format!("tcp/127.0.0.1:{}", free_port())], ..Default::default() };
    let sources = [WorkerSource::Zenoh { keyexpr: "gymwire/nobody/**".into(), options }];
    let err = WorkerPool::connect(&sources, None, cfg).await.err().unwrap().to_string();
    assert!(err.contains("no worker was admitted") && err.contains("zenoh:gymwire/nobody/**"), "{err}");
}
