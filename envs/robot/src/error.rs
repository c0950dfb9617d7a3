//! The crate's one error enum.

/// What can go wrong on the robot side.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A configuration value is missing, out of range or inconsistent.
    #[error("robot config: {0}")]
    Config(String),
    /// A command was refused before it reached the motors.
    #[error("command refused: {0}")]
    Refused(String),
    /// The driver failed (a bus error, a lost connection to the hardware).
    #[error("driver: {0}")]
    Driver(String),
}

/// `Result` with [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
