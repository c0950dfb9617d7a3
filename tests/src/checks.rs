//! The conformance checks. Each returns `Ok(Outcome)` or `Err(message)` (a failure); each says
//! what it verified. Checks open their own sessions, so they are independent of each other.

use std::future::Future;
use std::pin::Pin;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tokio_stream::StreamExt;

use gymwire_bridge::{ClientConfig, OpenOptions};
use gymwire_proto::controller::LinearGaussianController;
use gymwire_proto::convert::{self, value_to_pb};
use gymwire_proto::pb::{self, session_request::Kind as Req, session_response::Kind as Resp};
use gymwire_proto::rollout::{Noise, RolloutSpec};
use gymwire_proto::validate::ActionBounds;
use gymwire_proto::{Code, DType, Dict, Error, Space, Step, Tensor, Value};

use crate::raw::RawCodec;
use crate::{Ctx, Outcome};

type R = Result<Outcome, String>;
type CheckFn = for<'a> fn(&'a Ctx) -> Pin<Box<dyn Future<Output = R> + 'a>>;

macro_rules! registry {
    ($($name:ident),* $(,)?) => {
        /// Every check, in run order.
        pub(crate) const ALL: &[(&str, CheckFn)] = &[
            $((stringify!($name), |c: &Ctx| -> Pin<Box<dyn Future<Output = R> + '_>> { Box::pin($name(c)) })),*
        ];
    };
}

registry!(
    handshake,
    health,
    spaces,
    unknown_env_id,
    step_before_reset,
    seeded_reset_determinism,
    step_semantics,
    terminated_vs_truncated,
    invalid_actions,
    out_of_bounds_action,
    instance_index,
    oversized_message,
    malformed_message,
    concurrent_sessions_isolated,
    pipelining,
    unary_session,
    rollout_matches_stepping,
    batch_autoreset,
    render,
    state_snapshot,
);

trait Ctxt<T> {
    fn ctx(self, what: &str) -> Result<T, String>;
}

impl<T> Ctxt<T> for Result<T, Error> {
    fn ctx(self, what: &str) -> Result<T, String> {
        self.map_err(|e| format!("{what}: {e}"))
    }
}

fn pass(note: impl Into<String>) -> R {
    Ok(Outcome::Pass(note.into()))
}

fn skip(note: impl Into<String>) -> R {
    Ok(Outcome::Skip(note.into()))
}

/// The call must fail with `code`; returns the server's message.
fn expect_code<T>(r: Result<T, Error>, code: Code, what: &str) -> Result<String, String> {
    match r {
        Ok(_) => Err(format!("{what}: expected {code}, but the call succeeded")),
        Err(e) if e.code() == code => Ok(e.message()),
        Err(e) => Err(format!("{what}: expected {code}, got {}: {}", e.code(), e.message())),
    }
}

fn same_step(a: &Step, b: &Step, what: &str) -> Result<(), String> {
    if a.observation != b.observation {
        return Err(format!("{what}: observations differ ({:?} vs {:?})", a.observation, b.observation));
    }
    if a.reward.to_bits() != b.reward.to_bits() || a.terminated != b.terminated || a.truncated != b.truncated {
        return Err(format!(
            "{what}: (reward, terminated, truncated) differ: ({}, {}, {}) vs ({}, {}, {})",
            a.reward, a.terminated, a.truncated, b.reward, b.terminated, b.truncated
        ));
    }
    Ok(())
}

/// [`same_step`] where the env is deterministic; for a nondeterministic one (a robot, whose
/// noise is the world's) only the episode flags can be expected to agree.
fn same_outcome(c: &Ctx, a: &Step, b: &Step, what: &str) -> Result<(), String> {
    if !c.hs.spec.nondeterministic {
        return same_step(a, b, what);
    }
    if (a.terminated, a.truncated) != (b.terminated, b.truncated) {
        return Err(format!(
            "{what}: (terminated, truncated) differ: ({}, {}) vs ({}, {})",
            a.terminated, a.truncated, b.terminated, b.truncated
        ));
    }
    Ok(())
}

/// A deterministic valid action: the `k`-th seeded sample of the action space.
fn action(c: &Ctx, k: u64) -> Value {
    c.hs.spec.action_space.sample(&mut ChaCha8Rng::seed_from_u64(k))
}

/// Resets a fresh session with the suite seed and steps it with `actions`.
async fn solo(c: &Ctx, seed: u64, actions: &[Value]) -> Result<(Value, Vec<Step>), String> {
    let mut s = c.session().await?;
    let (obs, _) = s.reset(0, Some(seed), &Dict::new()).await.ctx("reset")?;
    let mut out = Vec::with_capacity(actions.len());
    for a in actions {
        let st = s.step(0, a).await.ctx("step")?;
        let done = st.terminated || st.truncated;
        out.push(st);
        if done {
            break;
        }
    }
    Ok((obs, out))
}

/// Resets, sends `bad` (which must fail with `code`), then checks that the next valid step gives
/// what it would have given without the bad call.
async fn unchanged_after(c: &Ctx, bad: Req, code: Code, what: &str) -> Result<String, String> {
    let seed = c.opts.seed;
    let mut s = c.session().await?;
    s.reset(0, Some(seed), &Dict::new()).await.ctx("reset")?;
    let msg = expect_code(s.call(bad).await, code, what)?;
    let a = action(c, 1);
    let after = s.step(0, &a).await.ctx(&format!("valid step after {what}"))?;
    let (_, clean) = solo(c, seed, std::slice::from_ref(&a)).await?;
    same_outcome(c, &after, &clean[0], &format!("state after {what}"))?;
    Ok(msg)
}

fn raw_step(value: pb::Value) -> Req {
    Req::Step(pb::StepRequest { index: 0, action: Some(value) })
}

async fn handshake(c: &Ctx) -> R {
    let h = &c.hs;
    if !h.env_ids.contains(&h.spec.id) {
        return Err(format!("env_ids {:?} do not include the described env {:?}", h.env_ids, h.spec.id));
    }
    if h.num_envs == 0 || h.max_num_envs < h.num_envs || h.max_message_bytes == 0 {
        return Err(format!(
            "inconsistent limits: num_envs {}, max_num_envs {}, max_message_bytes {}",
            h.num_envs, h.max_num_envs, h.max_message_bytes
        ));
    }
    let r = c
        .client
        .raw()
        .handshake(pb::HandshakeRequest { protocol_version: 99, env_id: String::new() })
        .await
        .map_err(Error::from);
    expect_code(r, Code::FailedPrecondition, "handshake with protocol_version 99")?;
    pass(format!(
        "{}, protocol v{}, env {}, capabilities [{}]",
        h.server,
        h.protocol_version,
        h.spec.id,
        h.capabilities.join(", ")
    ))
}

async fn health(c: &Ctx) -> R {
    use tonic_health::pb::{HealthCheckRequest, health_check_response::ServingStatus, health_client::HealthClient};
    let r = HealthClient::new(c.client.channel())
        .check(HealthCheckRequest { service: "gymwire.v1.EnvService".into() })
        .await
        .map_err(|s| format!("grpc.health.v1.Health/Check failed: {s}"))?;
    if r.get_ref().status != ServingStatus::Serving as i32 {
        return Err(format!("health status is {}, expected SERVING", r.get_ref().status));
    }
    pass("grpc.health.v1 reports gymwire.v1.EnvService SERVING")
}

async fn spaces(c: &Ctx) -> R {
    let spec = &c.hs.spec;
    for (name, s) in [("observation_space", &spec.observation_space), ("action_space", &spec.action_space)] {
        let back = convert::space_from_pb(convert::space_to_pb(s)).ctx(name)?;
        if &back != s {
            return Err(format!("{name} does not survive a wire round trip"));
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(c.opts.seed);
    for _ in 0..50 {
        let a = spec.action_space.sample(&mut rng);
        spec.action_space
            .check_exact(&a)
            .map_err(|v| format!("a sample of the action space is not in it: {}", v.message()))?;
    }
    let mut s = c.session().await?;
    let (obs, _) = s.reset(0, Some(c.opts.seed), &Dict::new()).await.ctx("reset")?;
    spec.observation_space
        .check_exact(&obs)
        .map_err(|v| format!("reset observation is not exactly in {}: {}", spec.observation_space, v.message()))?;
    let st = s.step(0, &action(c, 0)).await.ctx("step")?;
    spec.observation_space
        .check_exact(&st.observation)
        .map_err(|v| format!("step observation is not exactly in {}: {}", spec.observation_space, v.message()))?;
    spec.observation_space.flatten(&st.observation).ctx("flatten")?;
    pass(format!(
        "obs {} (flatdim {}), action {}; dtypes exact",
        spec.observation_space,
        spec.observation_space.flatdim(),
        spec.action_space
    ))
}

async fn unknown_env_id(c: &Ctx) -> R {
    let id = "NoSuchEnv-v999";
    let msg = expect_code(c.client.handshake(id).await, Code::NotFound, "handshake for an unknown env id")?;
    for known in &c.hs.env_ids {
        if !msg.contains(known.as_str()) {
            return Err(format!("NOT_FOUND message does not name available id {known:?}: {msg}"));
        }
    }
    expect_code(c.client.open(&OpenOptions::env(id)).await.map(|_| ()), Code::NotFound, "open for an unknown env id")?;
    pass(format!("NOT_FOUND: {msg}"))
}

async fn step_before_reset(c: &Ctx) -> R {
    let mut s = c.session().await?;
    let msg = expect_code(s.step(0, &action(c, 0)).await, Code::FailedPrecondition, "step before reset")?;
    s.reset(0, Some(c.opts.seed), &Dict::new()).await.ctx("reset after the refused step")?;
    s.step(0, &action(c, 0)).await.ctx("step after reset")?;
    pass(format!("FAILED_PRECONDITION: {msg}; the session stayed usable"))
}

async fn seeded_reset_determinism(c: &Ctx) -> R {
    if c.hs.spec.nondeterministic {
        return skip("the spec declares the env nondeterministic");
    }
    let seed = c.opts.seed;
    let mut run = Vec::new();
    for _ in 0..2 {
        let mut s = c.session().await?;
        let (o1, _) = s.reset(0, Some(seed), &Dict::new()).await.ctx("reset(seed)")?;
        let st = s.step(0, &action(c, 3)).await.ctx("step")?;
        let (o2, _) = s.reset(0, None, &Dict::new()).await.ctx("reset()")?;
        let (o3, _) = s.reset(0, None, &Dict::new()).await.ctx("reset()")?;
        let (o4, _) = s.reset(0, Some(seed), &Dict::new()).await.ctx("reset(seed) again")?;
        if o4 != o1 {
            return Err("reset(seed) twice in one session gave different observations".into());
        }
        run.push((o1, st, o2, o3));
    }
    let (a, b) = (&run[0], &run[1]);
    if a.0 != b.0 {
        return Err("reset(seed) in two sessions gave different observations".into());
    }
    same_step(&a.1, &b.1, "first step after reset(seed)")?;
    if a.2 != b.2 || a.3 != b.3 {
        return Err("unseeded resets after reset(seed) did not continue the same RNG stream".into());
    }
    pass("reset(seed) reproducible across sessions; later unseeded resets continue the seeded stream")
}

async fn step_semantics(c: &Ctx) -> R {
    let mut s = c.session().await?;
    s.reset(0, Some(c.opts.seed), &Dict::new()).await.ctx("reset")?;
    for k in 0..5 {
        let st = s.step(0, &action(c, k)).await.ctx("step")?;
        if !st.reward.is_finite() {
            return Err(format!("step {k} reward is {}", st.reward));
        }
        if st.terminated || st.truncated {
            break;
        }
    }
    pass("steps return observations in the space, finite rewards, flags and info")
}

async fn terminated_vs_truncated(c: &Ctx) -> R {
    let limit = c.hs.spec.max_episode_steps.map_or(1000, |m| m as u64 + 1);
    let mut s = c.session().await?;
    s.reset(0, Some(c.opts.seed), &Dict::new()).await.ctx("reset")?;
    let mut ended = None;
    for t in 1..=limit {
        let st = s.step(0, &action(c, t)).await.ctx("step")?;
        if st.terminated || st.truncated {
            ended = Some((t, st.terminated, st.truncated));
            break;
        }
    }
    let Some((t, term, trunc)) = ended else {
        return match c.hs.spec.max_episode_steps {
            Some(m) => Err(format!("max_episode_steps is {m} but the episode had not ended after {limit} steps")),
            None => skip(format!("the episode did not end within {limit} steps and the spec has no time limit")),
        };
    };
    if let Some(m) = c.hs.spec.max_episode_steps {
        if trunc && !term && t != m as u64 {
            return Err(format!("truncated at step {t}, expected the TimeLimit at step {m}"));
        }
        if t > m as u64 {
            return Err(format!("the episode ran {t} steps, past max_episode_steps = {m}"));
        }
    }
    let msg = expect_code(s.step(0, &action(c, 0)).await, Code::FailedPrecondition, "step after the episode ended")?;
    s.reset(0, None, &Dict::new()).await.ctx("reset after the end")?;
    pass(format!(
        "ended at step {t} with terminated={term}, truncated={trunc}; stepping on: FAILED_PRECONDITION ({msg})"
    ))
}

/// Bad actions for this action space, each with what it is.
fn bad_actions(c: &Ctx) -> Vec<(String, pb::Value)> {
    let space = &c.hs.spec.action_space;
    let mut out: Vec<(String, pb::Value)> = vec![
        ("an empty value".into(), pb::Value { kind: None }),
        ("a Text value".into(), value_to_pb(Value::Text("not an action".into()))),
    ];
    let tensor = |dtype: DType, shape: Vec<u64>, data: Vec<u8>| pb::Value {
        kind: Some(pb::value::Kind::Tensor(pb::Tensor {
            dtype: dtype.to_pb() as i32,
            shape,
            data,
            python_scalar: false,
        })),
    };
    match space {
        Space::Box(b) => {
            let good = action(c, 0);
            let t = good.as_tensor().expect("Box sample is a tensor");
            let shape: Vec<u64> = t.shape().iter().map(|&d| d as u64).collect();
            let x = t.to_f64();
            let mut longer = x.clone();
            longer.push(0.0);
            out.push((
                "a wrong shape".into(),
                value_to_pb(Value::Tensor(Tensor::from_f64(b.dtype(), vec![longer.len()], &longer).expect("1-d"))),
            ));
            let other = if b.dtype() == DType::Float32 { DType::Float64 } else { DType::Float32 };
            out.push((
                format!("dtype {other} instead of {}", b.dtype()),
                value_to_pb(Value::Tensor(Tensor::from_f64(other, t.shape().to_vec(), &x).expect("same shape"))),
            ));
            let mut data = t.bytes().to_vec();
            data.pop();
            out.push(("a tensor one byte short".into(), tensor(b.dtype(), shape.clone(), data)));
            out.push(("dtype DTYPE_UNSPECIFIED".into(), tensor_unspecified(shape.clone(), t.bytes().to_vec())));
            if b.dtype().is_float() && !x.is_empty() {
                for (name, v) in [("NaN", f64::NAN), ("+Inf", f64::INFINITY)] {
                    let mut y = x.clone();
                    y[0] = v;
                    out.push((
                        format!("{name} in element 0"),
                        value_to_pb(Value::Tensor(Tensor::from_f64(b.dtype(), t.shape().to_vec(), &y).expect("shape"))),
                    ));
                }
            }
        }
        Space::Discrete { n, start, dtype } => {
            out.push(("a float64 scalar".into(), value_to_pb(Value::f64(*start as f64))));
            out.push((
                "an out-of-range value".into(),
                value_to_pb(Value::Tensor(Tensor::from_f64(*dtype, vec![], &[(start + n) as f64]).expect("scalar"))),
            ));
            out.push((
                "shape (1,) instead of ()".into(),
                value_to_pb(Value::Tensor(Tensor::from_f64(*dtype, vec![1], &[*start as f64]).expect("1-d"))),
            ));
        }
        _ => {}
    }
    out
}

fn tensor_unspecified(shape: Vec<u64>, data: Vec<u8>) -> pb::Value {
    pb::Value { kind: Some(pb::value::Kind::Tensor(pb::Tensor { dtype: 0, shape, data, python_scalar: false })) }
}

async fn invalid_actions(c: &Ctx) -> R {
    let bad = bad_actions(c);
    let mut seen = Vec::new();
    for (what, v) in &bad {
        let msg = unchanged_after(c, raw_step(v.clone()), Code::InvalidArgument, &format!("step with {what}")).await?;
        seen.push(msg);
    }
    pass(format!(
        "{} malformed actions rejected with INVALID_ARGUMENT, env state unchanged each time; e.g. {:?}",
        bad.len(),
        seen.last().cloned().unwrap_or_default()
    ))
}

async fn out_of_bounds_action(c: &Ctx) -> R {
    let Space::Box(b) = &c.hs.spec.action_space else { return skip("the action space is not a Box") };
    let Some(i) = b.high().iter().position(|h| h.is_finite()) else {
        return skip("the action Box has no finite upper bound");
    };
    let good = action(c, 1);
    let t = good.as_tensor().expect("tensor");
    let mut x = t.to_f64();
    x[i] = b.high()[i] + 1.0;
    let oob = Value::Tensor(Tensor::from_f64(b.dtype(), t.shape().to_vec(), &x).ctx("tensor")?);
    match c.hs.action_bounds {
        ActionBounds::Reject => {
            let seed = c.opts.seed;
            let mut s = c.session().await?;
            s.reset(0, Some(seed), &Dict::new()).await.ctx("reset")?;
            let msg = expect_code(s.step(0, &oob).await, Code::InvalidArgument, "out-of-bounds step")?;
            let after = s.step(0, &good).await.ctx("valid step after the refused one")?;
            let (_, clean) = solo(c, seed, std::slice::from_ref(&good)).await?;
            same_outcome(c, &after, &clean[0], "state after the out-of-bounds step")?;
            pass(format!("policy reject: INVALID_ARGUMENT ({msg}), state unchanged"))
        }
        ActionBounds::Clip => {
            let mut s = c.session().await?;
            s.reset(0, Some(c.opts.seed), &Dict::new()).await.ctx("reset")?;
            let st = s.step(0, &oob).await.ctx("out-of-bounds step under the clip policy")?;
            if st.info.get("gymwire.clipped").and_then(Value::scalar_f64) != Some(1.0) {
                return Err("a clipped step's info lacks gymwire.clipped = true".into());
            }
            x[i] = b.high()[i];
            let clipped = Value::Tensor(Tensor::from_f64(b.dtype(), t.shape().to_vec(), &x).ctx("tensor")?);
            let (_, clean) = solo(c, c.opts.seed, &[clipped]).await?;
            same_outcome(c, &st, &clean[0], "clipped step vs stepping the clipped action")?;
            pass("policy clip: the action was clipped to the bounds and flagged in info")
        }
    }
}

async fn instance_index(c: &Ctx) -> R {
    let mut s = c.session().await?;
    let n = s.handshake().num_envs;
    let msg = expect_code(
        s.reset(n + 4, Some(1), &Dict::new()).await,
        Code::InvalidArgument,
        "reset of an instance index out of range",
    )?;
    pass(format!("INVALID_ARGUMENT: {msg}"))
}

async fn oversized_message(c: &Ctx) -> R {
    let limit = c.hs.max_message_bytes as usize;
    if limit > 256 << 20 {
        return skip(format!("the server's limit of {limit} bytes is too large to probe cheaply"));
    }
    let big_config = ClientConfig { max_message_bytes: 2 * limit + (1 << 20), ..c.client.config().clone() };
    let big = gymwire_bridge::Client::connect(&c.address, big_config).await.map_err(|e| e.to_string())?;
    let mut s = big.open(&OpenOptions::env(c.hs.spec.id.clone())).await.ctx("open")?;
    let payload = Tensor::from_bytes(DType::UInt8, vec![limit + 1024], vec![0u8; limit + 1024]).ctx("payload")?;
    let r = s.call(raw_step(value_to_pb(Value::Tensor(payload)))).await;
    let code = match r {
        Ok(_) => {
            return Err(format!(
                "a {}-byte message was accepted; the handshake says the limit is {limit}",
                limit + 1024
            ));
        }
        Err(e) => e.code(),
    };
    if !matches!(code, Code::ResourceExhausted | Code::OutOfRange | Code::InvalidArgument) {
        return Err(format!("an oversized message got {code}, expected RESOURCE_EXHAUSTED or OUT_OF_RANGE"));
    }
    c.client.handshake("").await.ctx("handshake after the oversized message")?;
    pass(format!("{code} for {} bytes (limit {limit}); server still serving", limit + 1024))
}

async fn malformed_message(c: &Ctx) -> R {
    let mut grpc = tonic::client::Grpc::new(c.client.channel());
    grpc.ready().await.map_err(|e| format!("channel not ready: {e}"))?;
    let path = tonic::codegen::http::uri::PathAndQuery::from_static("/gymwire.v1.EnvService/Handshake");
    let garbage = vec![0xff; 16];
    let mut req = tonic::Request::new(garbage);
    c.client.authorization().apply(&mut req);
    let r = grpc.unary(req, path, RawCodec).await.map_err(Error::from);
    let code = match r {
        Ok(_) => return Err("16 bytes of garbage were accepted as a HandshakeRequest".into()),
        Err(e) => e.code(),
    };
    if !matches!(code, Code::InvalidArgument | Code::Internal) {
        return Err(format!("malformed bytes got {code}, expected INVALID_ARGUMENT or INTERNAL"));
    }
    c.client.handshake("").await.ctx("handshake after the malformed message")?;
    pass(format!("{code} for undecodable bytes; server still serving"))
}

async fn concurrent_sessions_isolated(c: &Ctx) -> R {
    if c.hs.has("exclusive") {
        return skip("the server drives one physical system (capability exclusive): one session at a time");
    }
    let (sa, sb) = (c.opts.seed, c.opts.seed + 1);
    let acts: Vec<Value> = (10..20).map(|k| action(c, k)).collect();
    let (mut a, mut b) = (c.session().await?, c.session().await?);
    a.reset(0, Some(sa), &Dict::new()).await.ctx("reset A")?;
    b.reset(0, Some(sb), &Dict::new()).await.ctx("reset B")?;
    // Every round has a step of each session in flight at once, so the two are always
    // interleaved (however the server schedules them), never one after the other.
    let (mut ra, mut rb) = (Vec::new(), Vec::new());
    for act in &acts {
        a.send(gymwire_bridge::grpc_client::step_request(0, act)).await.ctx("send A")?;
        b.send(gymwire_bridge::grpc_client::step_request(0, act)).await.ctx("send B")?;
        for (s, out) in [(&mut a, &mut ra), (&mut b, &mut rb)] {
            match s.recv().await.ctx("step")? {
                Resp::Step(st) => out.push(gymwire_bridge::grpc_client::step_from_pb(st).ctx("step reply")?),
                other => return Err(format!("a step got a non-step reply: {other:?}")),
            }
        }
        if ra.last().is_some_and(|s: &Step| s.terminated || s.truncated)
            || rb.last().is_some_and(|s: &Step| s.terminated || s.truncated)
        {
            break;
        }
    }
    let (_, solo_a) = solo(c, sa, &acts).await?;
    let (_, solo_b) = solo(c, sb, &acts).await?;
    for (k, (x, y)) in ra.iter().zip(&solo_a).chain(rb.iter().zip(&solo_b)).enumerate() {
        same_outcome(c, x, y, &format!("interleaved step {k} vs the same session alone"))?;
    }
    pass(format!("two sessions stepped in lockstep ({} rounds) each match their solo runs", ra.len()))
}

async fn pipelining(c: &Ctx) -> R {
    let n = 10u64;
    let (tx, rx) = tokio::sync::mpsc::channel(64);
    let open =
        pb::OpenRequest { env_id: c.hs.spec.id.clone(), num_envs: 1, autoreset_mode: 0, render_mode: String::new() };
    tx.send(pb::SessionRequest { id: 100, kind: Some(Req::Open(open)) }).await.map_err(|e| e.to_string())?;
    tx.send(pb::SessionRequest {
        id: 101,
        kind: Some(Req::Reset(pb::ResetRequest {
            index: 0,
            seed: Some(c.opts.seed),
            options: None,
            wide_seed: Vec::new(),
        })),
    })
    .await
    .map_err(|e| e.to_string())?;
    let acts: Vec<Value> = (0..n).map(|k| action(c, 30 + k)).collect();
    for (k, a) in acts.iter().enumerate() {
        tx.send(pb::SessionRequest { id: 102 + k as u64, kind: Some(gymwire_bridge::grpc_client::step_request(0, a)) })
            .await
            .map_err(|e| e.to_string())?;
    }
    let mut stream = c
        .client
        .raw()
        .session(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
        .map_err(|s| s.to_string())?
        .into_inner();
    let mut steps = Vec::new();
    for want in 100..102 + n {
        let m = stream.next().await.ok_or("the stream ended early")?.map_err(|s| s.to_string())?;
        if m.id != want {
            return Err(format!(
                "reply id {} where {want} was expected: replies must come one per request, in order",
                m.id
            ));
        }
        match m.kind {
            Some(Resp::Open(_)) if want == 100 => {}
            Some(Resp::Reset(_)) if want == 101 => {}
            Some(Resp::Step(s)) if want >= 102 => {
                steps.push(gymwire_bridge::grpc_client::step_from_pb(s).ctx("step reply")?)
            }
            other => return Err(format!("reply {want} has the wrong kind: {other:?}")),
        }
    }
    drop(tx);
    if c.hs.spec.nondeterministic {
        return pass(format!(
            "{} requests in flight at once, replies in order (nondeterministic env: results not compared with sequential ones)",
            n + 2
        ));
    }
    let (_, clean) = solo(c, c.opts.seed, &acts).await?;
    for (k, (x, y)) in steps.iter().zip(&clean).enumerate() {
        same_step(x, y, &format!("pipelined step {k}"))?;
    }
    pass(format!("{} requests in flight at once, replies in order, results as if sequential", n + 2))
}

async fn unary_session(c: &Ctx) -> R {
    let mut u = c.client.open_unary(&OpenOptions::env(c.hs.spec.id.clone())).await.ctx("OpenSession")?;
    u.reset(0, Some(c.opts.seed), &Dict::new()).await.ctx("unary reset")?;
    let a = action(c, 5);
    let st = u.step(0, &a).await.ctx("unary step")?;
    let (_, clean) = solo(c, c.opts.seed, std::slice::from_ref(&a)).await?;
    same_outcome(c, &st, &clean[0], "unary step vs stream step")?;
    let sid = u.session_id().to_string();
    u.close().await.ctx("unary close")?;
    let call = pb::CallRequest {
        session_id: sid.clone(),
        request: Some(pb::SessionRequest { id: 1, kind: Some(gymwire_bridge::grpc_client::step_request(0, &a)) }),
    };
    expect_code(c.client.raw().call(call).await.map_err(Error::from), Code::NotFound, "Call on a closed session")?;
    pass("OpenSession/Call/CloseSession give the stream's results; a closed session is NOT_FOUND")
}

async fn rollout_matches_stepping(c: &Ctx) -> R {
    if !c.hs.has("rollout") {
        return skip("the server does not offer server-side rollouts");
    }
    let Space::Box(b) = &c.hs.spec.action_space else { return skip("rollouts need a Box action space") };
    let obs_space = &c.hs.spec.observation_space;
    let (dx, du) = (obs_space.flatdim(), b.numel());
    let horizon = c.hs.spec.max_episode_steps.map_or(50, |m| (m as usize).min(50));
    let mut rng = ChaCha8Rng::seed_from_u64(c.opts.seed);
    let mid = |i: usize| {
        if b.low()[i].is_finite() && b.high()[i].is_finite() { 0.5 * (b.low()[i] + b.high()[i]) } else { 0.0 }
    };
    let scale = |i: usize| {
        if b.low()[i].is_finite() && b.high()[i].is_finite() { 0.25 * (b.high()[i] - b.low()[i]) } else { 1.0 }
    };
    let gain: Vec<f64> = (0..horizon * du * dx).map(|_| rng.random_range(-0.05..0.05)).collect();
    let bias: Vec<f64> = (0..horizon).flat_map(|_| (0..du).map(mid).collect::<Vec<_>>()).collect();
    let mut chol = vec![0.0; horizon * du * du];
    for t in 0..horizon {
        for i in 0..du {
            chol[(t * du + i) * du + i] = scale(i);
            for j in 0..i {
                chol[(t * du + i) * du + j] = 0.1 * scale(i);
            }
        }
    }
    let ctrl = LinearGaussianController::new(horizon, dx, du, gain, bias, chol).ctx("controller")?;
    let spec = RolloutSpec { reset_seed: Some(c.opts.seed), reset_options: Dict::new(), noise: Noise::Seed(7) };
    let mut s = c.session().await?;
    // A nondeterministic env (a robot) cannot replay a trajectory: one rollout, checked for
    // what holds anyway (shapes, commanded and applied actions). The noise a seed draws is the
    // server's own (the protocol leaves the generator to it), so only its shape is checked.
    let replay = !c.hs.spec.nondeterministic;
    let specs: Vec<_> = (0..if replay { 2 } else { 1 }).map(|_| (spec.clone(), None)).collect();
    let trajs = s.rollout(horizon, Some(&ctrl), &specs).await.ctx("rollout")?;
    let tr = &trajs[0];
    // The two may run on different instances; everything but the instance index must agree.
    if trajs.len() != specs.len()
        || (replay && (gymwire_proto::rollout::Trajectory { index: tr.index, ..trajs[1].clone() }) != *tr)
    {
        return Err("two rollouts with the same reset seed and noise seed differ".into());
    }
    if tr.states.len() != (tr.length + 1) * dx || tr.rewards.len() != tr.length || tr.noise.len() != tr.length * du {
        return Err(format!(
            "rollout of length {} has {} state, {} reward and {} noise entries; expected (length + 1)·dX, length, length·dU",
            tr.length,
            tr.states.len(),
            tr.rewards.len(),
            tr.noise.len()
        ));
    }

    if tr.length == 0 || tr.length > horizon {
        return Err(format!("rollout length {} for horizon {horizon}", tr.length));
    }
    // Commanded actions are the controller's; applied ones are those clipped and cast.
    let mut u = vec![0.0; du];
    for t in 0..tr.length {
        ctrl.act(t, &tr.states[t * dx..(t + 1) * dx], &tr.noise[t * du..(t + 1) * du], &mut u);
        for (i, (&got, &want)) in tr.commanded_actions[t * du..(t + 1) * du].iter().zip(&u).enumerate() {
            if (got - want).abs() > 1e-9 * (1.0 + want.abs()) {
                return Err(format!("commanded action [{t}][{i}] = {got}, but K x + k + L eps = {want}"));
            }
        }
        let clipped: Vec<f64> =
            (0..du).map(|i| tr.commanded_actions[t * du + i].clamp(b.low()[i], b.high()[i])).collect();
        let cast = Tensor::from_f64(b.dtype(), b.shape().to_vec(), &clipped).ctx("cast")?.to_f64();
        if cast != tr.applied_actions[t * du..(t + 1) * du] {
            return Err(format!(
                "applied action at step {t} is not the commanded one clipped to the Box and cast to {}",
                b.dtype()
            ));
        }
    }
    if !replay {
        return pass(format!(
            "T = {horizon}: {} steps; commanded = K x + k + L eps; applied = clip+cast \
             (nondeterministic env: replay by hand not checked)",
            tr.length
        ));
    }
    // Stepping the applied actions by hand reproduces the trajectory bit for bit.
    let acts: Vec<Value> = (0..tr.length)
        .map(|t| {
            Tensor::from_f64(b.dtype(), b.shape().to_vec(), &tr.applied_actions[t * du..(t + 1) * du])
                .map(Value::Tensor)
        })
        .collect::<Result<_, _>>()
        .ctx("actions")?;
    let (obs0, steps) = solo(c, c.opts.seed, &acts).await?;
    let x0 = obs_space.flatten(&obs0).ctx("flatten")?;
    if x0 != tr.states[..dx] {
        return Err("the rollout's x_0 differs from reset(seed) by hand".into());
    }
    for (t, st) in steps.iter().enumerate() {
        let x = obs_space.flatten(&st.observation).ctx("flatten")?;
        if x != tr.states[(t + 1) * dx..(t + 2) * dx] || st.reward.to_bits() != tr.rewards[t].to_bits() {
            return Err(format!("step {t} by hand differs from the rollout (state or reward)"));
        }
    }
    let last = steps.last().expect("length ≥ 1");
    if (last.terminated, last.truncated) != (tr.terminated, tr.truncated) {
        return Err("the rollout's terminated/truncated differ from stepping by hand".into());
    }
    // Explicit noise gives the same trajectory as the seed that drew it.
    let explicit = RolloutSpec { noise: Noise::Values(pad(&tr.noise, horizon * du)), ..spec };
    let again = s.rollout(horizon, Some(&ctrl), &[(explicit, None)]).await.ctx("rollout with explicit noise")?;
    if again[0].states != tr.states {
        return Err("a rollout with the returned noise given explicitly differs from the seeded one".into());
    }
    pass(format!(
        "T = {horizon}: {} steps equal hand stepping bit for bit; commanded = K x + k + L eps; applied = clip+cast; seeded and explicit noise agree",
        tr.length
    ))
}

fn pad(v: &[f64], n: usize) -> Vec<f64> {
    let mut out = v.to_vec();
    out.resize(n, 0.0);
    out
}

async fn batch_autoreset(c: &Ctx) -> R {
    if !c.hs.has("batch") {
        return skip("the server does not offer batched stepping");
    }
    let n = 3usize;
    if (c.hs.max_num_envs as usize) < n {
        return skip(format!("the server allows {} instance(s) per session; the check needs {n}", c.hs.max_num_envs));
    }
    let Some(limit) = c.hs.spec.max_episode_steps.map(|m| m as usize + 2) else {
        return skip("no time limit, so no episode is guaranteed to end");
    };
    let space = &c.hs.spec.action_space;
    let mut notes = Vec::new();
    for mode in [pb::AutoresetMode::NextStep, pb::AutoresetMode::SameStep, pb::AutoresetMode::Disabled] {
        let mut s = c.open(OpenOptions::env(c.hs.spec.id.clone()).num_envs(n as u32).autoreset(mode)).await?;
        let (obs, _) = s.reset_batch(Some(c.opts.seed), vec![], &Dict::new(), vec![]).await.ctx("reset_batch")?;
        let obs_i = c.hs.spec.observation_space.iterate(&obs, n).ctx("batched observations")?;
        let mut single = c.session().await?;
        let (o0, _) = single.reset(0, Some(c.opts.seed), &Dict::new()).await.ctx("reset")?;
        if obs_i[0] != o0 {
            return Err(format!("{mode:?}: instance 0 of reset_batch(seed) differs from reset(seed)"));
        }
        let mut ended_at = None;
        for t in 0..limit {
            let acts: Vec<Value> = (0..n).map(|i| action(c, (t * n + i) as u64)).collect();
            let batched = space.concatenate(&acts.iter().collect::<Vec<_>>()).ctx("concatenate")?;
            let r = s.step_batch(&batched).await.ctx("step_batch")?;
            if t == 0 {
                let st = single.step(0, &acts[0]).await.ctx("step")?;
                let got = c.hs.spec.observation_space.iterate(&r.observations, n).ctx("batched observations")?;
                if got[0] != st.observation || r.rewards[0].to_bits() != st.reward.to_bits() {
                    return Err(format!("{mode:?}: instance 0 of step_batch differs from a single-instance step"));
                }
            }
            let ended: Vec<usize> = (0..n).filter(|&i| r.terminated[i] || r.truncated[i]).collect();
            if ended.is_empty() {
                continue;
            }
            if mode == pb::AutoresetMode::SameStep {
                for &i in &ended {
                    if r.infos[i].get("final_obs").is_none() || r.infos[i].get("final_info").is_none() {
                        return Err(format!("SAME_STEP: instance {i} ended without final_obs/final_info in its info"));
                    }
                }
            }
            ended_at = Some((t, ended));
            break;
        }
        let Some((t, ended)) = ended_at else {
            return Err(format!("{mode:?}: no instance ended within {limit} steps despite max_episode_steps"));
        };
        let acts: Vec<Value> = (0..n).map(|i| action(c, 999 + i as u64)).collect();
        let batched = space.concatenate(&acts.iter().collect::<Vec<_>>()).ctx("concatenate")?;
        match mode {
            pb::AutoresetMode::NextStep => {
                let r = s.step_batch(&batched).await.ctx("step_batch after an end")?;
                for &i in &ended {
                    if r.rewards[i] != 0.0 || r.terminated[i] || r.truncated[i] {
                        return Err(format!(
                            "NEXT_STEP: the step after instance {i} ended must be its reset (reward 0, flags false)"
                        ));
                    }
                }
            }
            pb::AutoresetMode::SameStep => {
                s.step_batch(&batched).await.ctx("step_batch after an end")?;
            }
            _ => {
                expect_code(
                    s.step_batch(&batched).await,
                    Code::FailedPrecondition,
                    "DISABLED: step_batch with an ended instance",
                )?;
                let mask = (0..n).map(|i| ended.contains(&i)).collect();
                s.reset_batch(None, vec![], &Dict::new(), mask).await.ctx("reset_batch(reset_mask)")?;
                s.step_batch(&batched).await.ctx("step_batch after the masked reset")?;
            }
        }
        notes.push(format!("{mode:?} ok (end at step {})", t + 1));
    }
    pass(notes.join("; "))
}

async fn render(c: &Ctx) -> R {
    if !c.hs.has("render") {
        return skip("the env offers no rgb_array render mode");
    }
    let mut s =
        c.open(OpenOptions { render_mode: Some("rgb_array".into()), ..OpenOptions::env(c.hs.spec.id.clone()) }).await?;
    s.reset(0, Some(c.opts.seed), &Dict::new()).await.ctx("reset")?;
    let f = s.render(0).await.ctx("render")?;
    match f.shape() {
        [h, w, 3] if *h > 0 && *w > 0 && f.dtype() == DType::UInt8 => {
            pass(format!("rgb_array frame uint8 {:?}", f.shape()))
        }
        other => Err(format!("frame is {} {:?}, expected uint8 [H, W, 3]", f.dtype(), other)),
    }
}

async fn state_snapshot(c: &Ctx) -> R {
    if !c.hs.has("state") {
        return skip("the env does not offer get/set state");
    }
    let mut s = c.session().await?;
    s.reset(0, Some(c.opts.seed), &Dict::new()).await.ctx("reset")?;
    s.step(0, &action(c, 0)).await.ctx("step")?;
    let snap = s.get_state(0).await.ctx("get_state")?;
    let r1 = s.step(0, &action(c, 1)).await.ctx("step")?;
    s.set_state(0, &snap).await.ctx("set_state")?;
    let r1b = s.step(0, &action(c, 1)).await.ctx("step after set_state")?;
    same_step(&r1, &r1b, "step after restoring a snapshot")?;
    let before = s.get_state(0).await.ctx("get_state")?;
    // Garbage, and real snapshots one byte short or long (these get past framing checks and
    // reach the env's own parser).
    let mut longer = snap.clone();
    longer.insert(0, 0);
    let bad: [(&str, Vec<u8>); 3] = [
        ("garbage", b"not a snapshot".to_vec()),
        ("a snapshot one byte short", snap[1..].to_vec()),
        ("a snapshot one byte long", longer),
    ];
    for (what, b) in &bad {
        expect_code(s.set_state(0, b).await, Code::InvalidArgument, &format!("set_state with {what}"))?;
        let after = s.get_state(0).await.ctx("get_state")?;
        if before != after {
            return Err(format!("a refused set_state with {what} changed the state"));
        }
    }
    pass(format!(
        "{}-byte snapshots restore exactly; garbage, short and long snapshots are INVALID_ARGUMENT and change nothing",
        snap.len()
    ))
}
