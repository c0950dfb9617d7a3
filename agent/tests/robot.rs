//! `gcl optimize` end to end against the simulated robot over gRPC with mutual TLS and a bearer
//! token, and a trial cut by the e-stop reporting why. The robot server runs in this process (the
//! library `gymwire robot serve` is made of); `gcl` runs as its own process, as a user runs it.

use std::path::PathBuf;
use std::process::Command;
use std::sync::Arc;
use std::time::Duration;

use gymwire_bridge::auth::write_dev_pki;
use gymwire_bridge::{Client, ClientConfig, ClientTls, OpenOptions, ServerConfig, ServerTls, Token};
use gymwire_proto::controller::LinearGaussianController;
use gymwire_proto::rollout::{Noise, RolloutSpec};
use gymwire_proto::{Code, Dict, Registry, Value};
use gymwire_robot::config::RobotConfig;
use gymwire_robot::control::ControlLoop;
use gymwire_robot::env::RobotEnvFactory;

/// The tiny budget every `gcl` run here uses: one condition, 2 iterations × 2 samples of 10
/// steps, from a quiet start with small KL steps (the arm is real-time: 0.5 s a trial).
const TINY: [&str; 12] = [
    "--conditions",
    "0",
    "--iterations",
    "2",
    "--samples",
    "2",
    "--horizon",
    "10",
    "--init-var",
    "0.003",
    "--kl-step",
    "0.05",
];

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

struct Fixture {
    pki: PathBuf,
    address: String,
    handle: Arc<gymwire_robot::control::RobotHandle>,
    rt: tokio::runtime::Runtime,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
}

impl Drop for Fixture {
    fn drop(&mut self) {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        let _ = std::fs::remove_dir_all(&self.pki);
    }
}

/// The shipped robot config served over mTLS with a token on a free loopback port.
fn serve(tag: &str) -> Fixture {
    let pki = std::env::temp_dir().join(format!("gymwire-robot-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&pki);
    write_dev_pki(&pki, &["localhost".into(), "127.0.0.1".into()]).unwrap();
    let config = RobotConfig::load_sim(&repo().join("configs/robot.toml")).unwrap();
    let handle = Arc::new(ControlLoop::spawn_sim(config).unwrap());
    let mut registry = Registry::new();
    registry.register(Arc::new(RobotEnvFactory::new(handle.clone()).unwrap()));
    let mut sc = ServerConfig::default()
        .with_tls(Some(
            ServerTls::load(&pki.join("server.pem"), &pki.join("server.key"), Some(&pki.join("ca.pem"))).unwrap(),
        ))
        .with_token(Some(Token::read(&pki.join("token")).unwrap()));
    sc.exclusive = true;
    sc.max_num_envs = 1;
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let listener = rt.block_on(tokio::net::TcpListener::bind("127.0.0.1:0")).unwrap();
    let port = listener.local_addr().unwrap().port();
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    rt.spawn(gymwire_bridge::serve_listener(registry, sc, listener, async move {
        let _ = rx.await;
    }));
    Fixture { pki, address: format!("grpcs://127.0.0.1:{port}"), handle, rt, stop: Some(tx) }
}

impl Fixture {
    /// `gcl ARGS` with the client's credentials in the environment: the CA and client
    /// certificate always, the token when `with_token`.
    fn gcl(&self, args: &[&str], with_token: bool) -> std::process::Output {
        let p = &self.pki;
        let mut c = Command::new(env!("CARGO_BIN_EXE_gcl"));
        c.args(args)
            .env("GYMWIRE_TLS_CA", p.join("ca.pem"))
            .env("GYMWIRE_TLS_CERT", p.join("client.pem"))
            .env("GYMWIRE_TLS_KEY", p.join("client.key"))
            .env_remove("GYMWIRE_TOKEN");
        if with_token {
            c.env("GYMWIRE_TOKEN_FILE", p.join("token"));
        } else {
            c.env_remove("GYMWIRE_TOKEN_FILE");
        }
        c.output().unwrap()
    }

    fn client_config(&self) -> ClientConfig {
        let p = &self.pki;
        ClientConfig {
            tls: Some(
                ClientTls::load(&p.join("ca.pem"), Some(&p.join("client.pem")), Some(&p.join("client.key"))).unwrap(),
            ),
            token: Some(Token::read(&p.join("token")).unwrap()),
            ..ClientConfig::default().with_timeout(Duration::from_secs(60))
        }
    }
}

#[test]
fn gcl_optimize_runs_against_the_simulated_robot_over_mutual_tls() {
    let f = serve("optimize");
    let run_dir = f.pki.join("run").to_string_lossy().into_owned();
    let args = [&["optimize", "--env", &f.address][..], &TINY, &["--json", "--run-dir", &run_dir]].concat();
    let out = f.gcl(&args, true);
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("gymwire/Robot-v0") && stderr.contains("iter   1"), "{stderr}");
    let summary: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(summary["iterations"], 2);
    assert!(summary["final"]["metrics"]["distance"].as_f64().unwrap().is_finite(), "{summary}");
    // Every sample was a trial in the loop (2 iterations × 2 samples, and the final
    // evaluation's), none cut short.
    let trials = f.handle.trials_done();
    assert!(trials >= 4, "{trials} trials");
    assert_eq!(f.handle.events().aborted_trials, 0);

    // With the client certificate but without the token, nothing gets through.
    let out = f.gcl(&["optimize", "--env", &f.address, "--iterations", "1", "--horizon", "5"], false);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("bearer token"), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(f.handle.trials_done(), trials, "an unauthenticated client moved the arm");
}

#[test]
fn guided_cost_learning_runs_against_the_simulated_robot_over_mutual_tls() {
    let f = serve("gcl");
    let p = &f.pki;
    let gcl = |args: &[&str]| {
        let out = f.gcl(args, true);
        let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(out.status.success(), "gcl {args:?}: {stderr}");
        String::from_utf8_lossy(&out.stdout).into_owned()
    };
    // Demonstrations from the true cost, recorded on the robot.
    let demos = p.join("demos.safetensors");
    let demos_s = demos.to_string_lossy().into_owned();
    gcl(&[&["demos", "--env", &f.address][..], &TINY, &["--demos-per-condition", "3", "--out", &demos_s]].concat());
    // GCL from them: the learned cost, trials for its samples.
    let config = p.join("train.toml");
    std::fs::write(
        &config,
        format!(
            "env = \"{}\"\ndemos = \"demos.safetensors\"\niterations = 2\nsamples_per_condition = 2\ninit_var = 0.003\n\
             [policy]\nkl_step = 0.05\n[cost]\nhidden = [24, 24]\nfeatures = 12\n[ioc]\nsteps = 20\ndemo_batch = 3\nsample_batch = 3\n",
            f.address
        ),
    )
    .unwrap();
    let before = f.handle.trials_done();
    let run = p.join("run");
    let stdout = gcl(&["train", "--config", &config.to_string_lossy(), "--run-dir", &run.to_string_lossy(), "--json"]);
    let summary: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(summary["iterations"], 2, "{summary}");
    assert!(f.handle.trials_done() >= before + 4, "GCL's samples are trials");
    assert!(run.join("config.toml").exists() && run.join("metrics.jsonl").exists());
}

#[test]
fn an_estop_during_a_trial_stops_it_and_the_reply_says_why() {
    let f = serve("estop");
    let config = f.client_config();
    let (address, handle) = (f.address.clone(), f.handle.clone());
    f.rt.block_on(async move {
        let client = Client::connect(&address, config).await.unwrap();
        let mut s = client.open(&OpenOptions::default()).await.unwrap();
        let (dx, du, horizon) = (handle.dx(), handle.dof(), 60);
        let ctrl = LinearGaussianController::constant(horizon, dx, &vec![0.0; du], 1e-4).unwrap();
        let spec = RolloutSpec {
            reset_seed: None,
            reset_options: Dict::new().with("condition", Value::i64(0)),
            noise: Noise::Seed(1),
        };
        // Pull the e-stop 1 s into the 3 s trial.
        let h = handle.clone();
        let puller = std::thread::spawn(move || {
            let before = h.trials_done();
            while h.mode() != gymwire_robot::control::Mode::Trial {
                std::thread::sleep(Duration::from_millis(1));
            }
            std::thread::sleep(Duration::from_secs(1));
            h.estop();
            before
        });
        let t = s.rollout(horizon, Some(&ctrl), &[(spec.clone(), None)]).await.unwrap().remove(0);
        puller.join().unwrap();
        assert!(t.truncated && t.length < horizon && t.length >= 10, "length {}", t.length);
        assert_eq!(t.final_info.get("end_reason"), Some(&Value::Text("estop".into())));
        assert_eq!(t.final_info.get("steps_run").and_then(Value::scalar_f64), Some(t.length as f64));
        assert_eq!(t.states.len(), (t.length + 1) * dx);
        // Motion stays refused until re-armed.
        let e = s.reset(0, None, &Dict::new()).await.unwrap_err();
        assert_eq!(e.code(), Code::FailedPrecondition, "{e}");
        assert!(e.to_string().contains("e-stop"), "{e}");
        handle.rearm();
        std::thread::sleep(Duration::from_millis(20));
        s.reset(0, None, &Dict::new()).await.unwrap();
        s.close().await.unwrap();
    });
}
