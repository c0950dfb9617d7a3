//! The gRPC env server: `EnvService` as a translation of [`crate::service::Service`], plus the
//! standard health service, dm_env_rpc's `Environment` (see [`crate::dm_env_rpc`]) on the same
//! port, message-size limits, keepalive and graceful shutdown.

use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;

use tokio::net::TcpListener;
use tokio::sync::oneshot;
use tonic::service::interceptor::InterceptedService;
use tonic::{Request, Response, Status, Streaming};

use gymwire_proto::Registry;
use gymwire_proto::pb;
use gymwire_proto::pb::env_service_server::{EnvService, EnvServiceServer};

use crate::auth::{TokenCheck, check_listen};
use crate::config::ServerConfig;
use crate::dm_env_rpc::DmEnvRpcService;
use crate::error::BridgeError;
use crate::service::{Service, StreamSession};

/// The `EnvService` implementation: a translation of [`Service`]. Cheap to clone.
#[derive(Clone)]
pub struct EnvServer {
    service: Service,
}

impl EnvServer {
    /// A service serving every env of `registry`.
    pub fn new(registry: Registry, config: ServerConfig) -> EnvServer {
        EnvServer { service: Service::new(registry, config) }
    }

    /// The gRPC face of an existing service (one service behind several transports).
    pub fn from_service(service: Service) -> EnvServer {
        EnvServer { service }
    }

    /// The transport-independent service behind it.
    pub fn service(&self) -> &Service {
        &self.service
    }

    /// The tonic service with this server's message-size limits and its token check.
    pub fn into_service(self) -> InterceptedService<EnvServiceServer<EnvServer>, TokenCheck> {
        let max = self.service.config().max_message_bytes;
        let check = TokenCheck::new(self.service.config().token.clone());
        InterceptedService::new(
            EnvServiceServer::new(self).max_decoding_message_size(max).max_encoding_message_size(max),
            check,
        )
    }
}

type SessionStream = Pin<Box<dyn tokio_stream::Stream<Item = Result<pb::SessionResponse, Status>> + Send>>;

#[tonic::async_trait]
impl EnvService for EnvServer {
    async fn handshake(
        &self,
        request: Request<pb::HandshakeRequest>,
    ) -> Result<Response<pb::HandshakeResponse>, Status> {
        Ok(Response::new(self.service.handshake(request.get_ref())?))
    }

    type SessionStream = SessionStream;

    async fn session(
        &self,
        request: Request<Streaming<pb::SessionRequest>>,
    ) -> Result<Response<SessionStream>, Status> {
        let state = StreamState {
            session: self.service.open_stream()?,
            inbound: request.into_inner(),
            closing: self.service.closing(),
            done: false,
        };
        // The reply stream is polled by the task that writes this HTTP/2 stream, and it reads the
        // next request itself: no task or channel in between, one wake-up fewer per step.
        let replies = futures_util::stream::unfold(state, |mut st| async move { st.next().await.map(|r| (r, st)) });
        Ok(Response::new(Box::pin(replies)))
    }

    async fn open_session(&self, request: Request<pb::OpenRequest>) -> Result<Response<pb::OpenResponse>, Status> {
        Ok(Response::new(self.service.open(request.get_ref())?))
    }

    async fn call(&self, request: Request<pb::CallRequest>) -> Result<Response<pb::SessionResponse>, Status> {
        Ok(Response::new(self.service.call(request.into_inner()).await?))
    }

    async fn close_session(
        &self,
        request: Request<pb::CloseSessionRequest>,
    ) -> Result<Response<pb::CloseSessionResponse>, Status> {
        Ok(Response::new(self.service.close(request.get_ref())?))
    }
}

/// One session stream: reads a request, answers it, until the client closes, sends `close`,
/// or the server shuts down. Dropping it (client gone) closes the session's envs.
struct StreamState {
    session: StreamSession,
    inbound: Streaming<pb::SessionRequest>,
    closing: tokio::sync::watch::Receiver<bool>,
    done: bool,
}

impl StreamState {
    async fn next(&mut self) -> Option<Result<pb::SessionResponse, Status>> {
        if self.done || self.session.is_done() {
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
        match next {
            Ok(Some(m)) => Some(Ok(self.session.handle(m))),
            Ok(None) => None,
            Err(status) => {
                // Undecodable or oversized message: the stream cannot continue; say why.
                self.done = true;
                Some(Err(status))
            }
        }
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
    serve_service_with(Service::new(registry, config), listener, shutdown, extra).await
}

/// [`serve_listener`] for an existing [`Service`], which other transports (the framed path)
/// may serve at the same time: one set of sessions and limits behind all of them.
pub async fn serve_service(
    service: Service,
    listener: TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), BridgeError> {
    serve_service_with(service, listener, shutdown, |r| r).await
}

/// [`serve_service`] with more services beside `EnvService`.
pub async fn serve_service_with(
    service: Service,
    listener: TcpListener,
    shutdown: impl Future<Output = ()> + Send + 'static,
    extra: impl FnOnce(tonic::service::Routes) -> tonic::service::Routes,
) -> Result<(), BridgeError> {
    let config = service.config().clone();
    if let Ok(addr) = listener.local_addr() {
        check_listen(addr, config.tls.is_some(), config.insecure)?;
    }
    let (health_reporter, health_service) = tonic_health::server::health_reporter();
    health_reporter.set_serving::<EnvServiceServer<EnvServer>>().await;
    let server = EnvServer::from_service(service.clone());
    let reaper = service.spawn_reaper();
    // With a caller-supplied listener tonic does not set TCP_NODELAY itself; without it every
    // small reply waits for the peer's delayed ACK (~40 ms).
    let incoming = tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
    let (stop_tx, stop_rx) = oneshot::channel::<()>();
    let mut builder = tonic::transport::Server::builder();
    if let Some(tls) = &config.tls {
        builder = builder.tls_config(tls.to_tonic()).map_err(|e| BridgeError::Auth(format!("TLS setup: {e}")))?;
    }
    // dm_env_rpc on the same port, a translation of the same service, behind the same token.
    let dm_env_rpc = InterceptedService::new(
        DmEnvRpcService::new(std::sync::Arc::new(service.clone())).into_server(config.max_message_bytes),
        TokenCheck::new(config.token.clone()),
    );
    let routes =
        extra(tonic::service::Routes::new(health_service).add_service(server.into_service()).add_service(dm_env_rpc));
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
            service.begin_shutdown();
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
