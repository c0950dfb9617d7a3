//! The env service, independent of any transport: handshake, unary sessions (open / call /
//! close) and session streams, with admission (`max_sessions`), session ids, idle expiry and
//! shutdown. It answers with `gymwire_proto` types and [`Error`]; gRPC ([`crate::grpc_server`]),
//! zenoh ([`crate::zenoh_transport`]) and the framed path ([`crate::framed`]) only translate
//! their messages to these calls and an [`Error`] to their status (the mapping lives once, in
//! `gymwire_proto::error`).
//!
//! The per-request semantics (validation, autoreset, rollouts) are [`Session`]'s.

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use tokio::sync::{Mutex, watch};

use gymwire_proto::pb::{self, session_request::Kind as Req, session_response::Kind as Resp};
use gymwire_proto::{Error, Registry, Result};

use crate::config::ServerConfig;
use crate::session::{Session, handshake};

/// The service: cheap to clone, shared by every connection of every transport of one server.
#[derive(Clone)]
pub struct Service {
    shared: Arc<Shared>,
}

struct Shared {
    registry: Registry,
    config: ServerConfig,
    unary: std::sync::Mutex<HashMap<String, Arc<Mutex<UnaryEntry>>>>,
    open_sessions: Arc<AtomicUsize>,
    next_session: AtomicU64,
    /// Flips to true when the server begins shutting down; session streams then end after
    /// their in-flight request, so that a graceful shutdown can complete.
    closing: watch::Sender<bool>,
}

impl Shared {
    fn new_id(&self) -> String {
        format!("s{}-{}", std::process::id(), self.next_session.fetch_add(1, Ordering::Relaxed))
    }
}

struct UnaryEntry {
    session: Session,
    last_used: Instant,
    slow: bool,
    _slot: SessionSlot,
}

/// One of the server's `max_sessions` places, released on drop however the session ends. It
/// holds the counter, not `Shared`, because unary entries live inside `Shared`.
struct SessionSlot(Arc<AtomicUsize>);

impl Drop for SessionSlot {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

impl Service {
    /// A service serving every env of `registry` under `config`'s limits.
    pub fn new(registry: Registry, config: ServerConfig) -> Service {
        Service {
            shared: Arc::new(Shared {
                registry,
                config,
                unary: std::sync::Mutex::new(HashMap::new()),
                open_sessions: Arc::new(AtomicUsize::new(0)),
                next_session: AtomicU64::new(1),
                closing: watch::channel(false).0,
            }),
        }
    }

    /// The server's settings.
    pub fn config(&self) -> &ServerConfig {
        &self.shared.config
    }

    /// The protocol handshake for `req.env_id` (empty: the registry's default env).
    pub fn handshake(&self, req: &pb::HandshakeRequest) -> Result<pb::HandshakeResponse> {
        handshake(&self.shared.registry, &self.shared.config, req)
    }

    /// Admits a session stream: the caller feeds it the stream's requests in order. Refused
    /// with RESOURCE_EXHAUSTED at `max_sessions`.
    pub fn open_stream(&self) -> Result<StreamSession> {
        Ok(StreamSession { _slot: self.admit()?, shared: self.shared.clone(), session: None, done: false, slow: false })
    }

    /// Opens a server-held session driven by [`call`](Self::call), closed by
    /// [`close`](Self::close) or after idling for `session_idle_timeout`.
    pub fn open(&self, req: &pb::OpenRequest) -> Result<pb::OpenResponse> {
        self.expire_idle();
        let slot = self.admit()?;
        let sid = self.shared.new_id();
        let (session, resp) = run_env(|| Session::open(&self.shared.registry, &self.shared.config, req, &sid))?;
        let entry = UnaryEntry { session, last_used: Instant::now(), slow: false, _slot: slot };
        self.shared.unary.lock().expect("session table").insert(sid, Arc::new(Mutex::new(entry)));
        Ok(resp)
    }

    /// One request on a unary session. Calls on one session are serialized; on different
    /// sessions they run concurrently.
    pub async fn call(&self, req: pb::CallRequest) -> Result<pb::SessionResponse> {
        let pb::CallRequest { session_id, request } = req;
        let entry = self.shared.unary.lock().expect("session table").get(&session_id).cloned().ok_or_else(|| {
            Error::NotFound(format!(
                "session {session_id:?} is not open (closed, expired after idling, or never opened)"
            ))
        })?;
        let req = request.ok_or_else(|| Error::InvalidArgument("call has no request".into()))?;
        let kind = match req.kind {
            None => return Err(Error::InvalidArgument("session request has no call set".into())),
            Some(Req::Open(_)) => {
                return Err(Error::InvalidArgument("open is not allowed in Call; use OpenSession".into()));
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
            self.remove(&session_id);
        }
        Ok(pb::SessionResponse { id: req.id, kind: Some(resp) })
    }

    /// Closes a unary session; its envs close when an in-flight call on it finishes.
    pub fn close(&self, req: &pb::CloseSessionRequest) -> Result<pb::CloseSessionResponse> {
        if !self.remove(&req.session_id) {
            return Err(Error::NotFound(format!("session {:?} is not open", req.session_id)));
        }
        Ok(pb::CloseSessionResponse {})
    }

    /// Closes unary sessions idle for longer than the timeout and frees their slots.
    pub fn expire_idle(&self) {
        let timeout = self.shared.config.session_idle_timeout;
        self.shared.unary.lock().expect("session table").retain(|_, e| match e.try_lock() {
            Ok(g) => g.last_used.elapsed() < timeout,
            Err(_) => true, // in use right now
        });
    }

    /// Expires idle sessions every quarter of the idle timeout until the task is aborted.
    pub fn spawn_reaper(&self) -> tokio::task::JoinHandle<()> {
        let service = self.clone();
        let every = (self.shared.config.session_idle_timeout / 4).max(Duration::from_millis(100));
        tokio::spawn(async move {
            loop {
                tokio::time::sleep(every).await;
                service.expire_idle();
            }
        })
    }

    /// Starts a graceful shutdown: open streams end after their in-flight request.
    pub fn begin_shutdown(&self) {
        self.shared.closing.send_replace(true);
    }

    /// Becomes true when the shutdown begins.
    pub fn closing(&self) -> watch::Receiver<bool> {
        self.shared.closing.subscribe()
    }

    /// Sessions open now, streams and unary ones together.
    pub fn open_sessions(&self) -> usize {
        self.shared.open_sessions.load(Ordering::SeqCst)
    }

    fn admit(&self) -> Result<SessionSlot> {
        let n = self.shared.open_sessions.fetch_add(1, Ordering::SeqCst);
        if n >= self.shared.config.max_sessions {
            self.shared.open_sessions.fetch_sub(1, Ordering::SeqCst);
            return Err(Error::ResourceExhausted(format!(
                "this server already holds {n} sessions, its limit; close one or retry later"
            )));
        }
        Ok(SessionSlot(self.shared.open_sessions.clone()))
    }

    fn remove(&self, sid: &str) -> bool {
        self.shared.unary.lock().expect("session table").remove(sid).is_some()
    }
}

/// One admitted session stream. Its envs close and its slot frees when it drops (the client
/// went away, or the transport ended the stream).
pub struct StreamSession {
    _slot: SessionSlot,
    shared: Arc<Shared>,
    session: Option<Session>,
    done: bool,
    slow: bool,
}

impl StreamSession {
    /// Answers one request of the stream; an error travels in band (`Resp::Error`) and leaves
    /// the session as it was. The first request must be `open`.
    pub fn handle(&mut self, msg: pb::SessionRequest) -> pb::SessionResponse {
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
        pb::SessionResponse { id: msg.id, kind: Some(kind) }
    }

    /// The client sent `close`: the stream should end after this reply.
    pub fn is_done(&self) -> bool {
        self.done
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
const SLOW_CALL: Duration = Duration::from_millis(1);

/// Answers `req`. Long calls of a session whose env has proven slow leave the async worker
/// (`block_in_place`, about 30 µs here); for fast envs that hand-off would cost more than the
/// call itself, so they run inline while the last long call took at most [`SLOW_CALL`].
fn respond(session: &mut Session, req: Req, slow: &mut bool) -> Result<Resp> {
    let long = is_long(&req);
    let t0 = Instant::now();
    let r = if *slow && long { run_env(|| session.handle(req)) } else { session.handle(req) };
    // Judged again by every long call: one slow call (a cold first reset of many instances)
    // does not send every later batch through the hand-off.
    if long || !*slow {
        *slow = t0.elapsed() > SLOW_CALL;
    }
    r
}
