//! gymwire transports.
//!
//! # Layout
//! - [`address`]: `grpc://HOST:PORT`, `grpcs://HOST:PORT`, `local:ENV_ID` and `spawn:ENV_ID`.
//! - [`auth`]: TLS, mutual TLS, the bearer token, the non-loopback rule, dev certificates.
//! - [`spawn`]: the Python server started for a `spawn:` address.
//! - [`config`]: [`ServerConfig`] and [`ClientConfig`], with defaults.
//! - [`session`]: the server side of one session, transport-independent (validation, autoreset,
//!   rollouts). Every transport's server drives this one type.
//! - [`grpc_server`]: `EnvService` over tonic, health, limits, graceful shutdown.
//! - [`grpc_client`]: [`Client`] and [`Session`], one typed API over the stream and the unary
//!   calls.
//! - [`pool`]: [`WorkerPool`], rollouts spread over many workers (zenoh and gRPC), re-dispatched
//!   when a worker fails, each result kept once.
//! - [`remote_env`]: [`RemoteEnv`] (a remote env behind the synchronous `Env` trait) and
//!   [`make_env`] for any address.
//! - [`subprocess_env`]: [`SubprocessEnv`], one instance in a worker process on this machine (a
//!   server's instances stepped in parallel, `gymwire-serve --num-envs N`).
//! - [`zenoh_transport`]: the protocol over zenoh queries (workers, their liveliness tokens,
//!   the client) and the gRPC⟷zenoh bridge.
//! - [`dm_env_rpc`]: DeepMind's dm_env_rpc, served as a translation of the same handler, and
//!   a client for any dm_env_rpc server.
//! - [`error`]: setup errors; call errors are `gymwire_proto::Error`.

pub mod address;
pub mod auth;
pub mod config;
pub mod dm_env_rpc;
pub mod error;
pub mod framed;
pub mod grpc_client;
pub mod grpc_server;
pub mod pool;
pub mod relay;
pub mod remote_env;
pub mod service;
pub mod session;
pub mod spawn;
pub mod subprocess_env;
pub mod zenoh_transport;

pub use address::Address;
pub use auth::{ClientTls, ServerTls, Token};
pub use config::{ClientConfig, ServerConfig};
pub use error::BridgeError;
pub use grpc_client::{BatchStep, Client, Handshake, OpenOptions, Session};
pub use grpc_server::{EnvServer, RunningServer, serve_listener, serve_listener_with, spawn};
pub use pool::{PoolConfig, WorkerPool, WorkerSource};
pub use remote_env::{RemoteEnv, make_env};
pub use service::{Service, StreamSession};
pub use spawn::{SpawnOptions, SpawnedServer};
pub use subprocess_env::SubprocessEnv;
