//! `PointMass-v0`: a 2D second-order point mass, the system of the paper's consistency
//! evaluation (Appendix B).
//!
//! State `x = [px, py, vx, vy]` (float64), action `u = [ax, ay]` (float64 acceleration, bounded
//! by ±[`ACTION_LIMIT`]). The integrator is the exact zero-order-hold discretization of the
//! double integrator with step [`DT`] = 0.05 s (20 Hz):
//!
//! ```text
//! p' = p + dt·v + ½·dt²·a
//! v' = v + dt·a
//! ```
//!
//! so the dynamics are exactly linear, `x' = A x + B u` ([`dynamics_matrices`]), which is what
//! the LQR and dynamics-fitting tests need. Reward is `−c(x, u)` with the quadratic cost
//! `c = ‖p‖² + 0.01·‖u‖²` (target: the origin). Episodes never terminate; the registry's
//! `TimeLimit` truncates them after 100 steps.
//!
//! Reset options: `initial_state` (float64 `[4]`) or `condition` (0–3: the corners
//! (±1, ±1) at rest, in the order (1, 1), (1, −1), (−1, 1), (−1, −1)); otherwise the start
//! position is uniform in [−1, 1]² at rest, drawn from the env's seeded RNG.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use gymwire_proto::{
    CostNetwork, CostSpec, DType, Dict, Env, EnvFactory, EnvSpec, Error, Result, Space, Step, Tensor, Value,
};

use crate::render::Canvas;

/// Seconds per step (20 Hz, as in the paper).
pub const DT: f64 = 0.05;
/// Episode length (the paper's T).
pub const HORIZON: u32 = 100;
/// Bound on each acceleration component.
pub const ACTION_LIMIT: f64 = 10.0;
/// Weight of ‖u‖² in the PointMass cost.
pub const ACTION_WEIGHT: f64 = 0.01;
/// The four initial conditions of the consistency evaluation.
pub const CONDITIONS: [[f64; 2]; 4] = [[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]];

/// The learned cost's network for the point-mass tasks (guided cost learning, App. D: 2D
/// navigation): 2 × 40 hidden units, 20 features. Published as the handshake's `cost_network`.
pub fn cost_network() -> CostNetwork {
    CostNetwork { hidden: vec![40, 40], features: 20 }
}

/// The PointMass cost as the handshake describes it: `‖p‖² + w_u ‖u‖²` ([`cost`]).
pub fn cost_spec() -> CostSpec {
    CostSpec::Quadratic { target: vec![0.0; 4], state_weights: vec![1.0, 1.0, 0.0, 0.0], action_weight: ACTION_WEIGHT }
}

/// `(A, B)` of `x' = A x + B u`, row-major `[4, 4]` and `[4, 2]`.
pub fn dynamics_matrices() -> ([f64; 16], [f64; 8]) {
    let h = 0.5 * DT * DT;
    #[rustfmt::skip]
    let a = [1.0, 0.0, DT, 0.0,
             0.0, 1.0, 0.0, DT,
             0.0, 0.0, 1.0, 0.0,
             0.0, 0.0, 0.0, 1.0];
    #[rustfmt::skip]
    let b = [h, 0.0,
             0.0, h,
             DT, 0.0,
             0.0, DT];
    (a, b)
}

/// One step of the exact double-integrator discretization.
pub fn integrate(x: &[f64; 4], u: &[f64; 2]) -> [f64; 4] {
    let h = 0.5 * DT * DT;
    [x[0] + DT * x[2] + h * u[0], x[1] + DT * x[3] + h * u[1], x[2] + DT * u[0], x[3] + DT * u[1]]
}

/// The PointMass cost `‖p‖² + 0.01·‖u‖²`.
pub fn cost(x: &[f64; 4], u: &[f64; 2]) -> f64 {
    x[0] * x[0] + x[1] * x[1] + ACTION_WEIGHT * (u[0] * u[0] + u[1] * u[1])
}

/// The state and RNG shared by the point-mass envs, with the snapshot format both use.
pub(crate) struct Body {
    pub(crate) x: [f64; 4],
    pub(crate) rng: ChaCha8Rng,
}

impl Body {
    pub(crate) fn new() -> Body {
        // Unseeded until the first reset(seed): Gymnasium draws such a seed from entropy.
        Body { x: [0.0; 4], rng: ChaCha8Rng::from_os_rng() }
    }

    pub(crate) fn reseed(&mut self, seed: Option<u64>) {
        if let Some(s) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(s);
        }
    }

    /// Snapshot: 4 × f64 state, 32-byte seed, u64 stream, u128 word position.
    pub(crate) fn state(&self) -> Vec<u8> {
        let mut s = Vec::with_capacity(STATE_BYTES);
        for v in self.x {
            s.extend_from_slice(&v.to_le_bytes());
        }
        s.extend_from_slice(&self.rng.get_seed());
        s.extend_from_slice(&self.rng.get_stream().to_le_bytes());
        s.extend_from_slice(&self.rng.get_word_pos().to_le_bytes());
        s
    }

    pub(crate) fn restore(&mut self, s: &[u8]) -> Result<()> {
        if s.len() != STATE_BYTES {
            return Err(Error::InvalidArgument(format!(
                "point-mass state snapshot has {} bytes, expected {STATE_BYTES}",
                s.len()
            )));
        }
        let f = |i: usize| f64::from_le_bytes(s[i * 8..i * 8 + 8].try_into().expect("8 bytes"));
        let x = [f(0), f(1), f(2), f(3)];
        if x.iter().any(|v| !v.is_finite()) {
            return Err(Error::InvalidArgument("point-mass state snapshot holds non-finite values".into()));
        }
        let mut rng = ChaCha8Rng::from_seed(s[32..64].try_into().expect("32 bytes"));
        rng.set_stream(u64::from_le_bytes(s[64..72].try_into().expect("8 bytes")));
        rng.set_word_pos(u128::from_le_bytes(s[72..88].try_into().expect("16 bytes")));
        self.x = x;
        self.rng = rng;
        Ok(())
    }

    pub(crate) fn observation(&self) -> Value {
        Value::Tensor(Tensor::from_slice(vec![4], &self.x).expect("shape [4]"))
    }

    /// Reads the `initial_state` option, if present.
    pub(crate) fn initial_state_option(options: &Dict) -> Result<Option<[f64; 4]>> {
        let Some(v) = options.get("initial_state") else { return Ok(None) };
        let bad = || {
            Error::InvalidArgument(format!(
                "reset option initial_state must be 4 finite numbers [px, py, vx, vy], got a {}",
                v.describe()
            ))
        };
        let t = v.as_tensor().filter(|t| t.numel() == 4).ok_or_else(bad)?;
        let x = t.to_f64();
        if x.iter().any(|v| !v.is_finite()) {
            return Err(bad());
        }
        Ok(Some([x[0], x[1], x[2], x[3]]))
    }

    /// Reads an integer option such as `condition`.
    pub(crate) fn index_option(options: &Dict, key: &str, n: usize) -> Result<Option<usize>> {
        let Some(v) = options.get(key) else { return Ok(None) };
        match v.scalar_f64() {
            Some(k) if k.fract() == 0.0 && k >= 0.0 && (k as usize) < n => Ok(Some(k as usize)),
            _ => Err(Error::InvalidArgument(format!(
                "reset option {key} must be an integer in 0..{n}, got {}",
                v.scalar_f64().map_or_else(|| v.describe(), |k| k.to_string())
            ))),
        }
    }

    pub(crate) fn read_action(action: &Value) -> Result<[f64; 2]> {
        match action.as_tensor() {
            Some(t) if t.numel() == 2 && t.dtype() == DType::Float64 => Ok([t.get_f64(0), t.get_f64(1)]),
            _ => Err(Error::InvalidAction(format!(
                "expected a float64 tensor of shape (2,), got a {}",
                action.describe()
            ))),
        }
    }
}

const STATE_BYTES: usize = 4 * 8 + 32 + 8 + 16;

pub(crate) fn state_space() -> Space {
    Space::box_uniform(DType::Float64, vec![4], f64::NEG_INFINITY, f64::INFINITY).expect("valid box")
}

pub(crate) fn action_space() -> Space {
    Space::box_uniform(DType::Float64, vec![2], -ACTION_LIMIT, ACTION_LIMIT).expect("valid box")
}

/// What distinguishes one point-mass env from another: its id and metadata, true cost, starts,
/// info and scene. [`PointMassEnv`] does the rest (dynamics, options, seeding, snapshots).
pub trait Task: Send + Sync + 'static {
    /// The spec (id, metadata); spaces and timing come from [`base_spec`].
    fn spec(&self) -> EnvSpec;
    /// The true cost `c(x, u)`; reward is `−c`.
    fn cost(&self, x: &[f64; 4], u: &[f64; 2]) -> f64;
    /// Start positions selectable with the `condition` reset option.
    fn conditions(&self) -> &[[f64; 2]];
    /// A random start position when no option chooses one.
    fn sample_start(&self, rng: &mut ChaCha8Rng) -> [f64; 2];
    /// `info` at state `x` (the task metric at least).
    fn info(&self, x: &[f64; 4]) -> Dict;
    /// Draws the static scene (goal, obstacles) under the point mass.
    fn draw(&self, canvas: &mut Canvas);
}

/// The spec fields every point-mass env shares: spaces, dt, time limit, render modes.
pub fn base_spec(id: &str, metadata: serde_json::Value) -> EnvSpec {
    EnvSpec {
        id: id.into(),
        observation_space: state_space(),
        action_space: action_space(),
        dt: DT,
        max_episode_steps: Some(HORIZON),
        render_modes: vec!["rgb_array".into()],
        render_fps: 1.0 / DT,
        metadata: metadata.as_object().cloned().unwrap_or_default(),
        reward_threshold: None,
        nondeterministic: false,
    }
}

/// Which state the point-mass tasks charge (the handshake's `cost_evaluated_on`).
pub const COST_EVALUATED_ON: &str = "the state the step starts from and the action applied in it";

/// A point-mass env for task `T`.
pub struct PointMassEnv<T: Task> {
    spec: EnvSpec,
    task: T,
    body: Body,
    render: bool,
}

/// Makes [`PointMassEnv`] instances of a task.
pub struct TaskFactory<T>(pub T);

impl<T: Task + Clone> EnvFactory for TaskFactory<T> {
    fn spec(&self) -> EnvSpec {
        self.0.spec()
    }
    fn make(&self, render_mode: Option<&str>) -> Result<Box<dyn Env>> {
        let task = self.0.clone();
        Ok(Box::new(PointMassEnv {
            spec: task.spec(),
            task,
            body: Body::new(),
            render: render_mode == Some("rgb_array"),
        }))
    }
}

impl<T: Task> Env for PointMassEnv<T> {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>, options: &Dict) -> Result<(Value, Dict)> {
        // Parse every option before touching state: a bad option changes nothing.
        let initial = Body::initial_state_option(options)?;
        let condition = Body::index_option(options, "condition", self.task.conditions().len())?;
        self.body.reseed(seed);
        self.body.x = match (initial, condition) {
            (Some(x), _) => x,
            (None, Some(c)) => {
                let p = self.task.conditions()[c];
                [p[0], p[1], 0.0, 0.0]
            }
            (None, None) => {
                let p = self.task.sample_start(&mut self.body.rng);
                [p[0], p[1], 0.0, 0.0]
            }
        };
        Ok((self.body.observation(), self.task.info(&self.body.x)))
    }

    fn step(&mut self, action: &Value) -> Result<Step> {
        let u = Body::read_action(action)?;
        let c = self.task.cost(&self.body.x, &u);
        self.body.x = integrate(&self.body.x, &u);
        Ok(Step {
            observation: self.body.observation(),
            reward: -c,
            terminated: false,
            truncated: false,
            info: self.task.info(&self.body.x),
        })
    }

    fn render(&mut self) -> Result<Tensor> {
        if !self.render {
            return Err(Error::FailedPrecondition("render needs render_mode=\"rgb_array\" at make time".into()));
        }
        let mut c = Canvas::new(128, 128, [-1.5, 1.5]);
        self.task.draw(&mut c);
        c.disk([self.body.x[0], self.body.x[1]], 0.05, [30, 80, 200]);
        Ok(c.into_tensor())
    }

    fn get_state(&self) -> Result<Vec<u8>> {
        Ok(self.body.state())
    }
    fn set_state(&mut self, state: &[u8]) -> Result<()> {
        self.body.restore(state)
    }
    fn supports_state(&self) -> bool {
        true
    }
}

/// The `PointMass-v0` task: reach the origin, quadratic cost.
#[derive(Clone, Copy, Debug, Default)]
pub struct PointMassTask;

impl Task for PointMassTask {
    fn spec(&self) -> EnvSpec {
        base_spec(
            "PointMass-v0",
            serde_json::json!({
                "state_layout": ["px", "py", "vx", "vy"],
                "integrator": "exact zero-order-hold double integrator: p' = p + dt v + dt^2/2 a, v' = v + dt a",
                "cost": cost_spec().to_json(),
                "cost_evaluated_on": COST_EVALUATED_ON,
                "cost_network": cost_network().to_json(),
                "conditions": CONDITIONS,
                "metric": "distance",
            }),
        )
    }
    fn cost(&self, x: &[f64; 4], u: &[f64; 2]) -> f64 {
        cost(x, u)
    }
    fn conditions(&self) -> &[[f64; 2]] {
        &CONDITIONS
    }
    fn sample_start(&self, rng: &mut ChaCha8Rng) -> [f64; 2] {
        [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)]
    }
    fn info(&self, x: &[f64; 4]) -> Dict {
        Dict::new().with("distance", Value::f64(x[0].hypot(x[1])))
    }
    fn draw(&self, canvas: &mut Canvas) {
        canvas.disk([0.0, 0.0], 0.06, [40, 160, 60]);
    }
}

/// `PointMass-v0`.
pub type PointMass = PointMassEnv<PointMassTask>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn integrator_matches_the_linear_model() {
        let (a, b) = dynamics_matrices();
        let x = [0.3, -0.2, 1.5, -0.7];
        let u = [2.0, -3.0];
        let y = integrate(&x, &u);
        for i in 0..4 {
            let lin: f64 =
                (0..4).map(|j| a[i * 4 + j] * x[j]).sum::<f64>() + (0..2).map(|j| b[i * 2 + j] * u[j]).sum::<f64>();
            assert!((lin - y[i]).abs() < 1e-14);
        }
    }

    #[test]
    fn the_handshake_describes_the_cost_the_reward_charges() {
        let meta = PointMassTask.spec().metadata;
        let spec = CostSpec::from_metadata(&meta).unwrap().unwrap();
        assert_eq!(spec, cost_spec());
        spec.validate(4, 2).unwrap();
        assert_eq!(CostNetwork::from_metadata(&meta).unwrap(), Some(cost_network()));
        let CostSpec::Quadratic { target, state_weights, action_weight } = spec else { panic!("{spec:?}") };
        let (x, u) = ([0.3, -0.2, 1.5, -0.7], [2.0, -3.0]);
        let from_spec: f64 = (0..4).map(|i| state_weights[i] * (x[i] - target[i]).powi(2)).sum::<f64>()
            + action_weight * (u[0] * u[0] + u[1] * u[1]);
        assert!((from_spec - cost(&x, &u)).abs() < 1e-15);
    }

    #[test]
    fn constant_acceleration_is_exact() {
        // p(t) = p0 + v0 t + a t²/2 holds exactly at every step for the ZOH discretization.
        let mut x = [0.0, 0.0, 1.0, 0.0];
        for _ in 0..20 {
            x = integrate(&x, &[2.0, 0.0]);
        }
        let t = 20.0 * DT;
        assert!((x[0] - (t + t * t)).abs() < 1e-12);
        assert!((x[2] - (1.0 + 2.0 * t)).abs() < 1e-12);
    }
}
