//! A zenoh worker: liveliness tokens and one queryable answering the four ops from a
//! [`Backend`]; a failed call replies with a `gymwire.v1.Status` (encoding
//! `application/protobuf`) made from the backend's [`Error`].

use std::future::Future;
use std::sync::Arc;

use prost::Message;

use gymwire_proto::pb;
use gymwire_proto::{Error, Result};

use super::keys::{KEY_ROOT, env_from_chunk, worker_key};
use super::options::ZenohOptions;
use crate::error::BridgeError;
use crate::relay::Backend;

/// Decodes a payload, naming what it should have been.
pub(crate) fn decode<M: Message + Default>(bytes: &[u8], what: &str) -> Result<M> {
    M::decode(bytes).map_err(|e| Error::InvalidArgument(format!("undecodable {what}: {e}")))
}

/// Answers one query: decodes by op, calls the backend, encodes the reply (also the Python
/// zenoh worker's answer, through `gymwire._core`).
pub async fn answer(backend: &dyn Backend, op: &str, env_id: String, payload: &[u8]) -> Result<Vec<u8>> {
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
            return Err(Error::Unsupported(format!(
                "unknown operation {other:?}; a worker answers handshake, open, call and close"
            )));
        }
    })
}

/// Answers one query and sends the reply (or the error, a `Status`).
async fn answer_query(backend: &dyn Backend, query: zenoh::query::Query) {
    let key = query.key_expr().as_str().to_string();
    let mut chunks = key.rsplit('/');
    let op = chunks.next().unwrap_or_default().to_string();
    let env_id = chunks.nth(1).map(env_from_chunk).unwrap_or_default();
    let payload = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
    let sent = match answer(backend, &op, env_id, &payload).await {
        Ok(bytes) => query.reply(query.key_expr().clone(), bytes).await,
        Err(error) => {
            query
                .reply_err(pb::Status::from(error).encode_to_vec())
                .encoding(zenoh::bytes::Encoding::APPLICATION_PROTOBUF)
                .await
        }
    };
    if let Err(e) = sent {
        tracing::warn!("zenoh reply to {key} failed: {e}");
    }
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
    // Each query is handed to this runtime from zenoh's own thread as it arrives (a callback,
    // not a channel read by a loop here: one wake-up fewer per step), in a task of its own since
    // calls may block (a rollout, a robot's trial).
    let runtime = tokio::runtime::Handle::current();
    let queryable = session
        .declare_queryable(format!("{KEY_ROOT}/{namespace}/*/{worker}/*"))
        .callback(move |query| {
            let backend = backend.clone();
            runtime.spawn(async move { answer_query(backend.as_ref(), query).await });
        })
        .await
        .map_err(|e| z("queryable", e))?;
    on_ready(&WorkerKeys { keys });
    shutdown.await;
    drop(queryable);
    drop(tokens);
    session.close().await.map_err(|e| z("closing the session", e))?;
    Ok(())
}
