//! gymwire wire protocol v1 and the core types both sides of it share.
//!
//! # Layout
//! - [`pb`]: the generated protobuf messages and tonic service (`proto/gymwire/v1/*.proto`).
//! - [`foreign`]: dm_env_rpc v1's messages and service, which gymwire servers also answer.
//! - [`dtype`], [`tensor`], [`value`]: element types, raw little-endian tensors, nested values.
//! - [`space`]: Gymnasium spaces — `contains`, seeded `sample`, `flatten`, batching.
//! - [`env`]: the [`Env`] trait (Gymnasium's contract), [`EnvSpec`], factories and the registry.
//! - [`seed`]: reset seeds of any size, as Gymnasium takes them.
//! - [`wrappers`]: `TimeLimit` and `OrderEnforcing`, applied by the registry as `gymnasium.make`
//!   applies them.
//! - [`validate`]: action validation at the boundary (shape, dtype, NaN/Inf, bounds policy).
//! - [`cost_spec`]: [`CostSpec`], the typed description of a task's true cost that envs publish
//!   in the handshake metadata, and the [`CostNetwork`] hint for the learned cost's size.
//! - [`controller`], [`rollout`]: time-varying linear-Gaussian controllers and the server-side
//!   rollout loop.
//! - [`convert`]: conversions between the generated messages and the types above, validating
//!   once at the boundary.
//! - [`error`]: the one error enum and its mapping to gRPC status codes.
//!
//! Nothing here opens a socket.

pub mod controller;
pub mod convert;
pub mod cost_spec;
pub mod dtype;
pub mod env;
pub mod error;
pub mod rollout;
pub mod seed;
pub mod space;
pub mod tensor;
pub mod validate;
pub mod value;
pub mod wrappers;

/// The generated protobuf messages and the `EnvService` client and server.
#[allow(missing_docs, unreachable_pub, clippy::all)]
pub mod pb {
    tonic::include_proto!("gymwire.v1");

    /// The encoded `FileDescriptorSet` of `gymwire/v1/*.proto`.
    pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/gymwire_v1_descriptor.bin"));
}

/// Another project's protocol that gymwire servers also speak: DeepMind's dm_env_rpc v1
/// (`proto/dm_env_rpc/v1/dm_env_rpc.proto`) with the `google.rpc.Status` its errors travel in.
/// Only the messages and the tonic service; the translation lives in gymwire-bridge.
#[allow(missing_docs, unreachable_pub, clippy::all)]
pub mod foreign {
    /// `dm_env_rpc.v1`
    pub mod dm_env_rpc {
        /// `dm_env_rpc.v1`
        pub mod v1 {
            tonic::include_proto!("dm_env_rpc.v1");
        }
    }
    /// `google.rpc`
    pub mod google {
        /// `google.rpc`
        pub mod rpc {
            tonic::include_proto!("google.rpc");
        }
    }
}

/// The protocol version this crate speaks.
pub const PROTOCOL_VERSION: u32 = 1;

pub use cost_spec::{CostNetwork, CostSpec, DistanceTerm, Nav2dParams};
pub use dtype::DType;
pub use env::{Attr, Env, EnvFactory, EnvSpec, Registry, Step};
pub use error::{Code, Error, Result};
pub use space::{BoxSpace, Space};
pub use tensor::Tensor;
pub use value::{Dict, Value};
