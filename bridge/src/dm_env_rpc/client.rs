//! [`DmEnvRemote`]: any dm_env_rpc server behind the synchronous [`Env`] trait, for the agent's
//! `dmenv://HOST:PORT` (create a world with default settings, destroyed on close) and
//! `dmenv://HOST:PORT/WORLD` (join an existing world, left on close).
//!
//! Specs become spaces: numeric and bool action specs become Box spaces of their dtype with
//! their bounds (unbounded floats ±∞, unbounded integers the type's range), observations the
//! same, without `reward` and `discount`; one leaf is the space itself, several a Dict keyed
//! by spec name in uid order. String and proto specs are not supported as actions and are not
//! requested as observations. `TERMINATED` is `terminated`, `INTERRUPTED` is `truncated`, the
//! `reward` observation (if the server has one) the reward. A `seed` reset setting is sent
//! when `reset` gets a seed; a server that refuses it is asked again without.

use std::time::Duration;

use tokio::sync::mpsc;
use tonic::Streaming;

use gymwire_proto::foreign::dm_env_rpc::v1 as dm;
use gymwire_proto::space::BoxSpace;
use gymwire_proto::{Code, DType, Dict, Env, EnvSpec, Error, Result, Space, Step, Tensor, Value};

use dm::environment_request::Payload as DmReq;
use dm::environment_response::Payload as DmResp;

use super::specs::split;
use super::tensor::{bound_from_dm, from_dm, from_dm_any, gym_dtype, to_dm};
use crate::config::ClientConfig;
use crate::error::BridgeError;
use crate::grpc_client::Client;

/// One leaf of the remote specs that this client uses.
struct RemoteLeaf {
    uid: u64,
    name: String,
    dtype: DType,
    shape: Vec<usize>,
}

/// A dm_env_rpc world, usable wherever an [`Env`] is.
///
/// Like [`crate::RemoteEnv`] it owns a one-worker runtime: for synchronous code only.
pub struct DmEnvRemote {
    runtime: tokio::runtime::Runtime,
    tx: mpsc::Sender<dm::EnvironmentRequest>,
    inbound: Streaming<dm::EnvironmentResponse>,
    timeout: Duration,
    spec: EnvSpec,
    actions: Vec<RemoteLeaf>,
    observations: Vec<RemoteLeaf>,
    reward_uid: Option<u64>,
    requested: Vec<u64>,
    /// The world this client created (destroyed on close), if it created one.
    created: Option<String>,
    seeds_refused: bool,
    closed: bool,
}

impl DmEnvRemote {
    /// Connects to a dm_env_rpc server at `authority` (`HOST:PORT`) and creates a world with
    /// default settings (`world: None`) or joins the named one.
    pub fn connect(authority: &str, world: Option<&str>, config: ClientConfig) -> Result<DmEnvRemote, BridgeError> {
        let fail = |reason: String| BridgeError::Connect { addr: format!("dmenv://{authority}"), reason };
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("gymwire-dmenv")
            .enable_all()
            .build()
            .map_err(|e| fail(e.to_string()))?;
        let timeout = config.timeout;
        let (tx, inbound) = runtime.block_on(async {
            let client = Client::connect(&format!("grpc://{authority}"), config.clone()).await?;
            let mut dm_client = dm::environment_client::EnvironmentClient::with_interceptor(
                client.channel(),
                client.authorization().clone(),
            )
            .max_decoding_message_size(config.max_message_bytes)
            .max_encoding_message_size(config.max_message_bytes);
            let (tx, rx) = mpsc::channel(4);
            let inbound = dm_client
                .process(tokio_stream::wrappers::ReceiverStream::new(rx))
                .await
                .map_err(|s| fail(format!("opening the dm_env_rpc stream: {}", s.message())))?
                .into_inner();
            Ok::<_, BridgeError>((tx, inbound))
        })?;
        let mut env = DmEnvRemote {
            runtime,
            tx,
            inbound,
            timeout,
            // Replaced by `adopt` from the JoinWorld specs before `connect` returns.
            spec: remote_spec(String::new(), Space::Dict(Vec::new()), Space::Dict(Vec::new())),
            actions: Vec::new(),
            observations: Vec::new(),
            reward_uid: None,
            requested: Vec::new(),
            created: None,
            seeds_refused: false,
            closed: false,
        };
        let name = match world {
            Some(w) => w.to_string(),
            None => {
                let DmResp::CreateWorld(r) = env.send(DmReq::CreateWorld(dm::CreateWorldRequest::default()))? else {
                    return Err(BridgeError::from(unexpected("CreateWorld")));
                };
                env.created = Some(r.world_name.clone());
                r.world_name
            }
        };
        let join = dm::JoinWorldRequest { world_name: name.clone(), settings: Default::default() };
        let DmResp::JoinWorld(r) = env.send(DmReq::JoinWorld(join))? else {
            return Err(BridgeError::from(unexpected("JoinWorld")));
        };
        let specs = r.specs.unwrap_or_default();
        env.adopt(&specs, &format!("dmenv://{authority}/{name}"))?;
        Ok(env)
    }

    /// Builds the spaces from the specs.
    fn adopt(&mut self, specs: &dm::ActionObservationSpecs, id: &str) -> Result<()> {
        let mut actions: Vec<_> = specs.actions.iter().collect();
        actions.sort_by_key(|(uid, _)| **uid);
        let mut act_spaces = Vec::new();
        for (&uid, s) in actions {
            let (leaf, space) = leaf_space(uid, s).map_err(|why| {
                Error::Unsupported(format!(
                    "action {:?} (uid {uid}): {why}; gymwire agents take numeric actions",
                    s.name
                ))
            })?;
            act_spaces.push((leaf.name.clone(), space));
            self.actions.push(leaf);
        }
        let mut obs: Vec<_> = specs.observations.iter().collect();
        obs.sort_by_key(|(uid, _)| **uid);
        let mut obs_spaces = Vec::new();
        for (&uid, s) in obs {
            if s.name == super::REWARD {
                self.reward_uid = Some(uid);
                self.requested.push(uid);
                continue;
            }
            if s.name == "discount" {
                continue;
            }
            // Observations the agent cannot use (strings, protos) are simply not requested.
            if let Ok((leaf, space)) = leaf_space(uid, s) {
                obs_spaces.push((leaf.name.clone(), space));
                self.requested.push(uid);
                self.observations.push(leaf);
            }
        }
        let one_or_dict = |mut v: Vec<(String, Space)>| if v.len() == 1 { v.remove(0).1 } else { Space::Dict(v) };
        if act_spaces.is_empty() {
            return Err(Error::Unsupported(format!("{id} has no actions")));
        }
        self.spec = remote_spec(id.to_string(), one_or_dict(obs_spaces), one_or_dict(act_spaces));
        Ok(())
    }

    /// Sends one request and waits for its reply; an in-band error becomes `Err`.
    fn send(&mut self, req: DmReq) -> Result<DmResp> {
        if self.closed {
            return Err(Error::FailedPrecondition("the dm_env_rpc env is closed".into()));
        }
        let (tx, inbound, timeout) = (&self.tx, &mut self.inbound, self.timeout);
        let reply = self.runtime.block_on(async {
            tx.send(dm::EnvironmentRequest { payload: Some(req) })
                .await
                .map_err(|_| Error::remote(Code::Unavailable as i32, "the dm_env_rpc stream is closed"))?;
            match tokio::time::timeout(timeout, inbound.message()).await {
                Err(_) => Err(Error::remote(Code::DeadlineExceeded as i32, format!("no reply within {timeout:?}"))),
                Ok(Err(s)) => Err(Error::from(s)),
                Ok(Ok(None)) => Err(Error::remote(Code::Unavailable as i32, "the server ended the dm_env_rpc stream")),
                Ok(Ok(Some(r))) => Ok(r),
            }
        })?;
        match reply.payload {
            Some(DmResp::Error(s)) => Err(Error::remote(s.code, s.message)),
            Some(p) => Ok(p),
            None => Err(unexpected("a request")),
        }
    }

    /// One step request with every used observation requested.
    fn step_raw(
        &mut self,
        actions: std::collections::HashMap<u64, dm::Tensor>,
    ) -> Result<(Value, f64, dm::EnvironmentStateType)> {
        let req = dm::StepRequest { actions, requested_observations: self.requested.clone() };
        let DmResp::Step(mut r) = self.send(DmReq::Step(req))? else {
            return Err(unexpected("Step"));
        };
        let state =
            dm::EnvironmentStateType::try_from(r.state).unwrap_or(dm::EnvironmentStateType::InvalidEnvironmentState);
        let reward = match self.reward_uid.and_then(|uid| r.observations.remove(&uid)) {
            Some(t) => match from_dm_any(t, "the reward")? {
                Ok(t) if t.numel() == 1 => t.get_f64(0),
                _ => return Err(Error::Env("the server's reward is not one number".into())),
            },
            None => 0.0,
        };
        let mut parts = Vec::with_capacity(self.observations.len());
        for leaf in &self.observations {
            let t = r.observations.remove(&leaf.uid).ok_or_else(|| {
                Error::Env(format!("the server left out the requested observation {:?} (uid {})", leaf.name, leaf.uid))
            })?;
            let what = format!("observation {:?}", leaf.name);
            let mut t = from_dm(t, leaf.dtype, &leaf.shape, &what)?;
            if leaf.dtype == DType::Bool {
                // A bool spec is a MultiBinary space, whose values are int8 0/1.
                let (_, shape, bytes) = t.into_parts();
                t = Tensor::from_bytes(DType::Int8, shape, bytes)?;
            }
            parts.push((leaf.name.clone(), Value::Tensor(t)));
        }
        let obs = if parts.len() == 1 { parts.remove(0).1 } else { Value::Dict(parts.into_iter().collect()) };
        Ok((obs, reward, state))
    }
}

/// The space of one numeric spec, or why it has none.
fn leaf_space(uid: u64, s: &dm::TensorSpec) -> std::result::Result<(RemoteLeaf, Space), String> {
    let dtype = dm::DataType::try_from(s.dtype).ok().and_then(gym_dtype).ok_or_else(|| {
        format!("its type {} is not numeric", dm::DataType::try_from(s.dtype).map_or("?", |d| d.as_str_name()))
    })?;
    let shape = s
        .shape
        .iter()
        .map(|&d| usize::try_from(d).map_err(|_| format!("its shape {:?} has a variable dimension", s.shape)))
        .collect::<std::result::Result<Vec<_>, _>>()?;
    let n = shape.iter().product();
    let (lo_default, hi_default) = match dtype {
        DType::Float32 | DType::Float64 => (f64::NEG_INFINITY, f64::INFINITY),
        DType::Bool => (0.0, 1.0),
        d => type_range(d),
    };
    let low = s.min.as_ref().and_then(|v| bound_from_dm(v, n)).unwrap_or_else(|| vec![lo_default; n]);
    let high = s.max.as_ref().and_then(|v| bound_from_dm(v, n)).unwrap_or_else(|| vec![hi_default; n]);
    let space = if dtype == DType::Bool {
        Space::MultiBinary { shape: shape.clone() }
    } else {
        Space::Box(BoxSpace::new(dtype, shape.clone(), low, high).map_err(|e| e.to_string())?)
    };
    Ok((RemoteLeaf { uid, name: s.name.clone(), dtype, shape }, space))
}

fn type_range(d: DType) -> (f64, f64) {
    match d {
        DType::Int8 => (f64::from(i8::MIN), f64::from(i8::MAX)),
        DType::Int32 => (f64::from(i32::MIN), f64::from(i32::MAX)),
        DType::Int64 => (i64::MIN as f64, i64::MAX as f64),
        DType::UInt8 => (0.0, f64::from(u8::MAX)),
        DType::UInt32 => (0.0, f64::from(u32::MAX)),
        _ => (0.0, u64::MAX as f64),
    }
}

/// The spec of a dm_env_rpc world: its spaces and name; dm_env_rpc carries no time limit, frame
/// rate, render modes or metadata, so those stay empty.
fn remote_spec(id: String, observation_space: Space, action_space: Space) -> EnvSpec {
    EnvSpec {
        id,
        observation_space,
        action_space,
        dt: 0.0,
        max_episode_steps: None,
        render_modes: Vec::new(),
        render_fps: 0.0,
        metadata: Default::default(),
        reward_threshold: None,
        nondeterministic: false,
    }
}

fn unexpected(what: &str) -> Error {
    Error::remote(Code::Internal as i32, format!("the dm_env_rpc server answered {what} with another reply"))
}

impl Env for DmEnvRemote {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>, _options: &Dict) -> Result<(Value, Dict)> {
        let mut settings = std::collections::HashMap::new();
        if let (Some(seed), false) = (seed, self.seeds_refused) {
            let seed = i64::try_from(seed)
                .map_err(|_| Error::InvalidArgument(format!("seed {seed} does not fit in int64")))?;
            settings.insert("seed".to_string(), to_dm(&Tensor::scalar(seed)));
        }
        let seeded = !settings.is_empty();
        match self.send(DmReq::Reset(dm::ResetRequest { settings })) {
            Err(e) if seeded && e.code() == Code::InvalidArgument => {
                tracing::warn!("{} refuses a seed reset setting ({}); resetting unseeded", self.spec.id, e.message());
                self.seeds_refused = true;
                self.send(DmReq::Reset(dm::ResetRequest::default()))?;
            }
            r => {
                r?;
            }
        }
        let (obs, _, state) = self.step_raw(Default::default())?;
        if state != dm::EnvironmentStateType::Running {
            return Err(Error::Env(format!(
                "the first step after a reset is {}, expected RUNNING",
                state.as_str_name()
            )));
        }
        Ok((obs, Dict::new()))
    }

    fn step(&mut self, action: &Value) -> Result<Step> {
        let mut parts = Vec::with_capacity(self.actions.len());
        split(&self.spec.action_space, action.clone(), &mut parts)?;
        let mut actions = std::collections::HashMap::with_capacity(parts.len());
        for (leaf, v) in self.actions.iter().zip(parts) {
            let Value::Tensor(t) = v else {
                return Err(Error::InvalidAction(format!(
                    "action {:?} is a {}, expected a tensor",
                    leaf.name,
                    v.describe()
                )));
            };
            let t = if leaf.dtype == DType::Bool {
                Tensor::from_bytes(DType::Bool, t.shape().to_vec(), t.bytes().to_vec())?
            } else {
                t
            };
            actions.insert(leaf.uid, to_dm(&t));
        }
        let (observation, reward, state) = self.step_raw(actions)?;
        Ok(Step {
            observation,
            reward,
            terminated: state == dm::EnvironmentStateType::Terminated,
            truncated: state == dm::EnvironmentStateType::Interrupted,
            info: Dict::new(),
        })
    }

    fn close(&mut self) {
        if self.closed {
            return;
        }
        // Best effort: the server frees the world after its idle timeout otherwise.
        let _ = self.send(DmReq::LeaveWorld(dm::LeaveWorldRequest {}));
        if let Some(name) = self.created.take() {
            let _ = self.send(DmReq::DestroyWorld(dm::DestroyWorldRequest { world_name: name }));
        }
        self.closed = true;
    }
}

impl Drop for DmEnvRemote {
    fn drop(&mut self) {
        self.close();
    }
}
