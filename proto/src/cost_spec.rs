//! The typed description of a task's true cost, as an env publishes it in the handshake and an
//! agent rebuilds it from there (guided cost learning compares its learned cost with this one,
//! and the policy step can optimize it directly).
//!
//! # Where it travels
//! In the env's task description: `EnvSpec::metadata` itself for the native envs, or
//! `metadata["task"]` where the server nests it (the Python server does for gymwire's MuJoCo
//! tasks; the robot env does too). Two keys of that description:
//! - [`COST_KEY`] `"cost"`: a [`CostSpec`], one of
//!   ```json
//!   {"type": "quadratic", "target": [dX], "state_weights": [dX], "action_weight": w_u}
//!   {"type": "nav2d", "goal": [2], "obstacle": [2], "radius": R, "w_goal": w_g, "w_obstacle": w_o, "action_weight": w_u}
//!   {"type": "distance", "terms": [{"name"?, "start", "stop", "w", "v", "alpha"}, …], "action_weight": w_u}
//!   ```
//! - [`COST_NETWORK_KEY`] `"cost_network"` (optional): a [`CostNetwork`], the size of the learned
//!   cost's network that suits the task (`{"hidden": [40, 40], "features": 20}`), so that an
//!   agent chooses it from the handshake rather than from the env's id.
//!
//! The reward of every task is `−c(x, u)`; which state a step charges (the one it starts from or
//! the one it reaches) is the env's to document.
//!
//! # Strictness
//! Parsing is strict: the `"type"` tag is required, unknown fields are errors (so a misspelt
//! weight is never silently ignored), and [`CostSpec::validate`] checks sizes and signs against
//! the env's `(dX, dU)`. The shapes before this type — an untagged `{"terms": […],
//! "action_weight"}` and the nav2d cost's `"w_action"` — are refused with an error that names
//! the expected shape: every producer in this repository emits the tagged form.

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value as Json};

use crate::error::{Error, Result};

/// The key of the [`CostSpec`] in a task description.
pub const COST_KEY: &str = "cost";
/// The key of the [`CostNetwork`] hint in a task description.
pub const COST_NETWORK_KEY: &str = "cost_network";

/// The shapes [`CostSpec`] reads, for error messages.
const EXPECTED: &str = "expected {\"type\": \"quadratic\", \"target\", \"state_weights\", \"action_weight\"}, \
     {\"type\": \"nav2d\", \"goal\", \"obstacle\", \"radius\", \"w_goal\", \"w_obstacle\", \"action_weight\"} or \
     {\"type\": \"distance\", \"terms\": [{\"start\", \"stop\", \"w\", \"v\", \"alpha\"}, …], \"action_weight\"}";

/// A task's true cost `c(x, u)` of a state `x` (size dX) and an action `u` (size dU); the
/// reward is `−c`. Serialized with its `"type"` tag: `{"type": "quadratic", …}`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum CostSpec {
    /// `c = Σ_i s_i (x_i − x*_i)² + w_u ‖u‖²` (the native `PointMass-v0`).
    Quadratic {
        /// `x*`, `[dX]`.
        target: Vec<f64>,
        /// `s`, `[dX]`, each ≥ 0.
        state_weights: Vec<f64>,
        /// `w_u` ≥ 0.
        action_weight: f64,
    },
    /// `c = w_goal ‖p − g‖² + w_obstacle max(0, R − ‖p − o‖)² + w_u ‖u‖²` on the state
    /// `[px, py, vx, vy]` (`p = x[0:2]`) and a 2D action (the native `Nav2D-v0`).
    Nav2d(Nav2dParams),
    /// `c = Σ_terms (w ‖x[start:stop]‖² + v log(‖x[start:stop]‖² + α)) + w_u ‖u‖²`: the paper's
    /// distance cost on slices of the state that are offsets to a target (the MuJoCo tasks, the
    /// robot).
    Distance {
        /// The terms, at least one.
        terms: Vec<DistanceTerm>,
        /// `w_u` ≥ 0.
        action_weight: f64,
    },
}

/// One term `w ‖d‖² + v log(‖d‖² + α)` of [`CostSpec::Distance`], on the offset
/// `d = x[start:stop]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DistanceTerm {
    /// The state layout's name of the slice (`"ee_offset"`), where the env has a layout.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// First state index of `d`.
    pub start: usize,
    /// One past the last state index of `d`.
    pub stop: usize,
    /// `w` ≥ 0.
    pub w: f64,
    /// `v` ≥ 0.
    pub v: f64,
    /// `α` > 0.
    pub alpha: f64,
}

/// The size of the learned cost's network `f_θ` that suits a task (guided cost learning,
/// App. D): ReLU hidden layers of widths `hidden`, then `features` outputs.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CostNetwork {
    /// Hidden layer widths, each ≥ 1.
    pub hidden: Vec<usize>,
    /// The feature dimension, ≥ 1.
    pub features: usize,
}

fn invalid(reason: String) -> Error {
    Error::InvalidArgument(reason)
}

fn check_weight(what: &str, w: f64) -> Result<()> {
    if w.is_finite() && w >= 0.0 {
        Ok(())
    } else {
        Err(invalid(format!("cost field \"{what}\" is {w}; expected a finite number ≥ 0")))
    }
}

fn check_vector(what: &str, v: &[f64], len: usize, len_name: &str, weights: bool) -> Result<()> {
    if v.len() != len {
        return Err(invalid(format!("cost field \"{what}\" has {} entries; expected {len_name} = {len}", v.len())));
    }
    match v.iter().position(|x| !x.is_finite() || (weights && *x < 0.0)) {
        Some(i) if weights => {
            Err(invalid(format!("cost field \"{what}\"[{i}] is {}; expected a finite number ≥ 0", v[i])))
        }
        Some(i) => Err(invalid(format!("cost field \"{what}\"[{i}] is {}; expected a finite number", v[i]))),
        None => Ok(()),
    }
}

/// The parameters of the Nav2D cost ([`CostSpec::Nav2d`]), and the cost itself: the one
/// formula the env's reward and the agent's rebuilt cost both evaluate.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Nav2dParams {
    /// The goal position `g`.
    pub goal: [f64; 2],
    /// The obstacle centre `o`.
    pub obstacle: [f64; 2],
    /// The obstacle radius `R` ≥ 0.
    pub radius: f64,
    /// `w_goal` ≥ 0.
    pub w_goal: f64,
    /// `w_obstacle` ≥ 0.
    pub w_obstacle: f64,
    /// `w_u` ≥ 0.
    pub action_weight: f64,
}

impl Nav2dParams {
    /// `max(0, R − ‖p − o‖)` for a state `[px, py, …]`.
    pub fn penetration(&self, x: &[f64]) -> f64 {
        (self.radius - (x[0] - self.obstacle[0]).hypot(x[1] - self.obstacle[1])).max(0.0)
    }

    /// `‖p − g‖`.
    pub fn distance_to_goal(&self, x: &[f64]) -> f64 {
        (x[0] - self.goal[0]).hypot(x[1] - self.goal[1])
    }

    /// `c(x, u)` for a state `[px, py, …]` and an action `[ux, uy]`.
    pub fn cost(&self, x: &[f64], u: &[f64]) -> f64 {
        let d = self.distance_to_goal(x);
        let pen = self.penetration(x);
        self.w_goal * d * d + self.w_obstacle * pen * pen + self.action_weight * (u[0] * u[0] + u[1] * u[1])
    }
}

impl CostSpec {
    /// The `"type"` tag: `"quadratic"`, `"nav2d"` or `"distance"`.
    pub fn type_name(&self) -> &'static str {
        match self {
            CostSpec::Quadratic { .. } => "quadratic",
            CostSpec::Nav2d(_) => "nav2d",
            CostSpec::Distance { .. } => "distance",
        }
    }

    /// `w_u`, the weight of `‖u‖²` (every form has one).
    pub fn action_weight(&self) -> f64 {
        match self {
            CostSpec::Quadratic { action_weight, .. }
            | CostSpec::Nav2d(Nav2dParams { action_weight, .. })
            | CostSpec::Distance { action_weight, .. } => *action_weight,
        }
    }

    /// Checks the spec against states of size `dx` and actions of size `du`: vector lengths,
    /// slices within the state, finite weights ≥ 0 and `α` > 0. The error says what is wrong
    /// and what was expected.
    pub fn validate(&self, dx: usize, du: usize) -> Result<()> {
        check_weight("action_weight", self.action_weight())?;
        match self {
            CostSpec::Quadratic { target, state_weights, .. } => {
                check_vector("target", target, dx, "dX", false)?;
                check_vector("state_weights", state_weights, dx, "dX", true)?;
            }
            CostSpec::Nav2d(Nav2dParams { goal, obstacle, radius, w_goal, w_obstacle, .. }) => {
                if (dx, du) != (4, 2) {
                    return Err(invalid(format!(
                        "a nav2d cost needs dX = 4 ([px, py, vx, vy]) and dU = 2; the env has dX = {dx}, dU = {du}"
                    )));
                }
                check_vector("goal", goal, 2, "2", false)?;
                check_vector("obstacle", obstacle, 2, "2", false)?;
                check_weight("radius", *radius)?;
                check_weight("w_goal", *w_goal)?;
                check_weight("w_obstacle", *w_obstacle)?;
            }
            CostSpec::Distance { terms, .. } => {
                if terms.is_empty() {
                    return Err(invalid("a distance cost has no terms; expected at least one".into()));
                }
                for (i, t) in terms.iter().enumerate() {
                    let label = match &t.name {
                        Some(n) => format!("cost term {i} ({n:?})"),
                        None => format!("cost term {i}"),
                    };
                    if !(t.start < t.stop && t.stop <= dx) {
                        return Err(invalid(format!(
                            "{label} slices x[{}:{}]; expected 0 ≤ start < stop ≤ dX = {dx}",
                            t.start, t.stop
                        )));
                    }
                    for (what, w) in [("w", t.w), ("v", t.v)] {
                        if !(w.is_finite() && w >= 0.0) {
                            return Err(invalid(format!(
                                "{label} field \"{what}\" is {w}; expected a finite number ≥ 0"
                            )));
                        }
                    }
                    if !(t.alpha.is_finite() && t.alpha > 0.0) {
                        return Err(invalid(format!(
                            "{label} field \"alpha\" is {}; expected a finite number > 0",
                            t.alpha
                        )));
                    }
                }
            }
        }
        Ok(())
    }

    /// Parses a cost description. Fails naming the expected shapes (the module docs) when the
    /// value is not one; the pre-`CostSpec` shapes get their own hint.
    pub fn from_json(value: &Json) -> Result<CostSpec> {
        let Some(object) = value.as_object() else {
            return Err(invalid(format!("the cost description is {value}, not an object; {EXPECTED}")));
        };
        if !object.contains_key("type") {
            let legacy = if object.contains_key("terms") {
                " (an untagged {\"terms\": …} cost is the shape before the typed cost description: \
                 tag it \"type\": \"distance\", or update the env's gymwire)"
            } else {
                ""
            };
            return Err(invalid(format!("the cost description has no \"type\"{legacy}; {EXPECTED}")));
        }
        CostSpec::deserialize(value).map_err(|e| {
            let renamed =
                if object.contains_key("w_action") { " (\"w_action\" is spelled \"action_weight\" now)" } else { "" };
            invalid(format!("the cost description does not parse: {e}{renamed}; {EXPECTED}"))
        })
    }

    /// The cost in `metadata[COST_KEY]`: `None` where there is none, an error where it does
    /// not parse ([`from_json`](Self::from_json)).
    pub fn from_metadata(metadata: &Map<String, Json>) -> Result<Option<CostSpec>> {
        metadata.get(COST_KEY).map(CostSpec::from_json).transpose()
    }

    /// The tagged JSON value, for `metadata[COST_KEY]`.
    pub fn to_json(&self) -> Json {
        serde_json::to_value(self).expect("a CostSpec always serializes")
    }
}

impl CostNetwork {
    /// Checks that the sizes are ≥ 1.
    pub fn validate(&self) -> Result<()> {
        if self.features == 0 || self.hidden.contains(&0) {
            return Err(invalid(format!(
                "the cost network hint has hidden = {:?}, features = {}; expected every size ≥ 1",
                self.hidden, self.features
            )));
        }
        Ok(())
    }

    /// The hint in `metadata[COST_NETWORK_KEY]`: `None` where there is none, an error naming
    /// the expected shape where it does not parse or validate.
    pub fn from_metadata(metadata: &Map<String, Json>) -> Result<Option<CostNetwork>> {
        let Some(value) = metadata.get(COST_NETWORK_KEY) else {
            return Ok(None);
        };
        let network = CostNetwork::deserialize(value).map_err(|e| {
            invalid(format!(
                "the cost network hint does not parse: {e}; expected {{\"hidden\": [widths], \"features\": F}}"
            ))
        })?;
        network.validate()?;
        Ok(Some(network))
    }

    /// The JSON value, for `metadata[COST_NETWORK_KEY]`.
    pub fn to_json(&self) -> Json {
        serde_json::to_value(self).expect("a CostNetwork always serializes")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn examples() -> Vec<CostSpec> {
        vec![
            CostSpec::Quadratic {
                target: vec![0.0, 0.5, 0.0, 0.0],
                state_weights: vec![1.0, 1.0, 0.0, 0.0],
                action_weight: 0.01,
            },
            CostSpec::Nav2d(Nav2dParams {
                goal: [1.0, 0.0],
                obstacle: [0.0, 0.0],
                radius: 0.4,
                w_goal: 1.0,
                w_obstacle: 200.0,
                action_weight: 0.01,
            }),
            CostSpec::Distance {
                terms: vec![
                    DistanceTerm { name: Some("tip_offset".into()), start: 0, stop: 2, w: 1.0, v: 1.0, alpha: 1e-5 },
                    DistanceTerm { name: None, start: 2, stop: 4, w: 0.5, v: 0.0, alpha: 1.0 },
                ],
                action_weight: 1e-3,
            },
        ]
    }

    #[test]
    fn every_form_round_trips_through_json_and_text() {
        for spec in examples() {
            let value = spec.to_json();
            assert_eq!(value["type"], spec.type_name());
            assert_eq!(value["action_weight"], spec.action_weight());
            assert_eq!(CostSpec::from_json(&value).unwrap(), spec);
            let text = serde_json::to_string(&spec).unwrap();
            assert_eq!(serde_json::from_str::<CostSpec>(&text).unwrap(), spec);
            spec.validate(4, 2).unwrap();
        }
        let network = CostNetwork { hidden: vec![40, 40], features: 20 };
        assert_eq!(network.to_json(), json!({"hidden": [40, 40], "features": 20}));
        let meta = json!({"cost_network": network.to_json()}).as_object().unwrap().clone();
        assert_eq!(CostNetwork::from_metadata(&meta).unwrap(), Some(network));
        assert_eq!(CostNetwork::from_metadata(&Map::new()).unwrap(), None);
    }

    #[test]
    fn the_wire_shape_is_the_documented_one() {
        // Integers where floats are expected, and an unnamed term: as a Python producer writes it.
        let v = json!({"type": "distance", "terms": [{"start": 6, "stop": 8, "w": 1, "v": 1, "alpha": 1e-5}],
                       "action_weight": 0.001});
        let spec = CostSpec::from_json(&v).unwrap();
        assert_eq!(
            spec,
            CostSpec::Distance {
                terms: vec![DistanceTerm { name: None, start: 6, stop: 8, w: 1.0, v: 1.0, alpha: 1e-5 }],
                action_weight: 0.001,
            }
        );
        assert_eq!(spec.to_json()["terms"][0].get("name"), None);
        let meta = json!({"cost": v}).as_object().unwrap().clone();
        assert_eq!(CostSpec::from_metadata(&meta).unwrap(), Some(spec));
        assert_eq!(CostSpec::from_metadata(&Map::new()).unwrap(), None);
    }

    #[test]
    fn bad_descriptions_say_what_is_wrong_and_what_is_expected() {
        let cases = [
            (json!([1, 2]), "not an object"),
            (json!({"terms": [], "action_weight": 0}), "untagged {\"terms\": …}"),
            (json!({"action_weight": 0}), "no \"type\""),
            (json!({"type": "cubic"}), "unknown variant `cubic`"),
            (json!({"type": "quadratic", "target": [0], "state_weights": [1]}), "missing field `action_weight`"),
            (
                json!({"type": "nav2d", "goal": [1, 0], "obstacle": [0, 0], "radius": 0.4, "w_goal": 1,
                       "w_obstacle": 200, "w_action": 0.01}),
                "\"w_action\" is spelled \"action_weight\"",
            ),
            (
                json!({"type": "distance", "terms": [{"start": 0, "stop": 2, "w": 1, "alpha": 1}], "action_weight": 0}),
                "missing field `v`",
            ),
            (
                json!({"type": "distance", "terms": [{"start": 0, "stop": 2, "w": 1, "v": 1, "alpha": 1, "beta": 2}],
                       "action_weight": 0}),
                "unknown field `beta`",
            ),
            (json!({"type": "distance", "terms": [], "action_weight": 0, "formula": "…"}), "unknown field `formula`"),
            (json!({"type": "nav2d", "goal": [1, 0, 0]}), "invalid length 3"),
        ];
        for (value, needle) in cases {
            let e = CostSpec::from_json(&value).unwrap_err().to_string();
            assert!(e.contains(needle), "{e:?} should mention {needle:?}");
            assert!(e.contains("expected {\"type\": \"quadratic\""), "{e:?} should name the expected shapes");
        }
        let bad_network = json!({"cost_network": {"hidden": [40], "features": 0}}).as_object().unwrap().clone();
        assert!(CostNetwork::from_metadata(&bad_network).unwrap_err().to_string().contains("every size ≥ 1"));
        let bad_network = json!({"cost_network": {"hidden": 40, "features": 20}}).as_object().unwrap().clone();
        assert!(CostNetwork::from_metadata(&bad_network).unwrap_err().to_string().contains("\"hidden\": [widths]"));
    }

    #[test]
    fn validate_checks_sizes_and_signs_against_the_env() {
        let [quadratic, nav2d, distance] = <[CostSpec; 3]>::try_from(examples()).unwrap();
        let e = |spec: &CostSpec, dx, du| spec.validate(dx, du).unwrap_err().to_string();
        assert!(e(&quadratic, 6, 2).contains("\"target\" has 4 entries; expected dX = 6"));
        assert!(e(&nav2d, 26, 7).contains("dX = 4") && e(&nav2d, 26, 7).contains("dX = 26, dU = 7"));
        assert!(e(&distance, 3, 2).contains("cost term 1 slices x[2:4]; expected 0 ≤ start < stop ≤ dX = 3"));
        let quadratic_with = |weights: Vec<f64>, action_weight: f64| CostSpec::Quadratic {
            target: vec![0.0; 4],
            state_weights: weights,
            action_weight,
        };
        assert!(
            e(&quadratic_with(vec![1.0, 1.0, -1.0, 0.0], 0.01), 4, 2)
                .contains("\"state_weights\"[2] is -1; expected a finite number ≥ 0")
        );
        assert!(e(&quadratic_with(vec![1.0; 4], f64::NAN), 4, 2).contains("\"action_weight\" is NaN"));
        let term = DistanceTerm { name: Some("tip_offset".into()), start: 0, stop: 2, w: 1.0, v: 1.0, alpha: 0.0 };
        let d = CostSpec::Distance { terms: vec![term], action_weight: 0.0 };
        assert!(
            e(&d, 4, 2).contains("cost term 0 (\"tip_offset\") field \"alpha\" is 0; expected a finite number > 0")
        );
        let d = CostSpec::Distance { terms: vec![], action_weight: 0.0 };
        assert!(e(&d, 4, 2).contains("no terms"));
    }
}
