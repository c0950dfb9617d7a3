//! The zenoh transport: the protocol's messages over zenoh queries, answered by the same
//! server-side handler as gRPC, and the gRPC⟷zenoh bridge.
//!
//! # Key space
//! A worker serving env `ENV` declares a liveliness token `gymwire/<namespace>/<ENV>/<worker>`
//! (an env id's `/` is written `~`, since a key chunk cannot hold one: `gymwire~Robot-v0`) and
//! answers queries on `<that key>/<op>`:
//!
//! | op | query payload | reply payload |
//! |---|---|---|
//! | `handshake` | `HandshakeRequest` | `HandshakeResponse` |
//! | `open` | `OpenRequest` | `OpenResponse` (its `session_id` names the session) |
//! | `call` | `CallRequest` | `SessionResponse` |
//! | `close` | `CloseSessionRequest` | `CloseSessionResponse` |
//!
//! Payloads are the protobuf encodings of `gymwire.v1`; a failed call replies with an error
//! whose payload is a `gymwire.v1.Status`, encoding `application/protobuf` (zenoh's own
//! errors, such as a query timeout, are `zenoh/string`: the client reads them as UNAVAILABLE). Sessions are the unary sessions of the gRPC server
//! (idle expiry included), so rollouts, per-step calls and batches behave exactly as over gRPC.
//!
//! # Pieces
//! - [`Backend`]: what answers the four calls: [`EnvServer`] (envs in this process), a gRPC
//!   [`Client`] (a gRPC-only server put on zenoh), or a [`ZenohClient`] (a zenoh worker).
//! - [`serve_zenoh`]: a worker: tokens plus a queryable over any backend.
//! - [`ZenohClient`]: finds a worker by its liveliness token and calls it.
//! - [`BackendService`] and [`serve_backend_grpc`]: `EnvService` over any backend, so a gRPC-only
//!   client (and `gymwire check`) reaches zenoh workers.

use std::future::Future;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use prost::Message;
use tokio::net::TcpListener;
use tonic::{Request, Response, Status, Streaming};

use gymwire_proto::pb::env_service_server::{EnvService, EnvServiceServer};
use gymwire_proto::pb::{self, session_request::Kind as Req, session_response::Kind as Resp};

use crate::error::BridgeError;
use crate::grpc_client::Client;
use crate::grpc_server::EnvServer;

/// The first chunk of every gymwire key.
pub const KEY_ROOT: &str = "gymwire";

/// How to join the zenoh network: a config file, or endpoints to connect to and listen on.
#[derive(Clone, Debug, Default)]
pub struct ZenohOptions {
    /// A zenoh config file (JSON5); other fields are applied on top of it.
    pub config_file: Option<PathBuf>,
    /// Endpoints to connect to, e.g. `tcp/127.0.0.1:7447` (a router, or a peer).
    pub connect: Vec<String>,
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:0`.
    pub listen: Vec<String>,
    /// `peer` (default), `client` or `router`.
    pub mode: Option<String>,
}

impl ZenohOptions {
    /// The zenoh config. With explicit endpoints and no config file, multicast scouting is off:
    /// the endpoints say where the network is, and scouting would join whatever else is on
    /// the LAN.
    pub fn to_config(&self) -> Result<zenoh::Config, BridgeError> {
        let bad = |what: &str, e: zenoh::Error| BridgeError::Zenoh(format!("{what}: {e}"));
        let mut c = match &self.config_file {
            Some(p) => zenoh::Config::from_file(p).map_err(|e| bad(&format!("zenoh config {}", p.display()), e))?,
            None => zenoh::Config::default(),
        };
        let list = |v: &[String]| serde_json::to_string(v).expect("strings serialize");
        if let Some(m) = &self.mode {
            if !["peer", "client", "router"].contains(&m.as_str()) {
                return Err(BridgeError::Zenoh(format!("zenoh mode {m:?}: expected peer, client or router")));
            }
            c.insert_json5("mode", &format!("{m:?}")).map_err(|e| bad("mode", e))?;
        }
        if !self.connect.is_empty() {
            c.insert_json5("connect/endpoints", &list(&self.connect)).map_err(|e| bad("--connect", e))?;
        }
        if !self.listen.is_empty() {
            c.insert_json5("listen/endpoints", &list(&self.listen)).map_err(|e| bad("--zenoh-listen", e))?;
        }
        if self.config_file.is_none() && (!self.connect.is_empty() || !self.listen.is_empty()) {
            c.insert_json5("scouting/multicast/enabled", "false").map_err(|e| bad("scouting", e))?;
        }
        Ok(c)
    }

    /// Opens a zenoh session with this config.
    pub async fn open(&self) -> Result<zenoh::Session, BridgeError> {
        let config = self.to_config()?;
        zenoh::open(config).await.map_err(|e| BridgeError::Zenoh(format!("cannot open a zenoh session: {e}")))
    }
}

/// An env id as one key chunk: `/` becomes `~`.
pub fn env_chunk(env_id: &str) -> String {
    env_id.replace('/', "~")
}

/// The env id a key chunk stands for.
pub fn env_from_chunk(chunk: &str) -> String {
    chunk.replace('~', "/")
}

/// `gymwire/<namespace>/<env>/<worker>`, checked: no chunk may be empty or hold a wildcard.
pub fn worker_key(namespace: &str, env_id: &str, worker: &str) -> Result<String, BridgeError> {
    for (what, v) in [("namespace", namespace), ("env id", env_id), ("worker id", worker)] {
        if v.is_empty() || v.contains(['*', '$', '?', '#']) || (what != "env id" && v.contains('/')) {
            return Err(BridgeError::Zenoh(format!(
                "{what} {v:?} cannot be a zenoh key chunk: expected a non-empty name without / * $ ? #"
            )));
        }
    }
    Ok(format!("{KEY_ROOT}/{namespace}/{}/{worker}", env_chunk(env_id)))
}

/// What answers a worker's four calls.
#[tonic::async_trait]
pub trait Backend: Send + Sync + 'static {
    /// `Handshake`.
    async fn handshake(&self, req: pb::HandshakeRequest) -> Result<pb::HandshakeResponse, Status>;
    /// `OpenSession`.
    async fn open(&self, req: pb::OpenRequest) -> Result<pb::OpenResponse, Status>;
    /// `Call`.
    async fn call(&self, req: pb::CallRequest) -> Result<pb::SessionResponse, Status>;
    /// `CloseSession`.
    async fn close(&self, req: pb::CloseSessionRequest) -> Result<pb::CloseSessionResponse, Status>;
}

#[tonic::async_trait]
impl Backend for EnvServer {
    async fn handshake(&self, req: pb::HandshakeRequest) -> Result<pb::HandshakeResponse, Status> {
        EnvService::handshake(self, Request::new(req)).await.map(Response::into_inner)
    }
    async fn open(&self, req: pb::OpenRequest) -> Result<pb::OpenResponse, Status> {
        EnvService::open_session(self, Request::new(req)).await.map(Response::into_inner)
    }
    async fn call(&self, req: pb::CallRequest) -> Result<pb::SessionResponse, Status> {
        EnvService::call(self, Request::new(req)).await.map(Response::into_inner)
    }
    async fn close(&self, req: pb::CloseSessionRequest) -> Result<pb::CloseSessionResponse, Status> {
        EnvService::close_session(self, Request::new(req)).await.map(Response::into_inner)
    }
}

/// A gRPC server behind a worker (`gymwire bridge --from grpc://… --to zenoh:…`).
#[tonic::async_trait]
impl Backend for Client {
    async fn handshake(&self, req: pb::HandshakeRequest) -> Result<pb::HandshakeResponse, Status> {
        self.raw().handshake(self.timed(req)).await.map(Response::into_inner)
    }
    async fn open(&self, req: pb::OpenRequest) -> Result<pb::OpenResponse, Status> {
        self.raw().open_session(self.timed(req)).await.map(Response::into_inner)
    }
    async fn call(&self, req: pb::CallRequest) -> Result<pb::SessionResponse, Status> {
        self.raw().call(self.timed(req)).await.map(Response::into_inner)
    }
    async fn close(&self, req: pb::CloseSessionRequest) -> Result<pb::CloseSessionResponse, Status> {
        self.raw().close_session(self.timed(req)).await.map(Response::into_inner)
    }
}

fn status_to_pb(s: &Status) -> pb::Status {
    pb::Status { code: s.code() as i32, message: s.message().to_string() }
}

fn status_from_pb(s: pb::Status) -> Status {
    Status::new(tonic::Code::from_i32(s.code), s.message)
}

fn decode<M: Message + Default>(bytes: &[u8], what: &str) -> Result<M, Status> {
    M::decode(bytes).map_err(|e| Status::invalid_argument(format!("undecodable {what}: {e}")))
}

/// Answers one query: decodes by op, calls the backend, encodes the reply.
async fn answer(backend: &dyn Backend, op: &str, env_id: String, payload: &[u8]) -> Result<Vec<u8>, Status> {
    Ok(match op {
        "handshake" => {
            let mut r: pb::HandshakeRequest = decode(payload, "HandshakeRequest")?;
            if r.env_id.is_empty() {
                r.env_id = env_id;
            }
            backend.handshake(r).await?.encode_to_vec()
        }
        "open" => {
            let mut r: pb::OpenRequest = decode(payload, "OpenRequest")?;
            if r.env_id.is_empty() {
                r.env_id = env_id;
            }
            backend.open(r).await?.encode_to_vec()
        }
        "call" => backend.call(decode(payload, "CallRequest")?).await?.encode_to_vec(),
        "close" => backend.close(decode(payload, "CloseSessionRequest")?).await?.encode_to_vec(),
        other => {
            return Err(Status::unimplemented(format!(
                "unknown operation {other:?}; a worker answers handshake, open, call and close"
            )));
        }
    })
}

/// A running worker's identity, printed by the commands.
#[derive(Clone, Debug)]
pub struct WorkerKeys {
    /// One liveliness key per env served.
    pub keys: Vec<String>,
}

/// Serves `env_ids` from `backend` as zenoh worker `worker` in `namespace` until `shutdown`
/// resolves. `on_ready` gets the declared keys once the tokens and the queryable exist.
pub async fn serve_zenoh(
    backend: Arc<dyn Backend>,
    env_ids: &[String],
    namespace: &str,
    worker: &str,
    opts: &ZenohOptions,
    on_ready: impl FnOnce(&WorkerKeys),
    shutdown: impl Future<Output = ()>,
) -> Result<(), BridgeError> {
    let keys: Vec<String> = env_ids.iter().map(|e| worker_key(namespace, e, worker)).collect::<Result<_, _>>()?;
    if keys.is_empty() {
        return Err(BridgeError::Zenoh("a worker needs at least one env id to serve".into()));
    }
    let session = opts.open().await?;
    let z = |what: &str, e: zenoh::Error| BridgeError::Zenoh(format!("{what}: {e}"));
    let mut tokens = Vec::with_capacity(keys.len());
    for k in &keys {
        tokens.push(session.liveliness().declare_token(k.as_str()).await.map_err(|e| z("liveliness token", e))?);
    }
    let queryable = session
        .declare_queryable(format!("{KEY_ROOT}/{namespace}/*/{worker}/*"))
        .await
        .map_err(|e| z("queryable", e))?;
    on_ready(&WorkerKeys { keys });
    tokio::pin!(shutdown);
    loop {
        let query = tokio::select! {
            q = queryable.recv_async() => match q { Ok(q) => q, Err(_) => break },
            () = &mut shutdown => break,
        };
        let backend = backend.clone();
        // Calls may block (a rollout, a robot's trial): each query gets its own task.
        tokio::spawn(async move {
            let key = query.key_expr().as_str().to_string();
            let mut chunks = key.rsplit('/');
            let op = chunks.next().unwrap_or_default().to_string();
            let env_id = chunks.nth(1).map(env_from_chunk).unwrap_or_default();
            let payload = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
            let sent = match answer(backend.as_ref(), &op, env_id, &payload).await {
                Ok(bytes) => query.reply(query.key_expr().clone(), bytes).await,
                Err(status) => {
                    query
                        .reply_err(status_to_pb(&status).encode_to_vec())
                        .encoding(zenoh::bytes::Encoding::APPLICATION_PROTOBUF)
                        .await
                }
            };
            if let Err(e) = sent {
                tracing::warn!("zenoh reply to {key} failed: {e}");
            }
        });
    }
    drop(tokens);
    session.close().await.map_err(|e| z("closing the session", e))?;
    Ok(())
}

/// A client of one zenoh worker, found by its liveliness token.
#[derive(Clone)]
pub struct ZenohClient {
    session: zenoh::Session,
    prefix: String,
    timeout: Duration,
}

impl ZenohClient {
    /// The live worker keys matching `keyexpr` (e.g. `gymwire/**`), sorted.
    pub async fn workers(session: &zenoh::Session, keyexpr: &str, wait: Duration) -> Result<Vec<String>, BridgeError> {
        let replies = session
            .liveliness()
            .get(keyexpr)
            .timeout(wait)
            .await
            .map_err(|e| BridgeError::Zenoh(format!("liveliness query on {keyexpr:?}: {e}")))?;
        let mut keys = Vec::new();
        while let Ok(r) = replies.recv_async().await {
            if let Ok(sample) = r.result() {
                let k = sample.key_expr().as_str().to_string();
                // gymwire/<ns>/<env>/<worker>: four chunks; anything else is not a worker.
                if k.split('/').count() == 4 && k.starts_with(KEY_ROOT) {
                    keys.push(k);
                }
            }
        }
        keys.sort();
        keys.dedup();
        Ok(keys)
    }

    /// Joins the network and picks the first worker matching `keyexpr` (waiting up to
    /// `timeout` for one to appear); calls then time out after `timeout`.
    pub async fn connect(keyexpr: &str, opts: &ZenohOptions, timeout: Duration) -> Result<ZenohClient, BridgeError> {
        let session = opts.open().await?;
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            let keys = Self::workers(&session, keyexpr, Duration::from_millis(500)).await?;
            if let Some(k) = keys.into_iter().next() {
                return Ok(ZenohClient { session, prefix: k, timeout });
            }
            if tokio::time::Instant::now() > deadline {
                return Err(BridgeError::Connect {
                    addr: format!("zenoh:{keyexpr}"),
                    reason: format!(
                        "no gymwire worker's liveliness token matches {keyexpr:?} within {timeout:?} \
                         (workers declare gymwire/<namespace>/<env>/<worker>; check --connect and the namespace)"
                    ),
                });
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    /// A client of worker `key` on an open session (the pool shares one session among its
    /// workers); calls time out after `timeout`.
    pub fn attach(session: zenoh::Session, key: &str, timeout: Duration) -> ZenohClient {
        ZenohClient { session, prefix: key.to_string(), timeout }
    }

    /// The worker's key, `gymwire/<namespace>/<env>/<worker>`.
    pub fn worker(&self) -> &str {
        &self.prefix
    }

    /// The env id the worker's key names.
    pub fn env_id(&self) -> String {
        self.prefix.split('/').nth(2).map(env_from_chunk).unwrap_or_default()
    }

    async fn query<R: Message + Default>(&self, op: &str, req: impl Message) -> Result<R, Status> {
        let key = format!("{}/{op}", self.prefix);
        let replies = self
            .session
            .get(key.as_str())
            .payload(req.encode_to_vec())
            // One worker answers once: deliver its reply as it arrives rather than hold it for
            // consolidation until the query's final message.
            .consolidation(zenoh::query::ConsolidationMode::None)
            .target(zenoh::query::QueryTarget::BestMatching)
            .timeout(self.timeout)
            .await
            .map_err(|e| Status::unavailable(format!("zenoh query {key}: {e}")))?;
        let sent = std::time::Instant::now();
        let reply = replies.recv_async().await.map_err(|_| {
            // The query ended without a reply: at its timeout (the worker is gone or its link
            // cut), or at once (nothing routed it: no such worker, or access control denied it).
            Status::unavailable(format!(
                "no reply from worker {} after {:.1?} (gone, its link cut, or the query not routed to it)",
                self.prefix,
                sent.elapsed()
            ))
        })?;
        match reply.into_result() {
            Ok(sample) => decode(&sample.payload().to_bytes(), "reply"),
            // A worker's errors are a protobuf `Status`; zenoh's own (a query timeout, no
            // route) are text.
            Err(e) if *e.encoding() == zenoh::bytes::Encoding::APPLICATION_PROTOBUF => {
                Err(decode::<pb::Status>(&e.payload().to_bytes(), "error reply").map(status_from_pb)?)
            }
            Err(e) => {
                let text = String::from_utf8_lossy(&e.payload().to_bytes()).into_owned();
                Err(Status::unavailable(if text == "Timeout" {
                    format!("no reply from worker {} (gone, or its link is cut)", self.prefix)
                } else {
                    format!("worker {}: {text}", self.prefix)
                }))
            }
        }
    }
}

#[tonic::async_trait]
impl Backend for ZenohClient {
    async fn handshake(&self, req: pb::HandshakeRequest) -> Result<pb::HandshakeResponse, Status> {
        self.query("handshake", req).await
    }
    async fn open(&self, req: pb::OpenRequest) -> Result<pb::OpenResponse, Status> {
        self.query("open", req).await
    }
    async fn call(&self, req: pb::CallRequest) -> Result<pb::SessionResponse, Status> {
        self.query("call", req).await
    }
    async fn close(&self, req: pb::CloseSessionRequest) -> Result<pb::CloseSessionResponse, Status> {
        self.query("close", req).await
    }
}

/// `EnvService` over any [`Backend`]: unary calls forward as they are; a session stream becomes
/// an open, one call per request, and a close when the stream ends.
#[derive(Clone)]
pub struct BackendService {
    backend: Arc<dyn Backend>,
}

impl BackendService {
    /// The service over `backend`.
    pub fn new(backend: Arc<dyn Backend>) -> BackendService {
        BackendService { backend }
    }
}

type ReplyStream = std::pin::Pin<Box<dyn tokio_stream::Stream<Item = Result<pb::SessionResponse, Status>> + Send>>;

#[tonic::async_trait]
impl EnvService for BackendService {
    async fn handshake(&self, r: Request<pb::HandshakeRequest>) -> Result<Response<pb::HandshakeResponse>, Status> {
        self.backend.handshake(r.into_inner()).await.map(Response::new)
    }

    type SessionStream = ReplyStream;

    async fn session(&self, r: Request<Streaming<pb::SessionRequest>>) -> Result<Response<ReplyStream>, Status> {
        struct State {
            backend: Arc<dyn Backend>,
            inbound: Streaming<pb::SessionRequest>,
            sid: Option<String>,
            done: bool,
        }
        impl Drop for State {
            fn drop(&mut self) {
                // The stream ended (or its client went): close the remote session. Outside a
                // runtime (a server torn down) the worker's idle expiry closes it instead.
                if let (Some(sid), Ok(rt)) = (self.sid.take(), tokio::runtime::Handle::try_current()) {
                    let backend = self.backend.clone();
                    rt.spawn(async move {
                        let _ = backend.close(pb::CloseSessionRequest { session_id: sid }).await;
                    });
                }
            }
        }
        let state = State { backend: self.backend.clone(), inbound: r.into_inner(), sid: None, done: false };
        let replies = futures_util::stream::unfold(state, |mut st| async move {
            if st.done {
                return None;
            }
            let msg = match st.inbound.message().await {
                Ok(Some(m)) => m,
                Ok(None) => return None,
                Err(status) => {
                    st.done = true;
                    return Some((Err(status), st));
                }
            };
            let id = msg.id;
            let kind = match (msg.kind, st.sid.clone()) {
                (None, _) => Err(Status::invalid_argument("session request has no call set")),
                (Some(Req::Open(open)), None) => match st.backend.open(open).await {
                    Ok(o) => {
                        st.sid = Some(o.session_id.clone());
                        Ok(Resp::Open(o))
                    }
                    Err(s) => Err(s),
                },
                (Some(_), None) => Err(Status::failed_precondition("the session is not open; send open first")),
                (Some(req), Some(sid)) => {
                    let closing = matches!(req, Req::Close(_));
                    let call =
                        pb::CallRequest { session_id: sid, request: Some(pb::SessionRequest { id, kind: Some(req) }) };
                    let r =
                        st.backend.call(call).await.and_then(|resp| {
                            resp.kind.ok_or_else(|| Status::internal("the worker's reply has no kind"))
                        });
                    if closing {
                        st.sid = None;
                        st.done = true;
                    }
                    r
                }
            };
            let kind = kind.unwrap_or_else(|s| Resp::Error(status_to_pb(&s)));
            Some((Ok(pb::SessionResponse { id, kind: Some(kind) }), st))
        });
        Ok(Response::new(Box::pin(replies)))
    }

    async fn open_session(&self, r: Request<pb::OpenRequest>) -> Result<Response<pb::OpenResponse>, Status> {
        self.backend.open(r.into_inner()).await.map(Response::new)
    }

    async fn call(&self, r: Request<pb::CallRequest>) -> Result<Response<pb::SessionResponse>, Status> {
        self.backend.call(r.into_inner()).await.map(Response::new)
    }

    async fn close_session(
        &self,
        r: Request<pb::CloseSessionRequest>,
    ) -> Result<Response<pb::CloseSessionResponse>, Status> {
        self.backend.close(r.into_inner()).await.map(Response::new)
    }
}

/// Serves `EnvService` over `backend` on `listener` (with the health service) until
/// `shutdown`: `gymwire bridge --from zenoh:… --listen …`.
pub async fn serve_backend_grpc(
    backend: Arc<dyn Backend>,
    listener: TcpListener,
    max_message_bytes: usize,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), BridgeError> {
    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    health_reporter.set_serving::<EnvServiceServer<BackendService>>().await;
    let svc = EnvServiceServer::new(BackendService::new(backend))
        .max_decoding_message_size(max_message_bytes)
        .max_encoding_message_size(max_message_bytes);
    let incoming = tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
    tonic::transport::Server::builder()
        .tcp_nodelay(true)
        .add_service(health_service)
        .add_service(svc)
        .serve_with_incoming_shutdown(incoming, shutdown)
        .await
        .map_err(|e| BridgeError::Serve(e.to_string()))
}

impl ZenohOptions {
    /// Options from `GYMWIRE_ZENOH_CONFIG` (a file), `GYMWIRE_ZENOH_CONNECT` (comma-separated
    /// endpoints) and `GYMWIRE_ZENOH_MODE`: what tools without zenoh flags (`gcl`) use.
    pub fn from_env() -> ZenohOptions {
        let var = |k: &str| std::env::var(k).ok().filter(|v| !v.trim().is_empty());
        ZenohOptions {
            config_file: var("GYMWIRE_ZENOH_CONFIG").map(PathBuf::from),
            connect: var("GYMWIRE_ZENOH_CONNECT")
                .map(|v| v.split(',').map(|e| e.trim().to_string()).filter(|e| !e.is_empty()).collect())
                .unwrap_or_default(),
            listen: Vec::new(),
            mode: var("GYMWIRE_ZENOH_MODE"),
        }
    }
}

/// A zenoh worker offered as a gRPC server on a free loopback port, in a runtime of its own,
/// for the lifetime of this value: how the gRPC-speaking tools reach a `zenoh:` address.
pub struct LocalBridge {
    runtime: Option<tokio::runtime::Runtime>,
    authority: String,
    worker: String,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
}

impl LocalBridge {
    /// Finds a worker matching `keyexpr` (waiting up to `timeout`) and starts the bridge. Call
    /// from outside an async runtime; inside one, use [`ZenohClient`] and
    /// [`serve_backend_grpc`] directly.
    pub fn start(keyexpr: &str, opts: &ZenohOptions, timeout: Duration) -> Result<LocalBridge, BridgeError> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("gymwire-zenoh-bridge")
            .enable_all()
            .build()
            .map_err(|e| BridgeError::Zenoh(format!("cannot start the bridge runtime: {e}")))?;
        let (client, listener) = runtime.block_on(async {
            let client = ZenohClient::connect(keyexpr, opts, timeout).await?;
            let listener = TcpListener::bind("127.0.0.1:0")
                .await
                .map_err(|e| BridgeError::Bind { addr: "127.0.0.1:0".into(), source: e })?;
            Ok::<_, BridgeError>((client, listener))
        })?;
        let authority =
            listener.local_addr().map_err(|e| BridgeError::Bind { addr: "127.0.0.1:0".into(), source: e })?.to_string();
        let worker = client.worker().to_string();
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        runtime.spawn(serve_backend_grpc(Arc::new(client), listener, 64 << 20, async move {
            let _ = rx.await;
        }));
        Ok(LocalBridge { runtime: Some(runtime), authority, worker, stop: Some(tx) })
    }

    /// `127.0.0.1:PORT` of the bridge.
    pub fn authority(&self) -> &str {
        &self.authority
    }

    /// The worker it reaches.
    pub fn worker(&self) -> &str {
        &self.worker
    }
}

impl Drop for LocalBridge {
    fn drop(&mut self) {
        if let Some(tx) = self.stop.take() {
            let _ = tx.send(());
        }
        if let Some(rt) = self.runtime.take() {
            rt.shutdown_background();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_checked_and_env_ids_round_trip() {
        assert_eq!(worker_key("lab", "gymwire/Robot-v0", "w1").unwrap(), "gymwire/lab/gymwire~Robot-v0/w1");
        assert_eq!(env_from_chunk(&env_chunk("gymwire/Robot-v0")), "gymwire/Robot-v0");
        for (ns, env, w) in [("", "E", "w"), ("a/b", "E", "w"), ("n", "E*", "w"), ("n", "E", "w#")] {
            let e = worker_key(ns, env, w).unwrap_err().to_string();
            assert!(e.contains("cannot be a zenoh key chunk"), "{e}");
        }
        let e = ZenohOptions { mode: Some("server".into()), ..Default::default() }.to_config().unwrap_err();
        assert!(e.to_string().contains("peer, client or router"), "{e}");
    }
}
