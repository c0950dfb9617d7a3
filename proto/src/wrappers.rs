//! Wrappers applied by [`crate::Registry::make`], as `gymnasium.make` applies its own: time
//! limits are wrappers, not part of envs.

use crate::controller::LinearGaussianController;
use crate::env::{Env, EnvSpec, Step};
use crate::error::{Error, Result};
use crate::rollout::{RolloutSpec, Trajectory};
use crate::tensor::Tensor;
use crate::value::{Dict, Value};

/// `gymnasium.wrappers.TimeLimit`: `truncated = true` once `max_episode_steps` steps ran.
pub struct TimeLimit<E> {
    env: E,
    max_episode_steps: u32,
    elapsed: u32,
}

impl<E: Env> TimeLimit<E> {
    /// Wraps `env`.
    pub fn new(env: E, max_episode_steps: u32) -> Self {
        TimeLimit { env, max_episode_steps, elapsed: 0 }
    }

    /// Counts a step taken, truncating at the limit.
    fn count(&mut self, mut s: Step) -> Step {
        self.elapsed += 1;
        if self.elapsed >= self.max_episode_steps {
            s.truncated = true;
        }
        s
    }
}

impl<E: Env> Env for TimeLimit<E> {
    fn spec(&self) -> &EnvSpec {
        self.env.spec()
    }
    fn reset(&mut self, seed: Option<u64>, options: &Dict) -> Result<(Value, Dict)> {
        let r = self.env.reset(seed, options)?;
        self.elapsed = 0;
        Ok(r)
    }
    fn reset_wide_seed(&mut self, seed: &[u8], options: &Dict) -> Result<(Value, Dict)> {
        let r = self.env.reset_wide_seed(seed, options)?;
        self.elapsed = 0;
        Ok(r)
    }
    fn step(&mut self, action: &Value) -> Result<Step> {
        let s = self.env.step(action)?;
        Ok(self.count(s))
    }
    fn step_async(&mut self, action: &Value) -> Result<Option<Step>> {
        Ok(self.env.step_async(action)?.map(|s| self.count(s)))
    }
    fn step_wait(&mut self) -> Result<Step> {
        let s = self.env.step_wait()?;
        Ok(self.count(s))
    }
    fn reset_async(&mut self, seed: Option<u64>, options: &Dict) -> Result<Option<(Value, Dict)>> {
        let r = self.env.reset_async(seed, options)?;
        if r.is_some() {
            self.elapsed = 0;
        }
        Ok(r)
    }
    fn reset_wait(&mut self) -> Result<(Value, Dict)> {
        let r = self.env.reset_wait()?;
        self.elapsed = 0;
        Ok(r)
    }
    fn render(&mut self) -> Result<Tensor> {
        self.env.render()
    }
    // The step counter is part of the state: restoring a snapshot restores the time left.
    fn get_state(&self) -> Result<Vec<u8>> {
        let mut s = self.env.get_state()?;
        s.extend_from_slice(&self.elapsed.to_le_bytes());
        Ok(s)
    }
    fn set_state(&mut self, state: &[u8]) -> Result<()> {
        let (inner, tail) = split_tail::<4>(state, "TimeLimit")?;
        self.env.set_state(inner)?;
        self.elapsed = u32::from_le_bytes(tail);
        Ok(())
    }
    fn supports_state(&self) -> bool {
        self.env.supports_state()
    }
    fn attr(&mut self, request: crate::env::Attr<'_>) -> Result<Value> {
        self.env.attr(request)
    }
    fn runs_in_parallel(&self) -> bool {
        self.env.runs_in_parallel()
    }
    fn rollout_native(
        &mut self,
        ctrl: &LinearGaussianController,
        spec: &RolloutSpec,
        horizon: usize,
    ) -> Option<Result<Trajectory>> {
        // The limit bounds a native rollout as it bounds stepping: the episode ends, truncated,
        // at `max_episode_steps`.
        let limit = horizon.min(self.max_episode_steps as usize);
        let r = self.env.rollout_native(ctrl, spec, limit)?;
        Some(r.map(|mut t| {
            self.elapsed = t.length as u32;
            if t.length >= self.max_episode_steps as usize && !t.terminated {
                t.truncated = true;
            }
            t
        }))
    }
    fn close(&mut self) {
        self.env.close()
    }
}

/// Sleeps before every step: stands in for a slower simulator or hardware when testing and
/// benchmarking distribution (`gymwire serve --step-delay-ms`). Rollouts step through it, so
/// an env's native rollout is not used.
pub struct StepDelay<E> {
    env: E,
    delay: std::time::Duration,
}

impl<E: Env> StepDelay<E> {
    /// Wraps `env`.
    pub fn new(env: E, delay: std::time::Duration) -> Self {
        StepDelay { env, delay }
    }
}

impl<E: Env> Env for StepDelay<E> {
    fn spec(&self) -> &EnvSpec {
        self.env.spec()
    }
    fn reset(&mut self, seed: Option<u64>, options: &Dict) -> Result<(Value, Dict)> {
        self.env.reset(seed, options)
    }
    fn reset_wide_seed(&mut self, seed: &[u8], options: &Dict) -> Result<(Value, Dict)> {
        self.env.reset_wide_seed(seed, options)
    }
    fn step(&mut self, action: &Value) -> Result<Step> {
        std::thread::sleep(self.delay);
        self.env.step(action)
    }
    fn render(&mut self) -> Result<Tensor> {
        self.env.render()
    }
    fn get_state(&self) -> Result<Vec<u8>> {
        self.env.get_state()
    }
    fn set_state(&mut self, state: &[u8]) -> Result<()> {
        self.env.set_state(state)
    }
    fn supports_state(&self) -> bool {
        self.env.supports_state()
    }
    fn attr(&mut self, request: crate::env::Attr<'_>) -> Result<Value> {
        self.env.attr(request)
    }
    fn runs_in_parallel(&self) -> bool {
        self.env.runs_in_parallel()
    }
    fn close(&mut self) {
        self.env.close()
    }
}

/// `gymnasium.wrappers.OrderEnforcing`, slightly stricter: `step` and `render` before the first
/// `reset` are [`Error::ResetNeeded`], and so is `step` after the episode ended (Gymnasium
/// leaves that undefined; a remote env, let alone a robot, must not guess).
pub struct OrderEnforcing<E> {
    env: E,
    has_reset: bool,
    ended: bool,
}

impl<E: Env> OrderEnforcing<E> {
    /// Wraps `env`.
    pub fn new(env: E) -> Self {
        OrderEnforcing { env, has_reset: false, ended: false }
    }

    fn check_step(&self) -> Result<()> {
        if !self.has_reset {
            return Err(Error::ResetNeeded("call reset before step".into()));
        }
        if self.ended {
            return Err(Error::ResetNeeded(
                "the episode has ended (terminated or truncated); call reset before stepping again".into(),
            ));
        }
        Ok(())
    }
}

impl<E: Env> Env for OrderEnforcing<E> {
    fn spec(&self) -> &EnvSpec {
        self.env.spec()
    }
    fn reset(&mut self, seed: Option<u64>, options: &Dict) -> Result<(Value, Dict)> {
        let r = self.env.reset(seed, options)?;
        self.has_reset = true;
        self.ended = false;
        Ok(r)
    }
    fn reset_wide_seed(&mut self, seed: &[u8], options: &Dict) -> Result<(Value, Dict)> {
        let r = self.env.reset_wide_seed(seed, options)?;
        self.has_reset = true;
        self.ended = false;
        Ok(r)
    }
    fn step(&mut self, action: &Value) -> Result<Step> {
        self.check_step()?;
        let s = self.env.step(action)?;
        self.ended = s.terminated || s.truncated;
        Ok(s)
    }
    fn step_async(&mut self, action: &Value) -> Result<Option<Step>> {
        self.check_step()?;
        let r = self.env.step_async(action)?;
        if let Some(s) = &r {
            self.ended = s.terminated || s.truncated;
        }
        Ok(r)
    }
    fn step_wait(&mut self) -> Result<Step> {
        let s = self.env.step_wait()?;
        self.ended = s.terminated || s.truncated;
        Ok(s)
    }
    fn reset_async(&mut self, seed: Option<u64>, options: &Dict) -> Result<Option<(Value, Dict)>> {
        let r = self.env.reset_async(seed, options)?;
        if r.is_some() {
            self.has_reset = true;
            self.ended = false;
        }
        Ok(r)
    }
    fn reset_wait(&mut self) -> Result<(Value, Dict)> {
        let r = self.env.reset_wait()?;
        self.has_reset = true;
        self.ended = false;
        Ok(r)
    }
    fn render(&mut self) -> Result<Tensor> {
        if !self.has_reset {
            return Err(Error::ResetNeeded("call reset before render".into()));
        }
        self.env.render()
    }
    fn get_state(&self) -> Result<Vec<u8>> {
        if !self.has_reset {
            return Err(Error::ResetNeeded("call reset before get_state".into()));
        }
        let mut s = self.env.get_state()?;
        s.push(self.ended as u8);
        Ok(s)
    }
    fn set_state(&mut self, state: &[u8]) -> Result<()> {
        let (inner, tail) = split_tail::<1>(state, "OrderEnforcing")?;
        if tail[0] > 1 {
            return Err(Error::InvalidArgument("state snapshot is corrupt (episode flag)".into()));
        }
        self.env.set_state(inner)?;
        self.has_reset = true;
        self.ended = tail[0] == 1;
        Ok(())
    }
    fn supports_state(&self) -> bool {
        self.env.supports_state()
    }
    fn attr(&mut self, request: crate::env::Attr<'_>) -> Result<Value> {
        self.env.attr(request)
    }
    fn runs_in_parallel(&self) -> bool {
        self.env.runs_in_parallel()
    }
    fn rollout_native(
        &mut self,
        ctrl: &LinearGaussianController,
        spec: &RolloutSpec,
        horizon: usize,
    ) -> Option<Result<Trajectory>> {
        // A rollout resets first, so it may come at any time; afterwards the episode is where
        // the rollout left it.
        let r = self.env.rollout_native(ctrl, spec, horizon)?;
        if let Ok(t) = &r {
            self.has_reset = true;
            self.ended = t.terminated || t.truncated;
        }
        Some(r)
    }
    fn close(&mut self) {
        self.env.close()
    }
}

fn split_tail<'a, const N: usize>(state: &'a [u8], who: &str) -> Result<(&'a [u8], [u8; N])> {
    if state.len() < N {
        return Err(Error::InvalidArgument(format!(
            "state snapshot of {} bytes is too short for {who}; pass back what get_state returned",
            state.len()
        )));
    }
    let (inner, tail) = state.split_at(state.len() - N);
    Ok((inner, tail.try_into().expect("length checked")))
}
