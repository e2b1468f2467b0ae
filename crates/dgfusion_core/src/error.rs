//! The crate's one error type. The bindings map every variant to a Python
//! `ValueError` whose message names the offending argument.

/// Errors of the kernels: always about an argument the caller passed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// `argument` does not have the shape or value range the kernel needs.
    #[error("{argument}: {message}")]
    InvalidArgument { argument: &'static str, message: String },
}

impl Error {
    /// Shorthand for [`Error::InvalidArgument`].
    pub fn invalid(argument: &'static str, message: impl Into<String>) -> Self {
        Error::InvalidArgument { argument, message: message.into() }
    }
}

pub type Result<T> = std::result::Result<T, Error>;
