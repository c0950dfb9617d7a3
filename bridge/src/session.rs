//! The server side of one session, independent of the transport: a set of env instances and
//! the protocol's per-request semantics (validation first, so a bad request changes nothing;
//! Gymnasium's vector autoreset modes; server-side rollouts).

use std::sync::Arc;

use gymwire_proto::controller::LinearGaussianController;
use gymwire_proto::convert::{self, dict_to_pb, value_to_pb};
use gymwire_proto::pb::{self, session_request::Kind as Req, session_response::Kind as Resp};
use gymwire_proto::rollout::{self, RolloutSpec};
use gymwire_proto::seed::Seed;
use gymwire_proto::validate::{ActionBounds, check_action};
use gymwire_proto::{Attr, Dict, Env, EnvSpec, Error, PROTOCOL_VERSION, Registry, Result, Step, Value};

use crate::config::ServerConfig;

/// The handshake for `env_id` on a server with `registry` and `config`.
pub fn handshake(
    registry: &Registry,
    config: &ServerConfig,
    req: &pb::HandshakeRequest,
) -> Result<pb::HandshakeResponse> {
    if req.protocol_version != 0 && req.protocol_version != PROTOCOL_VERSION {
        return Err(Error::FailedPrecondition(format!(
            "client speaks protocol version {}, this server speaks version {PROTOCOL_VERSION}",
            req.protocol_version
        )));
    }
    let factory = registry.get(&req.env_id)?;
    let spec = factory.spec();
    let mut caps: Vec<String> =
        ["session", "unary", "batch", "rollout", "autoreset:next_step", "autoreset:same_step", "autoreset:disabled"]
            .into_iter()
            .map(String::from)
            .collect();
    if spec.render_modes.iter().any(|m| m == "rgb_array") {
        caps.push("render".into());
    }
    if config.exclusive {
        caps.push("exclusive".into());
    }
    // Probing one instance is the only honest way to learn whether state snapshots work; an
    // exclusive env (a robot) says so in its spec instead, so that a handshake never claims it.
    if !config.exclusive && factory.supports_state() {
        caps.push("state".into());
    }
    Ok(pb::HandshakeResponse {
        protocol_version: PROTOCOL_VERSION,
        capabilities: caps,
        spec: Some(convert::spec_to_pb(&spec)),
        num_envs: config.num_envs,
        max_num_envs: config.max_num_envs,
        action_bounds: match config.action_bounds {
            ActionBounds::Reject => pb::ActionBoundsPolicy::ActionBoundsReject,
            ActionBounds::Clip => pb::ActionBoundsPolicy::ActionBoundsClip,
        } as i32,
        env_ids: registry.ids(),
        server: format!("gymwire-rust/{}", env!("CARGO_PKG_VERSION")),
        max_message_bytes: config.max_message_bytes as u64,
    })
}

/// Keeps a copy of `obs` (for batched replies that leave the instance alone) in the buffers of
/// the last one.
fn keep_obs(slot: &mut Option<Value>, obs: &Value) {
    match slot {
        Some(kept) => obs.copy_into(kept),
        None => *slot = Some(obs.clone()),
    }
}

/// A decoded rollout: its controller and spec.
type Job = (Arc<LinearGaussianController>, RolloutSpec);

struct Instance {
    env: Box<dyn Env>,
    /// Reset at least once since the session opened.
    started: bool,
    /// The episode ended (terminated or truncated) and no reset followed.
    ended: bool,
    /// Last observation, for batched replies that leave this instance alone.
    last_obs: Option<Value>,
}

/// One open session.
pub struct Session {
    spec: Arc<EnvSpec>,
    instances: Vec<Instance>,
    autoreset: pb::AutoresetMode,
    bounds: ActionBounds,
}

impl Drop for Session {
    fn drop(&mut self) {
        self.close();
    }
}

impl Session {
    /// Opens a session: makes the instances, answers with the handshake.
    pub fn open(
        registry: &Registry,
        config: &ServerConfig,
        req: &pb::OpenRequest,
        session_id: &str,
    ) -> Result<(Session, pb::OpenResponse)> {
        let mut hs =
            handshake(registry, config, &pb::HandshakeRequest { protocol_version: 0, env_id: req.env_id.clone() })?;
        let n = if req.num_envs == 0 { config.num_envs } else { req.num_envs };
        if n > config.max_num_envs {
            return Err(Error::ResourceExhausted(format!(
                "asked for {n} env instances; this server allows at most {} per session",
                config.max_num_envs
            )));
        }
        let autoreset = pb::AutoresetMode::try_from(req.autoreset_mode).map_err(|_| {
            Error::InvalidArgument(format!("autoreset_mode {} is not a valid AutoresetMode", req.autoreset_mode))
        })?;
        let render_mode = (!req.render_mode.is_empty()).then_some(req.render_mode.as_str());
        let id = registry.get(&req.env_id)?.spec().id;
        let instances = (0..n)
            .map(|_| {
                registry.make(&id, render_mode).map(|env| Instance {
                    env,
                    started: false,
                    ended: false,
                    last_obs: None,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let spec = Arc::new(instances[0].env.spec().clone());
        hs.num_envs = n;
        let session = Session { spec, instances, autoreset, bounds: config.action_bounds };
        Ok((session, pb::OpenResponse { session_id: session_id.to_string(), handshake: Some(hs) }))
    }

    /// The env spec of the session's instances.
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Number of instances.
    pub fn num_envs(&self) -> usize {
        self.instances.len()
    }

    /// Handles one request. On `Err`, the session and every env are as they were before the
    /// call (unless the env itself failed mid-call, which is reported as INTERNAL).
    pub fn handle(&mut self, req: Req) -> Result<Resp> {
        match req {
            Req::Open(_) => Err(Error::FailedPrecondition("the session is already open".into())),
            Req::Reset(r) => self.reset(r).map(Resp::Reset),
            Req::Step(r) => self.step(r).map(Resp::Step),
            Req::ResetBatch(r) => self.reset_batch(r).map(Resp::ResetBatch),
            Req::StepBatch(r) => self.step_batch(r).map(Resp::StepBatch),
            Req::Rollout(r) => self.rollout(r).map(Resp::Rollout),
            Req::Render(r) => {
                let frame = self.instance(r.index)?.env.render()?;
                Ok(Resp::Render(pb::RenderResponse { frame: Some(convert::tensor_to_pb(frame)) }))
            }
            Req::GetState(r) => {
                let inst = self.instance(r.index)?;
                Ok(Resp::GetState(pb::GetStateResponse { state: inst.env.get_state()? }))
            }
            Req::SetState(r) => {
                let inst = self.instance(r.index)?;
                inst.env.set_state(&r.state)?;
                inst.started = true;
                inst.ended = false;
                inst.last_obs = None;
                Ok(Resp::SetState(pb::SetStateResponse {}))
            }
            Req::Close(_) => {
                self.close();
                Ok(Resp::Close(pb::CloseResponse {}))
            }
            Req::Attr(r) => self.attr(r).map(Resp::Attr),
        }
    }

    /// `VectorEnv.call`/`get_attr`/`set_attr` on one instance. Private names are refused: the
    /// client is remote, and `_`-names (`__class__`, `__reduce__`) reach the env's internals.
    fn attr(&mut self, r: pb::EnvAttrRequest) -> Result<pb::EnvAttrResponse> {
        if r.name.is_empty() || r.name.starts_with('_') {
            return Err(Error::InvalidArgument(format!(
                "attribute name {:?}: expected a public name (not empty, not starting with \"_\")",
                r.name
            )));
        }
        let args = match r.args {
            Some(t) => t.items.into_iter().map(convert::value_from_pb).collect::<Result<Vec<_>>>()?,
            None => Vec::new(),
        };
        let kwargs = convert::opt_dict_from_pb(r.kwargs)?;
        let value = r.value.map(convert::value_from_pb).transpose()?;
        let request = match pb::AttrOp::try_from(r.op) {
            Ok(pb::AttrOp::Call) => Attr::Call { name: &r.name, args: &args, kwargs: &kwargs },
            Ok(pb::AttrOp::Get) => Attr::Get { name: &r.name },
            Ok(pb::AttrOp::Set) => Attr::Set {
                name: &r.name,
                value: value.as_ref().ok_or_else(|| Error::InvalidArgument("set_attr needs a value".into()))?,
            },
            _ => return Err(Error::InvalidArgument(format!("attr op {} is not CALL, GET or SET", r.op))),
        };
        let out = self.instance(r.index)?.env.attr(request)?;
        Ok(pb::EnvAttrResponse { value: Some(convert::value_to_pb(out)) })
    }

    /// Closes every instance (idempotent; also done on drop).
    pub fn close(&mut self) {
        for i in &mut self.instances {
            i.env.close();
        }
    }

    fn instance(&mut self, index: u32) -> Result<&mut Instance> {
        let n = self.instances.len();
        self.instances.get_mut(index as usize).ok_or_else(|| {
            Error::InvalidArgument(format!("instance index {index} is out of range; this session has {n} instance(s)"))
        })
    }

    fn reset(&mut self, r: pb::ResetRequest) -> Result<pb::ResetResponse> {
        let options = convert::opt_dict_from_pb(r.options)?;
        let seed = Seed::from_fields(r.seed, &r.wide_seed, "the reset request")?;
        let inst = self.instance(r.index)?;
        let (obs, info) = reset_seeded(inst.env.as_mut(), seed.as_ref(), &options)?;
        inst.started = true;
        inst.ended = false;
        keep_obs(&mut inst.last_obs, &obs);
        Ok(pb::ResetResponse { observation: Some(value_to_pb(obs)), info: Some(dict_to_pb(info)) })
    }

    fn step(&mut self, r: pb::StepRequest) -> Result<pb::StepResponse> {
        let (space, bounds) = (self.spec.clone(), self.bounds);
        let inst = self.instance(r.index)?;
        if !inst.started {
            return Err(Error::ResetNeeded(format!("instance {} has not been reset; call reset before step", r.index)));
        }
        if inst.ended {
            return Err(Error::ResetNeeded(format!(
                "the episode of instance {} has ended (terminated or truncated); call reset before stepping again",
                r.index
            )));
        }
        let action = convert::required_value(r.action, "step action")?;
        let (action, clipped) = check_action(&space.action_space, action, bounds)?;
        let mut s = inst.env.step(&action)?;
        inst.ended = s.terminated || s.truncated;
        keep_obs(&mut inst.last_obs, &s.observation);
        if clipped {
            s.info.insert("gymwire.clipped", Value::bool(true));
        }
        Ok(pb::StepResponse {
            observation: Some(value_to_pb(s.observation)),
            reward: s.reward,
            terminated: s.terminated,
            truncated: s.truncated,
            info: Some(dict_to_pb(s.info)),
        })
    }

    fn batched_obs(&self) -> Result<pb::Value> {
        let obs: Vec<&Value> =
            self.instances.iter().map(|i| i.last_obs.as_ref().expect("every instance has an observation")).collect();
        Ok(value_to_pb(self.spec.observation_space.concatenate(&obs)?))
    }

    fn reset_batch(&mut self, r: pb::ResetBatchRequest) -> Result<pb::ResetBatchResponse> {
        let n = self.instances.len();
        let options = convert::opt_dict_from_pb(r.options)?;
        if !r.seeds.is_empty() && r.seeds.len() != n {
            return Err(Error::InvalidArgument(format!(
                "{} seeds given for {n} instances; give one per instance or none",
                r.seeds.len()
            )));
        }
        if !r.unseeded.is_empty() && r.unseeded.len() != r.seeds.len() {
            return Err(Error::InvalidArgument(format!(
                "unseeded has {} entries for {} seeds; it marks entries of seeds, one per instance",
                r.unseeded.len(),
                r.seeds.len()
            )));
        }
        if !r.reset_mask.is_empty() && r.reset_mask.len() != n {
            return Err(Error::InvalidArgument(format!(
                "reset_mask has {} entries for {n} instances",
                r.reset_mask.len()
            )));
        }
        if !r.wide_seeds.is_empty() && r.wide_seeds.len() != r.seeds.len() {
            return Err(Error::InvalidArgument(format!(
                "wide_seeds has {} entries for {} seeds; it holds the seeds of 2**64 or more among them",
                r.wide_seeds.len(),
                r.seeds.len()
            )));
        }
        let base = Seed::from_fields(r.seed, &r.wide_seed, "the reset_batch request")?;
        let mask = |i: usize| r.reset_mask.is_empty() || r.reset_mask[i];
        if let Some(i) = (0..n).find(|&i| !mask(i) && self.instances[i].last_obs.is_none()) {
            return Err(Error::FailedPrecondition(format!(
                "instance {i} has no observation yet (never reset); include it in reset_mask"
            )));
        }
        let seed_of = |i: usize| {
            if r.seeds.is_empty() {
                // Gymnasium's rule, exactly: a seed near 2**64 goes past it, not round.
                base.as_ref().map(|s| s.plus(i as u64))
            } else if r.unseeded.get(i).copied().unwrap_or(false) {
                None
            } else {
                match r.wide_seeds.get(i) {
                    Some(w) if !w.is_empty() => Some(Seed::from_le_bytes(w)),
                    _ => Some(Seed::U64(r.seeds[i])),
                }
            }
        };
        // Every reset starts before any is waited for (see `in_parallel`); a seed past 2**64
        // resets at once (a rare call, left out of the split-phase protocol).
        let outcomes = in_parallel(
            &mut self.instances,
            |i, inst| {
                if !mask(i) {
                    return None;
                }
                Some(match seed_of(i) {
                    Some(Seed::Wide(w)) => inst.env.reset_wide_seed(&w, &options).map(Some),
                    Some(Seed::U64(s)) => inst.env.reset_async(Some(s), &options),
                    None => inst.env.reset_async(None, &options),
                })
            },
            |_, inst| inst.env.reset_wait(),
        );
        let mut infos = Vec::with_capacity(n);
        let mut first_error = None;
        for (inst, outcome) in self.instances.iter_mut().zip(outcomes) {
            match outcome {
                Outcome::Skipped | Outcome::UnderWay => infos.push(pb::Dict::default()),
                Outcome::Done((obs, info)) => {
                    inst.started = true;
                    inst.ended = false;
                    inst.last_obs = Some(obs);
                    infos.push(dict_to_pb(info));
                }
                Outcome::Failed(e) => {
                    first_error.get_or_insert(e);
                }
            }
        }
        if let Some(e) = first_error {
            return Err(e);
        }
        Ok(pb::ResetBatchResponse { observations: Some(self.batched_obs()?), infos })
    }

    fn step_batch(&mut self, r: pb::StepBatchRequest) -> Result<pb::StepBatchResponse> {
        let n = self.instances.len();
        let space = self.spec.clone();
        let actions = convert::required_value(r.actions, "step_batch actions")?;
        let actions = space.action_space.iterate(&actions, n)?;
        if actions.len() != n {
            return Err(Error::InvalidArgument(format!(
                "step_batch has {} actions for {n} instances; give one per instance",
                actions.len()
            )));
        }
        // Everything is checked before any instance moves.
        for (i, inst) in self.instances.iter().enumerate() {
            if !inst.started {
                return Err(Error::ResetNeeded(format!("instance {i} has not been reset; call reset_batch first")));
            }
            if inst.ended && self.autoreset == pb::AutoresetMode::Disabled {
                return Err(Error::ResetNeeded(format!(
                    "instance {i} has ended and autoreset is disabled; reset it with reset_batch(reset_mask)"
                )));
            }
        }
        let mut checked = Vec::with_capacity(n);
        for (i, a) in actions.into_iter().enumerate() {
            let (a, clipped) = check_action(&space.action_space, a, self.bounds).map_err(|e| {
                Error::InvalidAction(format!("instance {i}: {}", e.message().trim_start_matches("invalid action: ")))
            })?;
            checked.push((a, clipped));
        }
        let mut out = pb::StepBatchResponse {
            observations: None,
            rewards: Vec::with_capacity(n),
            terminated: Vec::with_capacity(n),
            truncated: Vec::with_capacity(n),
            infos: Vec::with_capacity(n),
        };
        let same_step = self.autoreset == pb::AutoresetMode::SameStep;
        let next_step = matches!(self.autoreset, pb::AutoresetMode::NextStep | pb::AutoresetMode::Unspecified);
        let empty = Dict::new();
        // Every instance's step starts before any is waited for (see `in_parallel`). An instance
        // that ended under NEXT_STEP resets instead (its `Step` is the reset's, reward 0).
        let was_ended: Vec<bool> = self.instances.iter().map(|i| i.ended).collect();
        let resets_now = |i: usize| next_step && was_ended[i];
        let mut outcomes = in_parallel(
            &mut self.instances,
            |i, inst| {
                Some(if resets_now(i) {
                    inst.env.reset_async(None, &empty).map(|r| r.map(reset_as_step))
                } else {
                    inst.env.step_async(&checked[i].0)
                })
            },
            |i, inst| if resets_now(i) { inst.env.reset_wait().map(reset_as_step) } else { inst.env.step_wait() },
        );
        // SAME_STEP: the instances whose episode just ended reset now, again all at once.
        let mut finals: Vec<Option<(Value, Dict)>> = (0..n).map(|_| None).collect();
        if same_step {
            let ends: Vec<bool> =
                outcomes.iter().map(|o| matches!(o, Outcome::Done(s) if s.terminated || s.truncated)).collect();
            let resets = in_parallel(
                &mut self.instances,
                |i, inst| if ends[i] { Some(inst.env.reset_async(None, &empty)) } else { None },
                |_, inst| inst.env.reset_wait(),
            );
            for (i, reset) in resets.into_iter().enumerate() {
                match reset {
                    Outcome::Skipped | Outcome::UnderWay => {}
                    Outcome::Done((obs, info)) => {
                        if let Outcome::Done(s) = &mut outcomes[i] {
                            let final_obs = std::mem::replace(&mut s.observation, obs);
                            let final_info = std::mem::replace(&mut s.info, info);
                            finals[i] = Some((final_obs, final_info));
                        }
                    }
                    Outcome::Failed(e) => outcomes[i] = Outcome::Failed(e),
                }
            }
        }
        let mut first_error = None;
        for (i, (inst, outcome)) in self.instances.iter_mut().zip(outcomes).enumerate() {
            let mut s = match outcome {
                Outcome::Done(s) => s,
                Outcome::Failed(e) => {
                    first_error.get_or_insert(e);
                    continue;
                }
                // Not started: an earlier instance failed to start.
                Outcome::Skipped | Outcome::UnderWay => continue,
            };
            if let Some((final_obs, final_info)) = finals[i].take() {
                s.info.insert("final_obs", final_obs);
                s.info.insert("final_info", Value::Dict(final_info));
            }
            if checked[i].1 {
                s.info.insert("gymwire.clipped", Value::bool(true));
            }
            // Under SAME_STEP the instance is already reset; otherwise it stays ended until the
            // next step (NEXT_STEP) or an explicit reset (DISABLED).
            inst.ended = (s.terminated || s.truncated) && !same_step;
            inst.last_obs = Some(s.observation);
            out.rewards.push(s.reward);
            out.terminated.push(s.terminated);
            out.truncated.push(s.truncated);
            out.infos.push(dict_to_pb(s.info));
        }
        if let Some(e) = first_error {
            return Err(e);
        }
        out.observations = Some(self.batched_obs()?);
        Ok(out)
    }

    fn rollout(&mut self, r: pb::RolloutRequest) -> Result<pb::RolloutResponse> {
        if r.rollouts.is_empty() {
            return Err(Error::InvalidArgument(
                "rollout request has no rollouts; send at least one RolloutSpec".into(),
            ));
        }
        let (dx, du) = (self.spec.observation_space.flatdim(), self.spec.action_space.flatdim());
        let horizon = r.horizon as usize;
        let default = r.controller.map(|c| convert::controller_from_pb(c, dx)).transpose()?.map(Arc::new);
        // Decode and check every rollout before running any.
        let mut jobs: Vec<Job> = Vec::with_capacity(r.rollouts.len());
        for (j, s) in r.rollouts.into_iter().enumerate() {
            let ctx = |e: Error| Error::InvalidArgument(format!("rollout {j}: {}", e.message()));
            let (spec, own) = convert::rollout_spec_from_pb(s, horizon, du).map_err(ctx)?;
            let ctrl = match own {
                Some(c) => Arc::new(convert::controller_from_pb(c, dx).map_err(ctx)?),
                None => default.clone().ok_or_else(|| {
                    Error::InvalidArgument(format!(
                        "rollout {j} has no controller and the request has no default controller"
                    ))
                })?,
            };
            rollout::check_compatible(&self.spec.observation_space, &self.spec.action_space, &ctrl, horizon).map_err(
                |e| match e {
                    Error::Unsupported(m) => Error::Unsupported(m),
                    other => ctx(other),
                },
            )?;
            jobs.push((ctrl, spec));
        }
        let n = self.instances.len();
        let mut per_instance: Vec<Vec<(usize, &Job)>> = vec![Vec::new(); n];
        for (j, job) in jobs.iter().enumerate() {
            per_instance[j % n].push((j, job));
        }
        let run =
            |inst: &mut Instance, index: usize, list: &[(usize, &Job)]| -> Result<Vec<(usize, rollout::Trajectory)>> {
                let mut out = Vec::with_capacity(list.len());
                for (j, (ctrl, spec)) in list {
                    let mut t = rollout::rollout(inst.env.as_mut(), ctrl, spec, horizon)?;
                    t.index = index;
                    inst.started = true;
                    inst.ended = t.terminated || t.truncated;
                    inst.last_obs = None;
                    out.push((*j, t));
                }
                Ok(out)
            };
        let busy = per_instance.iter().filter(|l| !l.is_empty()).count();
        let parallel = self.instances.iter().all(|i| i.env.runs_in_parallel());
        let mut results: Vec<(usize, rollout::Trajectory)> = if busy <= 1 {
            let (i, list) = per_instance.iter().enumerate().find(|(_, l)| !l.is_empty()).expect("one rollout at least");
            run(&mut self.instances[i], i, list)?
        } else if !parallel {
            // One instance after the other, each its own rollouts in order: the same results
            // as in parallel (each instance's rollouts are its own).
            let mut all = Vec::new();
            for (i, (inst, list)) in self.instances.iter_mut().zip(&per_instance).enumerate() {
                if !list.is_empty() {
                    all.extend(run(inst, i, list)?);
                }
            }
            all
        } else {
            // Instances run in parallel; each runs its own rollouts in order.
            std::thread::scope(|scope| {
                let handles: Vec<_> = self
                    .instances
                    .iter_mut()
                    .zip(&per_instance)
                    .enumerate()
                    .filter(|(_, (_, l))| !l.is_empty())
                    .map(|(i, (inst, list))| scope.spawn(move || run(inst, i, list)))
                    .collect();
                let mut all = Vec::new();
                for h in handles {
                    all.extend(h.join().map_err(|_| Error::Env("a rollout thread panicked".into()))??);
                }
                Ok::<_, Error>(all)
            })?
        };
        results.sort_by_key(|(j, _)| *j);
        Ok(pb::RolloutResponse {
            trajectories: results.into_iter().map(|(_, t)| convert::trajectory_to_pb(t)).collect(),
        })
    }
}

/// What became of one instance's call in [`in_parallel`].
enum Outcome<T> {
    /// Not asked for (masked out), or not started because an earlier instance failed to start.
    Skipped,
    /// Started and not yet waited for (only inside [`in_parallel`]).
    UnderWay,
    Done(T),
    Failed(Error),
}

/// Runs one call on every instance: `start` on each in order (an instance in a worker process
/// sends its request and returns `Ok(None)`; one in this process does the call there and then,
/// `Ok(Some)`), then `wait` on those under way, so that instances in separate processes run at
/// the same time, with the results one-after-the-other calls give (each instance's own). `start`
/// returns `None` to skip an instance. After a failed start no later instance starts, as one
/// after the other would stop there; calls already under way are still waited for, so that no
/// reply is left behind on a connection.
fn in_parallel<T>(
    instances: &mut [Instance],
    mut start: impl FnMut(usize, &mut Instance) -> Option<Result<Option<T>>>,
    mut wait: impl FnMut(usize, &mut Instance) -> Result<T>,
) -> Vec<Outcome<T>> {
    let mut out: Vec<Outcome<T>> = Vec::with_capacity(instances.len());
    let mut failed = false;
    for (i, inst) in instances.iter_mut().enumerate() {
        let o = if failed {
            Outcome::Skipped
        } else {
            match start(i, inst) {
                None => Outcome::Skipped,
                Some(Ok(Some(t))) => Outcome::Done(t),
                Some(Ok(None)) => Outcome::UnderWay,
                Some(Err(e)) => {
                    failed = true;
                    Outcome::Failed(of_instance(i, e))
                }
            }
        };
        out.push(o);
    }
    for (i, (inst, o)) in instances.iter_mut().zip(out.iter_mut()).enumerate() {
        if matches!(o, Outcome::UnderWay) {
            *o = match wait(i, inst) {
                Ok(t) => Outcome::Done(t),
                Err(e) => Outcome::Failed(of_instance(i, e)),
            };
        }
    }
    out
}

/// `env.reset` with any seed.
fn reset_seeded(env: &mut dyn Env, seed: Option<&Seed>, options: &Dict) -> Result<(Value, Dict)> {
    match seed {
        Some(Seed::Wide(w)) => env.reset_wide_seed(w, options),
        Some(Seed::U64(s)) => env.reset(Some(*s), options),
        None => env.reset(None, options),
    }
}

/// `e` with the instance it came from (its code kept): of a batch, which one failed.
fn of_instance(i: usize, e: Error) -> Error {
    Error::Remote { code: e.code(), message: format!("instance {i}: {}", e.message()) }
}

/// A reset as the step of an instance that NEXT_STEP autoreset resets: reward 0, not ended.
fn reset_as_step((observation, info): (Value, Dict)) -> Step {
    Step { observation, reward: 0.0, terminated: false, truncated: false, info }
}
