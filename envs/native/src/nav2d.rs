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
use rand_chacha::ChaCha8Rng;

use gymwire_proto::{CostSpec, Dict, EnvSpec, Value};

use crate::point_mass::{COST_EVALUATED_ON, PointMassEnv, Task, base_spec, cost_network};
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
    pub action_weight: f64,
}

impl Default for NavCost {
    fn default() -> Self {
        NavCost {
            goal: [1.0, 0.0],
            obstacle: [0.0, 0.0],
            radius: 0.4,
            w_goal: 1.0,
            w_obstacle: 200.0,
            action_weight: 0.01,
        }
    }
}

impl NavCost {
    /// The cost as the handshake describes it ([`CostSpec::Nav2d`]).
    pub fn spec(&self) -> CostSpec {
        CostSpec::Nav2d {
            goal: self.goal,
            obstacle: self.obstacle,
            radius: self.radius,
            w_goal: self.w_goal,
            w_obstacle: self.w_obstacle,
            action_weight: self.action_weight,
        }
    }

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
        self.w_goal * d * d + self.w_obstacle * pen * pen + self.action_weight * (u[0] * u[0] + u[1] * u[1])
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

/// The `Nav2D-v0` task: the true cost, the 32 fixed starts, the start region.
#[derive(Clone, Debug)]
pub struct Nav2DTask {
    /// The true cost.
    pub cost: NavCost,
    conditions: [[f64; 2]; NUM_CONDITIONS],
}

impl Default for Nav2DTask {
    fn default() -> Self {
        Nav2DTask { cost: NavCost::default(), conditions: conditions() }
    }
}

impl Task for Nav2DTask {
    fn spec(&self) -> EnvSpec {
        base_spec(
            "Nav2D-v0",
            serde_json::json!({
                "state_layout": ["px", "py", "vx", "vy"],
                "integrator": "exact zero-order-hold double integrator: p' = p + dt v + dt^2/2 a, v' = v + dt a",
                "cost": self.cost.spec().to_json(),
                "cost_evaluated_on": COST_EVALUATED_ON,
                "cost_network": cost_network().to_json(),
                "start_region": START_REGION,
                "conditions": self.conditions,
                "metric": "distance_to_goal",
            }),
        )
    }
    fn cost(&self, x: &[f64; 4], u: &[f64; 2]) -> f64 {
        self.cost.cost(x, u)
    }
    fn conditions(&self) -> &[[f64; 2]] {
        &self.conditions
    }
    fn sample_start(&self, rng: &mut ChaCha8Rng) -> [f64; 2] {
        sample_start(rng)
    }
    fn info(&self, x: &[f64; 4]) -> Dict {
        let pen = self.cost.penetration(x);
        Dict::new()
            .with("distance_to_goal", Value::f64(self.cost.distance_to_goal(x)))
            .with("obstacle_penetration", Value::f64(pen))
            .with("collided", Value::bool(pen > 0.0))
    }
    fn draw(&self, canvas: &mut Canvas) {
        canvas.rect(START_REGION, [225, 225, 235]);
        canvas.disk(self.cost.obstacle, self.cost.radius, [200, 60, 50]);
        canvas.disk(self.cost.goal, 0.06, [40, 160, 60]);
    }
}

/// `Nav2D-v0`.
pub type Nav2D = PointMassEnv<Nav2DTask>;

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
    fn the_handshake_describes_the_cost() {
        let task = Nav2DTask::default();
        let meta = task.spec().metadata;
        let spec = CostSpec::from_metadata(&meta).unwrap().unwrap();
        assert_eq!(spec, task.cost.spec());
        spec.validate(4, 2).unwrap();
        assert_eq!(
            serde_json::Value::Object(meta)["cost"],
            serde_json::json!({"type": "nav2d", "goal": [1.0, 0.0], "obstacle": [0.0, 0.0], "radius": 0.4,
                               "w_goal": 1.0, "w_obstacle": 200.0, "action_weight": 0.01})
        );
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
