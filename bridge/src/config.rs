//! Server and client configuration, with defaults.

use std::time::Duration;

use gymwire_proto::validate::ActionBounds;

use crate::auth::{ClientTls, ServerTls, Token};
use crate::error::BridgeError;

/// How an env server behaves. Build with [`ServerConfig::default`] and the `with_*` methods.
#[derive(Clone, Debug)]
pub struct ServerConfig {
    /// Instances a session gets when it asks for 0 (`--num-envs`).
    pub num_envs: u32,
    /// Most instances one session may hold.
    pub max_num_envs: u32,
    /// What a per-step call does with an out-of-bounds action.
    pub action_bounds: ActionBounds,
    /// Largest request or response message, in bytes.
    pub max_message_bytes: usize,
    /// Most sessions (streams and unary) open at once.
    pub max_sessions: usize,
    /// A unary session unused this long is closed.
    pub session_idle_timeout: Duration,
    /// HTTP/2 keepalive ping interval; `None` disables pings.
    pub keepalive_interval: Option<Duration>,
    /// How long to wait for a keepalive ack before closing the connection.
    pub keepalive_timeout: Duration,
    /// On shutdown, how long open sessions may finish their in-flight calls before their
    /// connections are dropped (a session stream would otherwise hold the server up forever).
    pub shutdown_grace: Duration,
    /// TLS, and for mutual TLS the client CA; `None`: plaintext.
    pub tls: Option<ServerTls>,
    /// The bearer token every `EnvService` call must carry; `None`: open.
    pub token: Option<Token>,
    /// Allows plaintext on a non-loopback address ([`crate::auth::check_listen`]).
    pub insecure: bool,
    /// The env is one physical system (a robot): sessions share it, so they are not isolated
    /// and one at a time may drive it; the handshake says so (capability `exclusive`).
    pub exclusive: bool,
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            num_envs: 1,
            max_num_envs: 256,
            action_bounds: ActionBounds::Reject,
            max_message_bytes: 64 << 20,
            max_sessions: 1024,
            session_idle_timeout: Duration::from_secs(600),
            keepalive_interval: Some(Duration::from_secs(30)),
            keepalive_timeout: Duration::from_secs(10),
            shutdown_grace: Duration::from_secs(5),
            tls: None,
            token: None,
            insecure: false,
            exclusive: false,
        }
    }
}

impl ServerConfig {
    /// Sets [`ServerConfig::num_envs`].
    pub fn with_num_envs(mut self, n: u32) -> Self {
        self.num_envs = n.max(1);
        self.max_num_envs = self.max_num_envs.max(self.num_envs);
        self
    }
    /// Sets [`ServerConfig::action_bounds`].
    pub fn with_action_bounds(mut self, b: ActionBounds) -> Self {
        self.action_bounds = b;
        self
    }
    /// Sets [`ServerConfig::max_message_bytes`].
    pub fn with_max_message_bytes(mut self, n: usize) -> Self {
        self.max_message_bytes = n;
        self
    }
    /// Sets [`ServerConfig::max_sessions`].
    pub fn with_max_sessions(mut self, n: usize) -> Self {
        self.max_sessions = n;
        self
    }
    /// Sets [`ServerConfig::shutdown_grace`].
    pub fn with_shutdown_grace(mut self, d: Duration) -> Self {
        self.shutdown_grace = d;
        self
    }
    /// Sets [`ServerConfig::tls`].
    pub fn with_tls(mut self, tls: Option<ServerTls>) -> Self {
        self.tls = tls;
        self
    }
    /// Sets [`ServerConfig::token`].
    pub fn with_token(mut self, token: Option<Token>) -> Self {
        self.token = token;
        self
    }
    /// Sets [`ServerConfig::session_idle_timeout`].
    pub fn with_session_idle_timeout(mut self, d: Duration) -> Self {
        self.session_idle_timeout = d;
        self
    }
}

/// How a client talks to a server.
#[derive(Clone, Debug)]
pub struct ClientConfig {
    /// Deadline for each call (a rollout is one call).
    pub timeout: Duration,
    /// Deadline for establishing the connection.
    pub connect_timeout: Duration,
    /// Largest message the client sends or accepts.
    pub max_message_bytes: usize,
    /// HTTP/2 keepalive ping interval; `None` disables pings.
    pub keepalive_interval: Option<Duration>,
    /// Used for `grpcs://` addresses: the CA to trust, the client certificate, the server name.
    pub tls: Option<ClientTls>,
    /// Sent as `authorization: Bearer <token>` on every call.
    pub token: Option<Token>,
    /// On the framed path (`tcp://`, `unix:`), how long to poll for a reply before parking the
    /// thread; zero parks at once. Spends up to this much CPU per call to save a wake-up (on a
    /// virtual machine 40–80 µs, more than the round trip itself; docs/bench.md).
    pub reply_spin: Duration,
}

impl Default for ClientConfig {
    fn default() -> Self {
        ClientConfig {
            reply_spin: Duration::from_micros(50),
            timeout: Duration::from_secs(60),
            connect_timeout: Duration::from_secs(10),
            max_message_bytes: 64 << 20,
            keepalive_interval: Some(Duration::from_secs(30)),
            tls: None,
            token: None,
        }
    }
}

impl ClientConfig {
    /// The defaults, with TLS and the token from `GYMWIRE_TLS_*` and `GYMWIRE_TOKEN[_FILE]`
    /// ([`crate::auth::client_auth_from_env`]). What the command-line tools use.
    pub fn from_env() -> Result<ClientConfig, BridgeError> {
        ClientConfig::default().with_env_auth()
    }

    /// Fills [`ClientConfig::tls`] and [`ClientConfig::token`] from the environment where they
    /// are unset, so that every tool honours `GYMWIRE_TLS_*` and `GYMWIRE_TOKEN[_FILE]`.
    pub fn with_env_auth(mut self) -> Result<ClientConfig, BridgeError> {
        if self.tls.is_none() || self.token.is_none() {
            let (tls, token) = crate::auth::client_auth_from_env()?;
            self.tls = self.tls.or(tls);
            self.token = self.token.or(token);
        }
        Ok(self)
    }

    /// Sets [`ClientConfig::timeout`].
    pub fn with_timeout(mut self, d: Duration) -> Self {
        self.timeout = d;
        self
    }
}
