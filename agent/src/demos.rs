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

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

use serde_json::{Value as Json, json};

use crate::error::{Error, Result};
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
    /// `[N, T, dU]`
    pub actions: Vec<f64>,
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
        let (t, dx, du) = (self.horizon, self.dx, self.du);
        let idx: Vec<usize> = (0..self.len()).filter(|&i| self.condition[i] == c).collect();
        let mut states = Vec::with_capacity(idx.len() * (t + 1) * dx);
        let mut actions = Vec::with_capacity(idx.len() * t * du);
        for &i in &idx {
            states.extend_from_slice(&self.states[i * (t + 1) * dx..(i + 1) * (t + 1) * dx]);
            actions.extend_from_slice(&self.actions[i * t * du..(i + 1) * t * du]);
        }
        SampleSet::new(idx.len(), t, dx, du, states, actions)
    }

    /// Checks that every array has the size its shape says and that the indices are in range.
    pub fn validate(&self) -> Result<()> {
        let (n, t, dx, du, c) = (self.len(), self.horizon, self.dx, self.du, self.conditions.len());
        for (what, got, want) in [
            ("states", self.states.len(), n * (t + 1) * dx),
            ("actions", self.actions.len(), n * t * du),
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
        let file_err = |e: std::io::Error| Error::File { path: path.display().to_string(), reason: e.to_string() };
        let (t, dx, du, c) = (self.horizon, self.dx, self.du, self.conditions.len());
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
        let n = self.len();
        let tensors: Vec<(&str, &str, Vec<usize>, Vec<u8>)> = vec![
            ("states", "F64", vec![n, t + 1, dx], f64_bytes(&self.states)),
            ("actions", "F64", vec![n, t, du], f64_bytes(&self.actions)),
            ("rewards", "F64", vec![n, t], f64_bytes(&self.rewards)),
            ("noise", "F64", vec![n, t, du], f64_bytes(&self.noise)),
            ("condition", "I64", vec![n], cond.iter().flat_map(|v| v.to_le_bytes()).collect()),
            ("controller_gain", "F64", vec![c, t, du, dx], f64_bytes(&gain)),
            ("controller_bias", "F64", vec![c, t, du], f64_bytes(&bias)),
            ("controller_chol", "F64", vec![c, t, du, du], f64_bytes(&chol)),
        ];
        let mut header = serde_json::Map::new();
        let mut offset = 0usize;
        for (name, dtype, shape, bytes) in &tensors {
            header.insert(
                name.to_string(),
                json!({"dtype": dtype, "shape": shape, "data_offsets": [offset, offset + bytes.len()]}),
            );
            offset += bytes.len();
        }
        let meta: BTreeMap<&str, String> = BTreeMap::from([
            ("format", FORMAT.to_string()),
            ("version", VERSION.to_string()),
            ("env_id", self.env_id.clone()),
            ("horizon", t.to_string()),
            ("dx", dx.to_string()),
            ("du", du.to_string()),
            ("conditions", Json::from(self.conditions.clone()).to_string()),
            ("task", Json::Object(self.task.clone()).to_string()),
            ("created_by", self.created_by.clone()),
        ]);
        header.insert("__metadata__".into(), json!(meta));
        let mut head = Json::Object(header).to_string().into_bytes();
        // safetensors pads the header with spaces so that the data starts 8-byte aligned.
        while !head.len().is_multiple_of(8) {
            head.push(b' ');
        }
        let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        let name = path.file_name().ok_or_else(|| Error::File {
            path: path.display().to_string(),
            reason: "expected a file path, e.g. demos.safetensors".into(),
        })?;
        let tmp = dir.join(format!(".{}.tmp{}", name.to_string_lossy(), std::process::id()));
        let write = || -> std::io::Result<()> {
            let mut f = std::io::BufWriter::new(std::fs::File::create(&tmp)?);
            f.write_all(&(head.len() as u64).to_le_bytes())?;
            f.write_all(&head)?;
            for (_, _, _, bytes) in &tensors {
                f.write_all(bytes)?;
            }
            f.into_inner().map_err(|e| e.into_error())?.sync_all()?;
            std::fs::rename(&tmp, path)
        };
        write().map_err(|e| {
            let _ = std::fs::remove_file(&tmp);
            file_err(e)
        })
    }

    /// Reads and validates a demos file: the safetensors layout, the format and version, every
    /// tensor's dtype and shape against the metadata, and finiteness.
    pub fn load(path: &Path) -> Result<Demos> {
        let p = path.display().to_string();
        let bad = |reason: String| Error::File { path: p.clone(), reason };
        let bytes = std::fs::read(path).map_err(|e| bad(e.to_string()))?;
        if bytes.len() < 8 {
            return Err(bad(format!(
                "{} bytes is too short for a safetensors file; the file is truncated",
                bytes.len()
            )));
        }
        let hlen = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes")) as usize;
        if hlen > bytes.len() - 8 {
            return Err(bad(format!(
                "header of {hlen} bytes does not fit in the {} bytes after the length; the file is truncated or not safetensors",
                bytes.len() - 8
            )));
        }
        let header: serde_json::Map<String, Json> = serde_json::from_slice(&bytes[8..8 + hlen])
            .map_err(|e| bad(format!("header is not a JSON object ({e}); expected a safetensors header")))?;
        let data = &bytes[8 + hlen..];
        let meta = header
            .get("__metadata__")
            .and_then(Json::as_object)
            .ok_or_else(|| bad(format!("no __metadata__; expected a {FORMAT} file written by `gcl demos`")))?;
        let field = |k: &str| -> Result<&str> {
            meta.get(k).and_then(Json::as_str).ok_or_else(|| bad(format!("metadata has no string {k:?}")))
        };
        let int = |k: &str| -> Result<usize> {
            field(k)?.parse().map_err(|_| bad(format!("metadata {k:?} is not a non-negative integer")))
        };
        if field("format")? != FORMAT {
            return Err(bad(format!("format is {:?}; expected {FORMAT:?}", field("format")?)));
        }
        if field("version")? != VERSION.to_string() {
            return Err(bad(format!(
                "version {:?} is not supported; this gcl reads version {VERSION}",
                field("version")?
            )));
        }
        let (t, dx, du) = (int("horizon")?, int("dx")?, int("du")?);
        let conditions: Vec<usize> = serde_json::from_str(field("conditions")?)
            .map_err(|_| bad("metadata \"conditions\" is not a JSON list of condition numbers".into()))?;
        let task: serde_json::Map<String, Json> =
            serde_json::from_str(field("task")?).map_err(|_| bad("metadata \"task\" is not a JSON object".into()))?;
        let tensor = |name: &str, dtype: &str| -> Result<(Vec<usize>, &[u8])> {
            let e = header.get(name).ok_or_else(|| bad(format!("tensor {name:?} is missing")))?;
            if e.get("dtype").and_then(Json::as_str) != Some(dtype) {
                return Err(bad(format!(
                    "tensor {name:?} has dtype {}; expected {dtype}",
                    e.get("dtype").unwrap_or(&Json::Null)
                )));
            }
            let shape: Vec<usize> = e
                .get("shape")
                .and_then(|s| serde_json::from_value(s.clone()).ok())
                .ok_or_else(|| bad(format!("tensor {name:?} has no valid shape")))?;
            let off: [usize; 2] = e
                .get("data_offsets")
                .and_then(|s| serde_json::from_value(s.clone()).ok())
                .ok_or_else(|| bad(format!("tensor {name:?} has no valid data_offsets")))?;
            let numel: usize = shape.iter().product();
            if off[1] < off[0] || off[1] - off[0] != numel * 8 {
                return Err(bad(format!("tensor {name:?}: offsets {off:?} do not hold {numel} 8-byte values")));
            }
            if off[1] > data.len() {
                return Err(bad(format!(
                    "tensor {name:?} ends at byte {} of the data but there are only {}; the file is truncated",
                    off[1],
                    data.len()
                )));
            }
            Ok((shape, &data[off[0]..off[1]]))
        };
        let f64s = |name: &str, want: &[usize]| -> Result<Vec<f64>> {
            let (shape, b) = tensor(name, "F64")?;
            if shape != want {
                return Err(bad(format!("tensor {name:?} has shape {shape:?}; the metadata implies {want:?}")));
            }
            let v: Vec<f64> = b.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes"))).collect();
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(bad(format!("tensor {name:?} entry {i} is {}; expected finite values", v[i])));
            }
            Ok(v)
        };
        let (cshape, cb) = tensor("condition", "I64")?;
        if cshape.len() != 1 {
            return Err(bad(format!("tensor \"condition\" has shape {cshape:?}; expected [N]")));
        }
        let n = cshape[0];
        let condition: Vec<usize> = cb
            .chunks_exact(8)
            .map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes")))
            .map(|v| usize::try_from(v).map_err(|_| bad(format!("condition index {v} is negative"))))
            .collect::<Result<_>>()?;
        let c = conditions.len();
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
            .map_err(|e| bad(format!("controller: {e}")))?;
        let demos = Demos {
            env_id: field("env_id")?.to_string(),
            horizon: t,
            dx,
            du,
            conditions,
            task,
            states: f64s("states", &[n, t + 1, dx])?,
            actions: f64s("actions", &[n, t, du])?,
            rewards: f64s("rewards", &[n, t])?,
            noise: f64s("noise", &[n, t, du])?,
            condition,
            controllers,
            created_by: field("created_by")?.to_string(),
        };
        demos.validate().map_err(|e| bad(e.to_string()))?;
        Ok(demos)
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

fn f64_bytes(v: &[f64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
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
