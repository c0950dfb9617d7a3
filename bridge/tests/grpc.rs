//! Transport behaviour over loopback: RemoteEnv equals the local env, session limits, idle
//! expiry, vector autoreset details, parallel rollouts, graceful shutdown.

use std::time::Duration;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use gymwire_bridge::{Client, ClientConfig, OpenOptions, RemoteEnv, ServerConfig, make_env};
use gymwire_proto::controller::LinearGaussianController;
use gymwire_proto::pb::AutoresetMode;
use gymwire_proto::rollout::{Noise, RolloutSpec, Trajectory};
use gymwire_proto::{Code, Dict, Env, Value};

const T: Duration = Duration::from_secs(20);

async fn serve(env_id: &str, config: ServerConfig) -> gymwire_bridge::RunningServer {
    let registry = gymwire_envs::registry().only(env_id).unwrap();
    gymwire_bridge::spawn(registry, config, "127.0.0.1:0".parse().unwrap()).await.unwrap()
}

fn actions(space: &gymwire_proto::Space, n: usize) -> Vec<Value> {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    (0..n).map(|_| space.sample(&mut rng)).collect()
}

#[test]
fn remote_env_equals_local_env_bit_for_bit() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let server = rt.block_on(serve("Nav2D-v0", ServerConfig::default()));
    let addr = server.local_addr.to_string();
    let mut remote = RemoteEnv::connect(&addr, &OpenOptions::default(), ClientConfig::default()).unwrap();
    let mut local = gymwire_envs::registry().make("Nav2D-v0", None).unwrap();
    let mut via_address = make_env(&format!("grpc://{addr}"), ClientConfig::default()).unwrap();
    let opts = Dict::new().with("condition", Value::i64(3));
    let r0 = remote.reset(Some(5), &opts).unwrap();
    assert_eq!(r0, local.reset(Some(5), &opts).unwrap());
    assert_eq!(r0, via_address.reset(Some(5), &opts).unwrap());
    for a in actions(&local.spec().action_space, 100) {
        let (x, y) = (remote.step(&a).unwrap(), local.step(&a).unwrap());
        assert_eq!(x, y);
        assert_eq!(x, via_address.step(&a).unwrap());
    }
    // Snapshots work through RemoteEnv too.
    let snap = remote.get_state().unwrap();
    remote.set_state(&snap).unwrap();
    remote.close();
    drop(via_address);
    rt.block_on(server.shutdown()).unwrap();
}

#[test]
fn local_addresses_make_native_envs_and_bad_ones_say_why() {
    let mut env = make_env("local:PointMass-v0", ClientConfig::default()).unwrap();
    assert_eq!(env.spec().id, "PointMass-v0");
    env.reset(Some(0), &Dict::new()).unwrap();
    let e = make_env("local:Nope-v1", ClientConfig::default()).err().unwrap().to_string();
    assert!(e.contains("available: PointMass-v0, Nav2D-v0"), "{e}");
    let e = make_env("udp://x:1", ClientConfig::default()).err().unwrap().to_string();
    assert!(
        e.contains(
            "expected grpc://HOST:PORT, grpcs://HOST:PORT (TLS), tcp://HOST:PORT, tls://HOST:PORT or unix:PATH \
             (framed), zenoh:KEYEXPR, dmenv://HOST:PORT (dm_env_rpc), local:ENV_ID or spawn:ENV_ID"
        ),
        "{e}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn session_limit_is_resource_exhausted_and_slots_free_on_close() {
    let server = serve("PointMass-v0", ServerConfig::default().with_max_sessions(2)).await;
    let client =
        Client::connect(&server.local_addr.to_string(), ClientConfig::default().with_timeout(T)).await.unwrap();
    let a = client.open(&OpenOptions::default()).await.unwrap();
    let _b = client.open_unary(&OpenOptions::default()).await.unwrap();
    let e = client.open(&OpenOptions::default()).await.err().unwrap();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e}");
    assert!(e.to_string().contains("limit"), "{e}");
    a.close().await.unwrap();
    // The closed stream's slot is released once the server task ends.
    let deadline = tokio::time::Instant::now() + T;
    loop {
        match client.open(&OpenOptions::default()).await {
            Ok(_) => break,
            Err(e) if e.code() == Code::ResourceExhausted && tokio::time::Instant::now() < deadline => {
                tokio::time::sleep(Duration::from_millis(20)).await
            }
            Err(e) => panic!("{e}"),
        }
    }
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_unary_sessions_expire() {
    let server =
        serve("PointMass-v0", ServerConfig::default().with_session_idle_timeout(Duration::from_millis(500))).await;
    let client =
        Client::connect(&server.local_addr.to_string(), ClientConfig::default().with_timeout(T)).await.unwrap();
    let mut u = client.open_unary(&OpenOptions::default()).await.unwrap();
    u.reset(0, Some(1), &Dict::new()).await.unwrap();
    tokio::time::sleep(Duration::from_millis(2000)).await;
    let e = u.reset(0, Some(1), &Dict::new()).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound, "{e}");
    assert!(e.to_string().contains("expired"), "{e}");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn same_step_autoreset_returns_the_reset_observation() {
    let server = serve("PointMass-v0", ServerConfig::default()).await;
    let client =
        Client::connect(&server.local_addr.to_string(), ClientConfig::default().with_timeout(T)).await.unwrap();
    let spec = client.handshake("").await.unwrap().spec;
    let mut v = client.open(&OpenOptions::default().num_envs(2).autoreset(AutoresetMode::SameStep)).await.unwrap();
    let mut single = client.open(&OpenOptions::default()).await.unwrap();
    v.reset_batch(None, vec![11, 12], &Dict::new(), vec![]).await.unwrap();
    single.reset(0, Some(11), &Dict::new()).await.unwrap();
    let acts = actions(&spec.action_space, 100);
    let mut last = None;
    for a in &acts {
        let batched = spec.action_space.concatenate(&[a, a]).unwrap();
        let r = v.step_batch(&batched).await.unwrap();
        let s = single.step(0, a).await.unwrap();
        last = Some((r, s));
    }
    let (r, s) = last.unwrap();
    assert!(r.truncated[0] && r.truncated[1] && s.truncated);
    // final_obs is the last observation of the episode; the returned obs is the next reset's.
    assert_eq!(r.infos[0].get("final_obs"), Some(&s.observation));
    let (next, _) = single.reset(0, None, &Dict::new()).await.unwrap();
    let obs = spec.observation_space.iterate(&r.observations, 2).unwrap();
    assert_eq!(obs[0], next);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reset_mask_leaves_other_instances_alone() {
    let server = serve("Nav2D-v0", ServerConfig::default()).await;
    let client =
        Client::connect(&server.local_addr.to_string(), ClientConfig::default().with_timeout(T)).await.unwrap();
    let spec = client.handshake("").await.unwrap().spec;
    let mut v = client.open(&OpenOptions::default().num_envs(3).autoreset(AutoresetMode::Disabled)).await.unwrap();
    let e = v.reset_batch(Some(0), vec![], &Dict::new(), vec![true, false, true]).await.unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition, "an instance never reset has no observation to keep: {e}");
    let (o1, _) = v.reset_batch(Some(0), vec![], &Dict::new(), vec![]).await.unwrap();
    let (o2, infos) = v.reset_batch(Some(100), vec![], &Dict::new(), vec![false, true, false]).await.unwrap();
    let (a, b) = (spec.observation_space.iterate(&o1, 3).unwrap(), spec.observation_space.iterate(&o2, 3).unwrap());
    assert_eq!(a[0], b[0]);
    assert_eq!(a[2], b[2]);
    assert_ne!(a[1], b[1]);
    assert!(infos[0].is_empty() && !infos[1].is_empty());
    let e = v.reset_batch(Some(0), vec![1], &Dict::new(), vec![]).await.unwrap_err();
    assert!(e.to_string().contains("1 seeds given for 3 instances"), "{e}");
    server.shutdown().await.unwrap();
}

fn strip_index(mut t: Trajectory) -> Trajectory {
    t.index = 0;
    t
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn parallel_rollouts_equal_sequential_ones_in_order() {
    let server = serve("Nav2D-v0", ServerConfig::default()).await;
    let client =
        Client::connect(&server.local_addr.to_string(), ClientConfig::default().with_timeout(T)).await.unwrap();
    let ctrl = LinearGaussianController::constant(100, 4, &[1.0, 0.5], 0.25).unwrap();
    let specs: Vec<(RolloutSpec, Option<&LinearGaussianController>)> = (0..8)
        .map(|k| {
            (
                RolloutSpec {
                    reset_seed: Some(k),
                    reset_options: Dict::new().with("condition", Value::i64(k as i64)),
                    noise: Noise::Seed(100 + k),
                },
                None,
            )
        })
        .collect();
    let mut one = client.open(&OpenOptions::default()).await.unwrap();
    let mut four = client.open(&OpenOptions::default().num_envs(4)).await.unwrap();
    let a = one.rollout(100, Some(&ctrl), &specs).await.unwrap();
    let b = four.rollout(100, Some(&ctrl), &specs).await.unwrap();
    assert_eq!(a.len(), 8);
    assert_eq!(b.iter().map(|t| t.index).collect::<Vec<_>>(), vec![0, 1, 2, 3, 0, 1, 2, 3]);
    for (x, y) in a.into_iter().zip(b) {
        assert_eq!(strip_index(x), strip_index(y));
    }
    // A controller of the wrong size is refused before anything runs, naming both sizes.
    let wrong = LinearGaussianController::constant(100, 3, &[0.0, 0.0], 1.0).unwrap();
    let e = one.rollout(100, Some(&wrong), &specs[..1]).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.to_string().contains("shape [100, 2, 4], got float64 of shape [100, 2, 3]"), "{e}");
    let e = one.rollout(101, Some(&ctrl), &specs[..1]).await.unwrap_err();
    assert!(e.to_string().contains("horizon 101 must be in 1..=100"), "{e}");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_with_an_open_session_finishes_and_the_client_sees_unavailable() {
    let server = serve("PointMass-v0", ServerConfig::default().with_shutdown_grace(Duration::from_millis(300))).await;
    let client =
        Client::connect(&server.local_addr.to_string(), ClientConfig::default().with_timeout(Duration::from_secs(5)))
            .await
            .unwrap();
    let mut s = client.open(&OpenOptions::default()).await.unwrap();
    s.reset(0, Some(0), &Dict::new()).await.unwrap();
    tokio::time::timeout(Duration::from_secs(10), server.shutdown())
        .await
        .expect("shutdown finishes despite the open session")
        .unwrap();
    let e = s.reset(0, None, &Dict::new()).await.unwrap_err();
    assert!(matches!(e.code(), Code::Unavailable | Code::Cancelled | Code::Unknown), "{e}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_that_never_answers_hits_the_client_deadline() {
    // A TCP listener that accepts and then says nothing: not even the HTTP/2 preface.
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let hold = tokio::spawn(async move {
        let mut socks = Vec::new();
        while let Ok((s, _)) = listener.accept().await {
            socks.push(s);
        }
    });
    let config = ClientConfig {
        timeout: Duration::from_millis(300),
        connect_timeout: Duration::from_millis(300),
        ..ClientConfig::default()
    };
    let t0 = std::time::Instant::now();
    let r = match Client::connect(&addr.to_string(), config).await {
        Ok(c) => c.handshake("").await.map(|_| ()).map_err(|e| e.to_string()),
        Err(e) => Err(e.to_string()),
    };
    assert!(r.is_err(), "a silent server cannot answer");
    assert!(t0.elapsed() < Duration::from_secs(5), "gave up after {:?}", t0.elapsed());
    hold.abort();
}
