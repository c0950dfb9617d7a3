//! Cross-language: the conformance suite against the Python server (`gymwire-serve`, grpcio),
//! started as a subprocess from the project's virtual environment, for Reacher-v5 and the
//! paper's MuJoCo tasks; each server stops cleanly on SIGTERM.
//!
//! `scripts/test.sh` creates `.venv` before running this. The test fails (it does not skip)
//! when the venv is missing, saying how to make it.

use std::time::Duration;

use gymwire_conformance::python::PythonServer;
use gymwire_conformance::{Outcome, SuiteOptions};

fn conformance(env_id: &str) {
    let server = PythonServer::start(env_id);
    let addr = server.authority.clone();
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
