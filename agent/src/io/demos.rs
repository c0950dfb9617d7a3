//! Demonstration files: what `gcl demos` writes and guided cost learning reads.
//!
//! # Format
//! A [safetensors](https://github.com/huggingface/safetensors) file (8-byte little-endian
//! header length, a JSON header, then the raw little-endian tensors), so that Python reads it
//! with `safetensors.numpy.load_file`, or with `gymwire.demos.load` using nothing but NumPy.
//!
//! | tensor | dtype | shape | meaning |
//! |---|---|---|---|
//! | `states` | F64 | `[N, T+1, dX]` | flattened observations `x_0 … x_T` |
//! | `actions` | F64 | `[N, T, dU]` | actions as applied (clipped to the action Box) |
//! | `commanded_actions` | F64 | `[N, T, dU]` | actions as the controller commanded them (what its density is over) |
//! | `rewards` | F64 | `[N, T]` | rewards the env reported |
//! | `noise` | F64 | `[N, T, dU]` | the standard-normal `ε_t` the controller used |
//! | `condition` | I64 | `[N]` | index into `conditions` of the metadata below |
//! | `controller_gain` | F64 | `[C, T, dU, dX]` | `K_t` of the controller of each condition |
//! | `controller_bias` | F64 | `[C, T, dU]` | `k_t` |
//! | `controller_chol` | F64 | `[C, T, dU, dU]` | lower Cholesky factor `L_t` of `Σ_t` |
//!
//! `__metadata__` (strings): `format` = `gymwire-demos`, `version` = `1`, `env_id`, `horizon`,
//! `dx`, `du`, `conditions` (JSON list of the env's condition numbers, one per controller),
//! `task` (the env's metadata JSON, which holds its cost) and `created_by`.
//!
//! The demos' controllers are the demo distribution itself (the paper's "true demo weights");
//! GCL can also fit one to the trajectories instead.

use std::path::Path;

use serde_json::Value as Json;

use crate::error::{Error, Result};
use crate::io::tensor_file::{TensorReader, TensorWriter};
use crate::policy::LinearGaussianPolicy;
use crate::sample::SampleSet;

/// The `format` field.
pub const FORMAT: &str = "gymwire-demos";
/// The `version` field this code writes and reads.
pub const VERSION: u32 = 1;

/// Demonstrations of one task: trajectories, their conditions and the controllers they came
/// from. Shapes as in the module docs, flattened row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Demos {
    /// The env they were recorded on.
    pub env_id: String,
    /// T
    pub horizon: usize,
    /// dX
    pub dx: usize,
    /// dU
    pub du: usize,
    /// The env's condition number of each controller, `[C]`.
    pub conditions: Vec<usize>,
    /// The env's metadata (task description, cost).
    pub task: serde_json::Map<String, Json>,
    /// `[N, T+1, dX]`
    pub states: Vec<f64>,
    /// `[N, T, dU]`, as applied.
    pub actions: Vec<f64>,
    /// `[N, T, dU]`, as commanded.
    pub commanded: Vec<f64>,
    /// `[N, T]`
    pub rewards: Vec<f64>,
    /// `[N, T, dU]`
    pub noise: Vec<f64>,
    /// Index into `conditions` of each trajectory, `[N]`.
    pub condition: Vec<usize>,
    /// One controller per condition.
    pub controllers: Vec<LinearGaussianPolicy>,
    /// What wrote the file.
    pub created_by: String,
}

impl Demos {
    /// N
    pub fn len(&self) -> usize {
        self.condition.len()
    }

    /// True when there are no trajectories.
    pub fn is_empty(&self) -> bool {
        self.condition.is_empty()
    }

    /// The trajectories of condition index `c` (into `conditions`) as a sample set.
    pub fn samples(&self, c: usize) -> Result<SampleSet> {
        self.validate()?;
        let (t, dx, du) = (self.horizon, self.dx, self.du);
        let idx: Vec<usize> = (0..self.len()).filter(|&i| self.condition[i] == c).collect();
        let mut states = Vec::with_capacity(idx.len() * (t + 1) * dx);
        let mut actions = Vec::with_capacity(idx.len() * t * du);
        let mut commanded = Vec::with_capacity(idx.len() * t * du);
        for &i in &idx {
            states.extend_from_slice(&self.states[i * (t + 1) * dx..(i + 1) * (t + 1) * dx]);
            actions.extend_from_slice(&self.actions[i * t * du..(i + 1) * t * du]);
            commanded.extend_from_slice(&self.commanded[i * t * du..(i + 1) * t * du]);
        }
        SampleSet::with_commanded(idx.len(), t, dx, du, states, actions, commanded)
    }

    /// Checks that every array has the size its shape says and that the indices are in range.
    pub fn validate(&self) -> Result<()> {
        let (n, t, dx, du, c) = (self.len(), self.horizon, self.dx, self.du, self.conditions.len());
        for (what, got, want) in [
            ("states", self.states.len(), n * (t + 1) * dx),
            ("actions", self.actions.len(), n * t * du),
            ("commanded actions", self.commanded.len(), n * t * du),
            ("rewards", self.rewards.len(), n * t),
            ("noise", self.noise.len(), n * t * du),
            ("controllers", self.controllers.len(), c),
        ] {
            if got != want {
                return Err(Error::dim(format!("demos {what} entries"), got, want));
            }
        }
        if let Some(i) = self.condition.iter().position(|&k| k >= c) {
            return Err(Error::InvalidArgument(format!(
                "demo {i} has condition index {}; expected < {c} (the number of controllers)",
                self.condition[i]
            )));
        }
        if let Some(p) = self.controllers.iter().find(|p| (p.horizon(), p.dx(), p.du()) != (t, dx, du)) {
            return Err(Error::InvalidArgument(format!(
                "a demo controller is for (T, dX, dU) = {:?}; the demos are {:?}",
                (p.horizon(), p.dx(), p.du()),
                (t, dx, du)
            )));
        }
        Ok(())
    }

    /// Writes the file atomically: a temporary file next to `path`, renamed over it, so a
    /// failure or a kill never leaves a half-written demos file.
    pub fn save(&self, path: &Path) -> Result<()> {
        self.validate()?;
        let (n, t, dx, du, c) = (self.len(), self.horizon, self.dx, self.du, self.conditions.len());
        let mut gain = Vec::with_capacity(c * t * du * dx);
        let mut bias = Vec::with_capacity(c * t * du);
        let mut chol = Vec::with_capacity(c * t * du * du);
        for p in &self.controllers {
            let w = p.to_controller()?;
            gain.extend_from_slice(w.gain());
            bias.extend_from_slice(w.bias());
            chol.extend_from_slice(w.chol());
        }
        let cond: Vec<i64> = self.condition.iter().map(|&k| k as i64).collect();
        let mut w = TensorWriter::new();
        w.f64("states", &[n, t + 1, dx], &self.states)
            .f64("actions", &[n, t, du], &self.actions)
            .f64("commanded_actions", &[n, t, du], &self.commanded)
            .f64("rewards", &[n, t], &self.rewards)
            .f64("noise", &[n, t, du], &self.noise)
            .i64("condition", &[n], &cond)
            .f64("controller_gain", &[c, t, du, dx], &gain)
            .f64("controller_bias", &[c, t, du], &bias)
            .f64("controller_chol", &[c, t, du, du], &chol);
        w.meta("format", FORMAT)
            .meta("version", VERSION.to_string())
            .meta("env_id", self.env_id.clone())
            .meta("horizon", t.to_string())
            .meta("dx", dx.to_string())
            .meta("du", du.to_string())
            .meta("conditions", Json::from(self.conditions.clone()).to_string())
            .meta("task", Json::Object(self.task.clone()).to_string())
            .meta("created_by", self.created_by.clone());
        w.save(path)
    }

    /// Reads and validates a demos file: the safetensors layout, the format and version, every
    /// tensor's dtype and shape against the metadata, and finiteness.
    pub fn load(path: &Path) -> Result<Demos> {
        let r = TensorReader::open(path, FORMAT)?;
        if r.meta("version")? != VERSION.to_string() {
            return Err(
                r.bad(format!("version {:?} is not supported; this gcl reads version {VERSION}", r.meta("version")?))
            );
        }
        let (t, dx, du) = (r.meta_usize("horizon")?, r.meta_usize("dx")?, r.meta_usize("du")?);
        let conditions: Vec<usize> = serde_json::from_str(r.meta("conditions")?)
            .map_err(|_| r.bad("metadata \"conditions\" is not a JSON list of condition numbers".into()))?;
        let task: serde_json::Map<String, Json> = serde_json::from_str(r.meta("task")?)
            .map_err(|_| r.bad("metadata \"task\" is not a JSON object".into()))?;
        let (cshape, cond) = r.i64("condition")?;
        if cshape.len() != 1 {
            return Err(r.bad(format!("tensor \"condition\" has shape {cshape:?}; expected [N]")));
        }
        let n = cshape[0];
        let condition: Vec<usize> = cond
            .into_iter()
            .map(|v| usize::try_from(v).map_err(|_| r.bad(format!("condition index {v} is negative"))))
            .collect::<Result<_>>()?;
        let c = conditions.len();
        let f64s = |name: &str, shape: &[usize]| r.f64(name, Some(shape)).map(|(_, v)| v);
        let (gain, bias, chol) = (
            f64s("controller_gain", &[c, t, du, dx])?,
            f64s("controller_bias", &[c, t, du])?,
            f64s("controller_chol", &[c, t, du, du])?,
        );
        let controllers = (0..c)
            .map(|k| {
                let w = gymwire_proto::controller::LinearGaussianController::new(
                    t,
                    dx,
                    du,
                    gain[k * t * du * dx..(k + 1) * t * du * dx].to_vec(),
                    bias[k * t * du..(k + 1) * t * du].to_vec(),
                    chol[k * t * du * du..(k + 1) * t * du * du].to_vec(),
                )?;
                LinearGaussianPolicy::from_controller(&w)
            })
            .collect::<Result<Vec<_>>>()
            .map_err(|e| r.bad(format!("controller: {e}")))?;
        let demos = Demos {
            env_id: r.meta("env_id")?.to_string(),
            horizon: t,
            dx,
            du,
            conditions,
            task,
            states: f64s("states", &[n, t + 1, dx])?,
            actions: f64s("actions", &[n, t, du])?,
            commanded: f64s("commanded_actions", &[n, t, du])?,
            rewards: f64s("rewards", &[n, t])?,
            noise: f64s("noise", &[n, t, du])?,
            condition,
            controllers,
            created_by: r.meta("created_by")?.to_string(),
        };
        demos.validate().map_err(|e| r.bad(e.to_string()))?;
        Ok(demos)
    }

    /// Demos from rollouts `trajs[m]` of controller `policies[m]` on condition m of `task` (the
    /// paper's way of making them: noisy rollouts of controllers optimized under the true
    /// cost); `metadata` is the env's.
    pub fn from_rollouts(
        task: &crate::algorithm::optimize::TaskInfo,
        metadata: &serde_json::Map<String, Json>,
        policies: &[&LinearGaussianPolicy],
        trajs: &[Vec<gymwire_proto::rollout::Trajectory>],
        created_by: String,
    ) -> Result<Demos> {
        let mut d = Demos {
            env_id: task.env_id.clone(),
            horizon: task.horizon,
            dx: task.dx,
            du: task.du,
            conditions: task.conditions.clone(),
            task: metadata.clone(),
            states: Vec::new(),
            actions: Vec::new(),
            commanded: Vec::new(),
            rewards: Vec::new(),
            noise: Vec::new(),
            condition: Vec::new(),
            controllers: policies.iter().map(|p| (*p).clone()).collect(),
            created_by,
        };
        for (m, ts) in trajs.iter().enumerate() {
            for tr in ts {
                d.states.extend_from_slice(&tr.states);
                d.actions.extend_from_slice(&tr.applied_actions);
                d.commanded.extend_from_slice(&tr.commanded_actions);
                d.rewards.extend_from_slice(&tr.rewards);
                d.noise.extend_from_slice(&tr.noise);
                d.condition.push(m);
            }
        }
        d.validate()?;
        Ok(d)
    }

    /// Checks that these demos are for `env_id` with (dX, dU); the error says which differs.
    pub fn check_task(&self, env_id: &str, dx: usize, du: usize) -> Result<()> {
        if self.env_id != env_id || (self.dx, self.du) != (dx, du) {
            return Err(Error::InvalidArgument(format!(
                "the demos are for {} (dX = {}, dU = {}); this run is on {env_id} (dX = {dx}, dU = {du})",
                self.env_id, self.dx, self.du
            )));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn demos() -> Demos {
        let (t, dx, du) = (3, 2, 1);
        let p = LinearGaussianPolicy::init_pd(t, &[0.5, 0.0], &[0], &[1], 2.0, 0.5, 0.3).unwrap();
        Demos {
            env_id: "PointMass-v0".into(),
            horizon: t,
            dx,
            du,
            conditions: vec![2, 3],
            task: serde_json::json!({"cost": {"type": "quadratic"}}).as_object().unwrap().clone(),
            states: (0..3 * (t + 1) * dx).map(|i| i as f64 * 0.5).collect(),
            actions: (0..3 * t * du).map(|i| -(i as f64)).collect(),
            commanded: (0..3 * t * du).map(|i| -2.0 * i as f64).collect(),
            rewards: vec![-1.0; 3 * t],
            noise: vec![0.25; 3 * t * du],
            condition: vec![0, 1, 1],
            controllers: vec![p.clone(), p],
            created_by: "test".into(),
        }
    }

    #[test]
    fn save_then_load_is_the_identity() {
        let dir = std::env::temp_dir().join(format!("gcl-demos-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("d.safetensors");
        let d = demos();
        d.save(&path).unwrap();
        let back = Demos::load(&path).unwrap();
        assert_eq!(back.states, d.states);
        assert_eq!(back.condition, d.condition);
        assert_eq!(back.conditions, d.conditions);
        assert_eq!(back.task, d.task);
        for (a, b) in back.controllers.iter().zip(&d.controllers) {
            assert!((a.covar(1) - b.covar(1)).norm() < 1e-12 && a.gain(0) == b.gain(0));
        }
        assert_eq!(back.samples(1).unwrap().len(), 2);
        assert!(back.check_task("PointMass-v0", 2, 1).is_ok());
        assert!(back.check_task("Nav2D-v0", 2, 1).unwrap_err().to_string().contains("this run is on Nav2D-v0"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn truncated_or_foreign_files_are_errors_and_failed_saves_leave_nothing() {
        let dir = std::env::temp_dir().join(format!("gcl-demos-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("d.safetensors");
        demos().save(&path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        for cut in [4, 20, bytes.len() - 8] {
            std::fs::write(&path, &bytes[..cut]).unwrap();
            let e = Demos::load(&path).unwrap_err().to_string();
            assert!(e.contains("truncated") || e.contains("not a JSON"), "cut {cut}: {e}");
        }
        // Another format's file.
        // (same length, so the header stays valid JSON of the same size)
        let at = bytes.windows(FORMAT.len()).position(|w| w == FORMAT.as_bytes()).unwrap();
        let mut other = bytes.clone();
        other[at..at + FORMAT.len()].copy_from_slice(b"other-formats");
        std::fs::write(&path, &other).unwrap();
        assert!(Demos::load(&path).unwrap_err().to_string().contains("expected \"gymwire-demos\""));
        // An inconsistent set is refused before anything is written.
        let mut d = demos();
        d.condition[0] = 7;
        let fresh = dir.join("never.safetensors");
        assert!(d.save(&fresh).unwrap_err().to_string().contains("condition index 7"));
        assert!(!fresh.exists());
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1, "no temporary file is left behind");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
