//! The true cost of a task, rebuilt from what its env says about itself in the handshake
//! (`EnvSpec::metadata["cost"]`), so that a remote agent optimizes exactly the cost whose
//! negative the env reports as reward.
//!
//! Three descriptions are understood:
//! - `{"type": "quadratic", "target": [dX], "state_weights": [dX], "action_weight": w_u}`:
//!   `c = Σ_i s_i (x_i − x*_i)² + w_u ‖u‖²` (the native `PointMass-v0`);
//! - `{"type": "nav2d", "goal", "obstacle", "radius", "w_goal", "w_obstacle", "w_action"}`: the
//!   native `Nav2D-v0` cost ([`Nav2dCost`]);
//! - `{"terms": [{"start", "stop", "w", "v", "alpha"}, …], "action_weight": w_u}`: the distance
//!   costs of the MuJoCo tasks, `Σ_terms w ‖x[start:stop]‖² + v log(‖x[start:stop]‖² + α) +
//!   w_u ‖u‖²` (`docs/tasks.md`).

use gymwire_envs::nav2d::NavCost;
use gymwire_proto::EnvSpec;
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

/// The true cost of the env `spec` describes, for states of size `dx` and actions of size `du`.
///
/// Fails, naming the field, when the metadata has no cost, a form not listed above, a missing
/// or non-numeric field, or sizes that disagree with `(dx, du)`.
///
/// Distance terms are quadratized by Gauss-Newton (PSD); [`true_cost_with`] chooses.
pub fn true_cost(spec: &EnvSpec, dx: usize, du: usize) -> Result<BoxedCost> {
    true_cost_with(spec, dx, du, DistanceHessian::GaussNewton)
}

/// [`true_cost`] with the Hessian of the distance terms chosen.
pub fn true_cost_with(spec: &EnvSpec, dx: usize, du: usize, hessian: DistanceHessian) -> Result<BoxedCost> {
    let bad = |reason: String| Error::UnsupportedEnv { env_id: spec.id.clone(), reason };
    let cost = task_description(spec).get("cost").and_then(Json::as_object).ok_or_else(|| {
        bad("its metadata has no \"cost\" object, so the true cost is unknown; expected a task that \
             describes its cost (PointMass-v0, Nav2D-v0, gymwire/Reacher3Link-v0, gymwire/PegInsertion-v0)"
            .into())
    })?;
    let num = |key: &str| -> Result<f64> {
        cost.get(key)
            .and_then(Json::as_f64)
            .filter(|v| v.is_finite())
            .ok_or_else(|| bad(format!("cost field \"{key}\" is missing or not a finite number")))
    };
    let vector = |key: &str, len: usize| -> Result<Vec<f64>> {
        let v: Option<Vec<f64>> =
            cost.get(key).and_then(Json::as_array).and_then(|a| a.iter().map(Json::as_f64).collect());
        match v {
            Some(v) if v.len() == len && v.iter().all(|x| x.is_finite()) => Ok(v),
            Some(v) => Err(bad(format!("cost field \"{key}\" has {} finite numbers; expected {len}", v.len()))),
            None => Err(bad(format!("cost field \"{key}\" is missing or not a list of numbers"))),
        }
    };
    let out: BoxedCost = match (cost.get("type").and_then(Json::as_str), cost.get("terms")) {
        (Some("quadratic"), _) => {
            // QuadraticCost is ½ (x − x*)ᵀ Q (x − x*): the weights of a sum of squares double.
            let wx: Vec<f64> = vector("state_weights", dx)?.iter().map(|w| 2.0 * w).collect();
            let wu = vec![2.0 * num("action_weight")?; du];
            Box::new(QuadraticCost::diagonal(&wx, &wu, &vector("target", dx)?, &vec![0.0; du])?)
        }
        (Some("nav2d"), _) => {
            if (dx, du) != (4, 2) {
                return Err(bad(format!("a nav2d cost needs dX = 4, dU = 2; the env has dX = {dx}, dU = {du}")));
            }
            let pair = |key: &str| -> Result<[f64; 2]> {
                let v = vector(key, 2)?;
                Ok([v[0], v[1]])
            };
            Box::new(Nav2dCost {
                cost: NavCost {
                    goal: pair("goal")?,
                    obstacle: pair("obstacle")?,
                    radius: num("radius")?,
                    w_goal: num("w_goal")?,
                    w_obstacle: num("w_obstacle")?,
                    w_action: num("w_action")?,
                },
            })
        }
        (None, Some(Json::Array(terms))) => {
            let mut sum: Vec<(f64, BoxedCost)> = Vec::with_capacity(terms.len() + 1);
            for (i, term) in terms.iter().enumerate() {
                let field = |key: &str| -> Result<f64> {
                    term.get(key)
                        .and_then(Json::as_f64)
                        .filter(|v| v.is_finite())
                        .ok_or_else(|| bad(format!("cost term {i} field \"{key}\" is missing or not a finite number")))
                };
                let index = |key: &str| -> Result<usize> {
                    term.get(key)
                        .and_then(Json::as_u64)
                        .map(|v| v as usize)
                        .ok_or_else(|| bad(format!("cost term {i} field \"{key}\" is missing or not an index")))
                };
                let (start, stop) = (index("start")?, index("stop")?);
                if !(start < stop && stop <= dx) {
                    return Err(bad(format!(
                        "cost term {i} slices x[{start}:{stop}]; expected 0 ≤ start < stop ≤ dX = {dx}"
                    )));
                }
                // A selection matrix: d = x[start:stop] − 0.
                let mut a = DMatrix::zeros(stop - start, dx);
                for r in 0..stop - start {
                    a[(r, start + r)] = 1.0;
                }
                let target = DVector::zeros(stop - start);
                let d = DistanceCost::new(a, target, field("w")?, field("v")?, field("alpha")?, hessian)?;
                sum.push((1.0, Box::new(d)));
            }
            let wu = 2.0 * num("action_weight")?;
            sum.push((
                1.0,
                Box::new(QuadraticCost::diagonal(&vec![0.0; dx], &vec![wu; du], &vec![0.0; dx], &vec![0.0; du])?),
            ));
            Box::new(SumCost::new(sum)?)
        }
        (Some(other), _) => {
            return Err(bad(format!(
                "cost type {other:?} is not known; expected \"quadratic\", \"nav2d\" or a \"terms\" list"
            )));
        }
        (None, _) => {
            return Err(bad("the cost has neither a \"type\" nor a \"terms\" list".into()));
        }
    };
    out.check_dims(dx, du)?;
    Ok(out)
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
            (serde_json::json!({"cost": {"type": "cubic"}}), "\"cubic\""),
            (
                serde_json::json!({"cost": {"type": "quadratic", "target": [0, 0], "state_weights": [1, 1, 1, 1], "action_weight": 1}}),
                "\"target\" has 2",
            ),
            (
                serde_json::json!({"cost": {"terms": [{"start": 2, "stop": 9, "w": 1, "v": 1, "alpha": 1}], "action_weight": 0}}),
                "x[2:9]",
            ),
            (
                serde_json::json!({"cost": {"terms": [{"start": 0, "stop": 2, "w": 1, "alpha": 1}], "action_weight": 0}}),
                "\"v\"",
            ),
        ];
        for (meta, needle) in cases {
            spec.metadata = meta.as_object().unwrap().clone();
            let e = true_cost(&spec, 4, 2).err().expect("must fail").to_string();
            assert!(e.contains(needle), "{e:?} should mention {needle:?}");
        }
        // A nav2d cost for the wrong sizes.
        spec.metadata = gymwire_envs::registry().make("Nav2D-v0", None).unwrap().spec().metadata.clone();
        assert!(true_cost(&spec, 6, 2).err().unwrap().to_string().contains("dX = 4"));
    }
}
