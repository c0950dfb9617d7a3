//! `Nav2D-v0`: the point mass of [`crate::point_mass`] navigating to a goal around an obstacle
//! that sits between the start region and the goal — a true cost with structure, the paper's 2D
//! navigation task.
//!
//! The true cost, a sum of squared residuals (so its Gauss-Newton quadratization is exact where
//! it is smooth and always PSD):
//!
//! ```text
//! c(x, u) = w_goal·‖p − g‖² + w_obstacle·max(0, R − ‖p − o‖)² + w_u·‖u‖²
//! ```
//!
//! with goal `g` = (1, 0), obstacle centre `o` = (0, 0) and radius `R` = 0.4, weights
//! [`NavCost::default`]. Reward is `−c`. Starts are uniform in the start region
//! x ∈ [−1.2, −0.8], y ∈ [−0.4, 0.4] at rest; reset options `initial_state` (float64 `[4]`) or
//! `condition` (0–31: the 32 fixed starts of [`conditions`]) choose one. Episodes never
//! terminate; the registry truncates them after 100 steps. `info` carries `distance_to_goal` (the
//! task metric), `obstacle_penetration` and `collided`.

use rand::{Rng, SeedableRng};

use gymwire_proto::{Dict, Env, EnvFactory, EnvSpec, Error, Result, Step, Tensor, Value};

use crate::point_mass::{self, Body, DT, HORIZON, integrate};
use crate::render::Canvas;

/// The Nav2D true cost and its parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NavCost {
    /// Goal position g.
    pub goal: [f64; 2],
    /// Obstacle centre o.
    pub obstacle: [f64; 2],
    /// Obstacle radius R.
    pub radius: f64,
    /// Weight of ‖p − g‖².
    pub w_goal: f64,
    /// Weight of the squared obstacle penetration.
    pub w_obstacle: f64,
    /// Weight of ‖u‖².
    pub w_action: f64,
}

impl Default for NavCost {
    fn default() -> Self {
        NavCost { goal: [1.0, 0.0], obstacle: [0.0, 0.0], radius: 0.4, w_goal: 1.0, w_obstacle: 200.0, w_action: 0.01 }
    }
}

impl NavCost {
    /// `max(0, R − ‖p − o‖)`.
    pub fn penetration(&self, x: &[f64; 4]) -> f64 {
        (self.radius - (x[0] - self.obstacle[0]).hypot(x[1] - self.obstacle[1])).max(0.0)
    }

    /// ‖p − g‖.
    pub fn distance_to_goal(&self, x: &[f64; 4]) -> f64 {
        (x[0] - self.goal[0]).hypot(x[1] - self.goal[1])
    }

    /// `c(x, u)`.
    pub fn cost(&self, x: &[f64; 4], u: &[f64; 2]) -> f64 {
        let d = self.distance_to_goal(x);
        let pen = self.penetration(x);
        self.w_goal * d * d + self.w_obstacle * pen * pen + self.w_action * (u[0] * u[0] + u[1] * u[1])
    }
}

/// The start region: x ∈ [−1.2, −0.8], y ∈ [−0.4, 0.4].
pub const START_REGION: [[f64; 2]; 2] = [[-1.2, -0.8], [-0.4, 0.4]];
/// Number of fixed start conditions.
pub const NUM_CONDITIONS: usize = 32;

/// The 32 fixed start positions (drawn once from ChaCha8 seeded with 0, so they never change).
pub fn conditions() -> [[f64; 2]; NUM_CONDITIONS] {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    std::array::from_fn(|_| sample_start(&mut rng))
}

fn sample_start<R: Rng>(rng: &mut R) -> [f64; 2] {
    [rng.random_range(START_REGION[0][0]..START_REGION[0][1]), rng.random_range(START_REGION[1][0]..START_REGION[1][1])]
}

/// `Nav2D-v0`.
pub struct Nav2D {
    spec: EnvSpec,
    body: Body,
    cost: NavCost,
    conditions: [[f64; 2]; NUM_CONDITIONS],
    render: bool,
}

/// Makes [`Nav2D`] instances.
pub struct Nav2DFactory;

fn spec() -> EnvSpec {
    let c = NavCost::default();
    let metadata = serde_json::json!({
        "state_layout": ["px", "py", "vx", "vy"],
        "integrator": "exact zero-order-hold double integrator: p' = p + dt v + dt^2/2 a, v' = v + dt a",
        "cost": {
            "type": "nav2d",
            "formula": "w_goal*|p-goal|^2 + w_obstacle*max(0, radius-|p-obstacle|)^2 + w_action*|u|^2",
            "goal": c.goal, "obstacle": c.obstacle, "radius": c.radius,
            "w_goal": c.w_goal, "w_obstacle": c.w_obstacle, "w_action": c.w_action,
            "reward": "-cost",
        },
        "start_region": START_REGION,
        "conditions": conditions(),
        "metric": "distance_to_goal",
    });
    EnvSpec {
        id: "Nav2D-v0".into(),
        observation_space: point_mass::state_space(),
        action_space: point_mass::action_space(),
        dt: DT,
        max_episode_steps: Some(HORIZON),
        render_modes: vec!["rgb_array".into()],
        render_fps: 1.0 / DT,
        metadata: metadata.as_object().expect("object").clone(),
        reward_threshold: None,
        nondeterministic: false,
    }
}

impl EnvFactory for Nav2DFactory {
    fn spec(&self) -> EnvSpec {
        spec()
    }
    fn make(&self, render_mode: Option<&str>) -> Result<Box<dyn Env>> {
        Ok(Box::new(Nav2D {
            spec: spec(),
            body: Body::new(),
            cost: NavCost::default(),
            conditions: conditions(),
            render: render_mode == Some("rgb_array"),
        }))
    }
}

impl Nav2D {
    fn info(&self) -> Dict {
        let pen = self.cost.penetration(&self.body.x);
        Dict::new()
            .with("distance_to_goal", Value::f64(self.cost.distance_to_goal(&self.body.x)))
            .with("obstacle_penetration", Value::f64(pen))
            .with("collided", Value::bool(pen > 0.0))
    }
}

impl Env for Nav2D {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: Option<u64>, options: &Dict) -> Result<(Value, Dict)> {
        let initial = Body::initial_state_option(options)?;
        let condition = Body::index_option(options, "condition", NUM_CONDITIONS)?;
        self.body.reseed(seed);
        self.body.x = match (initial, condition) {
            (Some(x), _) => x,
            (None, Some(c)) => [self.conditions[c][0], self.conditions[c][1], 0.0, 0.0],
            (None, None) => {
                let p = sample_start(&mut self.body.rng);
                [p[0], p[1], 0.0, 0.0]
            }
        };
        Ok((self.body.observation(), self.info()))
    }

    fn step(&mut self, action: &Value) -> Result<Step> {
        let u = Body::read_action(action)?;
        let c = self.cost.cost(&self.body.x, &u);
        self.body.x = integrate(&self.body.x, &u);
        Ok(Step { observation: self.body.observation(), reward: -c, terminated: false, truncated: false, info: self.info() })
    }

    fn render(&mut self) -> Result<Tensor> {
        if !self.render {
            return Err(Error::FailedPrecondition("render needs render_mode=\"rgb_array\" at make time".into()));
        }
        let mut c = Canvas::new(128, 128, [-1.5, 1.5]);
        c.rect(START_REGION, [225, 225, 235]);
        c.disk(self.cost.obstacle, self.cost.radius, [200, 60, 50]);
        c.disk(self.cost.goal, 0.06, [40, 160, 60]);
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cost_terms() {
        let c = NavCost::default();
        // At the goal, at rest: zero cost.
        assert_eq!(c.cost(&[1.0, 0.0, 0.0, 0.0], &[0.0, 0.0]), 0.0);
        // At the obstacle centre: goal term 1 plus full penetration 200·0.4².
        assert!((c.cost(&[0.0, 0.0, 0.0, 0.0], &[0.0, 0.0]) - (1.0 + 200.0 * 0.16)).abs() < 1e-12);
        // Outside the obstacle the penalty vanishes.
        assert_eq!(c.penetration(&[0.0, 0.5, 0.0, 0.0]), 0.0);
    }

    #[test]
    fn conditions_lie_in_the_start_region_and_are_fixed() {
        let a = conditions();
        assert_eq!(a, conditions());
        for p in a {
            assert!((START_REGION[0][0]..START_REGION[0][1]).contains(&p[0]));
            assert!((START_REGION[1][0]..START_REGION[1][1]).contains(&p[1]));
        }
    }
}
