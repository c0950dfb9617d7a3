//! The true cost of a task, rebuilt from what its env says about itself in the handshake
//! (`EnvSpec::metadata["cost"]`, a [`CostSpec`]), so that a remote agent optimizes exactly the
//! cost whose negative the env reports as reward. The agent knows a task only through this
//! description; `docs/tasks.md` and [`gymwire_proto::cost_spec`] document the three forms:
//! - `{"type": "quadratic", "target", "state_weights", "action_weight"}`:
//!   `c = Σ_i s_i (x_i − x*_i)² + w_u ‖u‖²` (the native `PointMass-v0`), a [`QuadraticCost`];
//! - `{"type": "nav2d", "goal", "obstacle", "radius", "w_goal", "w_obstacle", "action_weight"}`:
//!   the native `Nav2D-v0` cost, a [`Nav2dCost`];
//! - `{"type": "distance", "terms": [{"start", "stop", "w", "v", "alpha"}, …], "action_weight"}`:
//!   the distance costs of the MuJoCo tasks and the robot, `Σ_terms w ‖x[start:stop]‖² +
//!   v log(‖x[start:stop]‖² + α) + w_u ‖u‖²`, a [`SumCost`] of [`DistanceCost`]s.
//!
//! Beside it, `metadata["cost_network"]` ([`CostNetwork`], optional) sizes the learned cost
//! ([`cost_network`]).

use gymwire_proto::{CostNetwork, CostSpec, EnvSpec};
use nalgebra::{DMatrix, DVector};
use serde_json::Value as Json;

use super::{Cost, DistanceCost, DistanceHessian, Nav2dCost, QuadraticCost, SumCost};
use crate::error::{Error, Result};

/// A cost that can be shared by the threads that evaluate it.
pub type BoxedCost = Box<dyn Cost + Send + Sync>;

/// The task description of an env: `metadata["task"]` where the server nests it there (the
/// Python server does, for gymwire's MuJoCo tasks), else the metadata itself (the native envs).
pub fn task_description(spec: &EnvSpec) -> &serde_json::Map<String, Json> {
    spec.metadata.get("task").and_then(Json::as_object).unwrap_or(&spec.metadata)
}

fn unsupported(spec: &EnvSpec, e: gymwire_proto::Error) -> Error {
    let reason = match e {
        gymwire_proto::Error::InvalidArgument(reason) => reason,
        other => other.to_string(),
    };
    Error::UnsupportedEnv { env_id: spec.id.clone(), reason }
}

/// The env's [`CostSpec`], parsed from its task description, not yet checked against sizes.
///
/// Fails when the metadata has no cost or one that does not parse (the error names the
/// expected shapes).
pub fn cost_spec(spec: &EnvSpec) -> Result<CostSpec> {
    CostSpec::from_metadata(task_description(spec)).map_err(|e| unsupported(spec, e))?.ok_or_else(|| {
        Error::UnsupportedEnv {
            env_id: spec.id.clone(),
            reason: "its metadata has no \"cost\" object, so the true cost is unknown; expected a task that \
                     describes its cost (PointMass-v0, Nav2D-v0, gymwire/Reacher3Link-v0, gymwire/PegInsertion-v0)"
                .into(),
        }
    })
}

/// The size of the learned cost's network the env suggests (`metadata["cost_network"]`):
/// `None` where it suggests none, an error where the hint does not parse.
pub fn cost_network(spec: &EnvSpec) -> Result<Option<CostNetwork>> {
    CostNetwork::from_metadata(task_description(spec)).map_err(|e| unsupported(spec, e))
}

/// The true cost of the env `spec` describes, for states of size `dx` and actions of size `du`.
///
/// Fails, saying what is wrong and what was expected, when the metadata has no cost, one that
/// does not parse as a [`CostSpec`], or one that [`CostSpec::validate`] refuses for `(dx, du)`.
///
/// Distance terms are quadratized by Gauss-Newton (PSD); [`true_cost_with`] chooses.
pub fn true_cost(spec: &EnvSpec, dx: usize, du: usize) -> Result<BoxedCost> {
    true_cost_with(spec, dx, du, DistanceHessian::GaussNewton)
}

/// [`true_cost`] with the Hessian of the distance terms chosen.
pub fn true_cost_with(spec: &EnvSpec, dx: usize, du: usize, hessian: DistanceHessian) -> Result<BoxedCost> {
    let cost = cost_spec(spec)?;
    cost.validate(dx, du).map_err(|e| unsupported(spec, e))?;
    let out = build(&cost, dx, du, hessian)?;
    out.check_dims(dx, du)?;
    Ok(out)
}

/// The cost a validated `cost` describes.
fn build(cost: &CostSpec, dx: usize, du: usize, hessian: DistanceHessian) -> Result<BoxedCost> {
    Ok(match cost {
        CostSpec::Quadratic { target, state_weights, action_weight } => {
            // QuadraticCost is ½ (x − x*)ᵀ Q (x − x*): the weights of a sum of squares double.
            let wx: Vec<f64> = state_weights.iter().map(|w| 2.0 * w).collect();
            let wu = vec![2.0 * action_weight; du];
            Box::new(QuadraticCost::diagonal(&wx, &wu, target, &vec![0.0; du])?)
        }
        CostSpec::Nav2d(params) => Box::new(Nav2dCost { params: *params }),
        CostSpec::Distance { terms, action_weight } => {
            let mut sum: Vec<(f64, BoxedCost)> = Vec::with_capacity(terms.len() + 1);
            for t in terms {
                // A selection matrix: d = x[start:stop] − 0.
                let mut a = DMatrix::zeros(t.stop - t.start, dx);
                for r in 0..t.stop - t.start {
                    a[(r, t.start + r)] = 1.0;
                }
                let target = DVector::zeros(t.stop - t.start);
                sum.push((1.0, Box::new(DistanceCost::new(a, target, t.w, t.v, t.alpha, hessian)?)));
            }
            let wu = 2.0 * action_weight;
            sum.push((
                1.0,
                Box::new(QuadraticCost::diagonal(&vec![0.0; dx], &vec![wu; du], &vec![0.0; dx], &vec![0.0; du])?),
            ));
            Box::new(SumCost::new(sum)?)
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cost::{CostDerivs, StepMut};
    use gymwire_proto::Env;

    fn value(cost: &dyn Cost, x: &[f64], u: &[f64]) -> f64 {
        let mut d = CostDerivs::zeros(1, x.len(), u.len());
        let mut s: StepMut<'_> = d.step_mut(0);
        cost.eval_step(0, x, u, &mut s);
        d.total()
    }

    #[test]
    fn native_true_costs_equal_minus_the_reward() {
        let registry = gymwire_envs::registry();
        for id in ["PointMass-v0", "Nav2D-v0"] {
            let mut env = registry.make(id, None).unwrap();
            let cost = true_cost(env.spec(), 4, 2).unwrap();
            assert_eq!(cost_network(env.spec()).unwrap().map(|n| (n.hidden, n.features)), Some((vec![40, 40], 20)));
            let (obs, _) = env.reset(Some(3), &gymwire_proto::Dict::new()).unwrap();
            let mut x: Vec<f64> = obs.as_tensor().unwrap().to_f64();
            for k in 0..5 {
                let u = [0.7 - 0.3 * k as f64, -0.4 + 0.2 * k as f64];
                let a = gymwire_proto::Value::Tensor(gymwire_proto::Tensor::from_slice(vec![2], &u).unwrap());
                let step = env.step(&a).unwrap();
                // The native envs charge the state the step starts from.
                let c = value(cost.as_ref(), &x, &u);
                assert!((c + step.reward).abs() < 1e-9 * (1.0 + c.abs()), "{id}: cost {c} vs reward {}", step.reward);
                x = step.observation.as_tensor().unwrap().to_f64();
            }
        }
    }

    #[test]
    fn distance_terms_match_the_formula() {
        let mut spec = gymwire_envs::registry().make("PointMass-v0", None).unwrap().spec().clone();
        spec.metadata = serde_json::json!({"cost": {
            "type": "distance",
            "terms": [{"start": 1, "stop": 3, "w": 2.0, "v": 0.5, "alpha": 1e-3}],
            "action_weight": 0.1
        }})
        .as_object()
        .unwrap()
        .clone();
        let cost = true_cost(&spec, 4, 2).unwrap();
        let (x, u) = ([9.0, 0.3, -0.4, 7.0], [1.0, 2.0]);
        let d2: f64 = 0.3 * 0.3 + 0.4 * 0.4;
        let want = 2.0 * d2 + 0.5 * (d2 + 1e-3).ln() + 0.1 * 5.0;
        assert!((value(cost.as_ref(), &x, &u) - want).abs() < 1e-12);
    }

    #[test]
    fn bad_cost_descriptions_name_the_field() {
        let mut spec = gymwire_envs::registry().make("PointMass-v0", None).unwrap().spec().clone();
        let cases = [
            (serde_json::json!({}), "no \"cost\""),
            (serde_json::json!({"cost": {"type": "cubic"}}), "unknown variant `cubic`"),
            (
                serde_json::json!({"cost": {"type": "quadratic", "target": [0, 0], "state_weights": [1, 1, 1, 1], "action_weight": 1}}),
                "\"target\" has 2",
            ),
            (
                serde_json::json!({"cost": {"type": "distance", "terms": [{"start": 2, "stop": 9, "w": 1, "v": 1, "alpha": 1}], "action_weight": 0}}),
                "x[2:9]",
            ),
            (
                serde_json::json!({"cost": {"type": "distance", "terms": [{"start": 0, "stop": 2, "w": 1, "alpha": 1}], "action_weight": 0}}),
                "missing field `v`",
            ),
            // The untagged shape before CostSpec: refused, naming the tagged one.
            (
                serde_json::json!({"cost": {"terms": [{"start": 0, "stop": 2, "w": 1, "v": 1, "alpha": 1}], "action_weight": 0}}),
                "untagged {\"terms\": …}",
            ),
        ];
        for (meta, needle) in cases {
            spec.metadata = meta.as_object().unwrap().clone();
            let e = true_cost(&spec, 4, 2).err().expect("must fail").to_string();
            assert!(e.contains(needle), "{e:?} should mention {needle:?}");
        }
        // The hint of the learned cost's size, and a bad one.
        assert_eq!(cost_network(&spec).unwrap(), None);
        spec.metadata =
            serde_json::json!({"cost_network": {"hidden": [0], "features": 3}}).as_object().unwrap().clone();
        assert!(cost_network(&spec).unwrap_err().to_string().contains("every size ≥ 1"));
        // A nav2d cost for the wrong sizes.
        spec.metadata = gymwire_envs::registry().make("Nav2D-v0", None).unwrap().spec().metadata.clone();
        assert!(true_cost(&spec, 6, 2).err().unwrap().to_string().contains("dX = 4"));
    }
}
