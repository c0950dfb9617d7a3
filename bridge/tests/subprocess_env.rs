//! `SubprocessEnv` and the session's parallel stepping: instances served on framed Unix sockets
//! (here by in-process servers standing in for worker processes) give a session exactly the
//! results of in-process instances, in every autoreset mode, for rollouts, snapshots and
//! attribute calls; their steps overlap; a worker that goes away is an UNAVAILABLE error naming
//! its socket.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use gymwire_bridge::framed::{self, Endpoint, FramedServer};
use gymwire_bridge::session::Session;
use gymwire_bridge::{ServerConfig, Service, SubprocessEnv};
use gymwire_proto::controller::LinearGaussianController;
use gymwire_proto::convert::value_to_pb;
use gymwire_proto::dtype::DType;
use gymwire_proto::pb::{self, session_request::Kind as Req, session_response::Kind as Resp};
use gymwire_proto::rollout::{self, Noise, RolloutSpec};
use gymwire_proto::{Code, Dict, Env, EnvFactory, Registry, Tensor, Value};

const ENV: &str = "PointMass-v0";

/// Framed servers on Unix sockets, one per "worker", each with its own registry and runtime
/// (one thread: a worker serves its instance as a process of its own would).
struct Workers {
    workers: Vec<Option<(tokio::runtime::Runtime, FramedServer)>>,
    paths: Vec<PathBuf>,
    dir: PathBuf,
}

impl Drop for Workers {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

impl Workers {
    fn start(n: usize, step_delay: Option<Duration>) -> Workers {
        static NEXT: AtomicUsize = AtomicUsize::new(0);
        let dir = std::env::temp_dir().join(format!(
            "gymwire-subprocess-env-{}-{}",
            std::process::id(),
            NEXT.fetch_add(1, Ordering::SeqCst)
        ));
        std::fs::create_dir_all(&dir).unwrap();
        let mut workers = Vec::new();
        let mut paths = Vec::new();
        for i in 0..n {
            let path = dir.join(format!("w{i}.sock"));
            let registry = match step_delay {
                None => native(),
                Some(d) => delayed(d),
            };
            let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
            let service = Service::new(registry, ServerConfig::default());
            let server = runtime.block_on(framed::spawn(service, &Endpoint::Unix(path.clone()))).unwrap();
            workers.push(Some((runtime, server)));
            paths.push(path);
        }
        Workers { workers, paths, dir }
    }

    /// A registry whose instances are `SubprocessEnv`s on these workers, one each, in turn.
    fn registry(&self) -> Registry {
        let spec = native().get(ENV).unwrap().spec();
        let mut r = Registry::new();
        r.register(Arc::new(OnWorkers { spec, paths: self.paths.clone(), next: AtomicUsize::new(0) }));
        r
    }

    /// Worker `i` dies: its runtime ends with every connection it served.
    fn kill(&mut self, i: usize) {
        if let Some((runtime, server)) = self.workers[i].take() {
            runtime.shutdown_background();
            drop(server);
        }
    }
}

/// Instance `i` of a session on worker `i`.
struct OnWorkers {
    spec: gymwire_proto::EnvSpec,
    paths: Vec<PathBuf>,
    next: AtomicUsize,
}

impl EnvFactory for OnWorkers {
    fn spec(&self) -> gymwire_proto::EnvSpec {
        self.spec.clone()
    }
    fn make(&self, mode: Option<&str>) -> gymwire_proto::Result<Box<dyn Env>> {
        let path = &self.paths[self.next.fetch_add(1, Ordering::SeqCst) % self.paths.len()];
        Ok(Box::new(SubprocessEnv::connect(path, self.spec.clone(), false, mode, 64 << 20)?))
    }
    // Said, not probed: a probe would take a worker.
    fn supports_state(&self) -> bool {
        false
    }
}

fn native() -> Registry {
    gymwire_envs::registry().only(ENV).unwrap()
}

fn delayed(delay: Duration) -> Registry {
    let factory = native().get(ENV).unwrap().clone();
    let mut r = Registry::new();
    r.register(Arc::new((factory.spec(), move |mode: Option<&str>| {
        Ok(Box::new(gymwire_proto::wrappers::StepDelay::new(factory.make(mode)?, delay)) as Box<dyn Env>)
    })));
    r
}

fn open(registry: &Registry, n: u32, mode: pb::AutoresetMode) -> Session {
    let open =
        pb::OpenRequest { env_id: String::new(), num_envs: n, autoreset_mode: mode as i32, render_mode: String::new() };
    Session::open(registry, &ServerConfig::default(), &open, "t").unwrap().0
}

fn reset_batch(seed: u64) -> Req {
    Req::ResetBatch(pb::ResetBatchRequest { seed: Some(seed), ..Default::default() })
}

/// Actions for `n` instances at step `t`: varied, inside the box.
fn actions(n: usize, t: usize) -> Req {
    let data: Vec<f64> = (0..n * 2).map(|k| ((t * 7 + k * 3) as f64 * 0.37).sin()).collect();
    let a = Value::Tensor(Tensor::from_f64(DType::Float64, vec![n, 2], &data).unwrap());
    Req::StepBatch(pb::StepBatchRequest { actions: Some(value_to_pb(a)) })
}

#[test]
fn batched_calls_over_subprocess_envs_match_in_process_instances_in_every_autoreset_mode() {
    let workers = Workers::start(3, None);
    for mode in [pb::AutoresetMode::NextStep, pb::AutoresetMode::SameStep, pb::AutoresetMode::Disabled] {
        let mut local = open(&native(), 3, mode);
        let mut remote = open(&workers.registry(), 3, mode);
        assert_eq!(local.handle(reset_batch(11)).unwrap(), remote.handle(reset_batch(11)).unwrap(), "{mode:?}");
        // PointMass truncates at 100 steps: 230 steps cross two episode ends.
        let steps = if mode == pb::AutoresetMode::Disabled { 100 } else { 230 };
        for t in 0..steps {
            let (a, b) = (local.handle(actions(3, t)).unwrap(), remote.handle(actions(3, t)).unwrap());
            assert_eq!(a, b, "{mode:?} step {t}");
        }
        if mode == pb::AutoresetMode::Disabled {
            // Ended instances are refused alike, and a masked reset restarts one of them.
            let (a, b) = (local.handle(actions(3, 100)).unwrap_err(), remote.handle(actions(3, 100)).unwrap_err());
            assert_eq!((a.code(), a.message()), (b.code(), b.message()));
            let masked = || {
                Req::ResetBatch(pb::ResetBatchRequest {
                    seed: Some(3),
                    reset_mask: vec![false, true, false],
                    ..Default::default()
                })
            };
            assert_eq!(local.handle(masked()).unwrap(), remote.handle(masked()).unwrap());
        }
    }
}

#[test]
fn rollouts_snapshots_and_attributes_go_to_the_worker() {
    let workers = Workers::start(1, None);
    let spec = native().get(ENV).unwrap().spec();
    let mut local = native().make(ENV, None).unwrap();
    let mut remote = SubprocessEnv::connect(&workers.paths[0], spec.clone(), true, None, 64 << 20).unwrap();
    let (dx, du) = (spec.observation_space.flatdim(), spec.action_space.flatdim());
    let ctrl = LinearGaussianController::constant(50, dx, &vec![0.3; du], 0.1).unwrap();
    let rs = RolloutSpec { reset_seed: Some(4), reset_options: Dict::new(), noise: Noise::Seed(9) };
    let a = rollout::rollout(local.as_mut(), &ctrl, &rs, 50).unwrap();
    let b = rollout::rollout(&mut remote, &ctrl, &rs, 50).unwrap();
    assert_eq!(a, b, "a rollout in the worker is the one in process");

    remote.reset(Some(1), &Dict::new()).unwrap();
    let snapshot = remote.get_state().unwrap();
    let push = Value::Tensor(Tensor::from_f64(DType::Float64, vec![2], &[0.5, -0.5]).unwrap());
    let first = remote.step(&push).unwrap();
    remote.set_state(&snapshot).unwrap();
    assert_eq!(remote.step(&push).unwrap(), first, "set_state restored the worker's instance");

    let e = remote.attr(gymwire_proto::Attr::Get { name: "dt" }).unwrap_err();
    assert_eq!(e.code(), Code::Unimplemented, "the worker's env answers: {e}");

    // Split-phase calls are checked: nothing to wait for, or a second call while one is under way.
    let e = remote.step_wait().unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition, "{e}");
    assert!(remote.step_async(&push).unwrap().is_none(), "the step is under way");
    let e = remote.reset(None, &Dict::new()).unwrap_err();
    assert!(e.code() == Code::FailedPrecondition && e.message().contains("under way"), "{e}");
    remote.step_wait().unwrap();
}

#[test]
fn instances_in_workers_step_at_the_same_time() {
    const DELAY: Duration = Duration::from_millis(100);
    let workers = Workers::start(4, Some(DELAY));
    let mut s = open(&workers.registry(), 4, pb::AutoresetMode::NextStep);
    s.handle(reset_batch(0)).unwrap();
    let t0 = Instant::now();
    for t in 0..3 {
        s.handle(actions(4, t)).unwrap();
    }
    let per_batch = t0.elapsed() / 3;
    // One after the other would take 4 × 100 ms a batch.
    assert!(per_batch < DELAY * 2, "a batch of 4 took {per_batch:?}; each step takes {DELAY:?}");
}

#[test]
fn a_worker_that_goes_away_is_unavailable_naming_its_socket() {
    let mut workers = Workers::start(2, None);
    let mut s = open(&workers.registry(), 2, pb::AutoresetMode::NextStep);
    s.handle(reset_batch(0)).unwrap();
    workers.kill(1);
    let e = s.handle(actions(2, 0)).unwrap_err();
    assert_eq!(e.code(), Code::Unavailable, "{e}");
    assert!(e.message().contains("w1.sock"), "names the worker: {e}");
    // The instance that still has its worker was stepped and stays usable; the other stays an
    // error, not a hang.
    let e = s.handle(actions(2, 1)).unwrap_err();
    assert!(e.message().contains("w1.sock"), "{e}");
    match s.handle(Req::Step(pb::StepRequest {
        index: 0,
        action: Some(value_to_pb(Value::Tensor(Tensor::from_f64(DType::Float64, vec![2], &[0.0, 0.0]).unwrap()))),
    })) {
        Ok(Resp::Step(_)) => {}
        other => panic!("instance 0 still steps: {other:?}"),
    }
}
