//! The client side: [`ZenohClient`] calls one worker; [`LocalBridge`] offers it as a gRPC
//! server on a loopback port.

use std::sync::Arc;
use std::time::Duration;

use prost::Message;
use tokio::net::TcpListener;

use gymwire_proto::pb;
use gymwire_proto::{Code, Error, Result};

use super::keys::{KEY_ROOT, env_from_chunk};
use super::options::ZenohOptions;
use super::worker::decode;
use crate::error::BridgeError;
use crate::relay::{Backend, serve_backend_grpc};

fn unavailable(message: String) -> Error {
    Error::Remote { code: Code::Unavailable, message }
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

    async fn query<R: Message + Default>(&self, op: &str, req: impl Message) -> Result<R> {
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
            .map_err(|e| unavailable(format!("zenoh query {key}: {e}")))?;
        let sent = std::time::Instant::now();
        let reply = replies.recv_async().await.map_err(|_| {
            // The query ended without a reply: at its timeout (the worker is gone or its link
            // cut), or at once (nothing routed it: no such worker, or access control denied it).
            unavailable(format!(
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
                let s = decode::<pb::Status>(&e.payload().to_bytes(), "error reply")?;
                Err(Error::remote(s.code, s.message))
            }
            Err(e) => {
                let text = String::from_utf8_lossy(&e.payload().to_bytes()).into_owned();
                Err(unavailable(if text == "Timeout" {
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
    async fn handshake(&self, req: pb::HandshakeRequest) -> Result<pb::HandshakeResponse> {
        self.query("handshake", req).await
    }
    async fn open(&self, req: pb::OpenRequest) -> Result<pb::OpenResponse> {
        self.query("open", req).await
    }
    async fn call(&self, req: pb::CallRequest) -> Result<pb::SessionResponse> {
        self.query("call", req).await
    }
    async fn close(&self, req: pb::CloseSessionRequest) -> Result<pb::CloseSessionResponse> {
        self.query("close", req).await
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
