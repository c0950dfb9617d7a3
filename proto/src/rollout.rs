//! The server-side rollout loop: run a linear-Gaussian controller against an env next to the
//! physics and return the whole trajectory.

use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};

use crate::controller::LinearGaussianController;
use crate::env::Env;
use crate::error::{Error, Result};
use crate::space::Space;
use crate::tensor::Tensor;
use crate::value::{Dict, Value};

/// Where a rollout's standard-normal noise `eps` comes from.
#[derive(Clone, Debug, PartialEq)]
pub enum Noise {
    /// `eps = 0`: the controller's mean.
    Zero,
    /// Explicit `eps`, `[T, dU]` row-major.
    Values(Vec<f64>),
    /// Drawn from ChaCha8 seeded with this value, `T·dU` standard normals in row-major order.
    Seed(u64),
}

impl Noise {
    /// The `[T, dU]` noise this source stands for.
    pub fn materialize(&self, horizon: usize, du: usize) -> Result<Vec<f64>> {
        match self {
            Noise::Zero => Ok(vec![0.0; horizon * du]),
            Noise::Values(v) if v.len() == horizon * du => match v.iter().position(|x| !x.is_finite()) {
                Some(i) => Err(Error::InvalidArgument(format!("noise entry {i} is {}; expected finite", v[i]))),
                None => Ok(v.clone()),
            },
            Noise::Values(v) => Err(Error::InvalidArgument(format!(
                "noise has {} entries, expected T·dU = {horizon}·{du} = {}",
                v.len(),
                horizon * du
            ))),
            Noise::Seed(s) => {
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(*s);
                Ok((0..horizon * du).map(|_| StandardNormal.sample(&mut rng)).collect())
            }
        }
    }
}

/// One rollout to run.
#[derive(Clone, Debug, PartialEq)]
pub struct RolloutSpec {
    /// Seed for the reset; `None` continues the env's RNG.
    pub reset_seed: Option<u64>,
    /// Reset options (e.g. the initial condition).
    pub reset_options: Dict,
    /// The noise.
    pub noise: Noise,
}

/// A sampled trajectory.
///
/// # Shapes
/// `states` `[length + 1, dX]`; `commanded_actions`, `applied_actions`, `noise`
/// `[length, dU]`; `rewards` `[length]`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Trajectory {
    /// Steps run.
    pub length: usize,
    /// dX
    pub dx: usize,
    /// dU
    pub du: usize,
    /// Flattened observations x_0 … x_length.
    pub states: Vec<f64>,
    /// `K_t x_t + k_t + L_t eps_t`.
    pub commanded_actions: Vec<f64>,
    /// What the env received: clipped to the Box and cast to its dtype.
    pub applied_actions: Vec<f64>,
    /// One per step.
    pub rewards: Vec<f64>,
    /// Ended in a terminal state.
    pub terminated: bool,
    /// Ended by truncation.
    pub truncated: bool,
    /// The `eps` used.
    pub noise: Vec<f64>,
    /// Info of the reset.
    pub reset_info: Dict,
    /// Info of the last step.
    pub final_info: Dict,
    /// Instance that ran it.
    pub index: usize,
}

/// Checks that `ctrl` can drive `env` for `horizon` steps; returns (dX, dU).
pub fn check_compatible(obs: &Space, act: &Space, ctrl: &LinearGaussianController, horizon: usize) -> Result<()> {
    let b = act
        .as_box()
        .ok_or_else(|| Error::Unsupported(format!("rollouts need a Box action space; this env's is {act}")))?;
    let (dx, du) = (obs.flatdim(), b.numel());
    if ctrl.dx() != dx || ctrl.du() != du {
        return Err(Error::InvalidArgument(format!(
            "controller is for dX = {}, dU = {}; this env has dX = {dx} (flattened {obs}) and dU = {du} ({act})",
            ctrl.dx(),
            ctrl.du()
        )));
    }
    if horizon == 0 || horizon > ctrl.horizon() {
        return Err(Error::InvalidArgument(format!(
            "rollout horizon {horizon} must be in 1..={} (the controller's T)",
            ctrl.horizon()
        )));
    }
    Ok(())
}

/// Runs one rollout: reset, then `u_t = K_t x_t + k_t + L_t eps_t`, clipped to the action Box,
/// for up to `horizon` steps (fewer if the episode ends). An env with its own rollout
/// ([`Env::rollout_native`], a robot's trial) runs it instead.
pub fn rollout(
    env: &mut dyn Env,
    ctrl: &LinearGaussianController,
    spec: &RolloutSpec,
    horizon: usize,
) -> Result<Trajectory> {
    let (obs_space, act_space) = (env.spec().observation_space.clone(), env.spec().action_space.clone());
    check_compatible(&obs_space, &act_space, ctrl, horizon)?;
    if let Some(native) = env.rollout_native(ctrl, spec, horizon) {
        return native;
    }
    let bx = act_space.as_box().expect("checked");
    let (dx, du) = (ctrl.dx(), ctrl.du());
    let eps = spec.noise.materialize(horizon, du)?;

    let mut traj = Trajectory {
        dx,
        du,
        states: vec![0.0; (horizon + 1) * dx],
        commanded_actions: vec![0.0; horizon * du],
        applied_actions: vec![0.0; horizon * du],
        rewards: Vec::with_capacity(horizon),
        ..Default::default()
    };
    let (obs, info) = env.reset(spec.reset_seed, &spec.reset_options)?;
    obs_space.flatten_into(&obs, &mut traj.states[..dx])?;
    traj.reset_info = info;

    // One action value, overwritten in place each step: the loop allocates nothing of its own.
    let mut clipped = vec![0.0; du];
    let mut action = Value::Tensor(Tensor::from_f64(bx.dtype(), bx.shape().to_vec(), &clipped)?);
    for t in 0..horizon {
        let (x, u) = (&traj.states[t * dx..(t + 1) * dx], &mut traj.commanded_actions[t * du..(t + 1) * du]);
        ctrl.act(t, x, &eps[t * du..(t + 1) * du], u);
        for i in 0..du {
            clipped[i] = u[i].clamp(bx.low()[i], bx.high()[i]);
        }
        if let Value::Tensor(a) = &mut action {
            a.write_f64(&clipped)?;
            a.read_f64(&mut traj.applied_actions[t * du..(t + 1) * du]);
        }
        let step = env.step(&action)?;
        obs_space.flatten_into(&step.observation, &mut traj.states[(t + 1) * dx..(t + 2) * dx])?;
        traj.rewards.push(step.reward);
        traj.length = t + 1;
        traj.final_info = step.info;
        if step.terminated || step.truncated {
            traj.terminated = step.terminated;
            traj.truncated = step.truncated;
            break;
        }
    }
    let n = traj.length;
    traj.states.truncate((n + 1) * dx);
    traj.commanded_actions.truncate(n * du);
    traj.applied_actions.truncate(n * du);
    traj.noise = eps[..n * du].to_vec();
    Ok(traj)
}
