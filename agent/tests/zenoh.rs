//! `gcl optimize` against zenoh workers: two workers run in this process (the library
//! `gymwire serve --zenoh` is made of), `gcl` in its own, finding them by their liveliness keys
//! and spreading its rollouts over both through the worker pool.

use std::process::Command;
use std::sync::Arc;

use gymwire_bridge::zenoh_transport::{ZenohOptions, serve_zenoh};
use gymwire_bridge::{ServerConfig, Service};

#[test]
fn gcl_optimize_spreads_its_rollouts_over_the_zenoh_workers() {
    let free = || std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let endpoints = [format!("tcp/127.0.0.1:{}", free()), format!("tcp/127.0.0.1:{}", free())];
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let mut stops = Vec::new();
    let mut workers = Vec::new();
    for (i, endpoint) in endpoints.iter().enumerate() {
        let registry = gymwire_envs::registry().only("PointMass-v0").unwrap();
        let ids = registry.ids();
        let backend = Arc::new(Service::new(registry, ServerConfig::default()));
        let opts = ZenohOptions { listen: vec![endpoint.clone()], ..ZenohOptions::default() };
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let name = format!("w{}", i + 1);
        workers.push(rt.spawn(async move {
            serve_zenoh(backend, &ids, "agent", &name, &opts, |k| ready_tx.send(k.keys.clone()).unwrap(), async move {
                let _ = stop_rx.await;
            })
            .await
        }));
        let keys = ready_rx.recv_timeout(std::time::Duration::from_secs(30)).expect("the worker declared its token");
        assert_eq!(keys, [format!("gymwire/agent/PointMass-v0/w{}", i + 1)]);
        stops.push(stop_tx);
    }
    let endpoint = endpoints.join(","); // GYMWIRE_ZENOH_CONNECT's form, for the second run

    let out = Command::new(env!("CARGO_BIN_EXE_gcl"))
        .args(["optimize", "--env", "zenoh:gymwire/agent/**", "--iterations", "2", "--samples", "3", "--json"])
        .args(endpoints.iter().flat_map(|e| ["--connect", e.as_str()]))
        .output()
        .unwrap();
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("PointMass-v0 (zenoh:gymwire/agent/**)"), "{stderr}");
    let summary: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(summary["iterations"], 2);
    // Per condition: one probe for the initial controllers, 3 samples in each of 2 iterations,
    // 3 in the noisy evaluation, one of the means.
    let m = summary["conditions"].as_array().unwrap().len() as u64;
    let pool = &summary["pool"];
    assert_eq!(pool["rollouts"].as_u64().unwrap(), m * (1 + 2 * 3 + 3 + 1), "{pool}");
    assert_eq!(pool["duplicates_dropped"], 0, "{pool}");
    let per_worker = pool["per_worker"].as_array().unwrap();
    assert_eq!(per_worker.len(), 2, "{pool}");
    assert!(per_worker.iter().all(|w| w["rollouts"].as_u64().unwrap() > 0), "both workers ran rollouts: {pool}");

    // Nobody under another namespace: a clear error naming the key.
    let out = Command::new(env!("CARGO_BIN_EXE_gcl"))
        .args(["optimize", "--env", "zenoh:gymwire/elsewhere/**", "--iterations", "1"])
        .env("GYMWIRE_ZENOH_CONNECT", &endpoint)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("no worker was admitted"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for (stop, worker) in stops.into_iter().zip(workers) {
        let _ = stop.send(());
        rt.block_on(worker).unwrap().unwrap();
    }
}
