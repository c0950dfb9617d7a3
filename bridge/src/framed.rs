//! The framed fast path: the session stream's protobuf messages, length-prefixed, over a plain
//! TCP connection (`tcp://HOST:PORT`) or a Unix socket (`unix:PATH`). Another translation of
//! [`Service`]: no HTTP/2 framing, no per-message headers, one read and one write per step.
//!
//! # Frames
//! `[u32 little-endian n][u8 kind][n − 1 bytes of protobuf]`, `n ≤ max_message_bytes + 1`.
//!
//! | kind | direction | payload |
//! |---|---|---|
//! | `0x01` auth | client → server | the bearer token's bytes (first frame, when the server has one) |
//! | `0x02` handshake | client → server | `HandshakeRequest` |
//! | `0x03` session | client → server | `SessionRequest` (the first one `open`; then any, pipelined) |
//! | `0x82` handshake | server → client | `HandshakeResponse` |
//! | `0x83` session | server → client | `SessionResponse` (errors in band, as on the gRPC stream) |
//! | `0xFF` status | server → client | `Status`: the request could not be taken (bad frame, token, handshake); after a malformed or oversized frame or a refused token the server closes the connection |
//!
//! One connection carries at most one session; replies come back one per request, in order.
//! `tls://HOST:PORT` is the same over TLS (rustls, with the gRPC port's certificate, key and
//! client CA, so mutual TLS works the same); as for gRPC, a plain `tcp://` listener off
//! loopback is refused unless `insecure`, since the token would cross the network in the clear.

use std::future::Future;
use std::path::{Path, PathBuf};
use std::time::Duration;

use prost::Message;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt, BufReader, BufWriter};
use tokio::net::{TcpListener, TcpStream, UnixListener, UnixStream};

use gymwire_proto::pb;
use gymwire_proto::{Code, Error, Result};

use crate::auth::token_matches;
use crate::error::BridgeError;
use crate::service::{Service, StreamSession};

/// Frame kinds (see the module docs).
pub mod kind {
    /// Client → server: the bearer token.
    pub const AUTH: u8 = 0x01;
    /// Client → server: `HandshakeRequest`.
    pub const HANDSHAKE: u8 = 0x02;
    /// Client → server: `SessionRequest`.
    pub const SESSION: u8 = 0x03;
    /// Server → client: `HandshakeResponse`.
    pub const HANDSHAKE_REPLY: u8 = 0x82;
    /// Server → client: `SessionResponse`.
    pub const SESSION_REPLY: u8 = 0x83;
    /// Server → client: `Status`.
    pub const STATUS: u8 = 0xFF;
}

/// Where a framed server listens or a client connects.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Endpoint {
    /// `tcp://HOST:PORT`.
    Tcp(String),
    /// `tls://HOST:PORT`: TCP with TLS.
    Tls(String),
    /// `unix:PATH`.
    Unix(PathBuf),
}

impl Endpoint {
    /// Parses `tcp://HOST:PORT`, `tls://HOST:PORT` or `unix:PATH`.
    pub fn parse(s: &str) -> Result<Endpoint, BridgeError> {
        let bad = |reason: &str| BridgeError::Address { address: s.to_string(), reason: reason.to_string() };
        let tcp = s.strip_prefix("tcp://").map(|r| ("tcp", r)).or_else(|| s.strip_prefix("tls://").map(|r| ("tls", r)));
        if let Some((scheme, rest)) = tcp {
            let rest = rest.trim_end_matches('/');
            let (host, port) = rest
                .rsplit_once(':')
                .ok_or_else(|| bad(&format!("expected {scheme}://HOST:PORT, e.g. {scheme}://127.0.0.1:50061")))?;
            if host.is_empty() || port.parse::<u16>().is_err() {
                return Err(bad(&format!("expected {scheme}://HOST:PORT with a port in 0..=65535")));
            }
            return Ok(if scheme == "tls" { Endpoint::Tls(rest.to_string()) } else { Endpoint::Tcp(rest.to_string()) });
        }
        if let Some(path) = s.strip_prefix("unix:") {
            if path.is_empty() {
                return Err(bad("expected unix:PATH, e.g. unix:/tmp/gymwire.sock"));
            }
            return Ok(Endpoint::Unix(PathBuf::from(path)));
        }
        Err(bad("expected tcp://HOST:PORT, tls://HOST:PORT or unix:PATH"))
    }
}

impl std::fmt::Display for Endpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Endpoint::Tcp(a) => write!(f, "tcp://{a}"),
            Endpoint::Tls(a) => write!(f, "tls://{a}"),
            Endpoint::Unix(p) => write!(f, "unix:{}", p.display()),
        }
    }
}

/// Reads one frame into `buf` (reused); `Ok(None)` at a clean end of stream.
async fn read_frame<R: AsyncRead + Unpin>(r: &mut R, buf: &mut Vec<u8>, max: usize) -> Result<Option<u8>> {
    let mut len = [0u8; 4];
    match r.read_exact(&mut len).await {
        Ok(_) => {}
        Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => return Ok(None),
        Err(e) => return Err(io_error("reading a frame", &e)),
    }
    let n = u32::from_le_bytes(len) as usize;
    if n == 0 {
        return Err(Error::InvalidArgument("a frame of length 0: every frame has at least its kind byte".into()));
    }
    if n > max + 1 {
        return Err(Error::ResourceExhausted(format!(
            "a frame of {} bytes is over the limit of {max} (max_message_bytes)",
            n - 1
        )));
    }
    let mut k = [0u8; 1];
    r.read_exact(&mut k).await.map_err(|e| io_error("reading a frame", &e))?;
    buf.clear();
    buf.resize(n - 1, 0);
    r.read_exact(buf).await.map_err(|e| io_error("reading a frame", &e))?;
    Ok(Some(k[0]))
}

/// Writes one frame of `msg` through `scratch` (reused).
async fn write_frame<W: AsyncWrite + Unpin>(
    w: &mut W,
    kind: u8,
    msg: &impl Message,
    scratch: &mut Vec<u8>,
) -> std::io::Result<()> {
    scratch.clear();
    let n = msg.encoded_len() + 1;
    scratch.reserve(n + 4);
    scratch.extend_from_slice(&(n as u32).to_le_bytes());
    scratch.push(kind);
    msg.encode(scratch).expect("a Vec grows as needed");
    w.write_all(scratch).await
}

fn io_error(what: &str, e: &std::io::Error) -> Error {
    Error::Remote { code: Code::Unavailable, message: format!("{what}: {e}") }
}

/// A running framed server.
pub struct FramedServer {
    endpoint: Endpoint,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<()>,
}

impl FramedServer {
    /// Where it listens (the real port when bound to port 0).
    pub fn endpoint(&self) -> &Endpoint {
        &self.endpoint
    }

    /// Stops accepting; open connections end after their in-flight request.
    pub async fn shutdown(mut self) {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        let _ = self.task.await;
    }
}

/// Listens on `endpoint` (`tcp://…`, `tls://…` or `unix:…`) and serves `service` in the
/// background. `tls://` needs the service's TLS settings; plain TCP off loopback is refused
/// unless the service's config says `insecure`.
pub async fn spawn(service: Service, endpoint: &Endpoint) -> Result<FramedServer, BridgeError> {
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let shutdown = async move {
        let _ = rx.await;
    };
    let (endpoint, task) = match endpoint {
        Endpoint::Tcp(authority) => {
            let listener = TcpListener::bind(authority.as_str())
                .await
                .map_err(|e| BridgeError::Bind { addr: authority.clone(), source: e })?;
            let local = listener.local_addr().map_err(|e| BridgeError::Bind { addr: authority.clone(), source: e })?;
            if !(local.ip().is_loopback() || service.config().insecure) {
                return Err(BridgeError::Auth(format!(
                    "tcp://{local} would send every step (and the token) in the clear beyond loopback; listen on \
                     tls://{local} with --tls-cert/--tls-key, or pass --insecure to accept that"
                )));
            }
            (Endpoint::Tcp(local.to_string()), tokio::spawn(serve_tcp(service, listener, shutdown)))
        }
        Endpoint::Tls(authority) => {
            let tls = service.config().tls.as_ref().ok_or_else(|| {
                BridgeError::Auth(format!(
                    "tls://{authority} needs the server's certificate and key (--tls-cert/--tls-key, \
                     ServerConfig::tls)"
                ))
            })?;
            let acceptor = tokio_rustls::TlsAcceptor::from(tls.to_rustls()?);
            let listener = TcpListener::bind(authority.as_str())
                .await
                .map_err(|e| BridgeError::Bind { addr: authority.clone(), source: e })?;
            let local = listener.local_addr().map_err(|e| BridgeError::Bind { addr: authority.clone(), source: e })?;
            (Endpoint::Tls(local.to_string()), tokio::spawn(serve_tls(service, listener, acceptor, shutdown)))
        }
        Endpoint::Unix(path) => {
            let listener = bind_unix(path)?;
            (Endpoint::Unix(path.clone()), tokio::spawn(serve_unix(service, listener, path.clone(), shutdown)))
        }
    };
    Ok(FramedServer { endpoint, stop: Some(tx), task })
}

/// Binds a Unix socket, replacing a stale socket file (one nobody listens on) but never any
/// other file.
fn bind_unix(path: &Path) -> Result<UnixListener, BridgeError> {
    let fail = |source: std::io::Error| BridgeError::Bind { addr: format!("unix:{}", path.display()), source };
    if let Ok(meta) = std::fs::symlink_metadata(path) {
        use std::os::unix::fs::FileTypeExt;
        if !meta.file_type().is_socket() {
            return Err(fail(std::io::Error::new(
                std::io::ErrorKind::AlreadyExists,
                "the path exists and is not a socket; refusing to replace it",
            )));
        }
        if std::os::unix::net::UnixStream::connect(path).is_ok() {
            return Err(fail(std::io::Error::new(std::io::ErrorKind::AddrInUse, "a server is listening there")));
        }
        std::fs::remove_file(path).map_err(fail)?;
    }
    UnixListener::bind(path).map_err(fail)
}

/// Serves framed connections on `listener` until `shutdown` resolves; its connections then end
/// after their in-flight request (the service, which other transports may share, goes on).
pub async fn serve_tcp(service: Service, listener: TcpListener, shutdown: impl Future<Output = ()>) {
    let accept = || async {
        let (stream, _) = listener.accept().await?;
        // Without it every small reply waits for the peer's delayed ACK.
        stream.set_nodelay(true)?;
        Ok(std::future::ready(Ok(stream.into_split())))
    };
    accept_loop(service, accept, shutdown).await;
}

/// [`serve_tcp`] over TLS: each connection's handshake runs in its own task (bounded by
/// ten seconds), so a slow or silent peer holds up nobody else.
pub async fn serve_tls(
    service: Service,
    listener: TcpListener,
    acceptor: tokio_rustls::TlsAcceptor,
    shutdown: impl Future<Output = ()>,
) {
    let accept = || async {
        let (stream, peer) = listener.accept().await?;
        stream.set_nodelay(true)?;
        let acceptor = acceptor.clone();
        Ok(async move {
            let tls = tokio::time::timeout(TLS_HANDSHAKE_TIMEOUT, acceptor.accept(stream))
                .await
                .map_err(|_| std::io::Error::new(std::io::ErrorKind::TimedOut, "no TLS handshake"))?
                .inspect_err(|e| tracing::info!("framed TLS handshake with {peer} failed: {e}"))?;
            Ok(tokio::io::split(tls))
        })
    };
    accept_loop(service, accept, shutdown).await;
}

/// How long a `tls://` peer has to finish its handshake.
const TLS_HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

/// [`serve_tcp`] on a Unix socket; removes the socket file when it stops.
pub async fn serve_unix(service: Service, listener: UnixListener, path: PathBuf, shutdown: impl Future<Output = ()>) {
    let accept = || async { Ok(std::future::ready(Ok(listener.accept().await?.0.into_split()))) };
    accept_loop(service, accept, shutdown).await;
    let _ = std::fs::remove_file(&path);
}

/// Accepts connections until `shutdown`, one task each, which first finishes the connection's
/// setup (`H`: a TLS handshake, or nothing) and then serves its read and write halves.
async fn accept_loop<R, W, H, F>(service: Service, mut accept: impl FnMut() -> F, shutdown: impl Future<Output = ()>)
where
    R: AsyncRead + Unpin + Send + 'static,
    W: AsyncWrite + Unpin + Send + 'static,
    H: Future<Output = std::io::Result<(R, W)>> + Send + 'static,
    F: Future<Output = std::io::Result<H>>,
{
    let (stop, stopped) = tokio::sync::watch::channel(false);
    tokio::pin!(shutdown);
    loop {
        let accepted = tokio::select! {
            a = accept() => a,
            () = &mut shutdown => break,
        };
        match accepted {
            Ok(setup) => {
                let (service, stopped) = (service.clone(), stopped.clone());
                tokio::spawn(async move {
                    if let Ok((r, w)) = setup.await {
                        connection(service, r, w, stopped).await;
                    }
                });
            }
            Err(e) => {
                tracing::warn!("framed accept failed: {e}");
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        }
    }
    stop.send_replace(true);
}

/// One connection: frames in, frames out, until the client closes, closes its session, sends
/// something that cannot be read, or the service or this listener shuts down.
async fn connection<R: AsyncRead + Unpin, W: AsyncWrite + Unpin>(
    service: Service,
    r: R,
    w: W,
    mut stopped: tokio::sync::watch::Receiver<bool>,
) {
    let max = service.config().max_message_bytes;
    let mut reader = BufReader::with_capacity(64 << 10, r);
    let mut writer = BufWriter::with_capacity(64 << 10, w);
    let (mut buf, mut scratch) = (Vec::new(), Vec::new());
    let mut closing = service.closing();
    let mut authed = service.config().token.is_none();
    let mut stream: Option<StreamSession> = None;
    loop {
        let frame = tokio::select! {
            biased;
            f = read_frame(&mut reader, &mut buf, max) => f,
            () = async {
                tokio::select! {
                    _ = closing.wait_for(|c| *c) => {}
                    _ = stopped.wait_for(|c| *c) => {}
                }
            } => {
                let s = pb::Status::from(Error::Remote { code: Code::Unavailable, message: "the server is shutting down".into() });
                let _ = write_frame(&mut writer, kind::STATUS, &s, &mut scratch).await;
                let _ = writer.flush().await;
                return;
            }
        };
        let (k, fatal) = match frame {
            Ok(None) => return,
            Ok(Some(k)) => (k, None),
            Err(e) => (0, Some(e)),
        };
        let reply: std::result::Result<(), Error> = match (k, fatal) {
            (_, Some(e)) => Err(e),
            (kind::AUTH, None) => match &service.config().token {
                Some(t) if token_matches(t, &buf) => {
                    authed = true;
                    Ok(())
                }
                Some(_) => Err(unauthenticated("the bearer token is not valid")),
                None => Ok(()),
            },
            (_, None) if !authed => Err(unauthenticated(
                "this server requires a bearer token: send an auth frame first (GYMWIRE_TOKEN or GYMWIRE_TOKEN_FILE)",
            )),
            (kind::HANDSHAKE, None) => match pb::HandshakeRequest::decode(buf.as_slice()) {
                Ok(req) => match service.handshake(&req) {
                    Ok(resp) => write_frame(&mut writer, kind::HANDSHAKE_REPLY, &resp, &mut scratch)
                        .await
                        .map_err(|e| io_error("writing", &e)),
                    // A refused handshake is an answer, not the end of the connection.
                    Err(e) => write_status(&mut writer, e, &mut scratch).await,
                },
                Err(e) => Err(Error::InvalidArgument(format!("undecodable HandshakeRequest: {e}"))),
            },
            (kind::SESSION, None) => match pb::SessionRequest::decode(buf.as_slice()) {
                Ok(req) => {
                    let session = match &mut stream {
                        Some(s) => Ok(s),
                        None => service.open_stream().map(|s| stream.insert(s)),
                    };
                    match session {
                        Ok(s) => {
                            let resp = s.handle(req);
                            let done = s.is_done();
                            let sent = write_frame(&mut writer, kind::SESSION_REPLY, &resp, &mut scratch)
                                .await
                                .map_err(|e| io_error("writing", &e));
                            if done {
                                stream = None;
                            }
                            sent
                        }
                        Err(e) => write_status(&mut writer, e, &mut scratch).await,
                    }
                }
                Err(e) => Err(Error::InvalidArgument(format!("undecodable SessionRequest: {e}"))),
            },
            (other, None) => Err(Error::InvalidArgument(format!(
                "unknown frame kind {other:#04x}: expected auth (0x01), handshake (0x02) or session (0x03)"
            ))),
        };
        if let Err(e) = reply {
            // The stream cannot be trusted past this point: say why and hang up.
            let _ = write_status(&mut writer, e, &mut scratch).await;
            let _ = writer.flush().await;
            return;
        }
        // Pipelined requests already buffered are answered before the replies go out.
        if reader.buffer().is_empty() && writer.flush().await.is_err() {
            return;
        }
    }
}

fn unauthenticated(message: &str) -> Error {
    Error::Remote { code: Code::Unauthenticated, message: message.into() }
}

async fn write_status<W: AsyncWrite + Unpin>(w: &mut W, e: Error, scratch: &mut Vec<u8>) -> Result<()> {
    write_frame(w, kind::STATUS, &pb::Status::from(e), scratch).await.map_err(|e| io_error("writing", &e))
}

/// The client end of a framed connection: what a [`crate::grpc_client::Session`] sends its
/// requests over for `tcp://` and `unix:` addresses.
pub struct FramedLink {
    reader: BufReader<Box<dyn AsyncRead + Send + Unpin>>,
    writer: BufWriter<Box<dyn AsyncWrite + Send + Unpin>>,
    buf: Vec<u8>,
    scratch: Vec<u8>,
    max: usize,
    spin: Duration,
}

impl FramedLink {
    /// Connects to `endpoint` within `config.connect_timeout` (over TLS with `config.tls` for
    /// `tls://`) and sends `config.token` when set.
    pub async fn connect(endpoint: &Endpoint, config: &crate::config::ClientConfig) -> Result<FramedLink, BridgeError> {
        let (token, timeout, max_message_bytes) =
            (config.token.as_ref(), config.connect_timeout, config.max_message_bytes);
        let fail = |reason: String| BridgeError::Connect { addr: endpoint.to_string(), reason };
        let (r, w): (Box<dyn AsyncRead + Send + Unpin>, Box<dyn AsyncWrite + Send + Unpin>) = match endpoint {
            Endpoint::Tcp(a) => {
                let s = tokio::time::timeout(timeout, TcpStream::connect(a.as_str()))
                    .await
                    .map_err(|_| fail(format!("no connection within {timeout:?}")))?
                    .map_err(|e| fail(e.to_string()))?;
                s.set_nodelay(true).map_err(|e| fail(e.to_string()))?;
                let (r, w) = s.into_split();
                (Box::new(r), Box::new(w))
            }
            Endpoint::Tls(a) => {
                let tls = config.tls.as_ref().ok_or_else(|| fail(crate::auth::missing_ca("tls://")))?;
                let host = a.rsplit_once(':').map_or(a.as_str(), |(h, _)| h);
                let (rustls_config, name) = tls.to_rustls(host)?;
                let connect = async {
                    let s = TcpStream::connect(a.as_str()).await?;
                    s.set_nodelay(true)?;
                    tokio_rustls::TlsConnector::from(rustls_config).connect(name, s).await
                };
                let s = tokio::time::timeout(timeout, connect)
                    .await
                    .map_err(|_| fail(format!("no TLS connection within {timeout:?}")))?
                    .map_err(|e| fail(format!("TLS: {e}")))?;
                let (r, w) = tokio::io::split(s);
                (Box::new(r), Box::new(w))
            }
            Endpoint::Unix(p) => {
                let s = tokio::time::timeout(timeout, UnixStream::connect(p))
                    .await
                    .map_err(|_| fail(format!("no connection within {timeout:?}")))?
                    .map_err(|e| fail(e.to_string()))?;
                let (r, w) = s.into_split();
                (Box::new(r), Box::new(w))
            }
        };
        let mut link = FramedLink {
            reader: BufReader::with_capacity(64 << 10, r),
            writer: BufWriter::with_capacity(64 << 10, w),
            buf: Vec::new(),
            scratch: Vec::new(),
            max: max_message_bytes,
            spin: Duration::ZERO,
        };
        if let Some(t) = token {
            link.scratch.clear();
            let bytes = t.expose().as_bytes();
            link.scratch.extend_from_slice(&((bytes.len() + 1) as u32).to_le_bytes());
            link.scratch.push(kind::AUTH);
            link.scratch.extend_from_slice(bytes);
            link.writer.write_all(&link.scratch).await.map_err(|e| fail(e.to_string()))?;
        }
        Ok(link)
    }

    /// Polls for each reply for up to `spin` before parking (see [`poll_briefly`]).
    pub fn with_reply_spin(mut self, spin: Duration) -> FramedLink {
        self.spin = spin;
        self
    }

    /// Queues a request; [`flush`](Self::flush) sends what is queued.
    pub async fn send(&mut self, req: &pb::SessionRequest) -> Result<()> {
        write_frame(&mut self.writer, kind::SESSION, req, &mut self.scratch).await.map_err(|e| io_error("sending", &e))
    }

    /// Sends the queued requests.
    pub async fn flush(&mut self) -> Result<()> {
        self.writer.flush().await.map_err(|e| io_error("sending", &e))
    }

    /// The handshake for `env_id` (empty: the server's default env).
    pub async fn handshake(&mut self, env_id: &str) -> Result<pb::HandshakeResponse> {
        let req =
            pb::HandshakeRequest { protocol_version: gymwire_proto::PROTOCOL_VERSION, env_id: env_id.to_string() };
        self.handshake_with(&req).await
    }

    /// The handshake `req` as it is (another protocol version, say).
    pub async fn handshake_with(&mut self, req: &pb::HandshakeRequest) -> Result<pb::HandshakeResponse> {
        write_frame(&mut self.writer, kind::HANDSHAKE, req, &mut self.scratch)
            .await
            .map_err(|e| io_error("sending", &e))?;
        self.flush().await?;
        match self.next_frame().await? {
            kind::HANDSHAKE_REPLY => pb::HandshakeResponse::decode(self.buf.as_slice())
                .map_err(|e| Error::InvalidArgument(format!("undecodable HandshakeResponse: {e}"))),
            k => Err(unexpected_frame(k)),
        }
    }

    /// The next session reply.
    pub async fn recv(&mut self) -> Result<pb::SessionResponse> {
        match self.next_frame().await? {
            kind::SESSION_REPLY => pb::SessionResponse::decode(self.buf.as_slice())
                .map_err(|e| Error::InvalidArgument(format!("undecodable SessionResponse: {e}"))),
            k => Err(unexpected_frame(k)),
        }
    }

    /// The next frame's kind, its payload in `buf`; a status frame becomes its error.
    async fn next_frame(&mut self) -> Result<u8> {
        let max = self.max;
        let spin = self.spin;
        let frame = poll_briefly(read_frame(&mut self.reader, &mut self.buf, max), spin).await;
        let k = frame?
            .ok_or_else(|| io_error("the server closed the connection", &std::io::ErrorKind::UnexpectedEof.into()))?;
        if k == kind::STATUS {
            let s = pb::Status::decode(self.buf.as_slice())
                .map_err(|e| Error::InvalidArgument(format!("undecodable Status: {e}")))?;
            return Err(Error::remote(s.code, s.message));
        }
        Ok(k)
    }
}

/// Awaits `fut`, polling it without parking for up to `spin` first (yielding to the runtime,
/// which polls its I/O driver without blocking in between). On a virtual machine waking a
/// halted vCPU costs more than a whole loopback round trip (docs/bench.md); a client that
/// expects its reply within microseconds gets it sooner by not halting. Zero: plain `await`.
pub async fn poll_briefly<F: Future>(fut: F, spin: Duration) -> F::Output {
    let mut fut = std::pin::pin!(fut);
    if !spin.is_zero() {
        let until = std::time::Instant::now() + spin;
        loop {
            let polled = std::future::poll_fn(|cx| match fut.as_mut().poll(cx) {
                std::task::Poll::Ready(r) => std::task::Poll::Ready(Some(r)),
                std::task::Poll::Pending => std::task::Poll::Ready(None),
            })
            .await;
            if let Some(r) = polled {
                return r;
            }
            if std::time::Instant::now() >= until {
                break;
            }
            tokio::task::yield_now().await;
        }
    }
    fut.await
}

fn unexpected_frame(k: u8) -> Error {
    Error::Remote { code: Code::Internal, message: format!("the server answered with a frame of kind {k:#04x}") }
}

/// The framed path as a relay [`Backend`](crate::relay::Backend): each unary session is one
/// connection. It puts a framed server behind the gRPC⟷zenoh relay, and it is how
/// `gymwire check` runs the conformance suite (a gRPC client) against a framed server.
pub struct FramedBackend {
    endpoint: Endpoint,
    config: crate::config::ClientConfig,
    sessions: std::sync::Mutex<std::collections::HashMap<String, std::sync::Arc<tokio::sync::Mutex<FramedLink>>>>,
}

impl FramedBackend {
    /// A backend reaching the framed server at `endpoint`.
    pub fn new(endpoint: Endpoint, config: crate::config::ClientConfig) -> FramedBackend {
        FramedBackend { endpoint, config, sessions: Default::default() }
    }

    async fn link(&self) -> Result<FramedLink> {
        let c = &self.config;
        FramedLink::connect(&self.endpoint, c)
            .await
            .map_err(|e| Error::Remote { code: Code::Unavailable, message: e.to_string() })
    }

    fn session(&self, sid: &str) -> Result<std::sync::Arc<tokio::sync::Mutex<FramedLink>>> {
        self.sessions.lock().expect("framed sessions").get(sid).cloned().ok_or_else(|| {
            Error::NotFound(format!("session {sid:?} is not open (closed, expired after idling, or never opened)"))
        })
    }
}

async fn exchange(link: &mut FramedLink, req: pb::SessionRequest) -> Result<pb::SessionResponse> {
    link.send(&req).await?;
    link.flush().await?;
    link.recv().await
}

#[tonic::async_trait]
impl crate::relay::Backend for FramedBackend {
    async fn handshake(&self, req: pb::HandshakeRequest) -> Result<pb::HandshakeResponse> {
        self.link().await?.handshake_with(&req).await
    }

    async fn open(&self, req: pb::OpenRequest) -> Result<pb::OpenResponse> {
        let mut link = self.link().await?;
        let reply =
            exchange(&mut link, pb::SessionRequest { id: 0, kind: Some(pb::session_request::Kind::Open(req)) }).await?;
        match reply.kind {
            Some(pb::session_response::Kind::Open(o)) => {
                let link = std::sync::Arc::new(tokio::sync::Mutex::new(link));
                self.sessions.lock().expect("framed sessions").insert(o.session_id.clone(), link);
                Ok(o)
            }
            Some(pb::session_response::Kind::Error(s)) => Err(Error::remote(s.code, s.message)),
            _ => Err(unexpected_frame(kind::SESSION_REPLY)),
        }
    }

    async fn call(&self, req: pb::CallRequest) -> Result<pb::SessionResponse> {
        let link = self.session(&req.session_id)?;
        let request = req.request.ok_or_else(|| Error::InvalidArgument("call has no request".into()))?;
        if matches!(request.kind, Some(pb::session_request::Kind::Open(_))) {
            return Err(Error::InvalidArgument("open is not allowed in Call; use OpenSession".into()));
        }
        let closing = matches!(request.kind, Some(pb::session_request::Kind::Close(_)));
        let reply = exchange(&mut *link.lock().await, request).await;
        if closing || reply.is_err() {
            self.sessions.lock().expect("framed sessions").remove(&req.session_id);
        }
        reply
    }

    async fn close(&self, req: pb::CloseSessionRequest) -> Result<pb::CloseSessionResponse> {
        // Dropping the connection closes the session's envs on the server.
        match self.sessions.lock().expect("framed sessions").remove(&req.session_id) {
            Some(_) => Ok(pb::CloseSessionResponse {}),
            None => Err(Error::NotFound(format!("session {:?} is not open", req.session_id))),
        }
    }
}
