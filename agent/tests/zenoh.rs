//! `gcl optimize` against a zenoh worker: the worker runs in this process (the library
//! `gymwire serve --zenoh` is made of), `gcl` in its own, reaching it by its liveliness key.

use std::process::Command;
use std::sync::Arc;

use gymwire_bridge::zenoh_transport::{ZenohOptions, serve_zenoh};
use gymwire_bridge::{EnvServer, ServerConfig};

#[test]
fn gcl_optimize_reaches_a_zenoh_worker_by_its_key() {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let registry = gymwire_envs::registry().only("PointMass-v0").unwrap();
    let ids = registry.ids();
    let backend = Arc::new(EnvServer::new(registry, ServerConfig::default()));
    let opts = ZenohOptions { listen: vec![endpoint.clone()], ..ZenohOptions::default() };
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let worker = rt.spawn(async move {
        serve_zenoh(backend, &ids, "agent", "w1", &opts, |k| ready_tx.send(k.keys.clone()).unwrap(), async move {
            let _ = stop_rx.await;
        })
        .await
    });
    let keys = ready_rx.recv_timeout(std::time::Duration::from_secs(30)).expect("the worker declared its token");
    assert_eq!(keys, ["gymwire/agent/PointMass-v0/w1"]);

    let out = Command::new(env!("CARGO_BIN_EXE_gcl"))
        .args(["optimize", "--env", "zenoh:gymwire/agent/**", "--iterations", "2", "--samples", "3", "--json"])
        .env("GYMWIRE_ZENOH_CONNECT", &endpoint)
        .output()
        .unwrap();
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{stderr}");
    assert!(stderr.contains("PointMass-v0 (zenoh:gymwire/agent/**)"), "{stderr}");
    let summary: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(summary["iterations"], 2);

    // Nobody under another namespace: a clear error naming the key.
    let out = Command::new(env!("CARGO_BIN_EXE_gcl"))
        .args(["optimize", "--env", "zenoh:gymwire/elsewhere/**", "--iterations", "1"])
        .env("GYMWIRE_ZENOH_CONNECT", &endpoint)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("no gymwire worker"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let _ = stop_tx.send(());
    rt.block_on(worker).unwrap().unwrap();
}
