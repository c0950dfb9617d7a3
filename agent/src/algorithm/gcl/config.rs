//! The `gcl train --config FILE.toml` file: every setting of a GCL run, with defaults.
//!
//! ```toml
//! env = "local:Nav2D-v0"          # env address: local:ENV_ID or grpc://HOST:PORT
//! env_id = ""                     # the env to make on a server that serves several
//! demos = "demos.safetensors"     # relative to this file's folder
//! iterations = 15
//! samples_per_condition = 5
//! conditions = []                 # env conditions; [] = those of the demos
//! seed = 0
//! init = "zero"                   # zero | lqr | demos
//! action_model = "applied"        # applied | commanded
//! demo_density = "pooled_in_sample" # pooled | pooled_in_sample | per_condition | per_condition_in_sample | per_condition_prior | true
//! demo_model = "regression"       # regression | state_independent | auto
//! init_fit = "own_demos"          # init = "demos": own_demos | pooled_prior
//!
//! [policy]                        # the KL-constrained MaxEnt policy step
//! kl_step = 1.0
//! nu = 1.0                        # 0: no MaxEnt term
//! synthetic_cost_samples = 0      # draws from the fitted dynamics to quadratize the cost on (GPS: 100)
//!
//! [cost]                          # c = ‖A f(x) + b‖² + w_u‖u‖²
//! hidden = [40, 40]
//! features = 20
//! action_weight = 0.01
//!
//! [ioc]
//! steps = 200                     # Adam steps per iteration
//! importance_weights = true
//! [ioc.adam]
//! learning_rate = 1e-3
//! [ioc.regularization]
//! lcr_weight = 0.01
//! mono_weight = 1.0
//! mono_margin = -1.0
//! ```
//!
//! Every table refuses keys it does not know, naming the key, the nearest valid one and the
//! line. Unset `[cost]` fields take the sizes the task suggests in its handshake
//! (`cost_network`, [`NeuralCostConfig::for_task`]), known only once the env is reached.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::algorithm::gcl::{CostInput, DemoDensity, DensityModel, GclConfig, InitFit, PolicyInit, default_algorithm};
use crate::algorithm::optimize::{ActionModel, OptimizeConfig};
use crate::cost::neural::{CostInit, NeuralCostConfig};
use crate::error::{Error, Result};
use crate::ioc::IocConfig;

/// The file's top level.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Env address.
    pub env: String,
    /// Env id for a server that serves several (empty: its default).
    pub env_id: String,
    /// The demos file; relative paths are relative to the config file.
    pub demos: PathBuf,
    /// Outer iterations.
    pub iterations: usize,
    /// Rollouts per condition and iteration.
    pub samples_per_condition: usize,
    /// Env conditions to train; empty: those the demos cover.
    pub conditions: Vec<usize>,
    /// Steps per rollout; unset: the demos'.
    pub horizon: Option<usize>,
    /// Seed of θ's initialization, the rollouts and the minibatches.
    pub seed: u64,
    /// Initial controllers.
    pub init: PolicyInit,
    /// Initial action variance; unset: from the action Box.
    pub init_var: Option<f64>,
    /// Actions the dynamics fit and the cost use.
    pub action_model: ActionModel,
    /// The demo density of the importance weights.
    pub demo_density: DemoDensity,
    /// The fitted demo density's model.
    pub demo_model: DensityModel,
    /// How `init = "demos"` fits each condition's first controller.
    pub init_fit: InitFit,
    /// Environments stepped in parallel for `local:` addresses (0: one per core).
    pub parallel: usize,
    /// The policy step.
    pub policy: PolicyToml,
    /// The neural cost.
    pub cost: CostToml,
    /// The cost update.
    pub ioc: IocConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            env: "local:Nav2D-v0".into(),
            env_id: String::new(),
            demos: PathBuf::from("demos.safetensors"),
            iterations: 15,
            samples_per_condition: 5,
            conditions: Vec::new(),
            horizon: None,
            seed: 0,
            init: PolicyInit::Zero,
            init_var: None,
            action_model: ActionModel::Applied,
            demo_density: DemoDensity::PooledInSample,
            demo_model: DensityModel::Regression,
            init_fit: InitFit::OwnDemos,
            parallel: 0,
            policy: PolicyToml::default(),
            cost: CostToml::default(),
            ioc: IocConfig::default(),
        }
    }
}

/// `[policy]`: the settings of the policy step most runs touch.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyToml {
    /// ε per step (the KL bound is `kl_step · step_mult · T`).
    pub kl_step: f64,
    /// MaxEnt weight ν (1: the paper; 0: the "no MaxEnt" ablation).
    pub nu: f64,
    /// Bounds of `step_mult`.
    pub min_step_mult: f64,
    /// See `min_step_mult`.
    pub max_step_mult: f64,
    /// One dynamics prior fitted to every condition's samples.
    pub shared_prior: bool,
    /// Most GMM clusters of the dynamics prior.
    pub prior_max_clusters: usize,
    /// Regularization of the dynamics fit.
    pub dynamics_regularization: f64,
    /// Trajectories drawn from the fitted dynamics to quadratize the learned cost on, beside
    /// the real samples (GPS's IOC experiments: 100; 0: the real samples only).
    pub synthetic_cost_samples: usize,
}

impl Default for PolicyToml {
    fn default() -> Self {
        let a = default_algorithm();
        PolicyToml {
            kl_step: a.traj_opt.kl_step,
            nu: a.traj_opt.nu,
            min_step_mult: a.step_size.min_step_mult,
            max_step_mult: a.step_size.max_step_mult,
            shared_prior: a.shared_prior,
            prior_max_clusters: a.prior.max_clusters,
            dynamics_regularization: a.dynamics.regularization,
            synthetic_cost_samples: a.synthetic_cost_samples,
        }
    }
}

/// `[cost]`: unset sizes come from the task.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CostToml {
    /// Hidden widths.
    pub hidden: Option<Vec<usize>>,
    /// Feature dimension.
    pub features: Option<usize>,
    /// `w_u`; unset: the task's true action weight where its metadata has one, else 0.01.
    pub action_weight: Option<f64>,
    /// identity | random.
    pub init: Option<CostInit>,
    /// raw | scaled | standardized: what the cost reads (unset: raw).
    pub input: Option<CostInput>,
}

impl TrainConfig {
    /// Parses `text`; `origin` names it in errors.
    pub fn parse(text: &str, origin: &str) -> Result<TrainConfig> {
        toml::from_str(text).map_err(|e| Error::InvalidArgument(format!("{origin}: {}", explain(&e))))
    }

    /// Reads and parses a file, resolving `demos` against its folder.
    pub fn load(path: &Path) -> Result<TrainConfig> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| Error::File { path: path.display().to_string(), reason: e.to_string() })?;
        let mut c = Self::parse(&text, &path.display().to_string())?;
        if c.demos.is_relative() {
            c.demos = path.parent().unwrap_or(Path::new(".")).join(&c.demos);
        }
        Ok(c)
    }

    /// The loop's settings for an env with state size `dx` that suggests the learned cost's
    /// `network` (its handshake's `cost_network`, if any) and whose true cost (if known) charges
    /// `true_action_weight` per `‖u‖²`.
    pub fn gcl_config(
        &self,
        network: Option<&gymwire_proto::CostNetwork>,
        dx: usize,
        true_action_weight: Option<f64>,
    ) -> Result<GclConfig> {
        let mut algorithm = default_algorithm();
        let p = &self.policy;
        algorithm.traj_opt.kl_step = p.kl_step;
        algorithm.traj_opt.nu = p.nu;
        algorithm.step_size.min_step_mult = p.min_step_mult;
        algorithm.step_size.max_step_mult = p.max_step_mult;
        algorithm.shared_prior = p.shared_prior;
        algorithm.prior.max_clusters = p.prior_max_clusters;
        algorithm.dynamics.regularization = p.dynamics_regularization;
        algorithm.synthetic_cost_samples = p.synthetic_cost_samples;
        algorithm.synthetic_seed = self.seed;
        if !(p.kl_step > 0.0 && p.kl_step.is_finite() && p.nu >= 0.0 && p.nu.is_finite()) {
            return Err(Error::InvalidArgument(format!(
                "policy.kl_step must be > 0 and policy.nu ≥ 0, got {} and {}",
                p.kl_step, p.nu
            )));
        }
        if !(p.min_step_mult > 0.0 && p.min_step_mult <= p.max_step_mult) {
            return Err(Error::InvalidArgument(format!(
                "policy.min_step_mult must be > 0 and ≤ max_step_mult, got {} and {}",
                p.min_step_mult, p.max_step_mult
            )));
        }
        let wu = self.cost.action_weight.or(true_action_weight).unwrap_or(0.01);
        let mut cost = NeuralCostConfig::for_task(network, dx, wu);
        if let Some(h) = &self.cost.hidden {
            cost.hidden = h.clone();
        }
        if let Some(f) = self.cost.features {
            cost.features = f;
        }
        if let Some(i) = self.cost.init {
            cost.init = i;
        }
        cost.validate(dx)?;
        self.ioc.validate()?;
        if self.iterations == 0 {
            return Err(Error::InvalidArgument("iterations must be ≥ 1".into()));
        }
        Ok(GclConfig {
            run: OptimizeConfig {
                conditions: self.conditions.clone(),
                iterations: self.iterations,
                samples_per_condition: self.samples_per_condition,
                horizon: self.horizon,
                seed: self.seed,
                init: crate::algorithm::optimize::Init::Zero,
                action_model: self.action_model,
                init_var: self.init_var,
                algorithm,
            },
            init: self.init,
            cost,
            ioc: self.ioc,
            demo_density: self.demo_density,
            demo_model: self.demo_model,
            init_fit: self.init_fit,
            cost_input: self.cost.input.unwrap_or(CostInput::Raw),
            ..GclConfig::default()
        })
    }
}

/// What a `gcl train` run is checked against on resume (and saved in its checkpoints): the
/// resolved file and the loop's whole config resolved from it, so that a default changed in the
/// code between a run and its resume is noticed too. As JSON: the file's keys at the top level,
/// the loop's config under `resolved`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TrainSettings {
    /// The resolved file (every default filled in, the demos path absolute).
    pub config: TrainConfig,
    /// The loop's config made from it.
    pub resolved: GclConfig,
}

impl Serialize for TrainSettings {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        use serde::ser::Error as _;
        let mut tree = serde_json::to_value(&self.config).map_err(S::Error::custom)?;
        let resolved = serde_json::to_value(&self.resolved).map_err(S::Error::custom)?;
        match tree.as_object_mut() {
            Some(o) => o.insert("resolved".into(), resolved),
            None => return Err(S::Error::custom("the train config is not a table")),
        };
        tree.serialize(s)
    }
}

impl<'de> Deserialize<'de> for TrainSettings {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        use serde::de::Error as _;
        let mut tree = serde_json::Value::deserialize(d)?;
        let resolved = tree.as_object_mut().and_then(|o| o.remove("resolved"));
        let config = TrainConfig::deserialize(tree).map_err(D::Error::custom)?;
        let resolved = match resolved {
            Some(r) => GclConfig::deserialize(r).map_err(D::Error::custom)?,
            None => GclConfig::default(),
        };
        Ok(TrainSettings { config, resolved })
    }
}

impl crate::run::RunSettings for TrainSettings {
    const RESUMABLE: &'static [&'static str] = &["env", "iterations", "resolved.run.iterations"];
    const DERIVED: &'static [&'static str] = &["resolved"];
}

/// A TOML error with, for an unknown key, the nearest valid one.
pub(crate) fn explain(e: &toml::de::Error) -> String {
    let msg = e.message().to_string();
    let mut out = msg.clone();
    if let Some(rest) = msg.strip_prefix("unknown field `")
        && let Some((key, expected)) = rest.split_once('`')
    {
        let valid: Vec<&str> = expected.split('`').skip(1).step_by(2).collect();
        if let Some(best) = valid.iter().min_by_key(|v| edit_distance(key, v)) {
            out = format!("unknown key `{key}` (did you mean `{best}`?); valid keys here: {}", valid.join(", "));
        }
    }
    match e.span() {
        Some(span) => format!("{out} (at byte {})", span.start),
        None => out,
    }
}

/// Levenshtein distance.
fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut prev: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut cur = vec![i + 1; b.len() + 1];
        for (j, cb) in b.iter().enumerate() {
            cur[j + 1] = (prev[j] + usize::from(ca != *cb)).min(prev[j + 1] + 1).min(cur[j] + 1);
        }
        prev = cur;
    }
    prev[b.len()]
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// The first ```` ```toml ```` block of a module's `//!` docs, as a file.
    pub(crate) fn toml_example(source: &str) -> String {
        source
            .lines()
            .skip_while(|l| !l.starts_with("//! ```toml"))
            .skip(1)
            .take_while(|l| !l.starts_with("//! ```"))
            .map(|l| l.trim_start_matches("//!").trim_start().to_string() + "\n")
            .collect()
    }

    #[test]
    fn the_documented_example_parses_to_the_defaults() {
        let example = toml_example(include_str!("config.rs"));
        let c = TrainConfig::parse(&example, "example").unwrap();
        let d = TrainConfig::default();
        assert_eq!((c.iterations, c.ioc, c.policy, c.env), (d.iterations, d.ioc, d.policy, d.env));
        assert_eq!(c.cost.hidden, Some(vec![40, 40]));
    }

    #[test]
    fn a_misspelled_key_names_the_nearest_valid_key() {
        let e = TrainConfig::parse("[policy]\nkl_stpe = 0.5\n", "f.toml").unwrap_err().to_string();
        assert!(e.contains("`kl_stpe`") && e.contains("did you mean `kl_step`"), "{e}");
        let e = TrainConfig::parse("iteratons = 3\n", "f.toml").unwrap_err().to_string();
        assert!(e.contains("did you mean `iterations`"), "{e}");
        let e = TrainConfig::parse("[ioc.regularization]\nlcr = 1\n", "f.toml").unwrap_err().to_string();
        assert!(e.contains("did you mean `lcr_weight`"), "{e}");
    }

    #[test]
    fn wrong_types_and_values_are_errors() {
        assert!(TrainConfig::parse("iterations = \"many\"\n", "f").unwrap_err().to_string().contains("f:"));
        assert!(TrainConfig::parse("init = \"warm\"\n", "f").is_err());
        let c = TrainConfig::parse("[policy]\nkl_step = -1\n", "f").unwrap();
        assert!(c.gcl_config(None, 4, None).unwrap_err().to_string().contains("kl_step"));
        let c = TrainConfig::parse("[cost]\nhidden = [3]\n", "f").unwrap();
        assert!(c.gcl_config(None, 4, None).unwrap_err().to_string().contains("2·dX"));
    }

    #[test]
    fn train_settings_round_trip_through_json() {
        let config = TrainConfig::default();
        let s = TrainSettings { resolved: config.gcl_config(None, 4, None).unwrap(), config };
        let json = serde_json::to_string(&s).unwrap();
        assert!(json.contains("\"resolved\":{") && json.contains("\"min_eta\""), "{json}");
        assert_eq!(serde_json::from_str::<TrainSettings>(&json).unwrap(), s);
        // Settings saved as the file alone (TOML, before the loop's config was saved with them).
        let file_only: TrainSettings = toml::from_str(&toml::to_string(&s.config).unwrap()).unwrap();
        assert_eq!((file_only.config, file_only.resolved), (s.config.clone(), GclConfig::default()));
        assert!(serde_json::from_str::<TrainSettings>(r#"{"resolved": {"nope": 1}}"#).is_err());
    }

    #[test]
    fn cost_sizes_default_to_the_tasks_hint() {
        let c = TrainConfig::default();
        // The reacher's hint, as its handshake carries it.
        let reacher = gymwire_proto::CostNetwork { hidden: vec![24, 24], features: 100 };
        let g = c.gcl_config(Some(&reacher), 10, Some(0.5)).unwrap();
        assert_eq!((g.cost.hidden.clone(), g.cost.features, g.cost.action_weight), (vec![24, 24], 100, 0.5));
        let g = c.gcl_config(None, 10, None).unwrap();
        assert_eq!((g.cost.hidden.clone(), g.cost.features, g.cost.action_weight), (vec![20, 20], 20, 0.01));
    }
}
