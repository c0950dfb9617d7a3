//! Cross-language: the conformance suite against the Python server (`gymwire-serve`, grpcio),
//! started as a subprocess from the project's virtual environment, for Reacher-v5 and the
//! paper's MuJoCo tasks; each server stops cleanly on SIGTERM.
//!
//! `scripts/test.sh` creates `.venv` before running this. The test fails (it does not skip)
//! when the venv is missing, saying how to make it.

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use gymwire_conformance::{Outcome, SuiteOptions};

fn gymwire_serve() -> PathBuf {
    let p = std::env::var_os("GYMWIRE_SERVE")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/gymwire-serve"));
    assert!(
        p.exists(),
        "{} not found: run ./scripts/test.sh (it creates .venv and installs envs/python), or set GYMWIRE_SERVE",
        p.display()
    );
    p
}

/// Kills the server on drop, so a failing assertion leaves no process behind.
struct Server(Child);

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn start(env_id: &str) -> (Server, String) {
    let mut child = Command::new(gymwire_serve())
        .args([env_id, "--listen", "127.0.0.1:0"])
        .env("MUJOCO_GL", "egl")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("spawn gymwire-serve");
    let stdout = child.stdout.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut line = String::new();
        let _ = BufReader::new(stdout).read_line(&mut line);
        let _ = tx.send(line);
    });
    let server = Server(child);
    let line = rx.recv_timeout(Duration::from_secs(120)).expect("gymwire-serve printed its address in time");
    let addr = line.trim().rsplit("grpc://").next().unwrap().to_string();
    assert!(addr.starts_with("127.0.0.1:"), "unexpected first line {line:?}");
    (server, addr)
}

fn stop(mut server: Server) {
    let pid = server.0.id().to_string();
    assert!(Command::new("kill").args(["-TERM", &pid]).status().unwrap().success());
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        if let Some(status) = server.0.try_wait().unwrap() {
            assert!(status.success(), "gymwire-serve exited with {status} after SIGTERM");
            return;
        }
        assert!(Instant::now() < deadline, "gymwire-serve did not stop within 30 s of SIGTERM");
        std::thread::sleep(Duration::from_millis(50));
    }
}

fn conformance(env_id: &str) {
    let (server, addr) = start(env_id);
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let opts = SuiteOptions { timeout: Duration::from_secs(60), ..Default::default() };
    let report = rt.block_on(async {
        tokio::time::timeout(Duration::from_secs(300), gymwire_conformance::run(&addr, opts))
            .await
            .expect("suite in time")
    });
    assert!(report.passed(), "{env_id}:\n{}", report.table());
    let skipped: Vec<_> =
        report.checks.iter().filter(|c| matches!(c.outcome, Outcome::Skip(_))).map(|c| c.name).collect();
    assert!(skipped.is_empty(), "{env_id}: MuJoCo envs support every check, skipped {skipped:?}\n{}", report.table());
    stop(server);
}

#[test]
fn reacher_v5() {
    conformance("Reacher-v5");
}

#[test]
fn reacher_3link() {
    conformance("gymwire/Reacher3Link-v0");
}

#[test]
fn peg_insertion() {
    conformance("gymwire/PegInsertion-v0");
}
