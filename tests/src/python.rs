//! The Python server (`gymwire-serve`) as a subprocess, for the cross-language tests of this
//! crate and of the agent.
//!
//! `scripts/test.sh` creates `.venv` before the Rust tests run. A missing venv is a test failure
//! (not a skip) that says how to make it.

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A program of the project's virtual environment (`.venv/bin/NAME` at the workspace root);
/// `GYMWIRE_SERVE` overrides the path of `gymwire-serve`, `GYMWIRE_PYTHON` that of `python`.
///
/// # Panics
/// When the program does not exist, with how to create it (this is for tests).
pub fn venv_bin(name: &str) -> PathBuf {
    let var = match name {
        "gymwire-serve" => Some("GYMWIRE_SERVE"),
        "python" => Some("GYMWIRE_PYTHON"),
        _ => None,
    };
    let p = var
        .and_then(std::env::var_os)
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin").join(name));
    assert!(
        p.exists(),
        "{} not found: run ./scripts/test.sh (it creates .venv and installs envs/python){}",
        p.display(),
        var.map(|v| format!(", or set {v}")).unwrap_or_default()
    );
    p
}

/// A running `gymwire-serve`; killed on drop, so a failing assertion leaves no process behind.
pub struct PythonServer {
    child: Child,
    /// `HOST:PORT` it listens on.
    pub authority: String,
}

impl PythonServer {
    /// `gymwire-serve ENV_ID --listen 127.0.0.1:0` (headless MuJoCo), once it has printed its
    /// address (up to 120 s: the first import of MuJoCo is slow).
    ///
    /// # Panics
    /// When it cannot start or does not print its address in time (this is for tests).
    pub fn start(env_id: &str) -> PythonServer {
        let (child, line) = Self::spawn(&[env_id, "--listen", "127.0.0.1:0"]);
        let mut server = PythonServer { child, authority: String::new() };
        server.authority = line.trim().rsplit("grpc://").next().unwrap_or_default().to_string();
        assert!(server.authority.starts_with("127.0.0.1:"), "unexpected first line {line:?}");
        server
    }

    /// `gymwire-serve ENV_ID --transport zenoh --namespace NS --listen ENDPOINT`, once it has
    /// printed its key; [`PythonServer::authority`] is then the worker's key.
    ///
    /// # Panics
    /// As [`PythonServer::start`].
    pub fn start_zenoh(env_id: &str, namespace: &str, endpoint: &str) -> PythonServer {
        let (child, line) =
            Self::spawn(&[env_id, "--transport", "zenoh", "--namespace", namespace, "--listen", endpoint]);
        let mut server = PythonServer { child, authority: String::new() };
        server.authority = line.trim().rsplit("zenoh:").next().unwrap_or_default().to_string();
        assert!(server.authority.starts_with(&format!("gymwire/{namespace}/")), "unexpected first line {line:?}");
        server
    }

    /// Starts `gymwire-serve ARGS` and waits for its first line.
    fn spawn(args: &[&str]) -> (Child, String) {
        let mut child = Command::new(venv_bin("gymwire-serve"))
            .args(args)
            .env("MUJOCO_GL", "egl")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("spawn gymwire-serve");
        let stdout = child.stdout.take().expect("piped stdout");
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut line = String::new();
            let _ = BufReader::new(stdout).read_line(&mut line);
            let _ = tx.send(line);
        });
        match rx.recv_timeout(Duration::from_secs(120)) {
            Ok(line) => (child, line),
            Err(_) => {
                let _ = child.kill();
                panic!("gymwire-serve {} printed no first line within 120 s", args.join(" "));
            }
        }
    }

    /// `grpc://HOST:PORT`.
    pub fn address(&self) -> String {
        format!("grpc://{}", self.authority)
    }

    /// Sends SIGTERM and checks that the server exits cleanly within 30 s.
    ///
    /// # Panics
    /// When it does not (this is for tests).
    pub fn stop(mut self) {
        let pid = self.child.id().to_string();
        assert!(Command::new("kill").args(["-TERM", &pid]).status().expect("run kill").success());
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            if let Some(status) = self.child.try_wait().expect("wait for gymwire-serve") {
                assert!(status.success(), "gymwire-serve exited with {status} after SIGTERM");
                return;
            }
            assert!(Instant::now() < deadline, "gymwire-serve did not stop within 30 s of SIGTERM");
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for PythonServer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
