//! Authentication for servers that can move hardware: TLS and mutual TLS (rustls through
//! tonic), a bearer token checked by an interceptor, and the rule that a server listening beyond
//! loopback needs TLS unless the operator says `--insecure`.
//!
//! The wire contract, shared with the Python server and client:
//! - TLS is chosen by the address scheme: `grpcs://HOST:PORT` (gRPC), `tls://HOST:PORT` (the
//!   framed path, rustls directly with the same certificates);
//! - the token travels as gRPC metadata `authorization: Bearer <token>` on every `EnvService`
//!   (and `RobotService`) call; the health service stays open for probes;
//! - a missing token and a wrong one both get `UNAUTHENTICATED`, with different messages;
//! - clients read their defaults from `GYMWIRE_TLS_CA`, `GYMWIRE_TLS_CERT`, `GYMWIRE_TLS_KEY`,
//!   `GYMWIRE_TLS_SERVER_NAME`, and `GYMWIRE_TOKEN` or `GYMWIRE_TOKEN_FILE`.

use std::fmt;
use std::net::{IpAddr, SocketAddr};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::Interceptor;
use tonic::{Request, Status};

use crate::error::BridgeError;

/// A bearer token. Its `Debug` does not print it.
#[derive(Clone, PartialEq, Eq)]
pub struct Token(Arc<str>);

impl fmt::Debug for Token {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Token(<{} bytes>)", self.0.len())
    }
}

impl Token {
    /// A token from its text; it must be non-empty printable ASCII without spaces (it goes in
    /// an HTTP/2 header).
    pub fn new(text: &str) -> Result<Token, BridgeError> {
        let t = text.trim();
        if t.is_empty() {
            return Err(BridgeError::Auth("the token is empty; expected at least one character".into()));
        }
        if let Some(c) = t.chars().find(|c| !c.is_ascii_graphic()) {
            return Err(BridgeError::Auth(format!(
                "the token contains {c:?}; expected printable ASCII without spaces (it is sent as an HTTP header)"
            )));
        }
        Ok(Token(t.into()))
    }

    /// Reads a token file: its content, surrounding whitespace stripped.
    pub fn read(path: &Path) -> Result<Token, BridgeError> {
        let text = read_file(path, "token file")?;
        let text = String::from_utf8(text)
            .map_err(|_| BridgeError::Auth(format!("token file {} is not UTF-8 text", path.display())))?;
        Token::new(&text).map_err(|e| BridgeError::Auth(format!("token file {}: {e}", path.display())))
    }

    /// The token's text.
    pub fn expose(&self) -> &str {
        &self.0
    }
}

fn read_file(path: &Path, what: &str) -> Result<Vec<u8>, BridgeError> {
    std::fs::read(path).map_err(|e| BridgeError::Auth(format!("cannot read {what} {}: {e}", path.display())))
}

/// Checks that a PEM file holds at least one block of the expected kind, so that a swapped or
/// truncated file is reported by name at startup rather than as a handshake failure later.
fn read_pem(path: &Path, what: &str, kinds: &[&str]) -> Result<Vec<u8>, BridgeError> {
    let bytes = read_file(path, what)?;
    let text = String::from_utf8_lossy(&bytes);
    let found = kinds.iter().any(|k| text.contains(&format!("-----BEGIN {k}")));
    if !found {
        return Err(BridgeError::Auth(format!(
            "{what} {} holds no PEM block of kind {}; expected a PEM file (-----BEGIN {} ...)",
            path.display(),
            kinds.join(" or "),
            kinds[0]
        )));
    }
    Ok(bytes)
}

const KEY_KINDS: &[&str] = &["PRIVATE KEY", "EC PRIVATE KEY", "RSA PRIVATE KEY"];

/// A server's TLS setup: its certificate chain and key, and for mutual TLS the CA that signs
/// the clients' certificates.
#[derive(Clone)]
pub struct ServerTls {
    /// PEM certificate chain.
    pub cert_pem: Vec<u8>,
    /// PEM private key.
    pub key_pem: Vec<u8>,
    /// PEM CA certificate(s); when set, clients must present a certificate it signed.
    pub client_ca_pem: Option<Vec<u8>>,
}

impl fmt::Debug for ServerTls {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ServerTls").field("mutual", &self.client_ca_pem.is_some()).finish_non_exhaustive()
    }
}

impl ServerTls {
    /// Reads the PEM files.
    pub fn load(cert: &Path, key: &Path, client_ca: Option<&Path>) -> Result<ServerTls, BridgeError> {
        Ok(ServerTls {
            cert_pem: read_pem(cert, "TLS certificate", &["CERTIFICATE"])?,
            key_pem: read_pem(key, "TLS key", KEY_KINDS)?,
            client_ca_pem: client_ca.map(|p| read_pem(p, "client CA", &["CERTIFICATE"])).transpose()?,
        })
    }

    /// The tonic server configuration.
    pub fn to_tonic(&self) -> tonic::transport::ServerTlsConfig {
        let mut c = tonic::transport::ServerTlsConfig::new()
            .identity(tonic::transport::Identity::from_pem(&self.cert_pem, &self.key_pem));
        if let Some(ca) = &self.client_ca_pem {
            c = c.client_ca_root(tonic::transport::Certificate::from_pem(ca));
        }
        c
    }
}

impl ServerTls {
    /// The rustls configuration of the framed path's `tls://` listener: the same certificate,
    /// key and client CA as the gRPC port's.
    /// Checks what the listeners will check only once they serve: that the PEM blocks parse and
    /// the key is the certificate's (a mismatch is otherwise a failed accept loop, after start).
    pub fn check(&self) -> Result<(), BridgeError> {
        self.to_rustls().map(drop)
    }

    pub(crate) fn to_rustls(&self) -> Result<Arc<rustls::ServerConfig>, BridgeError> {
        let provider = ring_provider();
        let builder = rustls::ServerConfig::builder_with_provider(provider.clone())
            .with_safe_default_protocol_versions()
            .map_err(|e| BridgeError::Auth(format!("TLS setup: {e}")))?;
        let builder = match &self.client_ca_pem {
            Some(ca) => {
                let roots = Arc::new(root_store(ca, "client CA")?);
                let verifier = rustls::server::WebPkiClientVerifier::builder_with_provider(roots, provider)
                    .build()
                    .map_err(|e| BridgeError::Auth(format!("the client CA: {e}")))?;
                builder.with_client_cert_verifier(verifier)
            }
            None => builder.with_no_client_auth(),
        };
        let config = builder
            .with_single_cert(cert_chain(&self.cert_pem, "TLS certificate")?, private_key(&self.key_pem, "TLS key")?)
            .map_err(|e| BridgeError::Auth(format!("the TLS certificate and key: {e}")))?;
        Ok(Arc::new(config))
    }
}

/// ring, the provider tonic's `tls-ring` gives the gRPC port, so both ports negotiate alike
/// (rustls now flags it for lacking post-quantum key exchange; aws-lc-rs, which has it, would
/// add a C build of aws-lc for the framed path alone).
#[allow(deprecated)]
fn ring_provider() -> Arc<rustls::crypto::CryptoProvider> {
    Arc::new(rustls::crypto::ring::default_provider())
}

fn cert_chain(pem: &[u8], what: &str) -> Result<Vec<rustls::pki_types::CertificateDer<'static>>, BridgeError> {
    use rustls::pki_types::pem::PemObject;
    let certs = rustls::pki_types::CertificateDer::pem_slice_iter(pem)
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| BridgeError::Auth(format!("{what}: {e}")))?;
    if certs.is_empty() {
        return Err(BridgeError::Auth(format!("{what}: no certificate in the PEM data")));
    }
    Ok(certs)
}

fn private_key(pem: &[u8], what: &str) -> Result<rustls::pki_types::PrivateKeyDer<'static>, BridgeError> {
    use rustls::pki_types::pem::PemObject;
    rustls::pki_types::PrivateKeyDer::from_pem_slice(pem).map_err(|e| BridgeError::Auth(format!("{what}: {e}")))
}

fn root_store(pem: &[u8], what: &str) -> Result<rustls::RootCertStore, BridgeError> {
    let mut roots = rustls::RootCertStore::empty();
    for c in cert_chain(pem, what)? {
        roots.add(c).map_err(|e| BridgeError::Auth(format!("{what}: {e}")))?;
    }
    Ok(roots)
}

/// A client's TLS setup: the CA it trusts, its own certificate for mutual TLS, and the name the
/// server's certificate must carry when it differs from the address's host.
#[derive(Clone, Default)]
pub struct ClientTls {
    /// PEM CA certificate(s) the server's certificate must chain to.
    pub ca_pem: Vec<u8>,
    /// PEM certificate chain and key, for servers that require client certificates.
    pub identity: Option<(Vec<u8>, Vec<u8>)>,
    /// The name to verify the server's certificate against (default: the address's host).
    pub server_name: Option<String>,
}

impl fmt::Debug for ClientTls {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ClientTls")
            .field("identity", &self.identity.is_some())
            .field("server_name", &self.server_name)
            .finish_non_exhaustive()
    }
}

impl ClientTls {
    /// Reads the PEM files; `cert` and `key` go together.
    pub fn load(ca: &Path, cert: Option<&Path>, key: Option<&Path>) -> Result<ClientTls, BridgeError> {
        let identity = match (cert, key) {
            (Some(c), Some(k)) => {
                Some((read_pem(c, "client certificate", &["CERTIFICATE"])?, read_pem(k, "client key", KEY_KINDS)?))
            }
            (None, None) => None,
            (Some(_), None) => {
                return Err(BridgeError::Auth(
                    "a client certificate was given without its key (GYMWIRE_TLS_KEY / --tls-key)".into(),
                ));
            }
            (None, Some(_)) => {
                return Err(BridgeError::Auth(
                    "a client key was given without its certificate (GYMWIRE_TLS_CERT / --tls-cert)".into(),
                ));
            }
        };
        Ok(ClientTls { ca_pem: read_pem(ca, "CA certificate", &["CERTIFICATE"])?, identity, server_name: None })
    }

    /// The tonic channel configuration for a server at `host`.
    pub fn to_tonic(&self, host: &str) -> tonic::transport::ClientTlsConfig {
        let name =
            self.server_name.clone().unwrap_or_else(|| host.trim_start_matches('[').trim_end_matches(']').to_string());
        let mut c = tonic::transport::ClientTlsConfig::new()
            .ca_certificate(tonic::transport::Certificate::from_pem(&self.ca_pem))
            .domain_name(name);
        if let Some((cert, key)) = &self.identity {
            c = c.identity(tonic::transport::Identity::from_pem(cert, key));
        }
        c
    }
}

impl ClientTls {
    /// The rustls configuration of a framed `tls://` connection to `host`, and the name the
    /// server's certificate must carry.
    pub(crate) fn to_rustls(
        &self,
        host: &str,
    ) -> Result<(Arc<rustls::ClientConfig>, rustls::pki_types::ServerName<'static>), BridgeError> {
        let provider = ring_provider();
        let builder = rustls::ClientConfig::builder_with_provider(provider)
            .with_safe_default_protocol_versions()
            .map_err(|e| BridgeError::Auth(format!("TLS setup: {e}")))?
            .with_root_certificates(root_store(&self.ca_pem, "CA certificate")?);
        let config = match &self.identity {
            Some((cert, key)) => builder
                .with_client_auth_cert(cert_chain(cert, "client certificate")?, private_key(key, "client key")?)
                .map_err(|e| BridgeError::Auth(format!("the client certificate and key: {e}")))?,
            None => builder.with_no_client_auth(),
        };
        let name =
            self.server_name.clone().unwrap_or_else(|| host.trim_start_matches('[').trim_end_matches(']').to_string());
        let name = rustls::pki_types::ServerName::try_from(name.clone())
            .map_err(|e| BridgeError::Auth(format!("{name:?} is not a valid TLS server name: {e}")))?;
        Ok((Arc::new(config), name))
    }
}

/// Why a TLS address (`grpcs://`, `tls://`) cannot be dialled without a CA, and what to set.
pub(crate) fn missing_ca(scheme: &str) -> String {
    format!(
        "a {scheme} address needs the CA that signed the server's certificate: set GYMWIRE_TLS_CA \
         (and GYMWIRE_TLS_CERT/GYMWIRE_TLS_KEY for mutual TLS) or ClientConfig::tls"
    )
}

/// The client's TLS and token settings from the environment (see the module docs); `None`
/// where unset. An unreadable file or a certificate without its key is an error.
pub fn client_auth_from_env() -> Result<(Option<ClientTls>, Option<Token>), BridgeError> {
    let var = |k: &str| std::env::var_os(k).filter(|v| !v.is_empty()).map(PathBuf::from);
    let (ca, cert, key) = (var("GYMWIRE_TLS_CA"), var("GYMWIRE_TLS_CERT"), var("GYMWIRE_TLS_KEY"));
    let tls = match ca {
        Some(ca) => {
            let mut t = ClientTls::load(&ca, cert.as_deref(), key.as_deref())?;
            t.server_name = std::env::var("GYMWIRE_TLS_SERVER_NAME").ok().filter(|s| !s.is_empty());
            Some(t)
        }
        None if cert.is_some() || key.is_some() => {
            return Err(BridgeError::Auth(
                "GYMWIRE_TLS_CERT/GYMWIRE_TLS_KEY are set but GYMWIRE_TLS_CA is not; set the CA that signed the server's certificate".into(),
            ));
        }
        None => None,
    };
    let token = match (std::env::var("GYMWIRE_TOKEN").ok().filter(|s| !s.is_empty()), var("GYMWIRE_TOKEN_FILE")) {
        (Some(t), _) => Some(Token::new(&t).map_err(|e| BridgeError::Auth(format!("GYMWIRE_TOKEN: {e}")))?),
        (None, Some(p)) => Some(Token::read(&p)?),
        (None, None) => None,
    };
    Ok((tls, token))
}

/// Whether `ip` reaches only this host.
pub fn is_loopback(ip: IpAddr) -> bool {
    match ip {
        IpAddr::V4(v4) => v4.is_loopback(),
        IpAddr::V6(v6) => v6.is_loopback() || v6.to_ipv4_mapped().is_some_and(|v4| v4.is_loopback()),
    }
}

/// Refuses a plaintext server on an address other hosts can reach, unless `insecure`.
pub fn check_listen(addr: SocketAddr, tls: bool, insecure: bool) -> Result<(), BridgeError> {
    if tls || insecure || is_loopback(addr.ip()) {
        return Ok(());
    }
    Err(BridgeError::Auth(format!(
        "listening on {addr} without TLS would let anyone on the network drive this server; \
         pass --tls-cert/--tls-key (see `gymwire tls init`), or --insecure to accept that"
    )))
}

/// The server-side check of `authorization: Bearer <token>`; lets everything through when the
/// server has no token.
#[derive(Clone, Debug, Default)]
pub struct TokenCheck(Option<Token>);

impl TokenCheck {
    /// A check for `token` (none: open).
    pub fn new(token: Option<Token>) -> TokenCheck {
        TokenCheck(token)
    }
}

/// Equal-time comparison, so that response timing does not reveal a token's prefix.
fn same_bytes(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Whether `given` is `expected`, compared in equal time (the framed path's token check).
pub(crate) fn token_matches(expected: &Token, given: &[u8]) -> bool {
    same_bytes(given, expected.expose().as_bytes())
}

impl Interceptor for TokenCheck {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        let Some(expected) = &self.0 else { return Ok(request) };
        let given = request.metadata().get("authorization").and_then(|v| v.to_str().ok());
        match given.and_then(|v| v.strip_prefix("Bearer ")) {
            None => Err(Status::unauthenticated(
                "this server requires a bearer token: send metadata authorization: Bearer <token> \
                 (GYMWIRE_TOKEN or GYMWIRE_TOKEN_FILE)",
            )),
            Some(t) if same_bytes(t.as_bytes(), expected.expose().as_bytes()) => Ok(request),
            Some(_) => Err(Status::unauthenticated("the bearer token is not valid")),
        }
    }
}

/// The client-side interceptor that attaches the token to every call.
#[derive(Clone, Debug, Default)]
pub struct Authorization(Option<MetadataValue<Ascii>>);

impl Authorization {
    /// Attaches `token`, or nothing.
    pub fn new(token: Option<&Token>) -> Authorization {
        // `Token::new` admits only visible ASCII, which is always a valid header value.
        Authorization(token.map(|t| format!("Bearer {}", t.expose()).parse().expect("token is visible ASCII")))
    }

    /// Adds the header to a request built by hand (raw calls outside the generated client).
    pub fn apply<T>(&self, request: &mut Request<T>) {
        if let Some(v) = &self.0 {
            request.metadata_mut().insert("authorization", v.clone());
        }
    }
}

impl Interceptor for Authorization {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        self.apply(&mut request);
        Ok(request)
    }
}

/// File names [`write_dev_pki`] writes.
pub const DEV_PKI_FILES: [&str; 7] =
    ["ca.pem", "ca.key", "server.pem", "server.key", "client.pem", "client.key", "token"];

/// Writes a development PKI into `dir`: a CA, a server certificate for `hosts` (DNS names or IP
/// addresses) and a client certificate, all signed by the CA, and a random bearer token.
/// Refuses to overwrite existing files. Keys are written owner-readable only.
pub fn write_dev_pki(dir: &Path, hosts: &[String]) -> Result<(), BridgeError> {
    use rcgen::{
        BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair, KeyUsagePurpose,
    };
    let fail = |what: &str, e: rcgen::Error| BridgeError::Auth(format!("cannot generate the {what}: {e}"));
    if let Some(f) = DEV_PKI_FILES.iter().find(|f| dir.join(f).exists()) {
        return Err(BridgeError::Auth(format!(
            "{} already exists; `gymwire tls init` does not overwrite keys — choose an empty folder",
            dir.join(f).display()
        )));
    }
    if hosts.is_empty() {
        return Err(BridgeError::Auth("no host names given for the server certificate".into()));
    }
    std::fs::create_dir_all(dir).map_err(|e| BridgeError::Auth(format!("cannot create {}: {e}", dir.display())))?;

    let ca_key = KeyPair::generate().map_err(|e| fail("CA key", e))?;
    let mut ca_params = CertificateParams::new(Vec::<String>::new()).map_err(|e| fail("CA", e))?;
    ca_params.distinguished_name.push(DnType::CommonName, "gymwire development CA");
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca_params.key_usages =
        vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign, KeyUsagePurpose::DigitalSignature];
    let ca_cert = ca_params.self_signed(&ca_key).map_err(|e| fail("CA", e))?;
    let issuer = Issuer::new(ca_params, &ca_key);

    let leaf =
        |names: Vec<String>, cn: &str, usage: ExtendedKeyUsagePurpose| -> Result<(String, String), BridgeError> {
            let key = KeyPair::generate().map_err(|e| fail("key", e))?;
            let mut p = CertificateParams::new(names).map_err(|e| fail(cn, e))?;
            p.distinguished_name.push(DnType::CommonName, cn);
            p.extended_key_usages = vec![usage];
            let cert = p.signed_by(&key, &issuer).map_err(|e| fail(cn, e))?;
            Ok((cert.pem(), key.serialize_pem()))
        };
    let (server_pem, server_key) = leaf(hosts.to_vec(), "gymwire server", ExtendedKeyUsagePurpose::ServerAuth)?;
    let (client_pem, client_key) = leaf(vec![], "gymwire client", ExtendedKeyUsagePurpose::ClientAuth)?;
    let mut token = [0u8; 24];
    rand::fill(&mut token);
    let token: String = token.iter().map(|b| format!("{b:02x}")).collect();

    let files: [(&str, String, bool); 7] = [
        ("ca.pem", ca_cert.pem(), false),
        ("ca.key", ca_key.serialize_pem(), true),
        ("server.pem", server_pem, false),
        ("server.key", server_key, true),
        ("client.pem", client_pem, false),
        ("client.key", client_key, true),
        ("token", format!("{token}\n"), true),
    ];
    for (name, text, secret) in files {
        write_new(&dir.join(name), text.as_bytes(), secret)?;
    }
    Ok(())
}

/// Creates `path` (never overwriting), with mode 0600 for secrets.
fn write_new(path: &Path, bytes: &[u8], secret: bool) -> Result<(), BridgeError> {
    use std::io::Write;
    let mut o = std::fs::OpenOptions::new();
    o.write(true).create_new(true);
    #[cfg(unix)]
    if secret {
        use std::os::unix::fs::OpenOptionsExt;
        o.mode(0o600);
    }
    #[cfg(not(unix))]
    let _ = secret;
    let mut f = o.open(path).map_err(|e| BridgeError::Auth(format!("cannot create {}: {e}", path.display())))?;
    f.write_all(bytes)
        .and_then(|()| f.sync_all())
        .map_err(|e| BridgeError::Auth(format!("cannot write {}: {e}", path.display())))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_and_listen_rule() {
        assert!(Token::new("  ").is_err());
        assert!(Token::new("a b").unwrap_err().to_string().contains("printable ASCII"));
        assert_eq!(Token::new(" abc\n").unwrap().expose(), "abc");
        assert!(!format!("{:?}", Token::new("secret").unwrap()).contains("secret"));
        let lo: SocketAddr = "127.0.0.1:1".parse().unwrap();
        let any: SocketAddr = "0.0.0.0:1".parse().unwrap();
        let v6: SocketAddr = "[::1]:1".parse().unwrap();
        assert!(check_listen(lo, false, false).is_ok());
        assert!(check_listen(v6, false, false).is_ok());
        let e = check_listen(any, false, false).unwrap_err().to_string();
        assert!(e.contains("--insecure") && e.contains("0.0.0.0:1"), "{e}");
        assert!(check_listen(any, true, false).is_ok());
        assert!(check_listen(any, false, true).is_ok());
    }

    #[test]
    fn token_check_codes() {
        let mut check = TokenCheck::new(Some(Token::new("right").unwrap()));
        let with = |v: Option<&str>| {
            let mut r = Request::new(());
            if let Some(v) = v {
                r.metadata_mut().insert("authorization", v.parse().unwrap());
            }
            r
        };
        let e = check.call(with(None)).unwrap_err();
        assert_eq!(e.code(), tonic::Code::Unauthenticated);
        assert!(e.message().contains("requires a bearer token"));
        let e = check.call(with(Some("Bearer wrong"))).unwrap_err();
        assert_eq!((e.code(), e.message()), (tonic::Code::Unauthenticated, "the bearer token is not valid"));
        assert!(check.call(with(Some("Bearer right"))).is_ok());
        assert!(TokenCheck::new(None).call(with(None)).is_ok());
    }

    #[test]
    fn dev_pki_is_written_once() {
        let dir = std::env::temp_dir().join(format!("gymwire-pki-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        write_dev_pki(&dir, &["localhost".into(), "127.0.0.1".into()]).unwrap();
        for f in DEV_PKI_FILES {
            assert!(dir.join(f).metadata().unwrap().len() > 0, "{f}");
        }
        ServerTls::load(&dir.join("server.pem"), &dir.join("server.key"), Some(&dir.join("ca.pem"))).unwrap();
        Token::read(&dir.join("token")).unwrap();
        let e = write_dev_pki(&dir, &["localhost".into()]).unwrap_err().to_string();
        assert!(e.contains("does not overwrite"), "{e}");
        let e = ServerTls::load(&dir.join("server.key"), &dir.join("server.key"), None).unwrap_err().to_string();
        assert!(e.contains("CERTIFICATE"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
