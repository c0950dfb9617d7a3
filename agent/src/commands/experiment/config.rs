//! The `gcl experiment --config FILE.toml` file: one of the paper's simulated experiments
//! (2D navigation, reaching, peg insertion), from the demonstrations to the tables.
//!
//! ```toml
//! name = "reacher"
//! env = "spawn:gymwire/Reacher3Link-v0"   # local:ENV_ID, grpc://HOST:PORT or spawn:ENV_ID
//! parallel = 4                           # env instances
//! metric = "distance"                    # the task metric of the tables (last step)
//! success = ""                           # a 0/1 metric counted as a success rate ("inserted")
//! sketch = [6, 7]                        # state entries of the trajectory sketch (fingertip − target)
//!
//! [expert]                # the demonstrations: the policy step under the true cost
//! iterations = 15
//! kl_step = 0.2
//! nu = 0.0
//! action_model = "commanded"
//! shared_prior = false
//! init = "zero"           # zero | lqr
//! conditions = []         # [] = every condition the env declares
//! demos = 20              # in all, spread over the conditions, the first get one more
//! restarts = 1            # runs from successive seeds; per condition the lowest-cost demos
//!
//! [train]                 # gcl train's settings for every GCL run (gcl::algorithm::gcl::config)
//! iterations = 15
//! conditions = [0, 3, 6, 9]   # the comparison's initial conditions
//!
//! [main]                  # the paper's Figure 2
//! seeds = 4
//! inits = ["zero", "demos"]
//! baseline_budgets = [1, 5, 10, 15]   # relative-entropy IRL: iterations' worth of samples
//! reoptimize_iterations = 15
//!
//! [ablation]              # Appendix E: full, no lcr, no mono
//! variants = ["full", "no_lcr", "no_mono"]
//! inits = ["zero", "demos"]
//! seeds = 2
//!
//! [generalization]        # the learned cost re-optimized from held-out starts
//! reoptimize_iterations = 15
//! held_out = [{ initial_state = [0.5, 1.0, -1.0] }]
//! ```
//!
//! Every table refuses keys it does not know. In `[train]`, `env`, `demos`, `init` and `seed`
//! are set by the experiment and may not be given.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::algorithm::gcl::PolicyInit;
use crate::algorithm::gcl::config::TrainConfig;
use crate::algorithm::optimize::{ActionModel, Init, OptimizeConfig};
use crate::error::{Error, Result};

/// The file's top level.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExperimentConfig {
    /// Names the run folder and the RESULTS.md section.
    pub name: String,
    /// Env address.
    pub env: String,
    /// Env instances.
    pub parallel: usize,
    /// Task metric reported (its value at the last step).
    pub metric: String,
    /// A 0/1 task metric reported as a success rate; empty for none.
    pub success: String,
    /// The two state entries of the trajectory sketch (e.g. a position); empty: no sketch.
    pub sketch: Vec<usize>,
    /// The demonstrations.
    pub expert: ExpertToml,
    /// Settings of every GCL run.
    pub train: TrainConfig,
    /// The main comparison.
    pub main: MainToml,
    /// The regularization ablation.
    pub ablation: AblationToml,
    /// Generalization to held-out starts.
    pub generalization: GeneralizationToml,
}

impl Default for ExperimentConfig {
    fn default() -> Self {
        ExperimentConfig {
            name: "nav2d".into(),
            env: "local:Nav2D-v0".into(),
            parallel: 0,
            metric: "distance_to_goal".into(),
            success: String::new(),
            sketch: vec![0, 1],
            expert: ExpertToml::default(),
            train: TrainConfig::default(),
            main: MainToml::default(),
            ablation: AblationToml::default(),
            generalization: GeneralizationToml::default(),
        }
    }
}

/// `[expert]`: the policy step under the true cost, whose final controllers' noisy rollouts
/// are the demonstrations (as the paper made them).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExpertToml {
    /// Iterations of the policy step.
    pub iterations: usize,
    /// ε per step.
    pub kl_step: f64,
    /// MaxEnt weight.
    pub nu: f64,
    /// Actions the dynamics fit uses.
    pub action_model: ActionModel,
    /// One dynamics prior for all conditions.
    pub shared_prior: bool,
    /// First controllers.
    pub init: ExpertInit,
    /// Conditions; empty: every condition the env declares.
    pub conditions: Vec<usize>,
    /// Demonstrations in all, spread over the conditions (the first ones get one more).
    pub demos: usize,
    /// Runs of the policy step from successive seeds; each condition keeps the run whose demos
    /// have the lowest true cost (`expert_demos_from`). 1: one run, as the paper.
    pub restarts: usize,
}

impl Default for ExpertToml {
    fn default() -> Self {
        ExpertToml {
            iterations: 12,
            kl_step: 1.0,
            nu: 1.0,
            action_model: ActionModel::Applied,
            shared_prior: false,
            init: ExpertInit::Lqr,
            conditions: Vec::new(),
            demos: 40,
            restarts: 1,
        }
    }
}

/// The expert's first controllers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ExpertInit {
    /// Zero mean.
    Zero,
    /// GPS `init_lqr`.
    Lqr,
}

impl ExpertToml {
    /// The policy step's settings.
    pub fn optimize_config(&self) -> OptimizeConfig {
        let mut c = OptimizeConfig {
            conditions: self.conditions.clone(),
            iterations: self.iterations,
            init: match self.init {
                ExpertInit::Zero => Init::Zero,
                ExpertInit::Lqr => Init::Lqr,
            },
            action_model: self.action_model,
            ..OptimizeConfig::default()
        };
        c.algorithm.traj_opt.kl_step = self.kl_step;
        c.algorithm.traj_opt.nu = self.nu;
        c.algorithm.shared_prior = self.shared_prior;
        c
    }

    /// How many demos each of `n` conditions gets.
    pub fn per_condition(&self, n: usize) -> Vec<usize> {
        (0..n).map(|m| self.demos / n + usize::from(m < self.demos % n)).collect()
    }
}

/// `[main]`: the paper's Figure 2 protocol.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MainToml {
    /// Runs per method (seeds 0, 1, …).
    pub seeds: usize,
    /// GCL's initializations.
    pub inits: Vec<PolicyInit>,
    /// The relative-entropy IRL baseline's sample budgets, in iterations' worth of samples
    /// (each `samples_per_condition` per condition); empty: no baseline.
    pub baseline_budgets: Vec<usize>,
    /// Iterations of the policy step that re-optimize the baseline's learned cost.
    pub reoptimize_iterations: usize,
}

impl Default for MainToml {
    fn default() -> Self {
        MainToml {
            seeds: 4,
            inits: vec![PolicyInit::Zero, PolicyInit::Demos],
            baseline_budgets: vec![1, 5, 10, 15],
            reoptimize_iterations: 15,
        }
    }
}

/// One arm of the regularization ablation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Variant {
    /// lcr and mono.
    Full,
    /// Without the local-constant-rate term.
    NoLcr,
    /// Without the monotonicity term.
    NoMono,
}

impl Variant {
    /// As in the config and the tables.
    pub fn name(self) -> &'static str {
        match self {
            Variant::Full => "full",
            Variant::NoLcr => "no_lcr",
            Variant::NoMono => "no_mono",
        }
    }

    /// `train` with this arm's regularization.
    pub fn apply(self, train: &TrainConfig) -> TrainConfig {
        let mut t = train.clone();
        match self {
            Variant::Full => {}
            Variant::NoLcr => t.ioc.regularization.lcr_weight = 0.0,
            Variant::NoMono => t.ioc.regularization.mono_weight = 0.0,
        }
        t
    }
}

/// `[ablation]`: Appendix E.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AblationToml {
    /// Arms; empty: no ablation.
    pub variants: Vec<Variant>,
    /// GCL's initializations.
    pub inits: Vec<PolicyInit>,
    /// Runs per arm (seeds 0, 1, …; those the main comparison ran are reused).
    pub seeds: usize,
}

impl Default for AblationToml {
    fn default() -> Self {
        AblationToml { variants: Vec::new(), inits: vec![PolicyInit::Zero, PolicyInit::Demos], seeds: 2 }
    }
}

/// `[generalization]`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GeneralizationToml {
    /// Iterations of the policy step under the learned cost from each held-out start.
    pub reoptimize_iterations: usize,
    /// Reset options of the held-out starts (e.g. `{ initial_state = [...] }`); empty: none.
    pub held_out: Vec<toml::Table>,
}

impl crate::run::RunSettings for ExperimentConfig {
    /// An experiment's budgets decide its numbers: nothing may change on a rerun.
    const RESUMABLE: &'static [&'static str] = &[];
    const WHAT: &'static str = "an experiment";
}

impl ExperimentConfig {
    /// Parses `text`; `origin` names it in errors.
    pub fn parse(text: &str, origin: &str) -> Result<ExperimentConfig> {
        let c: ExperimentConfig = toml::from_str(text)
            .map_err(|e| Error::InvalidArgument(format!("{origin}: {}", crate::algorithm::gcl::config::explain(&e))))?;
        c.validate().map_err(|e| Error::InvalidArgument(format!("{origin}: {e}")))?;
        Ok(c)
    }

    /// Reads and parses a file.
    pub fn load(path: &Path) -> Result<ExperimentConfig> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| Error::File { path: path.display().to_string(), reason: e.to_string() })?;
        Self::parse(&text, &path.display().to_string())
    }

    fn validate(&self) -> std::result::Result<(), String> {
        let d = TrainConfig::default();
        let t = &self.train;
        for (key, set) in [
            ("env", t.env != d.env),
            ("demos", t.demos != d.demos),
            ("init", t.init != d.init),
            ("seed", t.seed != d.seed),
        ] {
            if set {
                return Err(format!(
                    "[train] {key} is set by the experiment (env: the top-level `env`; demos: made by [expert]; \
                     init: [main] inits; seed: [main] seeds)"
                ));
            }
        }
        if self.name.is_empty() || !self.name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
            return Err(format!("name must be a non-empty word of [A-Za-z0-9_-], got {:?}", self.name));
        }
        if !(self.sketch.is_empty() || self.sketch.len() == 2) {
            return Err(format!("sketch must name two state entries (or none), got {:?}", self.sketch));
        }
        if self.metric.is_empty() {
            return Err("metric must name the task metric of the tables, e.g. \"distance\"".into());
        }
        if self.expert.demos == 0 || self.expert.iterations == 0 || self.expert.restarts == 0 {
            return Err(format!(
                "[expert] demos, iterations and restarts must be ≥ 1, got {}, {} and {}",
                self.expert.demos, self.expert.iterations, self.expert.restarts
            ));
        }
        if self.main.seeds == 0 || self.main.inits.is_empty() {
            return Err("[main] needs seeds ≥ 1 and at least one init".into());
        }
        if let Some(b) = self.main.baseline_budgets.iter().find(|&&b| b == 0 || b > self.train.iterations) {
            return Err(format!(
                "[main] baseline_budgets must lie in 1..={} ([train] iterations), got {b}",
                self.train.iterations
            ));
        }
        if !self.main.baseline_budgets.is_empty() && self.main.reoptimize_iterations == 0 {
            return Err("[main] reoptimize_iterations must be ≥ 1 with a baseline".into());
        }
        if !self.ablation.variants.is_empty() && (self.ablation.seeds == 0 || self.ablation.inits.is_empty()) {
            return Err("[ablation] needs seeds ≥ 1 and at least one init".into());
        }
        if !self.generalization.held_out.is_empty() && self.generalization.reoptimize_iterations == 0 {
            return Err("[generalization] reoptimize_iterations must be ≥ 1 with held-out starts".into());
        }
        for (i, opts) in self.generalization.held_out.iter().enumerate() {
            reset_options(opts).map_err(|e| format!("[generalization] held_out[{i}]: {e}"))?;
        }
        Ok(())
    }
}

/// A TOML table of reset options as the wire's `Dict`: integers, floats, booleans, strings and
/// arrays of numbers (sent as float64 vectors).
pub fn reset_options(t: &toml::Table) -> std::result::Result<gymwire_proto::Dict, String> {
    use gymwire_proto::Value;
    let mut d = gymwire_proto::Dict::new();
    for (k, v) in t {
        let value = match v {
            toml::Value::Integer(i) => Value::i64(*i),
            toml::Value::Float(f) => Value::f64(*f),
            toml::Value::Boolean(b) => Value::bool(*b),
            toml::Value::String(s) => Value::Text(s.clone()),
            toml::Value::Array(a) => {
                let nums: Option<Vec<f64>> =
                    a.iter().map(|x| x.as_float().or_else(|| x.as_integer().map(|i| i as f64))).collect();
                Value::vector(&nums.ok_or_else(|| format!("`{k}`: expected an array of numbers"))?)
            }
            other => {
                return Err(format!(
                    "`{k}`: a {} is not a reset option (numbers, arrays of numbers, booleans, strings)",
                    other.type_str()
                ));
            }
        };
        d.insert(k.clone(), value);
    }
    Ok(d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_documented_example_parses() {
        let example = crate::algorithm::gcl::config::tests::toml_example(include_str!("config.rs"));
        let c = ExperimentConfig::parse(&example, "example").unwrap();
        assert_eq!(c.train.conditions, vec![0, 3, 6, 9]);
        assert_eq!(c.ablation.variants, vec![Variant::Full, Variant::NoLcr, Variant::NoMono]);
        let held = reset_options(&c.generalization.held_out[0]).unwrap();
        assert_eq!(held.get("initial_state").unwrap().as_tensor().unwrap().shape(), &[3]);
        assert_eq!(c.expert.per_condition(12), [2, 2, 2, 2, 2, 2, 2, 2, 1, 1, 1, 1]);
    }

    #[test]
    fn bad_files_say_what_is_wrong() {
        let e = |s: &str| ExperimentConfig::parse(s, "f.toml").unwrap_err().to_string();
        assert!(e("[main]\nseed = 3\n").contains("did you mean `seeds`"));
        assert!(e("[train]\nenv = \"local:PointMass-v0\"\n").contains("[train] env is set by the experiment"));
        assert!(e("[train]\niterations = 4\n[main]\nbaseline_budgets = [5]\n").contains("1..=4"));
        assert!(e("[ablation]\nvariants = [\"no_lrc\"]\n").contains("no_lrc"));
        assert!(
            e("[generalization]\nreoptimize_iterations = 3\nheld_out = [{ x = [\"a\"] }]\n").contains("held_out[0]")
        );
        assert!(e("name = \"a b\"\n").contains("name must be"));
    }
}
