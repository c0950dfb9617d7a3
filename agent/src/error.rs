//! The one error enum of the crate.
//!
//! Errors are built on the cold path only (validation at the boundary, a failed search); the LQR
//! passes and the EM loops never format a string unless they are about to return.

/// Everything that can go wrong in `gcl`. Every message says what was wrong and what was expected.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum Error {
    /// A shape or dimension does not match what the other operand expects.
    #[error("dimension mismatch: {what} is {got}, expected {expected}")]
    Dim {
        /// What was measured, e.g. "cost dX" or "trajectory 3 length".
        what: String,
        /// The size found.
        got: usize,
        /// The size expected.
        expected: usize,
    },
    /// A NaN or infinity where finite numbers are required.
    #[error("{what} is {value} at {at}; expected a finite value")]
    NonFinite {
        /// The quantity, e.g. "sample states" or "cost l".
        what: String,
        /// Where, e.g. "n = 2, t = 5, i = 0".
        at: String,
        /// The offending value.
        value: f64,
    },
    /// Not enough data for a fit.
    #[error("too few samples for {what}: got {got}, need at least {need}")]
    TooFewSamples {
        /// The fit, e.g. "dynamics fit".
        what: String,
        /// How many there are.
        got: usize,
        /// How many are needed.
        need: usize,
    },
    /// The backward pass could not make Q_uu positive definite by raising η.
    #[error(
        "Q_uu is not positive definite at time step {t} even with eta = {eta:e} (limit {max_eta:e}); \
         expected a cost and dynamics under which some eta below the limit gives a PD Q_uu \
         (check the cost Hessians and the fitted dynamics for NaN or huge values)"
    )]
    IndefiniteQuu {
        /// The last time step that failed.
        t: usize,
        /// The largest η tried.
        eta: f64,
        /// The limit on η.
        max_eta: f64,
    },
    /// A matrix that must be symmetric positive definite is not.
    #[error("{what} is not symmetric positive definite; expected an SPD matrix")]
    NotPositiveDefinite {
        /// Which matrix, e.g. "policy covariance at t = 3".
        what: String,
    },
    /// A scalar argument outside its valid range.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// An error from the protocol layer, e.g. when building a wire controller.
    #[error(transparent)]
    Proto(#[from] gymwire_proto::Error),
    /// Reaching the env (address, connection, session) failed.
    #[error("env at {address}: {reason}")]
    Env {
        /// The env address, e.g. `grpc://127.0.0.1:50051`.
        address: String,
        /// What went wrong.
        reason: String,
    },
    /// The env cannot be used by the policy step (spaces, metadata, conditions).
    #[error("env {env_id} is not usable here: {reason}")]
    UnsupportedEnv {
        /// The env id.
        env_id: String,
        /// What is wrong and what is expected.
        reason: String,
    },
    /// A run folder holds a run started with other settings than the ones given.
    #[error("{dir} holds {what} with other settings ({keys}); use another run folder, or delete it to start over")]
    OtherSettings {
        /// The run folder.
        dir: String,
        /// "a run", "an experiment".
        what: &'static str,
        /// The settings that differ, as dotted paths.
        keys: String,
    },
    /// An error with what was being done when it happened, e.g. "reading the demos d.safetensors".
    #[error("{context}: {inner}")]
    Context {
        /// What was being done.
        context: String,
        /// What went wrong.
        inner: Box<Error>,
    },
    /// An operating-system error outside any one file (a thread, a pipe, the clock).
    #[error("{0}")]
    Io(String),
    /// Reading or writing a file failed.
    #[error("{path}: {reason}")]
    File {
        /// The file.
        path: String,
        /// The OS error or the format problem, with what was expected.
        reason: String,
    },
}

impl From<std::io::Error> for Error {
    fn from(e: std::io::Error) -> Self {
        Error::Io(e.to_string())
    }
}

impl From<serde_json::Error> for Error {
    fn from(e: serde_json::Error) -> Self {
        Error::InvalidArgument(format!("JSON: {e}"))
    }
}

impl From<gymwire_bridge::BridgeError> for Error {
    fn from(e: gymwire_bridge::BridgeError) -> Self {
        Error::Env { address: "the env server".into(), reason: e.to_string() }
    }
}

/// Adds what was being done to an error, as `anyhow::Context` does, keeping the crate's one
/// error type.
pub trait Context<T> {
    /// Wraps the error in [`Error::Context`] with `context`.
    fn context(self, context: impl Into<String>) -> Result<T>;
    /// As [`Context::context`], the text made only on error.
    fn with_context(self, context: impl FnOnce() -> String) -> Result<T>;
}

impl<T, E: Into<Error>> Context<T> for std::result::Result<T, E> {
    fn context(self, context: impl Into<String>) -> Result<T> {
        self.map_err(|e| Error::Context { context: context.into(), inner: Box::new(e.into()) })
    }

    fn with_context(self, context: impl FnOnce() -> String) -> Result<T> {
        self.map_err(|e| Error::Context { context: context(), inner: Box::new(e.into()) })
    }
}

/// Returns an [`Error::InvalidArgument`] made like `format!`: a refused command-line value or
/// setting.
macro_rules! bail {
    ($($arg:tt)*) => {
        return Err($crate::error::Error::InvalidArgument(format!($($arg)*)))
    };
}
pub(crate) use bail;

/// `Result` with the crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub(crate) fn dim(what: impl Into<String>, got: usize, expected: usize) -> Self {
        Error::Dim { what: what.into(), got, expected }
    }
}

/// The first non-finite entry of `v`, as an error naming `what` and the flat index.
pub(crate) fn check_finite(what: &str, v: &[f64]) -> Result<()> {
    match v.iter().position(|x| !x.is_finite()) {
        None => Ok(()),
        Some(i) => Err(Error::NonFinite { what: what.to_string(), at: format!("flat index {i}"), value: v[i] }),
    }
}
