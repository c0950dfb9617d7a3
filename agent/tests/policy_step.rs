//! The policy step end to end: the sampler over `local:` and `grpc://`, the loop on the
//! point mass against the exact LQR optimum, and the `gcl` binary with tiny budgets.

use std::process::Command;

use gcl::algorithm::optimize::{self, OptimizeConfig, TaskInfo};
use gcl::algorithm::{AlgorithmConfig, TrajOptAlgorithm};
use gcl::cost::true_cost;
use gcl::io::demos::Demos;
use gcl::policy::LinearGaussianPolicy;
use gcl::sampler::{Sampler, SamplerOptions};
use gymwire_proto::{Dict, Value};
use nalgebra::{DMatrix, DVector};

/// Runs `f` with a native server for PointMass-v0 on a loopback port 0.
fn with_server<T>(f: impl FnOnce(String) -> T) -> T {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
    let registry = gymwire_envs::registry().only("PointMass-v0").unwrap();
    let server =
        rt.block_on(gymwire_bridge::spawn(registry, Default::default(), "127.0.0.1:0".parse().unwrap())).unwrap();
    f(server.address())
}

fn point_mass_task(sampler: &Sampler, starts: &[[f64; 4]]) -> TaskInfo {
    let (dx, du) = sampler.dims();
    let mut task = TaskInfo::new(sampler.spec(), dx, du, &OptimizeConfig::default()).unwrap();
    task.reset_options = starts.iter().map(|x| Dict::new().with("initial_state", Value::vector(&x[..]))).collect();
    task.conditions = (0..starts.len()).collect();
    task
}

#[test]
fn grpc_and_local_samplers_return_the_same_trajectories() {
    let starts = [[0.5, -0.3, 0.0, 0.0], [-0.4, 0.2, 0.1, 0.0]];
    let mut local =
        Sampler::connect("local:PointMass-v0", &SamplerOptions { parallel: 2, ..Default::default() }).unwrap();
    let task = point_mass_task(&local, &starts);
    let p = LinearGaussianPolicy::constant(task.horizon, 4, &[0.3, -0.2], 0.5).unwrap();
    let a = optimize::sample_conditions(&mut local, &task, &[&p, &p], 3, 7, Some(1)).unwrap();
    let b = with_server(|address| {
        let mut remote = Sampler::connect(&address, &SamplerOptions { parallel: 2, ..Default::default() }).unwrap();
        assert_eq!(remote.dims(), (4, 2));
        optimize::sample_conditions(&mut remote, &task, &[&p, &p], 3, 7, Some(1)).unwrap()
    });
    assert_eq!(a.len(), 2);
    for (ca, cb) in a.iter().zip(&b) {
        assert_eq!(ca.len(), 3);
        for (ta, tb) in ca.iter().zip(cb) {
            assert_eq!(ta.states, tb.states, "same seeds, same env: bit-identical states");
            assert_eq!(ta.noise, tb.noise);
        }
    }
    // Different samples of a condition get different noise; the start is the condition's.
    assert_ne!(a[0][0].noise, a[0][1].noise);
    assert_eq!(&a[1][2].states[..4], &starts[1]);
}

#[test]
fn sampler_rejects_what_it_cannot_drive() {
    let e = Sampler::connect("local:NoSuchEnv-v0", &SamplerOptions::default()).err().unwrap().to_string();
    assert!(e.contains("NoSuchEnv-v0"), "{e}");
    let e = Sampler::connect("udp://x:1", &SamplerOptions::default()).err().unwrap().to_string();
    // The address error lists every scheme the sampler takes.
    for scheme in ["grpc://", "grpcs://", "tcp://", "tls://", "unix:", "zenoh:", "dmenv://", "local:", "spawn:"] {
        assert!(e.contains(scheme), "{scheme} missing from: {e}");
    }
    let mut s = Sampler::connect("local:PointMass-v0", &SamplerOptions::default()).unwrap();
    let wrong = LinearGaussianPolicy::constant(10, 3, &[0.0, 0.0], 1.0).unwrap().to_controller().unwrap();
    let spec = gymwire_proto::rollout::RolloutSpec {
        reset_seed: Some(0),
        reset_options: Dict::new(),
        noise: gymwire_proto::rollout::Noise::Zero,
    };
    let e = s.sample(10, &[(&wrong, spec)]).unwrap_err().to_string();
    assert!(e.contains("dX = 4, dU = 2"), "{e}");
}

/// Finite-horizon discrete Riccati recursion for `Σ_t ‖p_t‖² + 0.01 ‖u_t‖²`, `t < T`: the
/// optimal cost from `x0`.
fn lqr_optimal_cost(x0: &[f64; 4], horizon: usize) -> f64 {
    let (a, b) = gymwire_envs::point_mass::dynamics_matrices();
    let (a, b) = (DMatrix::from_row_slice(4, 4, &a), DMatrix::from_row_slice(4, 2, &b));
    let q = DMatrix::from_diagonal(&DVector::from_column_slice(&[1.0, 1.0, 0.0, 0.0]));
    let r = DMatrix::identity(2, 2) * gymwire_envs::point_mass::ACTION_WEIGHT;
    let mut v = DMatrix::zeros(4, 4); // no terminal cost: x_T is not charged
    for _ in 0..horizon {
        let quu = &r + b.transpose() * &v * &b;
        let qux = b.transpose() * &v * &a;
        let k = -quu.clone().try_inverse().unwrap() * &qux;
        v = &q + a.transpose() * &v * &a + qux.transpose() * &k;
        v = (&v + v.transpose()) * 0.5;
    }
    let x = DVector::from_column_slice(x0);
    (x.transpose() * &v * &x)[(0, 0)]
}

#[test]
fn point_mass_converges_to_the_lqr_optimum() {
    // Starts inside the region where the optimal actions stay within the ±10 action box, so
    // the unconstrained LQR optimum is attainable.
    let starts = [[0.5, -0.3, 0.0, 0.0], [-0.4, 0.2, 0.0, 0.0]];
    let mut sampler = Sampler::connect("local:PointMass-v0", &SamplerOptions::default()).unwrap();
    let task = point_mass_task(&sampler, &starts);
    let cost = true_cost(sampler.spec(), 4, 2).unwrap();
    let mut config = OptimizeConfig { iterations: 15, samples_per_condition: 5, seed: 3, ..Default::default() };
    config.algorithm = AlgorithmConfig::default();
    // MaxEnt (ν = 1): the noise stays large (Σ = Q_uu⁻¹), so the samples keep exciting every
    // direction, the dynamics fit stays exact, and the controller's mean is the LQR solution.
    let policies = optimize::initial_policies(&mut sampler, &task, &config).unwrap();
    let mut alg = TrajOptAlgorithm::new(config.algorithm, policies).unwrap();
    let history = optimize::run(&mut sampler, &task, &mut alg, cost.as_ref(), &config, |_, _| Ok(())).unwrap();
    assert_eq!(history.len(), 15);
    assert!(
        history[14].cost < history[0].cost,
        "sample cost must fall: {:?}",
        history.iter().map(|h| h.cost).collect::<Vec<_>>()
    );
    let means = optimize::sample_conditions(&mut sampler, &task, &alg.policies(), 1, 0, None).unwrap();
    for (m, x0) in starts.iter().enumerate() {
        let achieved: f64 = -means[m][0].rewards.iter().sum::<f64>();
        let optimal = lqr_optimal_cost(x0, task.horizon);
        let gap = achieved / optimal - 1.0;
        eprintln!("condition {m}: mean controller cost {achieved:.6}, LQR optimum {optimal:.6}, gap {gap:.5}");
        assert!(
            (-1e-9..1e-3).contains(&gap),
            "condition {m}: mean controller cost {achieved} vs LQR optimum {optimal} (gap {gap:.4})"
        );
    }
}

#[test]
fn a_policy_step_that_fails_leaves_the_state_as_it_was() {
    let mut sampler = Sampler::connect("local:PointMass-v0", &SamplerOptions::default()).unwrap();
    let task = point_mass_task(&sampler, &[[0.5, 0.5, 0.0, 0.0]]);
    let cost = true_cost(sampler.spec(), 4, 2).unwrap();
    let config = OptimizeConfig::default();
    let policies = optimize::initial_policies(&mut sampler, &task, &config).unwrap();
    let mut alg = TrajOptAlgorithm::new(config.algorithm, policies).unwrap();
    let trajs = optimize::sample_conditions(&mut sampler, &task, &alg.policies(), 5, 0, Some(0)).unwrap();
    let mut set = gcl::sample::SampleSet::from_trajectories(&trajs[0]).unwrap();
    // A sample set of the wrong horizon, then too many sets: errors, nothing advances.
    let short = gcl::sample::SampleSet::new(2, 3, 4, 2, vec![0.0; 2 * 4 * 4], vec![0.0; 2 * 3 * 2]).unwrap();
    assert!(alg.iteration(&[short], cost.as_ref(), None).unwrap_err().to_string().contains("(T, dX, dU)"));
    assert!(alg.iteration(&[set.clone(), set.clone()], cost.as_ref(), None).is_err());
    assert_eq!(alg.iteration_count(), 0);
    let before = alg.policies()[0].clone();
    // A cost for other dimensions.
    let nav = gymwire_envs::registry().make("Nav2D-v0", None).unwrap();
    let mut spec = nav.spec().clone();
    spec.metadata = serde_json::json!({"cost": {"type": "distance", "terms": [{"start": 0, "stop": 6, "w": 1, "v": 0, "alpha": 1}], "action_weight": 0}})
        .as_object()
        .unwrap()
        .clone();
    assert!(true_cost(&spec, 4, 2).err().unwrap().to_string().contains("x[0:6]"));
    assert_eq!(alg.policies()[0], &before);
    set = gcl::sample::SampleSet::from_trajectories(&trajs[0]).unwrap();
    alg.iteration(&[set.clone()], cost.as_ref(), None).unwrap();
    assert_eq!(alg.iteration_count(), 1);
    // The shared prior's refit is timed apart from the conditions' clocks (GCL adds it to the
    // iteration's dynamics seconds); without a shared prior there is none.
    assert_eq!(alg.shared_prior_seconds(), 0.0);
    let mut shared_config = config.algorithm;
    shared_config.shared_prior = true;
    let mut shared = TrajOptAlgorithm::new(shared_config, alg.policies().into_iter().cloned().collect()).unwrap();
    shared.iteration(&[set], cost.as_ref(), None).unwrap();
    assert!(shared.shared_prior_seconds() > 0.0);
}

fn gcl_bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_gcl"))
}

#[test]
fn gcl_optimize_prints_iterations_and_a_json_summary() {
    let out = gcl_bin()
        // The README's main command, with a tiny budget.
        .args(["optimize", "--env", "local:Nav2D-v0", "--cost", "true", "--iterations", "2", "--samples", "3"])
        .args(["--conditions", "0,3", "--json"])
        .output()
        .unwrap();
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("iter   1") && stderr.contains("step_mult"), "{stderr}");
    let summary: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(summary["iterations"], 2);
    assert_eq!(summary["conditions"], serde_json::json!([0, 3]));
    assert!(summary["final"]["metrics"]["distance_to_goal"].as_f64().unwrap().is_finite());
    assert!(summary["final_mean"]["cost"].as_f64().unwrap().is_finite());
    assert_eq!(summary["history"].as_array().unwrap().len(), 2);
}

#[test]
fn gcl_demos_writes_a_file_that_loads_and_bad_runs_write_nothing() {
    let dir = std::env::temp_dir().join(format!("gcl-cli-demos-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("pm.safetensors");
    let out = gcl_bin()
        .args([
            "demos",
            "--env",
            "local:PointMass-v0",
            "--iterations",
            "2",
            "--samples",
            "3",
            "--demos-per-condition",
            "2",
        ])
        .arg("--out")
        .arg(&path)
        .arg("--run-dir")
        .arg(dir.join("run"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let d = Demos::load(&path).unwrap();
    assert_eq!((d.len(), d.conditions.len(), d.horizon, d.dx, d.du), (8, 4, 100, 4, 2));
    assert_eq!(d.env_id, "PointMass-v0");
    assert!(d.task.contains_key("cost"));
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("run/config.json")).unwrap()).unwrap();
    assert_eq!(config["config"]["algorithm"]["traj_opt"]["kl_step"], 0.2);
    assert_eq!(std::fs::read_to_string(dir.join("run/metrics.jsonl")).unwrap().lines().count(), 2);

    // An env that does not exist, an unknown condition, a missing directory: errors, no file.
    for (args, needle) in
        [(vec!["--env", "local:Nope-v0"], "Nope-v0"), (vec!["--conditions", "9"], "condition 9 does not exist")]
    {
        let bad = dir.join("bad.safetensors");
        let out = gcl_bin().args(["demos", "--iterations", "1"]).args(&args).arg("--out").arg(&bad).output().unwrap();
        assert!(!out.status.success());
        assert!(String::from_utf8_lossy(&out.stderr).contains(needle), "{}", String::from_utf8_lossy(&out.stderr));
        assert!(!bad.exists());
    }
    let out = gcl_bin().args(["demos", "--out", "/nonexistent-dir/x.safetensors"]).output().unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("does not exist"));
    std::fs::remove_dir_all(&dir).unwrap();
}

fn python() -> std::path::PathBuf {
    gymwire_conformance::python::venv_bin("python")
}

#[test]
fn python_reads_the_demos_gcl_writes() {
    let dir = std::env::temp_dir().join(format!("gcl-py-demos-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("pm.safetensors");
    let out = gcl_bin()
        .args(["demos", "--iterations", "1", "--samples", "2", "--conditions", "1,2", "--demos-per-condition", "3"])
        .arg("--out")
        .arg(&path)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let d = Demos::load(&path).unwrap();
    let script = r#"
import sys, json
import numpy as np
from gymwire.demos import load
d = load(sys.argv[1])
print(json.dumps({"env_id": d.env_id, "conditions": d.conditions, "shape": list(d.states.shape),
                  "x": float(d.states[4, 7, 2]), "k": float(d.controller_bias[1, 5, 0]),
                  "cond": d.condition.tolist(), "cost": d.task["cost"]["type"]}))
"#;
    let out = Command::new(python()).arg("-c").arg(script).arg(&path).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["env_id"], "PointMass-v0");
    assert_eq!(v["conditions"], serde_json::json!([1, 2]));
    assert_eq!(v["shape"], serde_json::json!([6, 101, 4]));
    // serde_json's default float parsing may be one ulp off Python's shortest repr.
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-15 * b.abs().max(1.0);
    assert!(close(v["x"].as_f64().unwrap(), d.states[(4 * 101 + 7) * 4 + 2]));
    assert!(close(v["k"].as_f64().unwrap(), d.controllers[1].bias(5)[0]));
    assert_eq!(v["cond"], serde_json::json!([0, 0, 0, 1, 1, 1]));
    assert_eq!(v["cost"], "quadratic");
    // Truncated: Python says so too.
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    let out = Command::new(python()).arg("-c").arg(script).arg(&path).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("truncated"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_run_directory_resumes_to_the_same_controllers_and_refuses_other_settings() {
    let base = std::env::temp_dir().join(format!("gcl-resume-{}", std::process::id()));
    let (straight, resumed) = (base.join("straight"), base.join("resumed"));
    let run = |dir: &std::path::Path, iterations: &str, extra: &[&str]| {
        gcl_bin()
            .args(["optimize", "--env", "local:PointMass-v0", "--samples", "3", "--conditions", "1,2"])
            .args(["--iterations", iterations])
            .args(extra)
            .arg("--run-dir")
            .arg(dir)
            .output()
            .unwrap()
    };
    let load = |d: &std::path::Path, shared: bool| {
        let c = AlgorithmConfig { shared_prior: shared, ..Default::default() };
        gcl::io::checkpoint::load(&d.join("checkpoint.safetensors"), c).unwrap().0
    };
    for shared in [false, true] {
        let flags: &[&str] = if shared { &["--shared-prior"] } else { &[] };
        let (s, r) = (base.join(format!("straight-{shared}")), base.join(format!("resumed-{shared}")));
        assert!(run(&s, "3", flags).status.success());
        assert!(run(&r, "2", flags).status.success());
        let out = run(&r, "3", flags);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        assert!(String::from_utf8_lossy(&out.stderr).contains("resuming after iteration 2"));
        let (a, b) = (load(&s, shared), load(&r, shared));
        assert_eq!((a.iteration_count(), b.iteration_count()), (3, 3));
        assert_eq!(
            a.shared_prior().map(|p| p.num_trajectories()),
            shared.then_some(2 * 3 * 3),
            "every condition's samples of the 3 iterations"
        );
        for (pa, pb) in a.policies().iter().zip(b.policies()) {
            assert_eq!(*pa, pb, "a resumed run computes the same controllers bit for bit (shared prior: {shared})");
        }
    }
    assert!(run(&straight, "3", &[]).status.success());
    assert!(run(&resumed, "3", &[]).status.success());
    for d in [&straight, &resumed] {
        assert_eq!(std::fs::read_to_string(d.join("metrics.jsonl")).unwrap().lines().count(), 3);
        assert!(std::fs::read(d.join("progress.png")).unwrap().starts_with(b"\x89PNG\r\n\x1a\n"));
    }
    // Other settings on the same directory: refused, naming them, and nothing is overwritten.
    let before = std::fs::read(resumed.join("checkpoint.safetensors")).unwrap();
    let out = run(&resumed, "4", &["--seed", "9"]);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("other settings (config.seed)"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(std::fs::read(resumed.join("checkpoint.safetensors")).unwrap(), before);
    // A damaged checkpoint is an error that says what to do, not a silent fresh start.
    std::fs::write(resumed.join("checkpoint.safetensors"), &before[..before.len() / 3]).unwrap();
    let out = run(&resumed, "4", &[]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("delete it or use another --run-dir"));
    std::fs::remove_dir_all(&base).unwrap();
}

#[test]
fn gcl_optimize_drives_the_python_reacher_with_the_cost_from_its_handshake() {
    // The README's remote command with a tiny budget: the task description nested under the
    // Python server's metadata gives the cost, the conditions and the metric.
    let server = gymwire_conformance::python::PythonServer::start("gymwire/Reacher3Link-v0");
    let addr = server.address();
    let out = gcl_bin()
        .args(["optimize", "--env", &addr, "--cost", "true", "--iterations", "2", "--samples", "2"])
        .args(["--conditions", "0,7", "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    let summary: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(summary["env_id"], "gymwire/Reacher3Link-v0");
    let first = summary["history"][0]["metrics"]["distance"].as_f64().unwrap();
    let last = summary["final_mean"]["metrics"]["distance"].as_f64().unwrap();
    assert!(first > 0.1 && last < first, "fingertip distance {first} → {last}");
}
