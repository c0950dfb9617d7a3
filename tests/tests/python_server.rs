//! Cross-language: the conformance suite against the Python server (`gymwire-serve`, a Python
//! env behind the Rust core's service),
//! started as a subprocess from the project's virtual environment, for Reacher-v5 and the
//! paper's MuJoCo tasks; each server stops cleanly on SIGTERM. And against the Python zenoh
//! worker (`--transport zenoh`, eclipse-zenoh), reached through the Rust zenoh client.
//!
//! `scripts/test.sh` creates `.venv` before running this. The test fails (it does not skip)
//! when the venv is missing, saying how to make it.

use std::time::Duration;

use gymwire_conformance::python::PythonServer;
use gymwire_conformance::{Outcome, SuiteOptions};

fn conformance(env_id: &str) {
    let server = PythonServer::start(env_id);
    suite(env_id, &server.authority);
    server.stop();
}

/// The suite against `addr`; every check must pass, none skip (MuJoCo envs support them all).
fn suite(env_id: &str, addr: &str) {
    let addr = addr.to_string();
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
}

#[test]
fn reacher_3link_over_zenoh() {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let server = PythonServer::start_zenoh("gymwire/Reacher3Link-v0", "xlang", &endpoint);
    assert!(server.authority.starts_with("gymwire/xlang/gymwire~Reacher3Link-v0/"), "{}", server.authority);
    let opts = gymwire_bridge::zenoh_transport::ZenohOptions { connect: vec![endpoint], ..Default::default() };
    // The Rust zenoh client behind a gRPC port in this process, as `gymwire check zenoh:…` runs.
    let bridge =
        gymwire_bridge::zenoh_transport::LocalBridge::start("gymwire/xlang/**", &opts, Duration::from_secs(30))
            .unwrap();
    assert_eq!(bridge.worker(), server.authority);
    suite("gymwire/Reacher3Link-v0 over zenoh", bridge.authority());
    drop(bridge);
    server.stop();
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
