//! Relaying between transports: a [`Backend`] is whatever answers the service's four unary
//! calls (the [`Service`] of this process, a gRPC server, a zenoh worker), and
//! [`BackendService`] is `EnvService` over any backend, so that gRPC-only clients (and
//! `gymwire check`) reach zenoh workers and zenoh clients reach gRPC-only servers.

use std::future::Future;
use std::sync::Arc;

use tokio::net::TcpListener;
use tonic::{Request, Response, Status, Streaming};

use gymwire_proto::pb::env_service_server::{EnvService, EnvServiceServer};
use gymwire_proto::pb::{self, session_request::Kind as Req, session_response::Kind as Resp};
use gymwire_proto::{Error, Result};

use crate::error::BridgeError;
use crate::grpc_client::Client;
use crate::service::Service;

/// What answers a worker's four calls.
#[tonic::async_trait]
pub trait Backend: Send + Sync + 'static {
    /// `Handshake`.
    async fn handshake(&self, req: pb::HandshakeRequest) -> Result<pb::HandshakeResponse>;
    /// `OpenSession`.
    async fn open(&self, req: pb::OpenRequest) -> Result<pb::OpenResponse>;
    /// `Call`.
    async fn call(&self, req: pb::CallRequest) -> Result<pb::SessionResponse>;
    /// `CloseSession`.
    async fn close(&self, req: pb::CloseSessionRequest) -> Result<pb::CloseSessionResponse>;
}

/// The envs of this process.
#[tonic::async_trait]
impl Backend for Service {
    async fn handshake(&self, req: pb::HandshakeRequest) -> Result<pb::HandshakeResponse> {
        Service::handshake(self, &req)
    }
    async fn open(&self, req: pb::OpenRequest) -> Result<pb::OpenResponse> {
        Service::open(self, &req)
    }
    async fn call(&self, req: pb::CallRequest) -> Result<pb::SessionResponse> {
        Service::call(self, req).await
    }
    async fn close(&self, req: pb::CloseSessionRequest) -> Result<pb::CloseSessionResponse> {
        Service::close(self, &req)
    }
}

/// A gRPC server behind a worker (`gymwire bridge --from grpc://… --to zenoh:…`).
#[tonic::async_trait]
impl Backend for Client {
    async fn handshake(&self, req: pb::HandshakeRequest) -> Result<pb::HandshakeResponse> {
        Ok(self.raw().handshake(self.timed(req)).await?.into_inner())
    }
    async fn open(&self, req: pb::OpenRequest) -> Result<pb::OpenResponse> {
        Ok(self.raw().open_session(self.timed(req)).await?.into_inner())
    }
    async fn call(&self, req: pb::CallRequest) -> Result<pb::SessionResponse> {
        Ok(self.raw().call(self.timed(req)).await?.into_inner())
    }
    async fn close(&self, req: pb::CloseSessionRequest) -> Result<pb::CloseSessionResponse> {
        Ok(self.raw().close_session(self.timed(req)).await?.into_inner())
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
        Ok(Response::new(self.backend.handshake(r.into_inner()).await?))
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
                (None, _) => Err(Error::InvalidArgument("session request has no call set".into())),
                (Some(Req::Open(open)), None) => match st.backend.open(open).await {
                    Ok(o) => {
                        st.sid = Some(o.session_id.clone());
                        Ok(Resp::Open(o))
                    }
                    Err(s) => Err(s),
                },
                (Some(_), None) => Err(Error::FailedPrecondition("the session is not open; send open first".into())),
                (Some(req), Some(sid)) => {
                    let closing = matches!(req, Req::Close(_));
                    let call =
                        pb::CallRequest { session_id: sid, request: Some(pb::SessionRequest { id, kind: Some(req) }) };
                    let r = st.backend.call(call).await.and_then(|resp| {
                        resp.kind.ok_or_else(|| Error::Remote {
                            code: gymwire_proto::Code::Internal,
                            message: "the worker's reply has no kind".into(),
                        })
                    });
                    if closing {
                        st.sid = None;
                        st.done = true;
                    }
                    r
                }
            };
            let kind = kind.unwrap_or_else(|e| Resp::Error(e.into()));
            Some((Ok(pb::SessionResponse { id, kind: Some(kind) }), st))
        });
        Ok(Response::new(Box::pin(replies)))
    }

    async fn open_session(&self, r: Request<pb::OpenRequest>) -> Result<Response<pb::OpenResponse>, Status> {
        Ok(Response::new(self.backend.open(r.into_inner()).await?))
    }

    async fn call(&self, r: Request<pb::CallRequest>) -> Result<Response<pb::SessionResponse>, Status> {
        Ok(Response::new(self.backend.call(r.into_inner()).await?))
    }

    async fn close_session(
        &self,
        r: Request<pb::CloseSessionRequest>,
    ) -> Result<Response<pb::CloseSessionResponse>, Status> {
        Ok(Response::new(self.backend.close(r.into_inner()).await?))
    }
}

/// Serves `EnvService` and dm_env_rpc over `backend` on `listener` (with the health service) until
/// `shutdown`: `gymwire bridge --from zenoh:… --listen …`.
pub async fn serve_backend_grpc(
    backend: Arc<dyn Backend>,
    listener: TcpListener,
    max_message_bytes: usize,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), BridgeError> {
    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    health_reporter.set_serving::<EnvServiceServer<BackendService>>().await;
    let dm_env_rpc = crate::dm_env_rpc::DmEnvRpcService::new(backend.clone()).into_server(max_message_bytes);
    let svc = EnvServiceServer::new(BackendService::new(backend))
        .max_decoding_message_size(max_message_bytes)
        .max_encoding_message_size(max_message_bytes);
    let incoming = tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
    tonic::transport::Server::builder()
        .tcp_nodelay(true)
        .add_service(health_service)
        .add_service(svc)
        .add_service(dm_env_rpc)
        .serve_with_incoming_shutdown(incoming, shutdown)
        .await
        .map_err(|e| BridgeError::Serve(e.to_string()))
}
