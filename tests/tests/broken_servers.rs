//! Every conformance check can fail: servers and envs that break one rule each are caught by
//! the check for that rule, and only by the checks that depend on it.

use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

use gymwire_bridge::{EnvServer, ServerConfig};
use gymwire_conformance::{Outcome, Report, SuiteOptions};
use gymwire_proto::pb::env_service_server::EnvService;
use gymwire_proto::pb::{self, session_response::Kind as Resp};
use gymwire_proto::{DType, Dict, Env, EnvFactory, EnvSpec, Error, Registry, Result, Space, Step, Tensor, Value};

/// A 1-D integrator env whose misbehaviour is chosen by `flaw`.
#[derive(Clone, Copy, PartialEq)]
enum Flaw {
    /// None: a correct env, the control.
    Nothing,
    /// reset(seed) ignores the seed.
    IgnoresSeed,
    /// All instances share one position (a global).
    SharedState,
    /// Observations are float32 though the space says float64.
    WrongObsDtype,
    /// set_state writes the position before validating the snapshot.
    PartialSetState,
}

static SHARED: AtomicU64 = AtomicU64::new(0);
static COUNTER: AtomicU64 = AtomicU64::new(1);

struct Flawed {
    spec: EnvSpec,
    flaw: Flaw,
    x: f64,
    rng: u64,
}

fn spec() -> EnvSpec {
    EnvSpec {
        id: "Flawed-v0".into(),
        observation_space: Space::box_uniform(DType::Float64, vec![1], f64::NEG_INFINITY, f64::INFINITY).unwrap(),
        action_space: Space::box_uniform(DType::Float64, vec![1], -1.0, 1.0).unwrap(),
        dt: 0.05,
        max_episode_steps: Some(20),
        render_modes: vec![],
        render_fps: 0.0,
        metadata: Default::default(),
        reward_threshold: None,
        nondeterministic: false,
    }
}

impl Flawed {
    fn pos(&self) -> f64 {
        if self.flaw == Flaw::SharedState { f64::from_bits(SHARED.load(Ordering::SeqCst)) } else { self.x }
    }
    fn set_pos(&mut self, v: f64) {
        if self.flaw == Flaw::SharedState {
            SHARED.store(v.to_bits(), Ordering::SeqCst);
        } else {
            self.x = v;
        }
    }
    fn obs(&self) -> Value {
        if self.flaw == Flaw::WrongObsDtype {
            Value::vector(&[self.pos() as f32])
        } else {
            Value::vector(&[self.pos()])
        }
    }
    fn draw(&mut self) -> f64 {
        // xorshift: enough for a test env.
        self.rng ^= self.rng << 13;
        self.rng ^= self.rng >> 7;
        self.rng ^= self.rng << 17;
        (self.rng % 1000) as f64 / 1000.0
    }
}

impl Env for Flawed {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn reset(&mut self, seed: Option<u64>, _options: &Dict) -> Result<(Value, Dict)> {
        match (seed, self.flaw) {
            (Some(_), Flaw::IgnoresSeed) => self.rng = COUNTER.fetch_add(7919, Ordering::SeqCst),
            (Some(s), _) => self.rng = s.wrapping_mul(6364136223846793005).wrapping_add(1) | 1,
            (None, _) => {}
        }
        let v = self.draw();
        self.set_pos(v);
        Ok((self.obs(), Dict::new()))
    }
    fn step(&mut self, action: &Value) -> Result<Step> {
        let a = action.as_tensor().unwrap().get_f64(0);
        let v = self.pos() + 0.05 * a;
        self.set_pos(v);
        Ok(Step { observation: self.obs(), reward: -v * v, terminated: false, truncated: false, info: Dict::new() })
    }
    fn get_state(&self) -> Result<Vec<u8>> {
        let mut s = self.pos().to_le_bytes().to_vec();
        s.extend_from_slice(&self.rng.to_le_bytes());
        Ok(s)
    }
    fn set_state(&mut self, s: &[u8]) -> Result<()> {
        if self.flaw == Flaw::PartialSetState && s.len() >= 8 {
            self.set_pos(f64::from_le_bytes(s[..8].try_into().unwrap()));
        }
        if s.len() != 16 {
            return Err(Error::InvalidArgument(format!("snapshot has {} bytes, expected 16", s.len())));
        }
        self.set_pos(f64::from_le_bytes(s[..8].try_into().unwrap()));
        self.rng = u64::from_le_bytes(s[8..].try_into().unwrap());
        Ok(())
    }
    fn supports_state(&self) -> bool {
        true
    }
}

struct FlawedFactory(Flaw);

impl EnvFactory for FlawedFactory {
    fn spec(&self) -> EnvSpec {
        spec()
    }
    fn make(&self, _render_mode: Option<&str>) -> Result<Box<dyn Env>> {
        Ok(Box::new(Flawed { spec: spec(), flaw: self.0, x: 0.0, rng: 1 }))
    }
}

async fn run_suite(server: gymwire_bridge::RunningServer) -> Report {
    let opts = SuiteOptions { timeout: Duration::from_secs(10), ..Default::default() };
    let r =
        tokio::time::timeout(Duration::from_secs(120), gymwire_conformance::run(&server.local_addr.to_string(), opts))
            .await
            .unwrap();
    server.shutdown().await.unwrap();
    r
}

async fn suite_for(flaw: Flaw) -> Report {
    let mut reg = Registry::new();
    reg.register(Arc::new(FlawedFactory(flaw)));
    run_suite(gymwire_bridge::spawn(reg, ServerConfig::default(), "127.0.0.1:0".parse().unwrap()).await.unwrap()).await
}

fn failed(r: &Report) -> Vec<&'static str> {
    r.failures().iter().map(|c| c.name).collect()
}

fn assert_fails(r: &Report, name: &str) {
    assert!(matches!(r.outcome(name), Some(Outcome::Fail(_))), "{name} should fail:\n{}", r.table());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn seed_ignored_fails_determinism() {
    let r = suite_for(Flaw::IgnoresSeed).await;
    assert_fails(&r, "seeded_reset_determinism");
    assert_eq!(r.outcome("handshake").map(|o| matches!(o, Outcome::Pass(_))), Some(true));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shared_state_fails_isolation() {
    let r = suite_for(Flaw::SharedState).await;
    assert_fails(&r, "concurrent_sessions_isolated");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wrong_dtype_fails_spaces() {
    let r = suite_for(Flaw::WrongObsDtype).await;
    assert_fails(&r, "spaces");
    match r.outcome("spaces") {
        Some(Outcome::Fail(m)) => assert!(m.contains("dtype is float32, expected float64"), "{m}"),
        o => panic!("{o:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn partial_set_state_fails_snapshot_check() {
    let r = suite_for(Flaw::PartialSetState).await;
    assert_eq!(failed(&r), vec!["state_snapshot"], "{}", r.table());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_same_env_without_a_flaw_passes() {
    // The control: the failures above come from the flaws, not from the test env.
    let r = suite_for(Flaw::Nothing).await;
    assert!(r.passed(), "{}", r.table());
    assert!(matches!(r.outcome("render"), Some(Outcome::Skip(_))), "{}", r.table());
}

/// Answers every in-band error with INTERNAL instead of its real code, as a sloppy server
/// might.
#[derive(Clone)]
struct WrongCodes(EnvServer);

type SessionStream = Pin<Box<dyn Stream<Item = std::result::Result<pb::SessionResponse, Status>> + Send>>;

#[tonic::async_trait]
impl EnvService for WrongCodes {
    async fn handshake(
        &self,
        r: Request<pb::HandshakeRequest>,
    ) -> std::result::Result<Response<pb::HandshakeResponse>, Status> {
        self.0
            .handshake(r)
            .await
            .map_err(|s| if s.code() == tonic::Code::NotFound { Status::internal(s.message()) } else { s })
    }
    type SessionStream = SessionStream;
    async fn session(
        &self,
        r: Request<Streaming<pb::SessionRequest>>,
    ) -> std::result::Result<Response<SessionStream>, Status> {
        let inner = self.0.session(r).await?.into_inner();
        let mapped = inner.map(|item| {
            item.map(|mut resp| {
                if let Some(Resp::Error(s)) = &mut resp.kind {
                    s.code = tonic::Code::Internal as i32;
                }
                resp
            })
        });
        Ok(Response::new(Box::pin(mapped)))
    }
    async fn open_session(
        &self,
        r: Request<pb::OpenRequest>,
    ) -> std::result::Result<Response<pb::OpenResponse>, Status> {
        self.0.open_session(r).await
    }
    async fn call(&self, r: Request<pb::CallRequest>) -> std::result::Result<Response<pb::SessionResponse>, Status> {
        self.0.call(r).await.map_err(|s| Status::internal(s.message()))
    }
    async fn close_session(
        &self,
        r: Request<pb::CloseSessionRequest>,
    ) -> std::result::Result<Response<pb::CloseSessionResponse>, Status> {
        self.0.close_session(r).await
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wrong_status_codes_fail_the_error_checks() {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let svc =
        WrongCodes(EnvServer::new(gymwire_envs::registry().only("PointMass-v0").unwrap(), ServerConfig::default()));
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let (_reporter, health) = tonic_health::server::health_reporter();
    let task = tokio::spawn(
        tonic::transport::Server::builder()
            .add_service(health)
            .add_service(gymwire_proto::pb::env_service_server::EnvServiceServer::new(svc))
            .serve_with_incoming_shutdown(tonic::transport::server::TcpIncoming::from(listener), async {
                let _ = rx.await;
            }),
    );
    let opts = SuiteOptions { timeout: Duration::from_secs(10), ..Default::default() };
    let r = tokio::time::timeout(Duration::from_secs(120), gymwire_conformance::run(&addr.to_string(), opts))
        .await
        .unwrap();
    let _ = tx.send(());
    task.await.unwrap().unwrap();
    for name in [
        "unknown_env_id",
        "step_before_reset",
        "terminated_vs_truncated",
        "invalid_actions",
        "out_of_bounds_action",
        "instance_index",
        "unary_session",
        "batch_autoreset",
        "state_snapshot",
    ] {
        assert_fails(&r, name);
    }
    for name in ["handshake", "spaces", "seeded_reset_determinism", "rollout_matches_stepping", "pipelining"] {
        assert!(
            matches!(r.outcome(name), Some(Outcome::Pass(_))),
            "{name} does not depend on error codes:\n{}",
            r.table()
        );
    }
}

#[test]
fn flawed_env_is_deterministic_without_flaws() {
    // Sanity of the test env itself: two instances seeded alike agree.
    let f = FlawedFactory(Flaw::Nothing);
    let (mut a, mut b) = (f.make(None).unwrap(), f.make(None).unwrap());
    assert_eq!(a.reset(Some(3), &Dict::new()).unwrap().0, b.reset(Some(3), &Dict::new()).unwrap().0);
    let t = Value::Tensor(Tensor::from_slice(vec![1], &[0.5f64]).unwrap());
    assert_eq!(a.step(&t).unwrap(), b.step(&t).unwrap());
}
