//! The paper's experiments (`gcl experiment --config configs/*.toml`) with tiny budgets, so the
//! shipped configs and the command cannot rot: Nav2D in-process, the reacher and the peg
//! through a `spawn:` Python server; tables, plots, RESULTS.md markers, resume and refusals.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn gcl_bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_gcl"));
    c.current_dir(workspace());
    c
}

fn workspace() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

mod common;
use common::{last_json, ok};

fn tmp(name: &str) -> PathBuf {
    common::tmp("experiment", name)
}

fn run_tiny(config: &str, dir: &Path, markdown: &Path) -> Output {
    run_tiny_jobs(config, dir, markdown, 2)
}

fn run_tiny_jobs(config: &str, dir: &Path, markdown: &Path, jobs: usize) -> Output {
    gcl_bin()
        .args(["experiment", "--config", config, "--tiny", "--json", "--jobs", &jobs.to_string(), "--run-dir"])
        .arg(dir)
        .arg("--markdown")
        .arg(markdown)
        .env("GYMWIRE_SERVE", gymwire_conformance::python::venv_bin("gymwire-serve"))
        .output()
        .unwrap()
}

fn is_png(path: &Path) -> bool {
    std::fs::read(path).is_ok_and(|b| b.starts_with(b"\x89PNG\r\n\x1a\n"))
}

/// Every part of a tiny experiment's output is there and finite.
fn check_outputs(name: &str, dir: &Path, markdown: &Path, summary: &serde_json::Value, ablation: bool) {
    assert_eq!(summary["name"], name);
    let gcl = summary["main"]["gcl"].as_array().unwrap();
    assert_eq!(gcl.len(), 2, "random and demo init");
    for g in gcl {
        let run = &g["runs"][0];
        assert!(run["score"]["samples"].as_f64().unwrap().is_finite(), "{run}");
        assert!(run["held_out"]["samples"].as_f64().unwrap().is_finite(), "{run}");
        assert_eq!(run["curve"].as_array().unwrap().len(), 3, "initial, after 1 and after 2 iterations: {run}");
    }
    // The demonstrator's own controllers, scored over many rollouts beside the demos.
    let d = &summary["demonstrator"];
    assert!(
        d["samples"].as_f64().is_some_and(f64::is_finite) && d["means"].as_f64().is_some_and(f64::is_finite),
        "{d}"
    );
    let relent = &summary["main"]["relent"][0];
    assert_eq!(relent["budgets"].as_array().unwrap().len(), 2, "{relent}");
    assert_eq!(summary["ablation"].as_array().unwrap().len(), if ablation { 6 } else { 0 });
    for f in ["distance_vs_samples.png", "cost_along_trajectories.png", "trajectories.png", "frames.png"] {
        assert!(is_png(&dir.join(f)), "{f}");
    }
    let md = std::fs::read_to_string(markdown).unwrap();
    let (begin, end) = (format!("<!-- experiment:{name}:begin -->"), format!("<!-- experiment:{name}:end -->"));
    assert!(md.contains(&begin) && md.contains(&end), "{md}");
    for part in [
        "Main comparison",
        "RelEnt IRL",
        "demos (reference)",
        "demonstrator: the demos' controllers",
        "relative to the demonstrator's expectation",
        "Generalization",
        "Claims at 95% confidence",
    ] {
        assert!(md.contains(part), "{part} missing from\n{md}");
    }
    assert_eq!(md.contains("Regularization ablation"), ablation);
    assert!(summary["peak_rss_bytes"]["agent"].as_u64().unwrap() > 0);
}

#[test]
fn nav2d_experiment_tiny_writes_its_tables_and_a_rerun_reuses_them() {
    let dir = tmp("nav2d");
    let md = dir.join("RESULTS.md");
    std::fs::write(&md, "# Results\n\nkept\n").unwrap();
    let run = dir.join("run");
    let first = last_json(&ok(&run_tiny("configs/nav2d.toml", &run, &md)));
    check_outputs("nav2d", &run, &md, &first, false);
    assert!(std::fs::read_to_string(&md).unwrap().starts_with("# Results\n\nkept\n"));
    // Rerunning finds every unit done: the same numbers, and the section replaced, not repeated.
    let again = last_json(&ok(&run_tiny("configs/nav2d.toml", &run, &md)));
    assert_eq!(first["main"], again["main"]);
    assert_eq!(std::fs::read_to_string(&md).unwrap().matches("<!-- experiment:nav2d:begin -->").count(), 1);
    // Other settings in the same folder are refused, naming the folder.
    let e = gcl_bin().args(["experiment", "--config", "configs/nav2d.toml", "--run-dir"]).arg(&run).output().unwrap();
    assert!(!e.status.success());
    assert!(String::from_utf8_lossy(&e.stderr).contains("holds an experiment with other settings"));
}

#[test]
fn a_bad_experiment_file_says_what_is_wrong() {
    let dir = tmp("bad");
    let f = dir.join("x.toml");
    std::fs::write(&f, "name = \"x\"\n[main]\nseed = 2\n").unwrap();
    let out = gcl_bin().args(["experiment", "--config"]).arg(&f).output().unwrap();
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(e.contains("did you mean `seeds`"), "{e}");
    std::fs::write(&f, "env = \"spawn:\"\n").unwrap();
    let out = gcl_bin().args(["experiment", "--config"]).arg(&f).arg("--run-dir").arg(dir.join("r")).output().unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("expected spawn:ENV_ID"));
}

#[test]
fn reacher_experiment_tiny_over_a_spawned_python_server() {
    let dir = tmp("reacher");
    let md = dir.join("RESULTS.md");
    let run = dir.join("run");
    let summary = last_json(&ok(&run_tiny("configs/reacher.toml", &run, &md)));
    check_outputs("reacher", &run, &md, &summary, true);
    assert!(summary["peak_rss_bytes"]["server"].as_u64().unwrap() > 0, "the spawned server's memory is reported");
    // Units run two at a time above; one at a time, every unit's numbers are the same (each
    // seeds its own rollouts and minibatches), the ablation's reuse of the main runs included.
    let serial = last_json(&ok(&run_tiny_jobs("configs/reacher.toml", &dir.join("serial"), &md, 1)));
    let strip = |v: &serde_json::Value| {
        let mut v = v.clone();
        strip_seconds(&mut v);
        v
    };
    assert_eq!(strip(&summary["main"]), strip(&serial["main"]));
    assert_eq!(strip(&summary["ablation"]), strip(&serial["ablation"]));
    assert_ne!(summary["ablation"], serde_json::Value::Array(Vec::new()));
}

/// `v` without its wall-clock fields (`seconds`), which depend on the schedule.
fn strip_seconds(v: &mut serde_json::Value) {
    match v {
        serde_json::Value::Object(m) => {
            m.remove("seconds");
            m.values_mut().for_each(strip_seconds);
        }
        serde_json::Value::Array(a) => a.iter_mut().for_each(strip_seconds),
        _ => {}
    }
}

#[test]
fn peg_experiment_tiny_over_a_spawned_python_server() {
    let dir = tmp("peg");
    let md = dir.join("RESULTS.md");
    let run = dir.join("run");
    let summary = last_json(&ok(&run_tiny("configs/peg.toml", &run, &md)));
    check_outputs("peg", &run, &md, &summary, true);
    let text = std::fs::read_to_string(&md).unwrap();
    assert!(text.contains("inserted (samples / means)"), "{text}");
}
