//! The run folder every long command writes into (`gcl optimize --run-dir`, `gcl train`, `gcl
//! experiment`): its resolved settings, one metrics line per finished iteration, checkpoints and
//! plots, each file replaced atomically, and the check that a rerun on the same folder is the
//! same run.
//!
//! A run is resumed only under the settings it was started with: the saved settings (in the
//! checkpoint, or the folder's settings file) and the current ones are compared as typed trees
//! ([`RunSettings`]), leaf by leaf, so a field added to any config struct is compared without
//! anyone listing it, and a folder written before a field existed still matches when the field is
//! at its default. Only the fields a settings type names as [`RunSettings::RESUMABLE`] (an
//! address, the iteration budget) may differ.
//!
//! `metrics.jsonl` holds the lines of the iterations the checkpoint has: a kill between the
//! metrics line and the checkpoint leaves one line more, dropped on resume.

use std::io::Write;
use std::path::{Path, PathBuf};

use serde::Serialize;
use serde::de::DeserializeOwned;
use serde_json::Value as Json;

use crate::error::{Error, Result};

/// Settings that decide a run's results, saved with it and compared on resume.
pub trait RunSettings: Serialize + DeserializeOwned {
    /// Dotted paths of the leaves (or subtrees) that may differ between a run and its resume.
    const RESUMABLE: &'static [&'static str];
    /// Subtrees computed from the rest (the loop's whole config resolved from a file's few
    /// settings): compared like the rest, but named in a refusal only when nothing else differs,
    /// so that `seed` is reported as `seed` and not also as each place it was copied to.
    const DERIVED: &'static [&'static str] = &[];
    /// What the folder holds, for messages: "a run", "an experiment".
    const WHAT: &'static str = "a run";
}

/// Writes `path` atomically: a uniquely named temporary file in the same folder, flushed to disk,
/// renamed over `path`, then the folder itself flushed so the rename survives a power cut. A kill
/// or a full disk leaves the old file or the new one, never a part of either, and no temporary
/// file behind.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let file_err = |what: &str, e: std::io::Error| Error::File {
        path: path.display().to_string(),
        reason: format!("{what}: {e}"),
    };
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let name = path.file_name().ok_or_else(|| Error::File {
        path: path.display().to_string(),
        reason: "the path has no file name; expected a file path".into(),
    })?;
    let mut prefix = std::ffi::OsString::from(".");
    prefix.push(name);
    prefix.push(".");
    let mut tmp = tempfile::Builder::new()
        .prefix(&prefix)
        .suffix(".tmp")
        .tempfile_in(dir)
        .map_err(|e| file_err("creating a temporary file beside it", e))?;
    tmp.write_all(bytes).map_err(|e| file_err("writing", e))?;
    tmp.as_file().sync_all().map_err(|e| file_err("flushing to disk", e))?;
    // On failure the temporary file is deleted when `PersistError` drops.
    tmp.persist(path).map_err(|e| file_err("renaming the temporary file over it", e.error))?;
    sync_dir(dir).map_err(|e| file_err("flushing its folder", e))
}

/// Flushes a folder's entries (the rename of [`write_atomic`]) to disk.
fn sync_dir(dir: &Path) -> std::io::Result<()> {
    std::fs::File::open(dir)?.sync_all()
}

/// Replaces the text between `<!-- MARKER:begin -->` and `<!-- MARKER:end -->` in `path`
/// (appending the markers and the text when the file has none, creating the file when it does
/// not exist). Atomic.
pub fn write_between_markers(path: &Path, marker: &str, text: &str) -> Result<()> {
    let (begin, end) = (format!("<!-- {marker}:begin -->"), format!("<!-- {marker}:end -->"));
    let old = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
        Err(e) => return Err(Error::File { path: path.display().to_string(), reason: e.to_string() }),
    };
    let block = format!("{begin}\n{text}{end}");
    let new = match (old.find(&begin), old.find(&end)) {
        (Some(b), Some(e)) if e > b => format!("{}{block}{}", &old[..b], &old[e + end.len()..]),
        _ => format!("{old}{}{block}\n", if old.is_empty() || old.ends_with('\n') { "" } else { "\n" }),
    };
    write_atomic(path, new.as_bytes())
}

/// The leaves where two settings trees differ, as dotted paths (`seed`, `policy.kl_step`),
/// skipping `ignore` (paths or prefixes of paths). A leaf present in one tree only counts as a
/// difference.
pub fn differing_paths(saved: &Json, now: &Json, ignore: &[&str]) -> Vec<String> {
    fn walk(a: Option<&Json>, b: Option<&Json>, path: &mut String, ignore: &[&str], out: &mut Vec<String>) {
        if !path.is_empty() && ignore.iter().any(|i| path == i || path.starts_with(&format!("{i}."))) {
            return;
        }
        match (a, b) {
            (Some(Json::Object(x)), Some(Json::Object(y))) => {
                let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
                for k in keys {
                    let len = path.len();
                    if !path.is_empty() {
                        path.push('.');
                    }
                    path.push_str(k);
                    walk(x.get(k.as_str()), y.get(k.as_str()), path, ignore, out);
                    path.truncate(len);
                }
            }
            (a, b) if a != b => out.push(if path.is_empty() { "(the whole settings)".into() } else { path.clone() }),
            _ => {}
        }
    }
    let mut out = Vec::new();
    walk(Some(saved), Some(now), &mut String::new(), ignore, &mut out);
    out
}

/// Serializes `(name, value)` pairs as one JSON object (`{"distance": 0.1, …}`), the shape of
/// metrics in `metrics.jsonl` and in the commands' `--json` summaries.
pub fn named_values<S: serde::Serializer>(values: &[(String, f64)], s: S) -> std::result::Result<S::Ok, S::Error> {
    use serde::ser::SerializeMap;
    let mut map = s.serialize_map(Some(values.len()))?;
    for (k, v) in values {
        map.serialize_entry(k, v)?;
    }
    map.end()
}

/// Parses settings saved as JSON or TOML text.
fn parse_settings<S: RunSettings>(text: &str) -> std::result::Result<S, String> {
    match serde_json::from_str(text) {
        Ok(s) => Ok(s),
        Err(json) => toml::from_str(text).map_err(|toml| {
            if text.trim_start().starts_with('{') { json.to_string() } else { toml.message().to_string() }
        }),
    }
}

/// The settings as a tree of JSON values (TOML's missing `None`s become absent keys, as
/// serde_json leaves `null`s: both sides go through the same path, so they compare alike).
fn tree<S: Serialize>(s: &S) -> Result<Json> {
    serde_json::to_value(s).map_err(|e| Error::InvalidArgument(format!("the settings cannot be serialized: {e}")))
}

/// A run folder being written: its path and the metrics lines of its finished iterations.
#[derive(Debug)]
pub struct RunFolder {
    dir: PathBuf,
    metrics: Vec<Json>,
}

/// The metrics file of a run folder.
pub const METRICS: &str = "metrics.jsonl";

impl RunFolder {
    /// Creates the folder (and its parents) if needed.
    pub fn create(dir: &Path) -> Result<RunFolder> {
        std::fs::create_dir_all(dir).map_err(|e| Error::File {
            path: dir.display().to_string(),
            reason: format!("cannot create the run folder: {e}"),
        })?;
        Ok(RunFolder { dir: dir.to_path_buf(), metrics: Vec::new() })
    }

    /// The folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The path of `name` in the folder.
    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    /// Refuses to continue a run started with `saved` settings (text as JSON or TOML) under
    /// `now`, naming every setting that differs outside [`RunSettings::RESUMABLE`].
    pub fn check_settings<S: RunSettings>(&self, saved: &str, now: &S) -> Result<()> {
        let refuse = |keys: Vec<String>| Error::OtherSettings {
            dir: self.dir.display().to_string(),
            what: S::WHAT,
            keys: keys.join(", "),
        };
        // Through the typed struct: fields the saved text lacks take their defaults, as they
        // would have had when it was written.
        let saved: S = parse_settings(text_or_empty(saved)).map_err(|e| refuse(vec![format!("unreadable: {e}")]))?;
        let mut keys = differing_paths(&tree(&saved)?, &tree(now)?, S::RESUMABLE);
        let derived = |k: &String| S::DERIVED.iter().any(|d| k == d || k.starts_with(&format!("{d}.")));
        if keys.iter().any(|k| !derived(k)) {
            keys.retain(|k| !derived(k));
        }
        if keys.is_empty() { Ok(()) } else { Err(refuse(keys)) }
    }

    /// Checks `now` against the settings file `name` if the folder has one, then writes `now`
    /// there (TOML for a `.toml` name, else pretty JSON).
    pub fn settings_file<S: RunSettings>(&self, name: &str, now: &S) -> Result<()> {
        let path = self.path(name);
        match std::fs::read_to_string(&path) {
            Ok(saved) => self.check_settings(&saved, now)?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(Error::File { path: path.display().to_string(), reason: e.to_string() }),
        }
        self.write_settings(name, now)
    }

    /// Writes `now` to `name` (TOML for a `.toml` name, else pretty JSON).
    pub fn write_settings<S: Serialize>(&self, name: &str, now: &S) -> Result<()> {
        let bad = |e: String| Error::InvalidArgument(format!("the settings cannot be written as {name}: {e}"));
        let text = if name.ends_with(".toml") {
            toml::to_string(now).map_err(|e| bad(e.to_string()))?
        } else {
            serde_json::to_string_pretty(now).map_err(|e| bad(e.to_string()))? + "\n"
        };
        self.write(name, text.as_bytes())
    }

    /// Keeps the metrics lines of the first `iterations` iterations (those a resumed checkpoint
    /// has) and rewrites the file with them: a fresh run passes 0.
    pub fn keep_metrics(&mut self, iterations: usize) -> Result<()> {
        let path = self.path(METRICS);
        let text = match std::fs::read_to_string(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
            Err(e) => return Err(Error::File { path: path.display().to_string(), reason: e.to_string() }),
        };
        self.metrics.clear();
        for (i, line) in text.lines().take(iterations).enumerate() {
            let v = serde_json::from_str(line).map_err(|e| Error::File {
                path: path.display().to_string(),
                reason: format!("line {} is not JSON ({e}); expected one object per iteration", i + 1),
            })?;
            self.metrics.push(v);
        }
        self.write_metrics()
    }

    /// Appends an iteration's metrics line (and rewrites the file atomically).
    pub fn push_metrics<M: Serialize>(&mut self, line: &M) -> Result<()> {
        self.metrics.push(tree(line)?);
        self.write_metrics()
    }

    /// The metrics lines so far.
    pub fn metrics(&self) -> &[Json] {
        &self.metrics
    }

    /// One number per metrics line (NaN where `f` finds none): a plot's series.
    pub fn column(&self, f: impl Fn(&Json) -> Option<f64>) -> Vec<f64> {
        self.metrics.iter().map(|m| f(m).unwrap_or(f64::NAN)).collect()
    }

    fn write_metrics(&self) -> Result<()> {
        let text: String = self.metrics.iter().map(|v| format!("{v}\n")).collect();
        self.write(METRICS, text.as_bytes())
    }

    /// Writes `name` in the folder atomically.
    pub fn write(&self, name: &str, bytes: &[u8]) -> Result<()> {
        write_atomic(&self.path(name), bytes)
    }
}

/// `{}` for empty text: settings saved before anything was set parse to the defaults.
fn text_or_empty(text: &str) -> &str {
    if text.trim().is_empty() { "{}" } else { text }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Default, Serialize, Deserialize)]
    #[serde(default, deny_unknown_fields)]
    struct Inner {
        a: f64,
        b: Option<usize>,
    }

    #[derive(Debug, Default, Serialize, Deserialize)]
    #[serde(default, deny_unknown_fields)]
    struct S {
        env: String,
        seed: u64,
        iterations: usize,
        inner: Inner,
    }

    impl RunSettings for S {
        const RESUMABLE: &'static [&'static str] = &["env", "iterations"];
        const DERIVED: &'static [&'static str] = &["inner"];
    }

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("gcl-run-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn differing_paths_name_leaves_and_skip_resumable_subtrees() {
        let a = serde_json::json!({"seed": 1, "env": "x", "inner": {"a": 1.0, "b": null}, "only_a": 3});
        let b = serde_json::json!({"seed": 2, "env": "y", "inner": {"a": 1.5, "b": null}});
        assert_eq!(differing_paths(&a, &b, &["env"]), vec!["inner.a", "only_a", "seed"]);
        assert_eq!(differing_paths(&a, &b, &["env", "inner", "seed", "only_a"]), Vec::<String>::new());
        // A prefix of a name is not a prefix of the path.
        assert_eq!(differing_paths(&a, &b, &["see", "en", "inner.a", "only_a"]), vec!["env", "seed"]);
    }

    #[test]
    fn settings_match_through_defaults_and_resumable_fields_may_change() {
        let f = RunFolder::create(&tmp("settings")).unwrap();
        let now = S { env: "grpc://a".into(), seed: 3, iterations: 10, inner: Inner { a: 0.0, b: None } };
        // Written before `inner` existed: its defaults are what that run had.
        f.check_settings(r#"{"env": "grpc://b", "seed": 3, "iterations": 4}"#, &now).unwrap();
        f.check_settings("env = \"grpc://b\"\nseed = 3\n", &now).unwrap();
        let e = f.check_settings("seed = 4\n[inner]\na = 2.0\n", &now).unwrap_err().to_string();
        assert!(e.contains("holds a run with other settings (seed)"), "{e}");
        // A derived subtree is named when it alone differs.
        let e = f.check_settings("seed = 3\n[inner]\na = 2.0\n", &now).unwrap_err().to_string();
        assert!(e.contains("holds a run with other settings (inner.a)"), "{e}");
        let e = f.check_settings("sed = 4\n", &now).unwrap_err().to_string();
        assert!(e.contains("unreadable") && e.contains("sed"), "{e}");
        // The settings file: checked, then written.
        f.settings_file("config.toml", &now).unwrap();
        f.settings_file("config.toml", &S { iterations: 99, ..now }).unwrap();
        let e = f.settings_file("config.toml", &S { seed: 5, ..S::default() }).unwrap_err().to_string();
        assert!(e.contains("(seed)"), "{e}");
        assert!(std::fs::read_to_string(f.path("config.toml")).unwrap().contains("iterations = 99"));
        std::fs::remove_dir_all(f.dir()).unwrap();
    }

    #[test]
    fn metrics_keep_the_checkpointed_iterations_only() {
        let mut f = RunFolder::create(&tmp("metrics")).unwrap();
        f.keep_metrics(0).unwrap();
        for i in 0..3 {
            f.push_metrics(&serde_json::json!({"iteration": i, "cost": i as f64 * 0.5})).unwrap();
        }
        assert_eq!(f.column(|m| m["cost"].as_f64()), vec![0.0, 0.5, 1.0]);
        let mut g = RunFolder::create(f.dir()).unwrap();
        g.keep_metrics(2).unwrap();
        assert_eq!(g.metrics().len(), 2);
        assert_eq!(std::fs::read_to_string(g.path(METRICS)).unwrap().lines().count(), 2);
        std::fs::write(g.path(METRICS), "{\"iteration\": 0}\nnot json\n").unwrap();
        let e = g.keep_metrics(2).unwrap_err().to_string();
        assert!(e.contains("line 2 is not JSON"), "{e}");
        std::fs::remove_dir_all(f.dir()).unwrap();
    }

    #[test]
    fn atomic_writes_replace_whole_files_and_leave_no_temporaries() {
        let d = tmp("atomic");
        std::fs::create_dir_all(&d).unwrap();
        let p = d.join("a.json");
        write_atomic(&p, b"one").unwrap();
        write_atomic(&p, b"two").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        assert_eq!(std::fs::read_dir(&d).unwrap().count(), 1, "no temporary file left");
        // A missing folder is an error naming the file, and nothing is created.
        let e = write_atomic(&d.join("missing/b.json"), b"x").unwrap_err().to_string();
        assert!(e.contains("missing/b.json") && e.contains("temporary"), "{e}");
        // Markers: appended, then replaced in place.
        let md = d.join("r.md");
        std::fs::write(&md, "intro\n").unwrap();
        write_between_markers(&md, "x", "first\n").unwrap();
        write_between_markers(&md, "x", "second\n").unwrap();
        assert_eq!(std::fs::read_to_string(&md).unwrap(), "intro\n<!-- x:begin -->\nsecond\n<!-- x:end -->\n");
        std::fs::remove_dir_all(&d).unwrap();
    }
}
