//! dm_env_rpc's `Environment.Process` as a translation of a [`Backend`]: a world is one unary
//! session of the backend (one env instance), a connection joins at most one world at a time,
//! and each dm_env_rpc request becomes at most one backend call.

use std::collections::HashMap;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use prost::Message;
use tokio::sync::Mutex;
use tonic::{Request, Response, Status, Streaming};

use gymwire_proto::convert::{self, value_to_pb};
use gymwire_proto::foreign::dm_env_rpc::v1 as dm;
use gymwire_proto::pb::{self, session_request::Kind as Req, session_response::Kind as Resp};
use gymwire_proto::{EnvSpec, Error, Result, Value};

use dm::environment_request::Payload as DmReq;
use dm::environment_response::Payload as DmResp;

use super::specs::{Leaf, assemble, default_value, leaves, split};
use super::tensor::{from_dm, int_from_dm, text_from_dm, text_to_dm, to_dm};
use crate::relay::Backend;

/// The observation name of the step's reward (dm_env_rpc's convention, which `DmEnvAdaptor`
/// turns into `TimeStep.reward`).
pub const REWARD: &str = "reward";
/// `type_url` of the rollout extension's request: a `gymwire.v1.RolloutRequest`.
pub const ROLLOUT_REQUEST_TYPE: &str = "type.googleapis.com/gymwire.v1.RolloutRequest";
/// `type_url` of its reply: a `gymwire.v1.RolloutResponse`.
pub const ROLLOUT_RESPONSE_TYPE: &str = "type.googleapis.com/gymwire.v1.RolloutResponse";

/// `dm_env_rpc.v1.Environment` over any backend. Cheap to clone; worlds are shared by every
/// connection (dm_env_rpc lets one connection create a world and another join it).
#[derive(Clone)]
pub struct DmEnvRpcService {
    backend: Arc<dyn Backend>,
    worlds: Arc<std::sync::Mutex<HashMap<String, Arc<World>>>>,
}

/// One created world: a session of the backend with one env instance.
struct World {
    name: String,
    /// A connection is joined to it (one at a time: gymwire envs have one agent).
    joined: AtomicBool,
    state: Mutex<WorldState>,
}

struct WorldState {
    spec: EnvSpec,
    observations: Vec<Leaf>,
    actions: Vec<Leaf>,
    specs: dm::ActionObservationSpecs,
    /// The next step starts a sequence (a reset; its actions are ignored).
    needs_start: bool,
    /// The seed of the next start's reset, from the settings.
    seed: Option<u64>,
    /// The last value sent for every action leaf: a step may leave actions out.
    last_actions: Vec<Value>,
}

impl DmEnvRpcService {
    /// The translation in front of `backend`.
    pub fn new(backend: Arc<dyn Backend>) -> DmEnvRpcService {
        DmEnvRpcService { backend, worlds: Arc::default() }
    }

    /// The tonic service.
    pub fn into_server(self, max_message_bytes: usize) -> dm::environment_server::EnvironmentServer<DmEnvRpcService> {
        dm::environment_server::EnvironmentServer::new(self)
            .max_decoding_message_size(max_message_bytes)
            .max_encoding_message_size(max_message_bytes)
    }

    fn world(&self, name: &str) -> Result<Arc<World>> {
        self.worlds.lock().expect("world table").get(name).cloned().ok_or_else(|| {
            Error::NotFound(format!("world {name:?} does not exist (never created, or destroyed); CreateWorld first"))
        })
    }

    async fn call(&self, world: &str, kind: Req) -> Result<Resp> {
        let req = pb::CallRequest {
            session_id: world.to_string(),
            request: Some(pb::SessionRequest { id: 0, kind: Some(kind) }),
        };
        match self.backend.call(req).await?.kind {
            Some(Resp::Error(s)) => Err(Error::remote(s.code, s.message)),
            Some(k) => Ok(k),
            None => Err(Error::remote(gymwire_proto::Code::Internal as i32, "the backend's reply has no kind")),
        }
    }

    async fn create_world(&self, req: dm::CreateWorldRequest) -> Result<dm::CreateWorldResponse> {
        let mut env_id = String::new();
        let mut seed = None;
        for (name, t) in req.settings {
            match name.as_str() {
                "env_id" => env_id = text_from_dm(t, "world setting \"env_id\"")?,
                "seed" => seed = Some(seed_from(&t, "world setting \"seed\"")?),
                other => {
                    return Err(Error::InvalidArgument(format!(
                        "unknown world setting {other:?}; this server takes \"env_id\" (a string, default the \
                         server's default env) and \"seed\" (a non-negative integer)"
                    )));
                }
            }
        }
        let open = pb::OpenRequest { env_id, num_envs: 1, ..Default::default() };
        let opened = self.backend.open(open).await?;
        let spec = opened.handshake.and_then(|h| h.spec).ok_or_else(|| {
            Error::remote(gymwire_proto::Code::Internal as i32, "the backend opened a session without a spec")
        })?;
        let spec = convert::spec_from_pb(spec)?;
        let observations = leaves("observation", &spec.observation_space);
        let actions = leaves("action", &spec.action_space);
        let mut specs = dm::ActionObservationSpecs::default();
        for (uid, l) in (1..).zip(&actions) {
            specs.actions.insert(uid, l.spec.clone());
        }
        for (uid, l) in (1..).zip(&observations) {
            specs.observations.insert(uid, l.spec.clone());
        }
        let reward = dm::TensorSpec { name: REWARD.into(), dtype: dm::DataType::Double as i32, ..Default::default() };
        specs.observations.insert(observations.len() as u64 + 1, reward);
        let last_actions = actions.iter().map(|l| default_value(&l.space)).collect();
        let name = opened.session_id;
        let state = WorldState { spec, observations, actions, specs, needs_start: true, seed, last_actions };
        let world = Arc::new(World { name: name.clone(), joined: AtomicBool::new(false), state: Mutex::new(state) });
        self.worlds.lock().expect("world table").insert(name.clone(), world);
        Ok(dm::CreateWorldResponse { world_name: name })
    }

    async fn destroy_world(&self, req: dm::DestroyWorldRequest) -> Result<dm::DestroyWorldResponse> {
        let world = self.world(&req.world_name)?;
        if world.joined.load(Ordering::SeqCst) {
            return Err(Error::FailedPrecondition(format!(
                "world {:?} has a joined connection; it must leave before the world is destroyed",
                req.world_name
            )));
        }
        self.worlds.lock().expect("world table").remove(&req.world_name);
        // The session may have idled out already; the world is gone either way.
        let _ = self.backend.close(pb::CloseSessionRequest { session_id: req.world_name }).await;
        Ok(dm::DestroyWorldResponse {})
    }

    async fn reset_world(&self, req: dm::ResetWorldRequest) -> Result<dm::ResetWorldResponse> {
        let world = self.world(&req.world_name)?;
        let seed = settings_seed(req.settings, "reset world")?;
        let mut st = world.state.lock().await;
        st.needs_start = true;
        if seed.is_some() {
            st.seed = seed;
        }
        Ok(dm::ResetWorldResponse {})
    }
}

/// A `seed` setting: a non-negative integer.
fn seed_from(t: &dm::Tensor, what: &str) -> Result<u64> {
    let v = int_from_dm(t, what)?;
    u64::try_from(v).map_err(|_| Error::InvalidArgument(format!("{what}: {v} is not a non-negative 64-bit integer")))
}

/// The settings of a Reset or ResetWorld: only `seed`.
fn settings_seed(settings: HashMap<String, dm::Tensor>, what: &str) -> Result<Option<u64>> {
    let mut seed = None;
    for (name, t) in settings {
        if name != "seed" {
            return Err(Error::InvalidArgument(format!(
                "unknown {what} setting {name:?}; the only one is \"seed\" (a non-negative integer)"
            )));
        }
        seed = Some(seed_from(&t, &format!("{what} setting \"seed\""))?);
    }
    Ok(seed)
}

/// One connection: the world it joined, if any.
struct Connection {
    service: DmEnvRpcService,
    joined: Option<Arc<World>>,
}

impl Drop for Connection {
    fn drop(&mut self) {
        // A connection that goes away leaves its world (dm_env_rpc worlds outlive connections).
        if let Some(w) = self.joined.take() {
            w.joined.store(false, Ordering::SeqCst);
        }
    }
}

impl Connection {
    async fn handle(&mut self, req: dm::EnvironmentRequest) -> DmResp {
        let r = match req.payload {
            None => Err(Error::InvalidArgument("the EnvironmentRequest has no payload".into())),
            Some(DmReq::CreateWorld(r)) => self.service.create_world(r).await.map(DmResp::CreateWorld),
            Some(DmReq::DestroyWorld(r)) => self.service.destroy_world(r).await.map(DmResp::DestroyWorld),
            Some(DmReq::ResetWorld(r)) => self.service.reset_world(r).await.map(DmResp::ResetWorld),
            Some(DmReq::JoinWorld(r)) => self.join(r).await.map(DmResp::JoinWorld),
            Some(DmReq::LeaveWorld(_)) => {
                if let Some(w) = self.joined.take() {
                    w.joined.store(false, Ordering::SeqCst);
                }
                Ok(DmResp::LeaveWorld(dm::LeaveWorldResponse {}))
            }
            Some(DmReq::Reset(r)) => self.reset(r).await.map(DmResp::Reset),
            Some(DmReq::Step(r)) => self.step(r).await.map(DmResp::Step),
            Some(DmReq::Extension(any)) => self.extension(any).await.map(DmResp::Extension),
        };
        r.unwrap_or_else(|e| DmResp::Error(e.into()))
    }

    fn joined(&self) -> Result<&Arc<World>> {
        self.joined
            .as_ref()
            .ok_or_else(|| Error::FailedPrecondition("this connection has not joined a world; JoinWorld first".into()))
    }

    async fn join(&mut self, req: dm::JoinWorldRequest) -> Result<dm::JoinWorldResponse> {
        if let Some(w) = &self.joined {
            return Err(Error::FailedPrecondition(format!(
                "this connection has already joined world {:?}; LeaveWorld first",
                w.name
            )));
        }
        if let Some(name) = req.settings.keys().next() {
            return Err(Error::InvalidArgument(format!("unknown join setting {name:?}; JoinWorld takes no settings")));
        }
        let world = self.service.world(&req.world_name)?;
        if world.joined.swap(true, Ordering::SeqCst) {
            return Err(Error::FailedPrecondition(format!(
                "world {:?} is joined by another connection; its env has a single agent",
                req.world_name
            )));
        }
        let mut st = world.state.lock().await;
        st.needs_start = true;
        let specs = st.specs.clone();
        drop(st);
        self.joined = Some(world);
        Ok(dm::JoinWorldResponse { specs: Some(specs) })
    }

    async fn reset(&mut self, req: dm::ResetRequest) -> Result<dm::ResetResponse> {
        let world = self.joined()?.clone();
        let seed = settings_seed(req.settings, "reset")?;
        let mut st = world.state.lock().await;
        st.needs_start = true;
        if seed.is_some() {
            st.seed = seed;
        }
        Ok(dm::ResetResponse { specs: Some(st.specs.clone()) })
    }

    async fn step(&mut self, req: dm::StepRequest) -> Result<dm::StepResponse> {
        let world = self.joined()?.clone();
        let mut st = world.state.lock().await;
        let reward_uid = st.observations.len() as u64 + 1;
        // Everything is checked before the env is touched: a refused step changes nothing.
        let mut requested = Vec::with_capacity(req.requested_observations.len());
        for &uid in &req.requested_observations {
            if uid == 0 || uid > reward_uid {
                return Err(Error::InvalidArgument(format!(
                    "requested observation uid {uid} is not in the specs (observation uids are 1..={reward_uid})"
                )));
            }
            if !requested.contains(&uid) {
                requested.push(uid);
            }
        }
        let (observation, reward, state) = if st.needs_start {
            // The first step of a sequence ignores its actions (dm_env_rpc's rule).
            let seed = st.seed.take();
            let reset = pb::ResetRequest { index: 0, seed, options: None, wide_seed: Vec::new() };
            let Resp::Reset(r) = self.service.call(&world.name, Req::Reset(reset)).await? else {
                return Err(unexpected("reset"));
            };
            st.needs_start = false;
            st.last_actions = st.actions.iter().map(|l| default_value(&l.space)).collect();
            (r.observation, 0.0, dm::EnvironmentStateType::Running)
        } else {
            let mut actions = st.last_actions.clone();
            for (uid, t) in req.actions {
                let leaf = uid.checked_sub(1).and_then(|i| st.actions.get(i as usize)).ok_or_else(|| {
                    Error::InvalidArgument(format!(
                        "action uid {uid} is not in the specs (action uids are 1..={})",
                        st.actions.len()
                    ))
                })?;
                let what = format!("action uid {uid} ({:?})", leaf.spec.name);
                actions[uid as usize - 1] = match leaf.dtype() {
                    Some(dtype) => Value::Tensor(from_dm(t, dtype, &leaf.shape(), &what)?),
                    None => Value::Text(text_from_dm(t, &what)?),
                };
            }
            let action = assemble(&st.spec.action_space, &mut actions.iter().cloned());
            let step = pb::StepRequest { index: 0, action: Some(value_to_pb(action)) };
            let Resp::Step(r) = self.service.call(&world.name, Req::Step(step)).await? else {
                return Err(unexpected("step"));
            };
            st.last_actions = actions;
            // Gymnasium's two endings in dm_env's terms: a terminal state has discount 0
            // (TERMINATED), a cut-short episode bootstraps with discount 1 (INTERRUPTED).
            let state = if r.terminated {
                dm::EnvironmentStateType::Terminated
            } else if r.truncated {
                dm::EnvironmentStateType::Interrupted
            } else {
                dm::EnvironmentStateType::Running
            };
            if state != dm::EnvironmentStateType::Running {
                st.needs_start = true;
            }
            (r.observation, r.reward, state)
        };
        let mut observations = HashMap::with_capacity(requested.len());
        if !requested.is_empty() {
            let obs = convert::required_value(observation, "observation")?;
            let mut parts = Vec::with_capacity(st.observations.len());
            split(&st.spec.observation_space, obs, &mut parts)?;
            for uid in requested {
                let t = if uid == reward_uid {
                    to_dm(&gymwire_proto::Tensor::scalar(reward))
                } else {
                    match &parts[uid as usize - 1] {
                        Value::Tensor(t) => to_dm(t),
                        Value::Text(s) => text_to_dm(s),
                        v => return Err(Error::Env(format!("an observation leaf is a {}", v.describe()))),
                    }
                };
                observations.insert(uid, t);
            }
        }
        Ok(dm::StepResponse { state: state as i32, observations })
    }

    /// gymwire's server-side rollouts as a dm_env_rpc extension (the way its own `properties`
    /// extension travels): a `gymwire.v1.RolloutRequest` packed in the request's `Any`, the
    /// `RolloutResponse` in the reply's. The world's sequence ends: the next step starts one.
    async fn extension(&mut self, any: prost_types::Any) -> Result<prost_types::Any> {
        if any.type_url != ROLLOUT_REQUEST_TYPE {
            return Err(Error::Unsupported(format!(
                "extension {:?} is not supported; this server understands {ROLLOUT_REQUEST_TYPE:?}",
                any.type_url
            )));
        }
        let req = pb::RolloutRequest::decode(any.value.as_slice())
            .map_err(|e| Error::InvalidArgument(format!("the rollout extension's payload does not decode: {e}")))?;
        let world = self.joined()?.clone();
        let mut st = world.state.lock().await;
        let Resp::Rollout(r) = self.service.call(&world.name, Req::Rollout(req)).await? else {
            return Err(unexpected("rollout"));
        };
        st.needs_start = true;
        Ok(prost_types::Any { type_url: ROLLOUT_RESPONSE_TYPE.into(), value: r.encode_to_vec() })
    }
}

fn unexpected(what: &str) -> Error {
    Error::remote(gymwire_proto::Code::Internal as i32, format!("the backend answered a {what} with another reply"))
}

type ProcessStream = Pin<Box<dyn tokio_stream::Stream<Item = Result<dm::EnvironmentResponse, Status>> + Send>>;

#[tonic::async_trait]
impl dm::environment_server::Environment for DmEnvRpcService {
    type ProcessStream = ProcessStream;

    async fn process(
        &self,
        request: Request<Streaming<dm::EnvironmentRequest>>,
    ) -> Result<Response<ProcessStream>, Status> {
        let conn = Connection { service: self.clone(), joined: None };
        let inbound = request.into_inner();
        // Requests are answered one at a time, in order, as dm_env_rpc requires.
        let replies =
            futures_util::stream::unfold((conn, inbound, false), |(mut conn, mut inbound, done)| async move {
                if done {
                    return None;
                }
                match inbound.message().await {
                    Ok(Some(req)) => {
                        let payload = conn.handle(req).await;
                        Some((Ok(dm::EnvironmentResponse { payload: Some(payload) }), (conn, inbound, false)))
                    }
                    Ok(None) => None,
                    Err(status) => Some((Err(status), (conn, inbound, true))),
                }
            });
        Ok(Response::new(Box::pin(replies)))
    }
}
