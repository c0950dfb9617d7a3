//! Guided cost learning end to end through the `gcl` binary, with tiny budgets: the README's
//! main job (`gcl demo`), `gcl train` with its run folder, resume after a kill, `gcl eval`,
//! the consistency command, and the refusals of bad configs and checkpoints.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn gcl_bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_gcl"))
}

mod common;
use common::{last_json, ok};

fn tmp(name: &str) -> PathBuf {
    common::tmp("gcl-train", name)
}

/// Demos for PointMass conditions 0 and 1 (3 each), from `gcl demos`.
fn point_mass_demos(dir: &Path) -> PathBuf {
    let path = dir.join("demos.safetensors");
    ok(&gcl_bin()
        .args(["demos", "--env", "local:PointMass-v0", "--cost", "true", "--iterations", "4", "--samples", "3"])
        .args(["--conditions", "0,1", "--demos-per-condition", "3", "--out"])
        .arg(&path)
        .output()
        .unwrap());
    path
}

fn write_config(dir: &Path, demos: &Path, iterations: usize) -> PathBuf {
    let path = dir.join("train.toml");
    std::fs::write(
        &path,
        format!(
            "env = \"local:PointMass-v0\"\ndemos = {:?}\niterations = {iterations}\nsamples_per_condition = 3\nseed = 5\n\
             [cost]\nhidden = [8, 8]\nfeatures = 4\n[ioc]\nsteps = 15\n",
            demos.display().to_string()
        ),
    )
    .unwrap();
    path
}

#[test]
fn gcl_demo_runs_the_main_job_and_writes_its_plots() {
    let dir = tmp("demo");
    let out = gcl_bin()
        .args([
            "demo",
            "--conditions",
            "4",
            "--expert-iterations",
            "3",
            "--iterations",
            "2",
            "--ioc-steps",
            "10",
            "--json",
        ])
        .arg("--run-dir")
        .arg(&dir)
        .output()
        .unwrap();
    let stdout = ok(&out);
    let v = last_json(&stdout);
    assert_eq!((v["conditions"].as_u64(), v["iterations"].as_u64()), (Some(4), Some(2)));
    // 40 demos from the starts: two from each of the 4 here (capped by the starts).
    assert_eq!(v["demos"].as_u64(), Some(8));
    for k in ["demos", "learned_means", "learned_samples"] {
        assert!(v["distance_to_goal"][k].as_f64().is_some_and(f64::is_finite), "{k}: {v}");
    }
    assert!(stdout.contains("distance to goal"), "{stdout}");
    for f in ["demos.safetensors", "run/config.toml", "run/metrics.jsonl", "run/checkpoint.safetensors"] {
        assert!(dir.join(f).is_file(), "{f} missing");
    }
    for f in ["run/progress.png", "run/cost_map.png"] {
        let bytes = std::fs::read(dir.join(f)).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{f}");
    }
    let metrics = std::fs::read_to_string(dir.join("run/metrics.jsonl")).unwrap();
    let line: serde_json::Value = serde_json::from_str(metrics.lines().next().unwrap()).unwrap();
    for k in ["sampling", "ioc", "dynamics", "policy", "total"] {
        assert!(line["seconds"][k].as_f64().is_some(), "seconds.{k}: {line}");
    }
    assert!(line["ioc"]["last"]["total"].as_f64().is_some() && line["true_cost"].as_f64().is_some());
    // The partition estimate's effective sample size: between 1 and the background set's size.
    let p = &line["partition"];
    let (ess, m) = (p["ess"].as_f64().unwrap(), p["trajectories"].as_f64().unwrap());
    assert!((1.0 - 1e-9..=m + 1e-9).contains(&ess), "ess {ess} of {m}: {line}");
    assert_eq!(p["ess_per_condition"].as_array().map(Vec::len), Some(4), "{line}");
    assert!(stdout.contains("demo density") || String::from_utf8_lossy(&out.stderr).contains("demo density"));
}

#[test]
fn a_killed_run_resumes_to_the_same_result_as_an_uninterrupted_one() {
    let dir = tmp("resume");
    let demos = point_mass_demos(&dir);
    let config = write_config(&dir, &demos, 4);
    let whole = dir.join("whole");
    ok(&gcl_bin().arg("train").arg("--config").arg(&config).arg("--run-dir").arg(&whole).output().unwrap());

    // Kill the second run once its first iteration is on disk. The kill is the one step that
    // depends on timing: on a loaded machine the poll below can wake only after the run has
    // finished all 4 iterations. That is a kill that came too late, not a failed resume, so
    // it is tried again in a fresh folder (each try: a few hundred ms).
    let mut killed = None;
    for attempt in 0..5 {
        let dir = dir.join(format!("killed{attempt}"));
        let mut child = gcl_bin()
            .arg("train")
            .arg("--config")
            .arg(&config)
            .arg("--run-dir")
            .arg(&dir)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let deadline = Instant::now() + Duration::from_secs(120);
        while Instant::now() < deadline {
            let lines = std::fs::read_to_string(dir.join("metrics.jsonl")).map(|s| s.lines().count()).unwrap_or(0);
            if lines >= 1 || child.try_wait().unwrap().is_some() {
                break;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        let _ = child.kill();
        let _ = child.wait();
        let done = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap().lines().count();
        if done < 4 {
            killed = Some(dir);
            break;
        }
        eprintln!("attempt {attempt}: the run finished ({done} iterations) before it could be killed; again");
    }
    let killed = killed.expect("five runs in a row finished before the kill landed");

    let out = ok(&gcl_bin().arg("train").arg("--resume").arg(&killed).arg("--json").output().unwrap());
    assert_eq!(last_json(&out)["iterations"].as_u64(), Some(4));
    // The same state, byte for byte: θ, Adam, controllers, priors, background samples.
    let a = std::fs::read(whole.join("checkpoint.safetensors")).unwrap();
    let b = std::fs::read(killed.join("checkpoint.safetensors")).unwrap();
    assert!(a == b, "checkpoints differ after resume");
    let strip = |p: &Path| -> Vec<serde_json::Value> {
        std::fs::read_to_string(p.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .map(|l| {
                let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
                v.as_object_mut().unwrap().remove("seconds");
                v["ioc"].as_object_mut().unwrap().remove("steps_per_second");
                // Wall times differ between runs; everything else is the same run's.
                for c in v["conditions"].as_array_mut().unwrap() {
                    let c = c.as_object_mut().unwrap();
                    c.retain(|k, _| !k.ends_with("_seconds"));
                }
                v
            })
            .collect()
    };
    assert_eq!(strip(&whole), strip(&killed));

    // Killed before its first checkpoint (only the resolved config.toml on disk): --resume
    // starts it over, and it is still the same run.
    let early = dir.join("early");
    std::fs::create_dir_all(&early).unwrap();
    std::fs::copy(whole.join("config.toml"), early.join("config.toml")).unwrap();
    let out = gcl_bin().arg("train").arg("--resume").arg(&early).arg("--json").output().unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("no checkpoint yet"), "{out:?}");
    assert_eq!(last_json(&ok(&out))["iterations"].as_u64(), Some(4));
    let c = std::fs::read(early.join("checkpoint.safetensors")).unwrap();
    assert!(a == c, "a run started over from its config.toml differs");

    // gcl eval reads the run folder.
    let out = ok(&gcl_bin().arg("eval").arg(&killed).arg("--json").output().unwrap());
    let v = last_json(&out);
    assert_eq!(v["final"].as_array().map(Vec::len), Some(2));
    assert!(v["final"][0]["learned_cost"].as_f64().is_some() && v["final"][1]["true_cost"].as_f64().is_some());
}

#[test]
fn bad_configs_and_checkpoints_are_refused_with_what_was_wrong() {
    let dir = tmp("refuse");
    let demos = point_mass_demos(&dir);
    let config = write_config(&dir, &demos, 1);
    let fail = |cmd: &mut Command| -> String {
        let out = cmd.output().unwrap();
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).to_string()
    };
    // A misspelled key names the nearest valid one.
    let bad = dir.join("bad.toml");
    std::fs::write(&bad, std::fs::read_to_string(&config).unwrap().replace("steps = 15", "stpes = 15")).unwrap();
    let e = fail(gcl_bin().arg("train").arg("--config").arg(&bad).arg("--run-dir").arg(dir.join("r0")));
    assert!(e.contains("stpes") && e.contains("did you mean `steps`"), "{e}");
    assert!(!dir.join("r0").exists(), "a refused config must not create the run folder");

    let run = dir.join("run");
    ok(&gcl_bin().arg("train").arg("--config").arg(&config).arg("--run-dir").arg(&run).output().unwrap());
    let ckpt = run.join("checkpoint.safetensors");
    let good = std::fs::read(&ckpt).unwrap();
    // Changed settings are refused, naming them.
    let other = dir.join("other.toml");
    std::fs::write(&other, std::fs::read_to_string(&config).unwrap().replace("seed = 5", "seed = 6")).unwrap();
    let e = fail(gcl_bin().arg("train").arg("--config").arg(&other).arg("--run-dir").arg(&run));
    assert!(e.contains("other settings (seed)"), "{e}");
    // A truncated checkpoint.
    std::fs::write(&ckpt, &good[..good.len() / 2]).unwrap();
    let e = fail(gcl_bin().arg("train").arg("--resume").arg(&run).arg("--iterations").arg("2"));
    assert!(e.contains("checkpoint.safetensors") && e.contains("cannot be resumed"), "{e}");
    // A foreign one: a `gcl optimize` checkpoint.
    let opt = dir.join("opt");
    ok(&gcl_bin()
        .args(["optimize", "--env", "local:PointMass-v0", "--cost", "true", "--iterations", "1", "--samples", "2"])
        .arg("--run-dir")
        .arg(&opt)
        .output()
        .unwrap());
    std::fs::copy(opt.join("checkpoint.safetensors"), &ckpt).unwrap();
    let e = fail(gcl_bin().arg("train").arg("--resume").arg(&run));
    assert!(e.contains("gymwire-gcl-train-checkpoint"), "{e}");
    // Not a run folder at all.
    let e = fail(gcl_bin().arg("eval").arg(&dir));
    assert!(e.contains("not a run folder"), "{e}");
}

#[test]
fn the_consistency_command_writes_its_table() {
    let dir = tmp("consistency");
    let md = dir.join("RESULTS.md");
    std::fs::write(&md, "# Results\n\n<!-- consistency:begin -->\nold\n<!-- consistency:end -->\n\ntail\n").unwrap();
    let out = gcl_bin()
        .args(["consistency", "--seeds", "1", "--iterations", "2", "--ioc-steps", "5", "--demos-per-condition", "3"])
        .args(["--variants", "true,no_maxent", "--json", "--markdown"])
        .arg(&md)
        .output()
        .unwrap();
    let v = last_json(&ok(&out));
    let rows = v["consistency"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    assert!(rows[0]["kl"][0].as_f64().is_some_and(|k| k.is_finite() && k >= 0.0), "{v}");
    // Without MaxEnt the learned variance collapses.
    assert!(rows[1]["variance_ratio"][0].as_f64().unwrap() < rows[0]["variance_ratio"][0].as_f64().unwrap());
    let text = std::fs::read_to_string(&md).unwrap();
    assert!(text.starts_with("# Results") && text.ends_with("tail\n") && !text.contains("old"), "{text}");
    assert!(text.contains("| true |") && text.contains("| no_maxent |"), "{text}");
    let e = gcl_bin().args(["consistency", "--variants", "nope"]).output().unwrap();
    assert!(!e.status.success() && String::from_utf8_lossy(&e.stderr).contains("unknown variant"));
}

#[test]
fn controllers_initialized_from_the_demos_start_where_the_demos_are() {
    let dir = tmp("init");
    let demos = point_mass_demos(&dir);
    let base = std::fs::read_to_string(write_config(&dir, &demos, 1)).unwrap();
    let first_true_cost = |extra: &str, name: &str| -> f64 {
        let cfg = dir.join(format!("{name}.toml"));
        std::fs::write(&cfg, extra.to_string() + &base).unwrap();
        let out = ok(&gcl_bin()
            .arg("train")
            .arg("--config")
            .arg(&cfg)
            .arg("--run-dir")
            .arg(dir.join(name))
            .arg("--json")
            .output()
            .unwrap());
        last_json(&out)["history"][0]["true_cost"].as_f64().unwrap()
    };
    let zero = first_true_cost("init = \"zero\"\n", "zero");
    let fitted = first_true_cost("init = \"demos\"\ndemo_density = \"true\"\ninit_var = 0.01\n", "demos");
    // The demos reach the origin; zero-mean controllers leave the mass at its corner.
    assert!(fitted < 0.5 * zero, "first-iteration true cost: from demos {fitted}, zero {zero}");
}
