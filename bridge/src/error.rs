//! Errors of setting up transports (addresses, binding, connecting). Errors of calls on an open
//! connection are [`gymwire_proto::Error`]s, carrying the peer's status code.

/// What can go wrong before a call is made.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// The address string is not one gymwire understands.
    #[error("invalid address {address:?}: {reason}")]
    Address {
        /// The address as given.
        address: String,
        /// What is wrong and what is expected.
        reason: String,
    },
    /// Binding a listening socket failed.
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        /// The address.
        addr: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// Connecting to a server failed.
    #[error("cannot connect to {addr}: {reason}")]
    Connect {
        /// The address.
        addr: String,
        /// Why.
        reason: String,
    },
    /// A `spawn:` server could not be started.
    #[error("cannot start gymwire-serve for {env_id}: {reason}")]
    Spawn {
        /// The env it was to serve.
        env_id: String,
        /// What went wrong.
        reason: String,
    },
    /// TLS or token setup failed (a file, a certificate, the listen rule).
    #[error("{0}")]
    Auth(String),
    /// Joining the zenoh network, or declaring on it, failed.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The server stopped with an error.
    #[error("server failed: {0}")]
    Serve(String),
    /// A protocol-level error during setup (handshake, open).
    #[error(transparent)]
    Protocol(#[from] gymwire_proto::Error),
}
