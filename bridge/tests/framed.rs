//! The framed fast path over loopback TCP and a Unix socket: the same envs bit for bit as
//! in-process, pipelined replies in order, admission, the token, and malformed input answered
//! with a status and a closed connection.

use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncWriteExt};

use gymwire_bridge::framed::{self, Endpoint, FramedServer};
use gymwire_bridge::grpc_client::{Session, step_request};
use gymwire_bridge::{ClientConfig, OpenOptions, RemoteEnv, ServerConfig, Service, make_env};
use gymwire_proto::pb;
use gymwire_proto::{Code, Dict, Env, Error, Value};

async fn serve(config: ServerConfig, endpoint: &Endpoint) -> FramedServer {
    let service = Service::new(gymwire_envs::registry().only("Nav2D-v0").unwrap(), config);
    framed::spawn(service, endpoint).await.unwrap()
}

fn socket_path(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("gymwire-framed-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join("s.sock")
}

fn code(e: &Error) -> Code {
    e.code()
}

#[test]
fn remote_env_over_tcp_and_unix_equals_the_local_env_bit_for_bit() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let tcp = rt.block_on(serve(ServerConfig::default(), &Endpoint::Tcp("127.0.0.1:0".into())));
    let unix = rt.block_on(serve(ServerConfig::default(), &Endpoint::Unix(socket_path("equal"))));
    let mut local = gymwire_envs::registry().make("Nav2D-v0", None).unwrap();
    let mut envs: Vec<Box<dyn Env>> = [tcp.endpoint(), unix.endpoint()]
        .iter()
        .map(|e| make_env(&e.to_string(), ClientConfig::default()).unwrap())
        .collect();
    let opts = Dict::new().with("condition", Value::i64(2));
    let r0 = local.reset(Some(7), &opts).unwrap();
    for e in &mut envs {
        assert_eq!(e.reset(Some(7), &opts).unwrap(), r0);
    }
    let a = Value::vector(&[0.3f64, -0.2]);
    for _ in 0..50 {
        let want = local.step(&a).unwrap();
        for e in &mut envs {
            assert_eq!(e.step(&a).unwrap(), want);
        }
    }
    // A bad action is refused and changes nothing.
    let bad = Value::vector(&[f64::NAN, 0.0]);
    for e in &mut envs {
        let err = e.step(&bad).unwrap_err();
        assert_eq!(code(&err), Code::InvalidArgument, "{err}");
    }
    let want = local.step(&a).unwrap();
    for e in &mut envs {
        assert_eq!(e.step(&a).unwrap(), want, "the refused step left the env as it was");
    }
    drop(envs);
    rt.block_on(tcp.shutdown());
    rt.block_on(unix.shutdown());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pipelined_requests_are_answered_in_order() {
    let server = serve(ServerConfig::default(), &Endpoint::Tcp("127.0.0.1:0".into())).await;
    let mut s =
        Session::open_framed(server.endpoint(), &OpenOptions::default(), &ClientConfig::default()).await.unwrap();
    s.reset(0, Some(1), &Dict::new()).await.unwrap();
    let a = Value::vector(&[0.1f64, 0.1]);
    let mut ids = Vec::new();
    for _ in 0..8 {
        ids.push(s.send(step_request(0, &a)).await.unwrap());
    }
    for _ in &ids {
        assert!(matches!(s.recv().await.unwrap(), pb::session_response::Kind::Step(_)));
    }
    assert!(ids.windows(2).all(|w| w[1] == w[0] + 1));
    s.close().await.unwrap();
    server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_are_admitted_up_to_the_limit_and_freed_on_disconnect() {
    let config = ServerConfig { max_sessions: 1, ..ServerConfig::default() };
    let server = serve(config, &Endpoint::Unix(socket_path("admit"))).await;
    let c = ClientConfig::default();
    let first = Session::open_framed(server.endpoint(), &OpenOptions::default(), &c).await.unwrap();
    let e = Session::open_framed(server.endpoint(), &OpenOptions::default(), &c).await.err().unwrap();
    assert!(e.to_string().contains("its limit"), "{e}");
    drop(first);
    // The slot frees when the server sees the connection end.
    let deadline = tokio::time::Instant::now() + Duration::from_secs(5);
    loop {
        match Session::open_framed(server.endpoint(), &OpenOptions::default(), &c).await {
            Ok(s) => {
                s.close().await.unwrap();
                break;
            }
            Err(e) if tokio::time::Instant::now() < deadline => {
                assert!(e.to_string().contains("its limit"), "{e}");
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            Err(e) => panic!("the slot was not freed: {e}"),
        }
    }
    server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_with_a_token_refuses_clients_without_it() {
    let token = gymwire_bridge::auth::Token::new("s3cret").unwrap();
    let config = ServerConfig { token: Some(token.clone()), ..ServerConfig::default() };
    let server = serve(config, &Endpoint::Tcp("127.0.0.1:0".into())).await;
    let open = |t: Option<&str>| {
        let c =
            ClientConfig { token: t.map(|t| gymwire_bridge::auth::Token::new(t).unwrap()), ..ClientConfig::default() };
        let ep = server.endpoint().clone();
        async move { Session::open_framed(&ep, &OpenOptions::default(), &c).await }
    };
    let none = open(None).await.err().unwrap().to_string();
    assert!(none.contains("requires a bearer token"), "{none}");
    let wrong = open(Some("nope")).await.err().unwrap().to_string();
    assert!(wrong.contains("not valid"), "{wrong}");
    let s = open(Some("s3cret")).await.unwrap();
    s.close().await.unwrap();
    server.shutdown().await;
}

/// Sends raw bytes; returns the status frame the server answered with and whether it then
/// closed the connection.
async fn raw(endpoint: &Endpoint, bytes: &[u8]) -> (pb::Status, bool) {
    let Endpoint::Tcp(a) = endpoint else { unreachable!() };
    let mut s = tokio::net::TcpStream::connect(a.as_str()).await.unwrap();
    s.write_all(bytes).await.unwrap();
    let mut len = [0u8; 4];
    s.read_exact(&mut len).await.unwrap();
    let mut body = vec![0u8; u32::from_le_bytes(len) as usize];
    s.read_exact(&mut body).await.unwrap();
    assert_eq!(body[0], framed::kind::STATUS, "a status frame");
    let status = <pb::Status as prost::Message>::decode(&body[1..]).unwrap();
    let mut rest = [0u8; 1];
    let closed = matches!(tokio::time::timeout(Duration::from_secs(5), s.read(&mut rest)).await, Ok(Ok(0)));
    (status, closed)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_frames_get_a_status_and_a_closed_connection() {
    let config = ServerConfig { max_message_bytes: 1 << 16, ..ServerConfig::default() };
    let server = serve(config, &Endpoint::Tcp("127.0.0.1:0".into())).await;
    let ep = server.endpoint().clone();
    let frame = |kind: u8, payload: &[u8]| {
        let mut v = ((payload.len() + 1) as u32).to_le_bytes().to_vec();
        v.push(kind);
        v.extend_from_slice(payload);
        v
    };
    let (s, closed) = raw(&ep, &frame(0x07, b"")).await;
    assert_eq!(s.code, Code::InvalidArgument as i32);
    assert!(s.message.contains("unknown frame kind 0x07") && closed, "{s:?}");
    let (s, closed) = raw(&ep, &frame(framed::kind::SESSION, &[0xff, 0xff, 0xff])).await;
    assert!(s.message.contains("undecodable SessionRequest") && closed, "{s:?}");
    let (s, closed) = raw(&ep, &(1u32 << 20).to_le_bytes()).await;
    assert_eq!(s.code, Code::ResourceExhausted as i32);
    assert!(s.message.contains("over the limit of 65536") && closed, "{s:?}");
    let (s, closed) = raw(&ep, &0u32.to_le_bytes()).await;
    assert!(s.message.contains("length 0") && closed, "{s:?}");
    // A step before open is an in-band error: the connection stays usable.
    let mut link =
        framed::FramedLink::connect(&ep, &ClientConfig { max_message_bytes: 1 << 16, ..ClientConfig::default() })
            .await
            .unwrap();
    link.send(&pb::SessionRequest { id: 4, kind: Some(step_request(0, &Value::vector(&[0.0f64, 0.0]))) })
        .await
        .unwrap();
    link.flush().await.unwrap();
    let r = link.recv().await.unwrap();
    assert_eq!(r.id, 4);
    assert!(
        matches!(r.kind, Some(pb::session_response::Kind::Error(ref s)) if s.message.contains("send open first")),
        "{r:?}"
    );
    let h = link.handshake("Nav2D-v0").await.unwrap();
    assert_eq!(h.spec.unwrap().id, "Nav2D-v0");
    let e = link.handshake("Nope-v0").await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound, "{e}");
    server.shutdown().await;
}

#[test]
fn unix_sockets_replace_a_stale_socket_but_never_another_file() {
    let rt = tokio::runtime::Runtime::new().unwrap();
    let path = socket_path("stale");
    let first = rt.block_on(serve(ServerConfig::default(), &Endpoint::Unix(path.clone())));
    // A second server on a live socket is refused.
    let service = Service::new(gymwire_envs::registry().only("Nav2D-v0").unwrap(), ServerConfig::default());
    let e = rt.block_on(framed::spawn(service.clone(), &Endpoint::Unix(path.clone()))).err().unwrap().to_string();
    assert!(e.contains("a server is listening there"), "{e}");
    rt.block_on(first.shutdown());
    assert!(!path.exists(), "the socket file is removed on shutdown");
    // A stale socket (its server gone without cleaning up) is replaced.
    let stale = std::os::unix::net::UnixListener::bind(&path).unwrap();
    drop(stale);
    let again = rt.block_on(framed::spawn(service.clone(), &Endpoint::Unix(path.clone()))).unwrap();
    let mut env =
        RemoteEnv::connect_framed(again.endpoint(), &OpenOptions::default(), ClientConfig::default()).unwrap();
    env.reset(Some(0), &Dict::new()).unwrap();
    drop(env);
    rt.block_on(again.shutdown());
    std::fs::write(&path, b"not a socket").unwrap();
    let e = rt.block_on(framed::spawn(service, &Endpoint::Unix(path.clone()))).err().unwrap().to_string();
    assert!(e.contains("not a socket"), "{e}");
    assert_eq!(std::fs::read(&path).unwrap(), b"not a socket");
}

/// A throwaway PKI (`gymwire tls init`'s files) in a fresh folder.
fn dev_pki(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("gymwire-framed-pki-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    gymwire_bridge::auth::write_dev_pki(&dir, &["localhost".into(), "127.0.0.1".into()]).unwrap();
    dir
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_with_mutual_certificates_and_the_token_as_on_the_grpc_port() {
    use gymwire_bridge::{ClientTls, ServerTls};
    let (pki, other) = (dev_pki("tls"), dev_pki("untrusted"));
    let p = |d: &std::path::Path, f: &str| d.join(f);
    let token = gymwire_bridge::auth::Token::read(&p(&pki, "token")).unwrap();
    let config = ServerConfig {
        tls: Some(ServerTls::load(&p(&pki, "server.pem"), &p(&pki, "server.key"), Some(&p(&pki, "ca.pem"))).unwrap()),
        token: Some(token.clone()),
        ..ServerConfig::default()
    };
    let server = serve(config, &Endpoint::Tls("127.0.0.1:0".into())).await;
    let ep = server.endpoint().clone();
    assert!(ep.to_string().starts_with("tls://127.0.0.1:"), "{ep}");
    let client = |ca: &std::path::Path, cert: bool, token: Option<gymwire_bridge::auth::Token>| {
        let (c, k) = (p(&pki, "client.pem"), p(&pki, "client.key"));
        let tls = ClientTls::load(&p(ca, "ca.pem"), cert.then_some(c.as_path()), cert.then_some(k.as_path())).unwrap();
        ClientConfig { tls: Some(tls), token, ..ClientConfig::default() }
    };
    let open = |c: ClientConfig| {
        let ep = ep.clone();
        async move { Session::open_framed(&ep, &OpenOptions::default(), &c).await }
    };
    // Everything right: the same env as in-process.
    let mut s = open(client(&pki, true, Some(token.clone()))).await.unwrap();
    let mut local = gymwire_envs::registry().make("Nav2D-v0", None).unwrap();
    let (a, _) = s.reset(0, Some(5), &Dict::new()).await.unwrap();
    assert_eq!(a, local.reset(Some(5), &Dict::new()).unwrap().0);
    s.close().await.unwrap();
    // A server certificate from another CA, no client certificate, no token: each refused.
    let e = open(client(&other, true, Some(token.clone()))).await.err().unwrap().to_string();
    assert!(e.contains("TLS"), "{e}");
    let e = open(client(&pki, false, Some(token.clone()))).await.err().unwrap().to_string();
    assert!(!e.is_empty());
    let e = open(client(&pki, true, None)).await.err().unwrap().to_string();
    assert!(e.contains("requires a bearer token"), "{e}");
    // Plaintext to the TLS port, and tls:// without a CA, fail with a reason instead of hanging.
    let Endpoint::Tls(a) = &ep else { unreachable!() };
    let plain = Endpoint::Tcp(a.clone());
    let c = ClientConfig { token: Some(token), ..ClientConfig::default().with_timeout(Duration::from_secs(5)) };
    assert!(Session::open_framed(&plain, &OpenOptions::default(), &c).await.is_err());
    let e = open(ClientConfig::default()).await.err().unwrap().to_string();
    assert!(e.contains("needs the CA"), "{e}");
    server.shutdown().await;
    // And a tls:// listener without a certificate is refused at bind.
    let service = Service::new(gymwire_envs::registry().only("Nav2D-v0").unwrap(), ServerConfig::default());
    let e = framed::spawn(service, &Endpoint::Tls("127.0.0.1:0".into())).await.err().unwrap().to_string();
    assert!(e.contains("--tls-cert"), "{e}");
    for d in [pki, other] {
        let _ = std::fs::remove_dir_all(d);
    }
}
