//! The conformance suite passes against the Rust server for every native env and every server
//! configuration that changes behaviour (bounds policy, instance count, message limit).

use std::time::Duration;

use gymwire_bridge::ServerConfig;
use gymwire_conformance::{Outcome, SuiteOptions};
use gymwire_proto::validate::ActionBounds;

async fn check(env_id: &str, config: ServerConfig) -> gymwire_conformance::Report {
    let registry = gymwire_envs::registry().only(env_id).unwrap();
    let server = gymwire_bridge::spawn(registry, config, "127.0.0.1:0".parse().unwrap()).await.unwrap();
    let opts = SuiteOptions { timeout: Duration::from_secs(20), ..Default::default() };
    let report =
        tokio::time::timeout(Duration::from_secs(120), gymwire_conformance::run(&server.local_addr.to_string(), opts))
            .await
            .expect("suite finished in time");
    tokio::time::timeout(Duration::from_secs(10), server.shutdown()).await.expect("shutdown in time").unwrap();
    report
}

fn assert_all_pass(report: &gymwire_conformance::Report) {
    assert!(report.passed(), "{}", report.table());
    let skipped: Vec<_> = report.checks.iter().filter(|c| matches!(c.outcome, Outcome::Skip(_))).collect();
    assert!(skipped.is_empty(), "native envs support every check:\n{}", report.table());
    assert_eq!(report.checks.len(), 20, "{}", report.table());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn point_mass_passes() {
    assert_all_pass(&check("PointMass-v0", ServerConfig::default()).await);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn nav2d_passes() {
    assert_all_pass(&check("Nav2D-v0", ServerConfig::default()).await);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn clip_policy_and_many_instances_pass() {
    let config =
        ServerConfig::default().with_action_bounds(ActionBounds::Clip).with_num_envs(4).with_max_message_bytes(1 << 20);
    let report = check("Nav2D-v0", config).await;
    assert_all_pass(&report);
    match report.outcome("out_of_bounds_action") {
        Some(Outcome::Pass(note)) => assert!(note.contains("policy clip"), "{note}"),
        other => panic!("{other:?}"),
    }
    match report.outcome("oversized_message") {
        Some(Outcome::Pass(note)) => assert!(note.contains("limit 1048576"), "{note}"),
        other => panic!("{other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unreachable_server_is_a_failed_connect_check() {
    // Bind and drop a listener so the port is (almost certainly) closed.
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let opts = SuiteOptions { timeout: Duration::from_secs(2), ..Default::default() };
    let report =
        tokio::time::timeout(Duration::from_secs(30), gymwire_conformance::run(&format!("127.0.0.1:{port}"), opts))
            .await
            .unwrap();
    assert!(!report.passed());
    assert_eq!(report.checks[0].name, "connect", "{}", report.table());
}
