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
//! - [`options`]: how to join the zenoh network ([`ZenohOptions`]).
//! - [`keys`]: the key space ([`worker_key`]).
//! - [`worker`]: [`serve_zenoh`], tokens plus a queryable over any [`Backend`]: the
//!   [`Service`](crate::service::Service) of this process, a gRPC server, another worker.
//! - [`client`]: [`ZenohClient`] finds a worker by its liveliness token and calls it;
//!   [`LocalBridge`] offers one to gRPC-speaking tools on a loopback port.
//! - [`Backend`], [`BackendService`] and [`serve_backend_grpc`] (in [`crate::relay`]): what a
//!   worker serves, and `EnvService` over any backend.

pub mod client;
pub mod keys;
pub mod options;
pub mod worker;

pub use client::{LocalBridge, ZenohClient};
pub use keys::{KEY_ROOT, env_chunk, env_from_chunk, worker_key};
pub use options::ZenohOptions;
pub use worker::{WorkerKeys, serve_zenoh};

pub use crate::relay::{Backend, BackendService, serve_backend_grpc};
