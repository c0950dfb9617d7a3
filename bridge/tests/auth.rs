//! TLS, mutual TLS and the bearer token, end to end over loopback: the wrong credentials are
//! refused with the right codes, the right ones pass.

use std::path::{Path, PathBuf};
use std::time::Duration;

use gymwire_bridge::auth::write_dev_pki;
use gymwire_bridge::{BridgeError, Client, ClientConfig, ClientTls, ServerConfig, ServerTls, Token};
use gymwire_proto::Code;

const T: Duration = Duration::from_secs(10);

/// A fresh PKI in a temp folder, removed on drop.
struct Pki(PathBuf);

impl Pki {
    fn new(tag: &str) -> Pki {
        let dir = std::env::temp_dir().join(format!("gymwire-auth-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        write_dev_pki(&dir, &["localhost".into(), "127.0.0.1".into()]).unwrap();
        Pki(dir)
    }
    fn p(&self, f: &str) -> PathBuf {
        self.0.join(f)
    }
    fn server(&self, mutual: bool) -> ServerTls {
        ServerTls::load(&self.p("server.pem"), &self.p("server.key"), mutual.then(|| self.p("ca.pem")).as_deref())
            .unwrap()
    }
    fn client(&self, ca_of: &Path, with_cert: bool) -> ClientTls {
        let (c, k) = (self.p("client.pem"), self.p("client.key"));
        ClientTls::load(ca_of, with_cert.then_some(c.as_path()), with_cert.then_some(k.as_path())).unwrap()
    }
    fn token(&self) -> Token {
        Token::read(&self.p("token")).unwrap()
    }
}

impl Drop for Pki {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

async fn serve(config: ServerConfig) -> gymwire_bridge::RunningServer {
    let registry = gymwire_envs::registry().only("PointMass-v0").unwrap();
    gymwire_bridge::spawn(registry, config, "127.0.0.1:0".parse().unwrap()).await.unwrap()
}

/// Connects and makes one call; the error's code and text, or `None` when it passed.
async fn attempt(address: &str, tls: Option<ClientTls>, token: Option<Token>) -> Option<(Option<Code>, String)> {
    let config = ClientConfig { tls, token, ..ClientConfig::default().with_timeout(T) };
    let client = match Client::connect(address, config).await {
        Ok(c) => c,
        Err(e) => return Some((None, e.to_string())),
    };
    match client.handshake("").await {
        Ok(h) => {
            assert_eq!(h.spec.id, "PointMass-v0");
            None
        }
        Err(e) => Some((Some(e.code()), e.to_string())),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bearer_token_is_checked() {
    let pki = Pki::new("token");
    let server = serve(ServerConfig::default().with_token(Some(pki.token()))).await;
    let addr = server.address();

    let (code, msg) = attempt(&addr, None, None).await.expect("no token must be refused");
    assert_eq!(code, Some(Code::Unauthenticated), "{msg}");
    assert!(msg.contains("requires a bearer token"), "{msg}");
    let (code, msg) = attempt(&addr, None, Some(Token::new("not-the-token").unwrap())).await.expect("wrong token");
    assert_eq!(code, Some(Code::Unauthenticated), "{msg}");
    assert!(msg.contains("not valid"), "{msg}");
    assert!(attempt(&addr, None, Some(pki.token())).await.is_none());

    // Sessions (the stream) are guarded too, not only the unary calls.
    let client = Client::connect(&addr, ClientConfig::default().with_timeout(T)).await.unwrap();
    let e = client.open(&Default::default()).await.err().expect("stream without a token");
    assert_eq!(e.code(), Code::Unauthenticated);
    let config = ClientConfig { token: Some(pki.token()), ..ClientConfig::default().with_timeout(T) };
    let mut s = Client::connect(&addr, config).await.unwrap().open(&Default::default()).await.unwrap();
    s.reset(0, Some(1), &Default::default()).await.unwrap();
    s.close().await.unwrap();
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tls_and_mutual_tls() {
    let (pki, other) = (Pki::new("tls"), Pki::new("untrusted"));
    let ca = pki.p("ca.pem");

    // Server-authenticated TLS.
    let server = serve(ServerConfig::default().with_tls(Some(pki.server(false)))).await;
    let port = server.local_addr.port();
    let tls_addr = format!("grpcs://127.0.0.1:{port}");
    assert!(attempt(&tls_addr, Some(pki.client(&ca, false)), None).await.is_none());
    // The certificate names localhost too.
    assert!(attempt(&format!("grpcs://localhost:{port}"), Some(pki.client(&ca, false)), None).await.is_none());
    // A server whose certificate another CA signed is not trusted.
    let (_, msg) = attempt(&tls_addr, Some(other.client(&other.p("ca.pem"), false)), None).await.expect("wrong CA");
    assert!(msg.to_lowercase().contains("certificate"), "{msg}");
    // Plaintext to a TLS server fails, and grpcs:// without a CA says what is missing.
    assert!(attempt(&format!("grpc://127.0.0.1:{port}"), None, None).await.is_some());
    let (_, msg) = attempt(&tls_addr, None, None).await.expect("no CA");
    assert!(msg.contains("GYMWIRE_TLS_CA"), "{msg}");
    server.shutdown().await.unwrap();

    // Mutual TLS: a client certificate from the trusted CA is required.
    let server = serve(ServerConfig::default().with_tls(Some(pki.server(true))).with_token(Some(pki.token()))).await;
    let addr = format!("grpcs://127.0.0.1:{}", server.local_addr.port());
    assert!(attempt(&addr, Some(pki.client(&ca, false)), Some(pki.token())).await.is_some(), "no client certificate");
    // A client certificate signed by an untrusted CA (the client still trusts the server).
    let mut untrusted = other.client(&other.p("ca.pem"), true);
    untrusted.ca_pem = std::fs::read(&ca).unwrap();
    let refused = attempt(&addr, Some(untrusted), Some(pki.token())).await;
    assert!(refused.is_some(), "an untrusted client certificate must be refused");
    // The right certificate, but no token: TLS does not replace the token.
    let (code, _) = attempt(&addr, Some(pki.client(&ca, true)), None).await.expect("no token");
    assert_eq!(code, Some(Code::Unauthenticated));
    assert!(attempt(&addr, Some(pki.client(&ca, true)), Some(pki.token())).await.is_none());
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn plaintext_beyond_loopback_is_refused() {
    let registry = gymwire_envs::registry().only("PointMass-v0").unwrap();
    let any = "0.0.0.0:0".parse().unwrap();
    let e = gymwire_bridge::spawn(registry.clone(), ServerConfig::default(), any).await.err().unwrap();
    assert!(matches!(e, BridgeError::Auth(_)), "{e}");
    assert!(e.to_string().contains("--insecure"), "{e}");
    let server =
        gymwire_bridge::spawn(registry, ServerConfig { insecure: true, ..ServerConfig::default() }, any).await.unwrap();
    server.shutdown().await.unwrap();
}
