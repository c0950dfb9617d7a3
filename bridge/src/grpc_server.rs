//! The gRPC env server: `EnvService` over [`crate::session::Session`], plus the standard health
//! service, message-size limits, keepalive and graceful shutdown.

use std::collections::HashMap;
use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::Instant;

use tokio::net::TcpListener;
use tokio::sync::{Mutex, oneshot};
use tonic::service::interceptor::InterceptedService;
use tonic::{Request, Response, Status, Streaming};

use gymwire_proto::pb::env_service_server::{EnvService, EnvServiceServer};
use gymwire_proto::pb::{self, session_request::Kind as Req, session_response::Kind as Resp};
use gymwire_proto::{Error, Registry};

use crate::auth::{TokenCheck, check_listen};
use crate::config::ServerConfig;
use crate::error::BridgeError;
use crate::session::{Session, handshake};

struct UnaryEntry {
    session: Session,
    last_used: Instant,
    slow: bool,
    _slot: SessionSlot,
}

struct Shared {
    registry: Registry,
    config: ServerConfig,
    unary: std::sync::Mutex<HashMap<String, Arc<Mutex<UnaryEntry>>>>,
    open_sessions: Arc<AtomicUsize>,
    next_session: AtomicU64,
    /// Flips to true when the server begins shutting down; session streams then end with
    /// UNAVAILABLE after their in-flight request, so graceful shutdown can complete.
    closing: tokio::sync::watch::Sender<bool>,
}

impl Shared {
    /// Reserves a session slot, or says why not.
    fn admit(&self) -> Result<SessionSlot, Error> {
        let n = self.open_sessions.fetch_add(1, Ordering::SeqCst);
        if n >= self.config.max_sessions {
            self.open_sessions.fetch_sub(1, Ordering::SeqCst);
            return Err(Error::ResourceExhausted(format!(
                "this server already holds {n} sessions, its limit; close one or retry later"
            )));
        }
        Ok(SessionSlot(self.open_sessions.clone()))
    }

    fn new_id(&self) -> String {
        format!("s{}-{}", std::process::id(), self.next_session.fetch_add(1, Ordering::Relaxed))
    }

    /// Closes unary sessions idle for longer than the timeout and frees their slots.
    fn expire_idle(&self) {
        let timeout = self.config.session_idle_timeout;
        self.unary.lock().expect("session table").retain(|_, e| match e.try_lock() {
            Ok(g) => g.last_used.elapsed() < timeout,
            Err(_) => true, // in use right now
        });
    }
}

/// One of the server's `max_sessions` places, released on drop however the session ends. It
/// holds the counter, not `Shared`, because unary entries live inside `Shared`.
struct SessionSlot(Arc<AtomicUsize>);

impl Drop for SessionSlot {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

/// The `EnvService` implementation. Cheap to clone.
#[derive(Clone)]
pub struct EnvServer {
    shared: Arc<Shared>,
}

impl EnvServer {
    /// A service serving every env of `registry`.
    pub fn new(registry: Registry, config: ServerConfig) -> EnvServer {
        EnvServer {
            shared: Arc::new(Shared {
                registry,
                config,
                unary: std::sync::Mutex::new(HashMap::new()),
                open_sessions: Arc::new(AtomicUsize::new(0)),
                next_session: AtomicU64::new(1),
                closing: tokio::sync::watch::channel(false).0,
            }),
        }
    }

    /// The tonic service with this server's message-size limits and its token check.
    pub fn into_service(self) -> InterceptedService<EnvServiceServer<EnvServer>, TokenCheck> {
        let max = self.shared.config.max_message_bytes;
        let check = TokenCheck::new(self.shared.config.token.clone());
        InterceptedService::new(
            EnvServiceServer::new(self).max_decoding_message_size(max).max_encoding_message_size(max),
            check,
        )
    }
}

fn run_env<T>(f: impl FnOnce() -> T) -> T {
    // Env calls are synchronous and may be long (a rollout, a render). On the multi-threaded
    // runtime, block_in_place lets other connections proceed meanwhile.
    match tokio::runtime::Handle::try_current() {
        Ok(h) if h.runtime_flavor() == tokio::runtime::RuntimeFlavor::MultiThread => tokio::task::block_in_place(f),
        _ => f(),
    }
}

fn is_long(req: &Req) -> bool {
    matches!(req, Req::Rollout(_) | Req::Render(_) | Req::StepBatch(_) | Req::ResetBatch(_))
}

/// A call longer than this marks its session's env as slow.
const SLOW_CALL: std::time::Duration = std::time::Duration::from_millis(1);

/// Answers `req`. Long calls of a session whose env has proven slow leave the async worker
/// (`block_in_place`, about 30 µs here); for fast envs that hand-off would cost more than the
/// call itself, so they run inline until one takes longer than [`SLOW_CALL`].
fn respond(session: &mut Session, req: Req, slow: &mut bool) -> Result<Resp, Error> {
    if *slow && is_long(&req) {
        return run_env(|| session.handle(req));
    }
    let t0 = Instant::now();
    let r = session.handle(req);
    if t0.elapsed() > SLOW_CALL {
        *slow = true;
    }
    r
}

type SessionStream = Pin<Box<dyn tokio_stream::Stream<Item = Result<pb::SessionResponse, Status>> + Send>>;

#[tonic::async_trait]
impl EnvService for EnvServer {
    async fn handshake(
        &self,
        request: Request<pb::HandshakeRequest>,
    ) -> Result<Response<pb::HandshakeResponse>, Status> {
        Ok(Response::new(handshake(&self.shared.registry, &self.shared.config, request.get_ref())?))
    }

    type SessionStream = SessionStream;

    async fn session(
        &self,
        request: Request<Streaming<pb::SessionRequest>>,
    ) -> Result<Response<SessionStream>, Status> {
        let state = StreamState {
            _slot: self.shared.admit()?,
            inbound: request.into_inner(),
            session: None,
            closing: self.shared.closing.subscribe(),
            shared: self.shared.clone(),
            done: false,
            slow: false,
        };
        // The reply stream is polled by the task that writes this HTTP/2 stream, and it reads the
        // next request itself: no task or channel in between, one wake-up fewer per step.
        let replies = futures_util::stream::unfold(state, |mut st| async move { st.next().await.map(|r| (r, st)) });
        Ok(Response::new(Box::pin(replies)))
    }

    async fn open_session(&self, request: Request<pb::OpenRequest>) -> Result<Response<pb::OpenResponse>, Status> {
        self.shared.expire_idle();
        let slot = self.shared.admit()?;
        let sid = self.shared.new_id();
        let (session, resp) =
            run_env(|| Session::open(&self.shared.registry, &self.shared.config, request.get_ref(), &sid))?;
        let entry = UnaryEntry { session, last_used: Instant::now(), slow: false, _slot: slot };
        self.shared.unary.lock().expect("session table").insert(sid, Arc::new(Mutex::new(entry)));
        Ok(Response::new(resp))
    }

    async fn call(&self, request: Request<pb::CallRequest>) -> Result<Response<pb::SessionResponse>, Status> {
        let pb::CallRequest { session_id, request } = request.into_inner();
        let entry = self.shared.unary.lock().expect("session table").get(&session_id).cloned().ok_or_else(|| {
            Error::NotFound(format!(
                "session {session_id:?} is not open (closed, expired after idling, or never opened)"
            ))
        })?;
        let req = request.ok_or_else(|| Error::InvalidArgument("call has no request".into()))?;
        let kind = match req.kind {
            None => return Err(Error::InvalidArgument("session request has no call set".into()).into()),
            Some(Req::Open(_)) => {
                return Err(Error::InvalidArgument("open is not allowed in Call; use OpenSession".into()).into());
            }
            Some(k) => k,
        };
        let closing = matches!(kind, Req::Close(_));
        let mut guard = entry.lock().await;
        guard.last_used = Instant::now();
        let UnaryEntry { session, slow, .. } = &mut *guard;
        let resp = respond(session, kind, slow)?;
        drop(guard);
        if closing {
            self.remove_unary(&session_id);
        }
        Ok(Response::new(pb::SessionResponse { id: req.id, kind: Some(resp) }))
    }

    async fn close_session(
        &self,
        request: Request<pb::CloseSessionRequest>,
    ) -> Result<Response<pb::CloseSessionResponse>, Status> {
        let sid = &request.get_ref().session_id;
        if !self.remove_unary(sid) {
            return Err(Error::NotFound(format!("session {sid:?} is not open")).into());
        }
        Ok(Response::new(pb::CloseSessionResponse {}))
    }
}

/// One session stream: reads a request, answers it, until the client closes, sends `close`,
/// or the server shuts down. Dropping it (client gone) closes the session's envs.
struct StreamState {
    _slot: SessionSlot,
    inbound: Streaming<pb::SessionRequest>,
    session: Option<Session>,
    closing: tokio::sync::watch::Receiver<bool>,
    shared: Arc<Shared>,
    done: bool,
    slow: bool,
}

impl StreamState {
    async fn next(&mut self) -> Option<Result<pb::SessionResponse, Status>> {
        if self.done {
            return None;
        }
        let closing = &mut self.closing;
        let next = tokio::select! {
            biased;
            m = self.inbound.message() => m,
            () = async { let _ = closing.wait_for(|c| *c).await; } => {
                self.done = true;
                return Some(Err(Status::unavailable("the server is shutting down")));
            }
        };
        let msg = match next {
            Ok(Some(m)) => m,
            Ok(None) => return None,
            Err(status) => {
                // Undecodable or oversized message: the stream cannot continue; say why.
                self.done = true;
                return Some(Err(status));
            }
        };
        let kind = match (msg.kind, self.session.as_mut()) {
            (None, _) => Err(Error::InvalidArgument("session request has no call set".into())),
            (Some(Req::Open(open)), None) => {
                let sid = self.shared.new_id();
                run_env(|| Session::open(&self.shared.registry, &self.shared.config, &open, &sid)).map(|(s, resp)| {
                    self.session = Some(s);
                    Resp::Open(resp)
                })
            }
            (Some(_), None) => Err(Error::FailedPrecondition("the session is not open; send open first".into())),
            (Some(req), Some(s)) => {
                self.done = matches!(req, Req::Close(_));
                respond(s, req, &mut self.slow)
            }
        };
        let kind = kind.unwrap_or_else(|e| Resp::Error(e.into()));
        Some(Ok(pb::SessionResponse { id: msg.id, kind: Some(kind) }))
    }
}

impl EnvServer {
    /// Removes a unary session; its envs close and its slot frees when the entry drops (at
    /// once, or when an in-flight call on it finishes).
    fn remove_unary(&self, sid: &str) -> bool {
        self.shared.unary.lock().expect("session table").remove(sid).is_some()
    }
}

/// A running server: its bound address and a handle to stop it.
pub struct RunningServer {
    /// The address it listens on (the real port when bound to port 0).
    pub local_addr: SocketAddr,
    shutdown: Option<oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<Result<(), BridgeError>>,
}

impl RunningServer {
    /// `grpc://ip:port` of the server.
    pub fn address(&self) -> String {
        format!("grpc://{}", self.local_addr)
    }

    /// Graceful shutdown: stop accepting, let in-flight calls finish, then return.
    pub async fn shutdown(mut self) -> Result<(), BridgeError> {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
        self.task.await.map_err(|e| BridgeError::Serve(e.to_string()))?
    }
}

/// Binds `listen` (e.g. `127.0.0.1:0`) and serves `registry` in the background. A
/// non-loopback address without TLS is refused unless `config.insecure`.
pub async fn spawn(registry: Registry, config: ServerConfig, listen: SocketAddr) -> Result<RunningServer, BridgeError> {
    check_listen(listen, config.tls.is_some(), config.insecure)?;
    let listener =
        TcpListener::bind(listen).await.map_err(|e| BridgeError::Bind { addr: listen.to_string(), source: e })?;
    let local_addr = listener.local_addr().map_err(|e| BridgeError::Bind { addr: listen.to_string(), source: e })?;
    let (tx, rx) = oneshot::channel::<()>();
    let task = tokio::spawn(serve_listener(registry, config, listener, async move {
        let _ = rx.await;
    }));
    Ok(RunningServer { local_addr, shutdown: Some(tx), task })
}

/// Serves on `listener` until `shutdown` resolves.
pub async fn serve_listener(
    registry: Registry,
    config: ServerConfig,
    listener: TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), BridgeError> {
    serve_listener_with(registry, config, listener, shutdown, |r| r).await
}

/// [`serve_listener`] with more services beside `EnvService` (the robot's e-stop service),
/// served under the same TLS; each extra service does its own token check.
pub async fn serve_listener_with(
    registry: Registry,
    config: ServerConfig,
    listener: TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
    extra: impl FnOnce(tonic::service::Routes) -> tonic::service::Routes,
) -> Result<(), BridgeError> {
    if let Ok(addr) = listener.local_addr() {
        check_listen(addr, config.tls.is_some(), config.insecure)?;
    }
    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    health_reporter.set_serving::<EnvServiceServer<EnvServer>>().await;
    let server = EnvServer::new(registry, config.clone());
    let closing = server.shared.closing.clone();
    let reaper = {
        let shared = server.shared.clone();
        let every = (config.session_idle_timeout / 4).max(std::time::Duration::from_millis(100));
        tokio::spawn(async move {
            loop {
                tokio::time::sleep(every).await;
                shared.expire_idle();
            }
        })
    };
    // With a caller-supplied listener tonic does not set TCP_NODELAY itself; without it every
    // small reply waits for the peer's delayed ACK (~40 ms).
    let incoming = tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
    let (stop_tx, stop_rx) = oneshot::channel::<()>();
    let mut builder = tonic::transport::Server::builder();
    if let Some(tls) = &config.tls {
        builder = builder.tls_config(tls.to_tonic()).map_err(|e| BridgeError::Auth(format!("TLS setup: {e}")))?;
    }
    let routes = extra(tonic::service::Routes::new(health_service).add_service(server.into_service()));
    let serve = builder
        .tcp_nodelay(true)
        .http2_keepalive_interval(config.keepalive_interval)
        .http2_keepalive_timeout(Some(config.keepalive_timeout))
        .add_routes(routes)
        .serve_with_incoming_shutdown(incoming, async {
            let _ = stop_rx.await;
        });
    tokio::pin!(serve);
    let result = tokio::select! {
        r = &mut serve => r,
        () = shutdown => {
            // Stop accepting and let in-flight calls finish; sessions still open after the grace
            // period are cut off.
            let _ = stop_tx.send(());
            closing.send_replace(true);
            match tokio::time::timeout(config.shutdown_grace, &mut serve).await {
                Ok(r) => r,
                Err(_) => {
                    tracing::info!("shutdown grace of {:?} over; dropping open sessions", config.shutdown_grace);
                    Ok(())
                }
            }
        }
    };
    reaper.abort();
    result.map_err(|e| BridgeError::Serve(e.to_string()))
}
