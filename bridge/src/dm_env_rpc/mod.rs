//! DeepMind's dm_env_rpc v1, spoken by every gymwire gRPC server as a translation of the same
//! handler (and by the relays, so Python-served envs answer it too), and a client that lets
//! the agent drive any dm_env_rpc server (`dmenv://HOST:PORT`).
//!
//! # The mapping (docs/protocol.md, "dm_env_rpc")
//! - `CreateWorld` opens a backend session with one env instance; the world's name is the
//!   session id. Settings: `env_id` (string; default the server's default env) and `seed`
//!   (integer; the first episode's reset seed). `DestroyWorld` closes it; worlds also close when
//!   the server's idle timeout passes without a request on them.
//! - `JoinWorld` answers the specs ([`specs`]): the action space's leaves under `action`, the
//!   observation space's under `observation`, and a `reward` observation (float64 scalar).
//!   One connection per world.
//! - `Step`: the first step of a sequence is `env.reset(seed)` and ignores its actions; later
//!   steps are `env.step(action)`, with actions left out of the request keeping their last
//!   value. `terminated` ends the sequence as `TERMINATED` (dm_env: discount 0), `truncated`
//!   as `INTERRUPTED` (discount 1), which is how `DmEnvAdaptor` reads them. Actions must have
//!   the spec's type exactly; a payload of one element broadcasts; one dimension may be -1.
//! - `Reset` / `ResetWorld` (setting: `seed`): the next step starts a new sequence.
//! - Server-side rollouts are the extension [`server::ROLLOUT_REQUEST_TYPE`].
//! - Errors are `google.rpc.Status` in the response, with gymwire's codes and messages.

mod client;
mod server;
mod specs;
mod tensor;

pub use client::DmEnvRemote;
pub use server::{DmEnvRpcService, REWARD, ROLLOUT_REQUEST_TYPE, ROLLOUT_RESPONSE_TYPE};
