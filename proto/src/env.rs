//! The [`Env`] trait — Gymnasium's `Env` contract — and the registry that makes envs by id.

use std::sync::Arc;

use crate::controller::LinearGaussianController;
use crate::error::{Error, Result};
use crate::rollout::{RolloutSpec, Trajectory};
use crate::space::Space;
use crate::tensor::Tensor;
use crate::value::{Dict, Value};
use crate::wrappers::{OrderEnforcing, TimeLimit};

/// What an env is: its id, spaces, timing and metadata (Gymnasium's `EnvSpec` plus the env's
/// spaces and `metadata`).
#[derive(Clone, Debug, PartialEq)]
pub struct EnvSpec {
    /// Gymnasium id, e.g. `PointMass-v0`.
    pub id: String,
    /// `env.observation_space`
    pub observation_space: Space,
    /// `env.action_space`
    pub action_space: Space,
    /// Seconds per step; 0 when meaningless.
    pub dt: f64,
    /// The time limit `Registry::make` applies.
    pub max_episode_steps: Option<u32>,
    /// `metadata["render_modes"]`
    pub render_modes: Vec<String>,
    /// `metadata["render_fps"]`; 0 when unset.
    pub render_fps: f64,
    /// Everything else worth telling a client (the true cost, conditions, metric names).
    pub metadata: serde_json::Map<String, serde_json::Value>,
    /// `spec.reward_threshold`
    pub reward_threshold: Option<f64>,
    /// `spec.nondeterministic`
    pub nondeterministic: bool,
}

/// The result of [`Env::step`].
#[derive(Clone, Debug, PartialEq)]
pub struct Step {
    /// Observation after the step.
    pub observation: Value,
    /// Reward for the transition.
    pub reward: f64,
    /// A terminal state of the MDP was reached.
    pub terminated: bool,
    /// The episode was cut short (time limit) without reaching a terminal state.
    pub truncated: bool,
    /// Diagnostic information.
    pub info: Dict,
}

/// An environment with Gymnasium's semantics exactly.
///
/// - `reset(seed, options)` starts an episode. `Some(seed)` reseeds the env's RNG; `None`
///   continues the current stream (an env never seeded draws its seed from entropy), so
///   `reset(Some(s)); reset(None)` is reproducible.
/// - `step(action)` advances one step; `terminated` (a terminal MDP state) and `truncated`
///   (cut short, e.g. by a time limit) are distinct.
/// - Observations are in `spec().observation_space` with its dtype exactly.
///
/// Implementations may assume actions are in the action space: the boundary (the server, or
/// [`crate::validate`]) checks them once, and [`Registry::make`] enforces reset-before-step.
pub trait Env: Send {
    /// The env's spec.
    fn spec(&self) -> &EnvSpec;

    /// Starts an episode; returns the first observation and the reset info.
    fn reset(&mut self, seed: Option<u64>, options: &Dict) -> Result<(Value, Dict)>;

    /// Applies `action`.
    fn step(&mut self, action: &Value) -> Result<Step>;

    /// [`Env::reset`] with a seed of 2**64 or more, as its unsigned little-endian bytes (see
    /// [`crate::seed`]): Python envs take any non-negative int. The default, for envs whose RNGs
    /// take 64-bit seeds: [`Error::Unsupported`].
    fn reset_wide_seed(&mut self, seed: &[u8], _options: &Dict) -> Result<(Value, Dict)> {
        Err(Error::Unsupported(format!(
            "{} takes seeds below 2**64; got one of {} bits",
            self.spec().id,
            seed.len() * 8
        )))
    }

    /// Starts a step without waiting for its result where the env runs elsewhere, so that a
    /// session can start every instance's step before it waits for any (Gymnasium's
    /// `step_async`/`step_wait`): instances in worker processes then step at the same time.
    /// `Ok(Some(step))`: the env stepped at once (the default, for envs in this process);
    /// `Ok(None)`: the step is under way and [`Env::step_wait`] returns it. Nothing else may be
    /// called in between.
    fn step_async(&mut self, action: &Value) -> Result<Option<Step>> {
        self.step(action).map(Some)
    }

    /// The step that [`Env::step_async`] left under way.
    fn step_wait(&mut self) -> Result<Step> {
        Err(Error::FailedPrecondition(format!("{}: step_wait without a step under way", self.spec().id)))
    }

    /// [`Env::reset`] as [`Env::step_async`] is to [`Env::step`].
    fn reset_async(&mut self, seed: Option<u64>, options: &Dict) -> Result<Option<(Value, Dict)>> {
        self.reset(seed, options).map(Some)
    }

    /// The reset that [`Env::reset_async`] left under way.
    fn reset_wait(&mut self) -> Result<(Value, Dict)> {
        Err(Error::FailedPrecondition(format!("{}: reset_wait without a reset under way", self.spec().id)))
    }

    /// Renders an RGB frame, uint8 `[height, width, 3]`, when made with `render_mode
    /// "rgb_array"`.
    fn render(&mut self) -> Result<Tensor> {
        Err(Error::Unsupported(format!("{} does not render", self.spec().id)))
    }

    /// A snapshot of the complete state (physics, RNG, counters) as opaque bytes.
    fn get_state(&self) -> Result<Vec<u8>> {
        Err(Error::Unsupported(format!("{} does not support get_state", self.spec().id)))
    }

    /// Restores a snapshot from [`Env::get_state`]; a malformed snapshot is an error that leaves
    /// the state as it was.
    fn set_state(&mut self, _state: &[u8]) -> Result<()> {
        Err(Error::Unsupported(format!("{} does not support set_state", self.spec().id)))
    }

    /// Whether `get_state`/`set_state` are supported.
    fn supports_state(&self) -> bool {
        false
    }

    /// Runs a whole rollout itself, for envs that do it better than being stepped by the server:
    /// a robot runs the controller inside its control loop (GPS's trials on the PR2) and returns
    /// the sample. The controller and horizon are already checked against the spaces
    /// ([`crate::rollout::check_compatible`]). The trajectory must follow [`Trajectory`]'s shapes
    /// and contract exactly (a shorter one when the episode ended early, `final_info` saying
    /// why). `None`, the default: the server steps the env ([`crate::rollout::rollout`]).
    fn rollout_native(
        &mut self,
        _ctrl: &LinearGaussianController,
        _spec: &RolloutSpec,
        _horizon: usize,
    ) -> Option<Result<Trajectory>> {
        None
    }

    /// Whether instances gain from running on parallel threads (a session spreads a request's
    /// rollouts over its instances' threads when they do). `false` for envs that serialize on a
    /// lock of their own: a Python env holds the GIL, and two of its instances on two threads
    /// measured slower than one after the other (PegInsertion, 8 rollouts: 150 vs 109 ms).
    fn runs_in_parallel(&self) -> bool {
        true
    }

    /// `VectorEnv.call`/`get_attr`/`set_attr` on this instance: a method called or an
    /// attribute read or written by name (Python envs have them; the default, for Rust envs,
    /// is [`Error::Unsupported`]). Names starting with `_` never get here (the session refuses
    /// them).
    fn attr(&mut self, request: Attr<'_>) -> Result<Value> {
        Err(Error::Unsupported(format!(
            "{} has no attribute {:?} to call, get or set: attribute access reaches Python envs only",
            self.spec().id,
            request.name()
        )))
    }

    /// Releases resources. Idempotent.
    fn close(&mut self) {}
}

/// What [`Env::attr`] does.
#[derive(Clone, Copy, Debug)]
pub enum Attr<'a> {
    /// `getattr(env, name)(*args, **kwargs)` if callable, else the attribute itself.
    Call {
        /// The method or attribute.
        name: &'a str,
        /// Positional arguments.
        args: &'a [Value],
        /// Keyword arguments.
        kwargs: &'a Dict,
    },
    /// `getattr(env, name)`.
    Get {
        /// The attribute.
        name: &'a str,
    },
    /// `setattr(env, name, value)`.
    Set {
        /// The attribute.
        name: &'a str,
        /// Its new value.
        value: &'a Value,
    },
}

impl Attr<'_> {
    /// The method or attribute named.
    pub fn name(&self) -> &str {
        match self {
            Attr::Call { name, .. } | Attr::Get { name } | Attr::Set { name, .. } => name,
        }
    }
}

impl<E: Env + ?Sized> Env for Box<E> {
    fn spec(&self) -> &EnvSpec {
        (**self).spec()
    }
    fn reset(&mut self, seed: Option<u64>, options: &Dict) -> Result<(Value, Dict)> {
        (**self).reset(seed, options)
    }
    fn step(&mut self, action: &Value) -> Result<Step> {
        (**self).step(action)
    }
    fn reset_wide_seed(&mut self, seed: &[u8], options: &Dict) -> Result<(Value, Dict)> {
        (**self).reset_wide_seed(seed, options)
    }
    fn step_async(&mut self, action: &Value) -> Result<Option<Step>> {
        (**self).step_async(action)
    }
    fn step_wait(&mut self) -> Result<Step> {
        (**self).step_wait()
    }
    fn reset_async(&mut self, seed: Option<u64>, options: &Dict) -> Result<Option<(Value, Dict)>> {
        (**self).reset_async(seed, options)
    }
    fn reset_wait(&mut self) -> Result<(Value, Dict)> {
        (**self).reset_wait()
    }
    fn render(&mut self) -> Result<Tensor> {
        (**self).render()
    }
    fn get_state(&self) -> Result<Vec<u8>> {
        (**self).get_state()
    }
    fn set_state(&mut self, state: &[u8]) -> Result<()> {
        (**self).set_state(state)
    }
    fn supports_state(&self) -> bool {
        (**self).supports_state()
    }
    fn attr(&mut self, request: Attr<'_>) -> Result<Value> {
        (**self).attr(request)
    }
    fn runs_in_parallel(&self) -> bool {
        (**self).runs_in_parallel()
    }
    fn rollout_native(
        &mut self,
        ctrl: &LinearGaussianController,
        spec: &RolloutSpec,
        horizon: usize,
    ) -> Option<Result<Trajectory>> {
        (**self).rollout_native(ctrl, spec, horizon)
    }
    fn close(&mut self) {
        (**self).close()
    }
}

/// Makes instances of one env.
pub trait EnvFactory: Send + Sync {
    /// The spec every instance has.
    fn spec(&self) -> EnvSpec;
    /// A new, unwrapped instance (no time limit, no order enforcement: the registry adds them).
    fn make(&self, render_mode: Option<&str>) -> Result<Box<dyn Env>>;
    /// Whether instances support `get_state`/`set_state` (the handshake's `state` capability).
    /// The default makes one instance to ask it; a factory whose instances are costly to make
    /// (a MuJoCo env in Python) answers from what it learned once.
    fn supports_state(&self) -> bool {
        self.make(None).map(|e| e.supports_state()).unwrap_or(false)
    }
}

impl<F> EnvFactory for (EnvSpec, F)
where
    F: Fn(Option<&str>) -> Result<Box<dyn Env>> + Send + Sync,
{
    fn spec(&self) -> EnvSpec {
        self.0.clone()
    }
    fn make(&self, render_mode: Option<&str>) -> Result<Box<dyn Env>> {
        (self.1)(render_mode)
    }
}

/// Env ids and their factories, in registration order (the first is the default).
#[derive(Clone, Default)]
pub struct Registry {
    entries: Vec<(String, Arc<dyn EnvFactory>)>,
}

impl Registry {
    /// An empty registry.
    pub fn new() -> Registry {
        Registry::default()
    }

    /// Registers `factory` under its spec's id, replacing an earlier one of the same id.
    pub fn register(&mut self, factory: Arc<dyn EnvFactory>) {
        let id = factory.spec().id;
        self.entries.retain(|(k, _)| *k != id);
        self.entries.push((id, factory));
    }

    /// The ids, in order.
    pub fn ids(&self) -> Vec<String> {
        self.entries.iter().map(|(k, _)| k.clone()).collect()
    }

    /// The factory for `id`; an empty id means the first registered.
    pub fn get(&self, id: &str) -> Result<&Arc<dyn EnvFactory>> {
        let found = if id.is_empty() { self.entries.first() } else { self.entries.iter().find(|(k, _)| k == id) };
        found.map(|(_, f)| f).ok_or_else(|| Error::UnknownEnv { id: id.to_string(), available: self.ids() })
    }

    /// A registry holding only `id` (for `gymwire serve ID`).
    pub fn only(&self, id: &str) -> Result<Registry> {
        let f = self.get(id)?.clone();
        Ok(Registry { entries: vec![(f.spec().id, f)] })
    }

    /// `gymnasium.make(id, render_mode=...)`: a new instance wrapped in `OrderEnforcing` and,
    /// when the spec has one, `TimeLimit`.
    pub fn make(&self, id: &str, render_mode: Option<&str>) -> Result<Box<dyn Env>> {
        let factory = self.get(id)?;
        let spec = factory.spec();
        if let Some(mode) = render_mode
            && !spec.render_modes.iter().any(|m| m == mode)
        {
            return Err(Error::InvalidArgument(format!(
                "render_mode {mode:?} is not offered by {}; available: {:?}",
                spec.id, spec.render_modes
            )));
        }
        let env: Box<dyn Env> = Box::new(OrderEnforcing::new(factory.make(render_mode)?));
        Ok(match spec.max_episode_steps {
            Some(max) => Box::new(TimeLimit::new(env, max)),
            None => env,
        })
    }
}
