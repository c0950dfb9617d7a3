//! The one error type of the protocol layer, and the one place it maps to gRPC status codes.

use std::fmt;

/// A gRPC status code (google.rpc.Code), kept here so that code above the transport can reason
/// about errors without depending on one transport's types.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(i32)]
pub enum Code {
    /// Not an error.
    Ok = 0,
    /// The operation was cancelled by the caller.
    Cancelled = 1,
    /// Unknown error, e.g. from a peer speaking another protocol.
    Unknown = 2,
    /// The request itself is wrong (shape, dtype, NaN, bounds, malformed field).
    InvalidArgument = 3,
    /// The deadline passed before the operation completed.
    DeadlineExceeded = 4,
    /// An id (env, session) is not known.
    NotFound = 5,
    /// The entity already exists.
    AlreadyExists = 6,
    /// The caller may not do this.
    PermissionDenied = 7,
    /// A limit (message size, sessions, instances) was hit.
    ResourceExhausted = 8,
    /// The system is not in a state for this request (step before reset).
    FailedPrecondition = 9,
    /// Aborted, e.g. by a concurrency conflict.
    Aborted = 10,
    /// A value is outside its valid range.
    OutOfRange = 11,
    /// The server does not offer this (render, state, a space kind).
    Unimplemented = 12,
    /// A bug or an env failure on the server.
    Internal = 13,
    /// The server cannot be reached now.
    Unavailable = 14,
    /// Unrecoverable data loss.
    DataLoss = 15,
    /// Missing or wrong credentials.
    Unauthenticated = 16,
}

impl Code {
    /// The code for a google.rpc.Code number; unknown numbers map to `Unknown`.
    pub fn from_i32(n: i32) -> Code {
        use Code::*;
        match n {
            0 => Ok,
            1 => Cancelled,
            3 => InvalidArgument,
            4 => DeadlineExceeded,
            5 => NotFound,
            6 => AlreadyExists,
            7 => PermissionDenied,
            8 => ResourceExhausted,
            9 => FailedPrecondition,
            10 => Aborted,
            11 => OutOfRange,
            12 => Unimplemented,
            13 => Internal,
            14 => Unavailable,
            15 => DataLoss,
            16 => Unauthenticated,
            _ => Unknown,
        }
    }

    /// The SCREAMING_CASE name gRPC uses, for messages and tables.
    pub fn name(self) -> &'static str {
        use Code::*;
        match self {
            Ok => "OK",
            Cancelled => "CANCELLED",
            Unknown => "UNKNOWN",
            InvalidArgument => "INVALID_ARGUMENT",
            DeadlineExceeded => "DEADLINE_EXCEEDED",
            NotFound => "NOT_FOUND",
            AlreadyExists => "ALREADY_EXISTS",
            PermissionDenied => "PERMISSION_DENIED",
            ResourceExhausted => "RESOURCE_EXHAUSTED",
            FailedPrecondition => "FAILED_PRECONDITION",
            Aborted => "ABORTED",
            OutOfRange => "OUT_OF_RANGE",
            Unimplemented => "UNIMPLEMENTED",
            Internal => "INTERNAL",
            Unavailable => "UNAVAILABLE",
            DataLoss => "DATA_LOSS",
            Unauthenticated => "UNAUTHENTICATED",
        }
    }
}

impl fmt::Display for Code {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Everything that can go wrong in the protocol layer, an env, or a remote peer.
///
/// Each variant's message says what was wrong and what was expected; [`Error::code`] is the
/// single mapping to gRPC codes used by every transport.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum Error {
    /// An action is not in the action space (shape, dtype, NaN/Inf, bounds).
    #[error("invalid action: {0}")]
    InvalidAction(String),
    /// A request field or tensor is malformed.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// Step (or render, or get_state) before the first reset, or after the episode ended.
    #[error("reset needed: {0}")]
    ResetNeeded(String),
    /// Another precondition on the session state does not hold.
    #[error("failed precondition: {0}")]
    FailedPrecondition(String),
    /// The env id is not served here.
    #[error("unknown env id {id:?}; available: {}", available.join(", "))]
    UnknownEnv {
        /// The id asked for.
        id: String,
        /// The ids that are served.
        available: Vec<String>,
    },
    /// Some other id (a session) is not known.
    #[error("not found: {0}")]
    NotFound(String),
    /// The env or server does not support this operation.
    #[error("unsupported: {0}")]
    Unsupported(String),
    /// A size or count limit was exceeded.
    #[error("resource exhausted: {0}")]
    ResourceExhausted(String),
    /// The env itself failed while handling a valid request.
    #[error("env error: {0}")]
    Env(String),
    /// A status received from a remote peer.
    #[error("{code}: {message}")]
    Remote {
        /// The status code the peer sent.
        code: Code,
        /// The peer's message.
        message: String,
    },
}

/// Result with [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// The gRPC status code this error travels as.
    pub fn code(&self) -> Code {
        match self {
            Error::InvalidAction(_) | Error::InvalidArgument(_) => Code::InvalidArgument,
            Error::ResetNeeded(_) | Error::FailedPrecondition(_) => Code::FailedPrecondition,
            Error::UnknownEnv { .. } | Error::NotFound(_) => Code::NotFound,
            Error::Unsupported(_) => Code::Unimplemented,
            Error::ResourceExhausted(_) => Code::ResourceExhausted,
            Error::Env(_) => Code::Internal,
            Error::Remote { code, .. } => *code,
        }
    }

    /// The error for a status received from a peer (the inverse of [`Error::code`] up to the
    /// variant: the code and message survive, the variant becomes `Remote`).
    pub fn remote(code: i32, message: impl Into<String>) -> Error {
        Error::Remote { code: Code::from_i32(code), message: message.into() }
    }

    /// The message without the variant prefix for `Remote`, with it otherwise.
    pub fn message(&self) -> String {
        match self {
            Error::Remote { message, .. } => message.clone(),
            other => other.to_string(),
        }
    }
}

impl From<Error> for tonic::Status {
    fn from(e: Error) -> tonic::Status {
        tonic::Status::new(tonic::Code::from_i32(e.code() as i32), e.message())
    }
}

impl From<tonic::Status> for Error {
    fn from(s: tonic::Status) -> Error {
        Error::remote(s.code() as i32, s.message())
    }
}

impl From<Error> for crate::pb::Status {
    fn from(e: Error) -> crate::pb::Status {
        crate::pb::Status { code: e.code() as i32, message: e.message() }
    }
}

/// dm_env_rpc's errors travel in band as a `google.rpc.Status`, with the same codes.
impl From<Error> for crate::foreign::google::rpc::Status {
    fn from(e: Error) -> crate::foreign::google::rpc::Status {
        crate::foreign::google::rpc::Status { code: e.code() as i32, message: e.message(), details: Vec::new() }
    }
}
