//! zenoh with mutual TLS and access control, run from the sample configs in
//! `docs/zenoh-secure/` (only their `certs/` paths and the port are substituted, so the docs
//! cannot drift from what is tested): a router, a worker with CN `worker`, an agent with CN
//! `agent`, all on loopback.
//!
//! With the ACL, the agent finds the worker and uses it; a client without a certificate, or
//! with one from another CA, is refused at the TLS handshake; a CA-signed stranger, the worker's
//! own identity and an agent posing as a worker get nothing. The control test runs the same
//! identities against the same router with access control switched off, and each of them gets
//! through: what the first test sees denied is denied by the ACL, not by a broken setup.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use gymwire_bridge::zenoh_transport::{Backend, ZenohClient, ZenohOptions, serve_zenoh};
use gymwire_bridge::{BridgeError, ServerConfig, Service};
use gymwire_proto::pb::{self, session_request::Kind as Req, session_response::Kind as Resp};
use prost::Message;
use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair, KeyUsagePurpose,
};

const NS: &str = "lab";
const ENV: &str = "PointMass-v0";
/// How long a call waits for its reply: a denied query gets none and fails after this.
const CALL: Duration = Duration::from_secs(2);
/// How long a liveliness query (or a subscriber expected to stay silent) waits.
const LOOK: Duration = Duration::from_millis(800);
/// The bound on every wait for something that should happen.
const BOUND: Duration = Duration::from_secs(20);

fn key(worker: &str) -> String {
    format!("gymwire/{NS}/{ENV}/{worker}")
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A CA, certificates for the router and the identities the ACL names (`worker`, `agent`), a
/// CA-signed stranger (`intruder`) and an `agent` signed by another CA (`rogue`), in a temp
/// folder removed on drop.
struct Pki(PathBuf);

impl Pki {
    fn new(tag: &str) -> Pki {
        let dir = std::env::temp_dir().join(format!("gymwire-zenoh-sec-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let write = |name: &str, text: &str| std::fs::write(dir.join(name), text).unwrap();

        let (ca_pem, ca) = authority("gymwire zenoh test CA");
        write("ca.pem", &ca_pem);
        let (router_pem, router_key) = leaf(
            &ca,
            "router",
            vec!["127.0.0.1".into(), "localhost".into()],
            vec![ExtendedKeyUsagePurpose::ServerAuth, ExtendedKeyUsagePurpose::ClientAuth],
        );
        write("router.pem", &router_pem);
        write("router.key", &router_key);
        for cn in ["worker", "agent", "intruder"] {
            let (pem, key) = leaf(&ca, cn, vec![], vec![ExtendedKeyUsagePurpose::ClientAuth]);
            write(&format!("{cn}.pem"), &pem);
            write(&format!("{cn}.key"), &key);
        }
        let (_, other_ca) = authority("someone else's CA");
        let (pem, key) = leaf(&other_ca, "agent", vec![], vec![ExtendedKeyUsagePurpose::ClientAuth]);
        write("rogue.pem", &pem);
        write("rogue.key", &key);
        Pki(dir)
    }

    fn path(&self, file: &str) -> PathBuf {
        self.0.join(file)
    }

    /// `docs/zenoh-secure/<name>.json5` with its `certs/` paths pointing here, written here.
    fn sample(&self, name: &str) -> PathBuf {
        let docs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/zenoh-secure").join(format!("{name}.json5"));
        let text = std::fs::read_to_string(&docs).unwrap_or_else(|e| panic!("{}: {e}", docs.display()));
        assert!(text.contains("\"certs/"), "{} names no certs/ paths to substitute", docs.display());
        let out = self.path(&format!("{name}.json5"));
        std::fs::write(&out, text.replace("\"certs/", &format!("\"{}/", self.0.display()))).unwrap();
        out
    }
}

impl Drop for Pki {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn authority(cn: &str) -> (String, Issuer<'static, KeyPair>) {
    let key = KeyPair::generate().unwrap();
    let mut p = CertificateParams::new(Vec::<String>::new()).unwrap();
    p.distinguished_name.push(DnType::CommonName, cn);
    p.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    p.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign, KeyUsagePurpose::DigitalSignature];
    let pem = p.self_signed(&key).unwrap().pem();
    (pem, Issuer::new(p, key))
}

fn leaf(
    issuer: &Issuer<'static, KeyPair>,
    cn: &str,
    names: Vec<String>,
    usage: Vec<ExtendedKeyUsagePurpose>,
) -> (String, String) {
    let key = KeyPair::generate().unwrap();
    let mut p = CertificateParams::new(names).unwrap();
    p.distinguished_name.push(DnType::CommonName, cn);
    p.extended_key_usages = usage;
    (p.signed_by(&key, issuer).unwrap().pem(), key.serialize_pem())
}

/// One network: the router on a free loopback port, from `router.json5`.
struct Net {
    pki: Pki,
    endpoint: String,
    router: zenoh::Session,
}

impl Net {
    async fn start(tag: &str, acl: bool) -> Net {
        let pki = Pki::new(tag);
        let endpoint = format!("tls/127.0.0.1:{}", free_port());
        let opts = ZenohOptions {
            config_file: Some(pki.sample("router")),
            listen: vec![endpoint.clone()],
            mode: Some("router".into()),
            ..Default::default()
        };
        let mut config = opts.to_config().unwrap();
        if !acl {
            config.insert_json5("access_control/enabled", "false").unwrap();
        }
        let router = zenoh::open(config).await.unwrap();
        Net { pki, endpoint, router }
    }

    /// `docs/zenoh-secure/<sample>.json5` pointed at this router (as `--connect` does).
    fn options(&self, sample: &str) -> ZenohOptions {
        ZenohOptions {
            config_file: Some(self.pki.sample(sample)),
            connect: vec![self.endpoint.clone()],
            ..Default::default()
        }
    }

    /// `agent.json5` with another identity: the certificate `<who>.pem`, or none.
    fn config_as(&self, who: Option<&str>) -> zenoh::Config {
        let mut c = self.options("agent").to_config().unwrap();
        let s = |p: PathBuf| serde_json::to_string(p.to_str().unwrap()).unwrap();
        match who {
            Some(who) => {
                c.insert_json5("transport/link/tls/connect_certificate", &s(self.pki.path(&format!("{who}.pem"))))
                    .unwrap();
                c.insert_json5("transport/link/tls/connect_private_key", &s(self.pki.path(&format!("{who}.key"))))
                    .unwrap();
            }
            None => c.insert_json5("transport/link/tls/enable_mtls", "false").unwrap(),
        }
        c
    }

    async fn session_as(&self, who: Option<&str>) -> Result<zenoh::Session, zenoh::Error> {
        tokio::time::timeout(BOUND, zenoh::open(self.config_as(who))).await.expect("zenoh::open returned")
    }

    async fn session(&self, sample: &str) -> zenoh::Session {
        self.options(sample).open().await.unwrap()
    }

    /// A worker serving PointMass-v0 as `gymwire/lab/PointMass-v0/<name>`, from `worker.json5`.
    async fn worker(&self, name: &str) -> Worker {
        let registry = gymwire_envs::registry().only(ENV).unwrap();
        let ids = registry.ids();
        let backend = Arc::new(Service::new(registry, ServerConfig::default()));
        let opts = self.options("worker");
        let (ready_tx, ready_rx) = tokio::sync::oneshot::channel();
        let (stop, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let name = name.to_string();
        let task = tokio::spawn(async move {
            serve_zenoh(
                backend,
                &ids,
                NS,
                &name,
                &opts,
                |k| {
                    let _ = ready_tx.send(k.keys.clone());
                },
                async move {
                    let _ = stop_rx.await;
                },
            )
            .await
        });
        let keys = match tokio::time::timeout(BOUND, ready_rx).await.expect("the worker started in time") {
            Ok(keys) => keys,
            Err(_) => panic!("the worker ended before it was ready: {:?}", task.await),
        };
        Worker { keys, stop: Some(stop), task: Some(task) }
    }
}

struct Worker {
    keys: Vec<String>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: Option<tokio::task::JoinHandle<Result<(), BridgeError>>>,
}

impl Worker {
    async fn stop(mut self) {
        let _ = self.stop.take().unwrap().send(());
        let task = self.task.take().unwrap();
        tokio::time::timeout(BOUND, task).await.expect("the worker stopped").unwrap().unwrap();
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
    }
}

/// The worker keys a liveliness query on `gymwire/**` finds.
async fn workers(session: &zenoh::Session) -> Vec<String> {
    ZenohClient::workers(session, "gymwire/**", LOOK).await.unwrap()
}

/// Queries until `want` is among the workers found, or `BOUND` passes; the last list.
async fn workers_until(session: &zenoh::Session, want: &str) -> Vec<String> {
    let deadline = tokio::time::Instant::now() + BOUND;
    loop {
        let found = workers(session).await;
        if found.iter().any(|k| k == want) || tokio::time::Instant::now() > deadline {
            return found;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// A handshake with worker `key` over `session`.
async fn handshake(session: &zenoh::Session, key: &str) -> Result<pb::HandshakeResponse, gymwire_proto::Error> {
    let client = ZenohClient::attach(session.clone(), key, CALL);
    tokio::time::timeout(BOUND, client.handshake(pb::HandshakeRequest::default())).await.expect("bounded by CALL")
}

/// Asserts that a call failed as a query that got no reply does (not with an error reply).
fn assert_unanswered<T: std::fmt::Debug>(r: Result<T, gymwire_proto::Error>, who: &str) {
    let e = r.expect_err(&format!("{who}: expected no reply"));
    assert_eq!(e.code(), gymwire_proto::Code::Unavailable, "{who}: {e:?}");
    assert!(e.message().contains("no reply from worker"), "{who}: {e:?}");
}

/// The first liveliness sample a subscriber (with history, as the worker pool declares it)
/// on `gymwire/**` gets within `wait`.
async fn token_seen(session: &zenoh::Session, wait: Duration) -> Option<String> {
    let sub = session.liveliness().declare_subscriber("gymwire/**").history(true).await.unwrap();
    let got = tokio::time::timeout(wait, sub.recv_async()).await.ok().and_then(Result::ok);
    sub.undeclare().await.unwrap();
    got.map(|s| s.key_expr().as_str().to_string())
}

/// An `agent`-certified session posing as worker `fake`: its token and a queryable that
/// answers every query (counted).
struct Impostor {
    _token: zenoh::liveliness::LivelinessToken,
    asked: Arc<AtomicUsize>,
    task: tokio::task::JoinHandle<()>,
}

async fn impostor(session: &zenoh::Session) -> Impostor {
    let token = session.liveliness().declare_token(key("fake")).await.unwrap();
    let queryable = session.declare_queryable(format!("gymwire/{NS}/*/fake/*")).await.unwrap();
    let asked = Arc::new(AtomicUsize::new(0));
    let count = asked.clone();
    let task = tokio::spawn(async move {
        while let Ok(q) = queryable.recv_async().await {
            count.fetch_add(1, Ordering::SeqCst);
            let reply = pb::HandshakeResponse { protocol_version: 1, ..Default::default() };
            let _ = q.reply(q.key_expr().clone(), reply.encode_to_vec()).await;
        }
    });
    Impostor { _token: token, asked, task }
}

/// Open, reset, close on worker `key`: a session's calls, not just the handshake.
async fn use_worker(client: &ZenohClient) {
    let h = client.handshake(pb::HandshakeRequest::default()).await.unwrap();
    assert_eq!(h.spec.unwrap().id, ENV);
    let open = client.open(pb::OpenRequest { env_id: ENV.into(), num_envs: 1, ..Default::default() }).await.unwrap();
    let reset = pb::SessionRequest {
        id: 1,
        kind: Some(Req::Reset(pb::ResetRequest { index: 0, seed: Some(3), options: None, wide_seed: Vec::new() })),
    };
    let r = client.call(pb::CallRequest { session_id: open.session_id.clone(), request: Some(reset) }).await.unwrap();
    assert!(matches!(r.kind, Some(Resp::Reset(_))), "{r:?}");
    client.close(pb::CloseSessionRequest { session_id: open.session_id }).await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mtls_and_the_acl_let_agents_use_workers_and_no_one_else() {
    let net = Net::start("acl", true).await;
    let w1 = net.worker("w1").await;
    assert_eq!(w1.keys, [key("w1")]);

    // The agent, as gcl joins (GYMWIRE_ZENOH_CONFIG=agent.json5): finds the worker, uses it.
    let agent = ZenohClient::connect("gymwire/lab/**", &net.options("agent"), BOUND).await.unwrap();
    assert_eq!(agent.worker(), key("w1"));
    use_worker(&agent).await;
    let agent_session = net.session("agent").await;
    assert_eq!(workers(&agent_session).await, [key("w1")]);
    // The worker pool's discovery (a liveliness subscriber with history) works too.
    assert_eq!(token_seen(&agent_session, BOUND).await.as_deref(), Some(key("w1").as_str()));
    // A worker's error reply passes the ACL as its replies do: an unknown op is UNIMPLEMENTED.
    let replies = agent_session.get(format!("{}/bogus", key("w1"))).timeout(CALL).await.unwrap();
    let reply = tokio::time::timeout(BOUND, replies.recv_async()).await.unwrap().unwrap();
    let err = reply.into_result().expect_err("an unknown op is an error reply");
    assert_eq!(*err.encoding(), zenoh::bytes::Encoding::APPLICATION_PROTOBUF);
    let status = pb::Status::decode(&*err.payload().to_bytes()).unwrap();
    assert_eq!(status.code, tonic::Code::Unimplemented as i32, "{status:?}");

    // No client certificate, or one from another CA (even with CN `agent`): the TLS handshake
    // fails, and a client-mode session does not open at all.
    let e = net.session_as(None).await.expect_err("a client without a certificate is refused");
    assert!(e.to_string().contains("Unable to connect"), "{e}");
    let e = net.session_as(Some("rogue")).await.expect_err("a certificate from another CA is refused");
    assert!(e.to_string().contains("Unable to connect"), "{e}");

    // A CA-signed certificate with a CN the ACL does not name: linked, but nothing passes.
    let intruder = net.session_as(Some("intruder")).await.unwrap();
    assert_eq!(workers(&intruder).await, Vec::<String>::new());
    assert_eq!(token_seen(&intruder, LOOK).await, None);
    assert_unanswered(handshake(&intruder, &key("w1")).await, "intruder");

    // The worker's identity only answers: it cannot list workers or query one.
    let as_worker = net.session("worker").await;
    assert_eq!(workers(&as_worker).await, Vec::<String>::new());
    assert_unanswered(handshake(&as_worker, &key("w1")).await, "worker identity");

    // The agent's identity only asks: its token and queryable never reach the router. A real
    // worker started after them is seen, so the impostor would have been too.
    let posing = net.session("agent").await;
    let fake = impostor(&posing).await;
    let w2 = net.worker("w2").await;
    // (Only w2 and not the impostor is asserted: w1's token sometimes drops out of the agent's
    // view here, 2 runs of 8, the zenoh problem `many_sessions_through_the_acl` shows.)
    let found = workers_until(&agent_session, &key("w2")).await;
    assert!(found.contains(&key("w2")) && !found.contains(&key("fake")), "{found:?}");
    assert_unanswered(handshake(&agent_session, &key("fake")).await, "impostor");
    assert_eq!(fake.asked.load(Ordering::SeqCst), 0, "a query reached the impostor");

    // (A last handshake with w2 is left out: it met the zenoh problem that
    // `many_sessions_through_the_acl` shows, in 2 runs of 9.)

    fake.task.abort();
    for s in [intruder, as_worker, posing, agent_session] {
        s.close().await.unwrap();
    }
    w2.stop().await;
    w1.stop().await;
    net.router.close().await.unwrap();
}

/// The same identities, the same router config with `access_control/enabled: false`: each of
/// them gets through, so the denials above are the ACL's. Only the TLS refusals remain.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn without_the_acl_the_same_identities_get_through() {
    let net = Net::start("open", false).await;
    let w1 = net.worker("w1").await;
    let agent = ZenohClient::connect("gymwire/lab/**", &net.options("agent"), BOUND).await.unwrap();
    use_worker(&agent).await;

    // mTLS does not depend on the ACL.
    assert!(net.session_as(None).await.is_err(), "a client without a certificate was let in");
    assert!(net.session_as(Some("rogue")).await.is_err(), "a certificate from another CA was let in");

    let intruder = net.session_as(Some("intruder")).await.unwrap();
    assert_eq!(workers_until(&intruder, &key("w1")).await, [key("w1")]);
    assert_eq!(token_seen(&intruder, BOUND).await.as_deref(), Some(key("w1").as_str()));
    assert_eq!(handshake(&intruder, &key("w1")).await.unwrap().spec.unwrap().id, ENV);

    let as_worker = net.session("worker").await;
    assert_eq!(handshake(&as_worker, &key("w1")).await.unwrap().spec.unwrap().id, ENV);

    let posing = net.session("agent").await;
    let fake = impostor(&posing).await;
    let agent_session = net.session("agent").await;
    assert_eq!(workers_until(&agent_session, &key("fake")).await, [key("fake"), key("w1")]);
    assert_eq!(handshake(&agent_session, &key("fake")).await.unwrap().protocol_version, 1);
    assert_eq!(fake.asked.load(Ordering::SeqCst), 1);

    fake.task.abort();
    for s in [intruder, as_worker, posing, agent_session] {
        s.close().await.unwrap();
    }
    w1.stop().await;
    net.router.close().await.unwrap();
}

/// Many sessions through the ACL'd router, as `gymwire check` and `gcl` make them. Ignored:
/// with zenoh 1.10.2 it failed in 4 runs of 4 here. After tens to hundreds of calls every
/// further query of the agent's session ends at once without a reply (the router drops the query
/// or its reply although the rules allow it; with `key_exprs: ["**"]` too), while the same run
/// without the ACL has no failures. See docs/zenoh-security.md, "Known problem".
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "zenoh 1.10.2's access control drops an agent's queries after a while (docs/zenoh-security.md)"]
async fn many_sessions_through_the_acl() {
    let net = Net::start("many", true).await;
    let w1 = net.worker("w1").await;
    let agent = ZenohClient::connect("gymwire/lab/**", &net.options("agent"), BOUND).await.unwrap();
    let mut failed = Vec::new();
    for i in 0..300 {
        let open = pb::OpenRequest { env_id: ENV.into(), num_envs: 1, ..Default::default() };
        let open = match agent.open(open).await {
            Ok(o) => o,
            Err(e) => {
                failed.push((i, e.message().to_string()));
                continue;
            }
        };
        for id in 0..3 {
            let reset = pb::ResetRequest { index: 0, seed: Some(3), options: None, wide_seed: Vec::new() };
            let call = pb::CallRequest {
                session_id: open.session_id.clone(),
                request: Some(pb::SessionRequest { id, kind: Some(Req::Reset(reset)) }),
            };
            if let Err(e) = agent.call(call).await {
                failed.push((i, e.message().to_string()));
            }
        }
        if let Err(e) = agent.close(pb::CloseSessionRequest { session_id: open.session_id }).await {
            failed.push((i, e.message().to_string()));
        }
    }
    w1.stop().await;
    assert!(
        failed.is_empty(),
        "{} of 1500 calls failed, the first: {:?}",
        failed.len(),
        &failed[..failed.len().min(3)]
    );
}
