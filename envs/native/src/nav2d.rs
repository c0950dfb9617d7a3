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
//! [`NAV_COST`]. Reward is `−c`. Starts are uniform in the start region
//! x ∈ [−1.2, −0.8], y ∈ [−0.4, 0.4] at rest; reset options `initial_state` (float64 `[4]`) or
//! `condition` (0–31: the 32 fixed starts of [`conditions`]) choose one. Episodes never
//! terminate; the registry truncates them after 100 steps. `info` carries `distance_to_goal` (the
//! task metric), `obstacle_penetration` and `collided`.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use gymwire_proto::{CostSpec, Dict, EnvSpec, Nav2dParams, Value};

use crate::point_mass::{COST_EVALUATED_ON, PointMassEnv, Task, base_spec, cost_network};
use crate::render::Canvas;

/// The Nav2D true cost and its parameters (the formula lives with its handshake description,
/// [`CostSpec::Nav2d`], so that the agent's rebuilt cost is the env's to the bit).
pub type NavCost = Nav2dParams;

/// The task's cost: goal (1, 0), an obstacle of radius 0.4 at the origin.
pub const NAV_COST: NavCost = Nav2dParams {
    goal: [1.0, 0.0],
    obstacle: [0.0, 0.0],
    radius: 0.4,
    w_goal: 1.0,
    w_obstacle: 200.0,
    action_weight: 0.01,
};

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
        Nav2DTask { cost: NAV_COST, conditions: conditions() }
    }
}

impl Task for Nav2DTask {
    fn spec(&self) -> EnvSpec {
        base_spec(
            "Nav2D-v0",
            serde_json::json!({
                "state_layout": ["px", "py", "vx", "vy"],
                "integrator": "exact zero-order-hold double integrator: p' = p + dt v + dt^2/2 a, v' = v + dt a",
                "cost": CostSpec::Nav2d(self.cost).to_json(),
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
        let c = NAV_COST;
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
        assert_eq!(spec, CostSpec::Nav2d(task.cost));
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
