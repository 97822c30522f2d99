//! The one domain error enum shared by the engine, the CLI and the HTTP layer.
//!
//! Every variant carries a message written for the caller (no backtraces, no raw candle strings),
//! and most name the request field or the tensor that is wrong, so a 4xx body can point at it.

use std::fmt;

/// What went wrong, in terms a caller can act on.
#[derive(Debug, Clone, PartialEq)]
pub enum Error {
    /// A request field broke a rule (range, type, dimension, finiteness).
    InvalidInput { field: String, message: String },
    /// A name (attack, divergence, norm, policy, ...) that is not one of the valid ones.
    UnknownName { field: String, given: String, valid: Vec<String> },
    /// A policy file that cannot be used: missing tensor, wrong shape, bad metadata, bad format.
    PolicyFormat { message: String },
    /// No policy with that id is loaded.
    PolicyNotFound { id: String },
    /// A request is larger than a configured limit.
    LimitExceeded { field: String, message: String },
    /// The attack produced a perturbation outside its budget: what the check after every attack
    /// (`check_budget`) returns. It would be a bug, so it is answered as a 500.
    BudgetViolation { message: String },
    /// The request was cancelled or ran past its deadline.
    Cancelled { message: String },
    /// Anything else (I/O, a bug). The message is safe to show.
    Internal { message: String },
}

impl Error {
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        Error::InvalidInput { field: field.into(), message: message.into() }
    }
    pub fn unknown(field: impl Into<String>, given: impl Into<String>, valid: &[&str]) -> Self {
        Error::UnknownName { field: field.into(), given: given.into(), valid: valid.iter().map(|s| s.to_string()).collect() }
    }
    pub fn policy_format(message: impl Into<String>) -> Self {
        Error::PolicyFormat { message: message.into() }
    }
    pub fn internal(message: impl Into<String>) -> Self {
        Error::Internal { message: message.into() }
    }

    /// A stable machine-readable class, used as `error_type` in JSON bodies.
    pub fn error_type(&self) -> &'static str {
        match self {
            Error::InvalidInput { .. } => "invalid_input",
            Error::UnknownName { .. } => "unknown_name",
            Error::PolicyFormat { .. } => "policy_format",
            Error::PolicyNotFound { .. } => "policy_not_found",
            Error::LimitExceeded { .. } => "limit_exceeded",
            Error::BudgetViolation { .. } => "budget_violation",
            Error::Cancelled { .. } => "cancelled",
            Error::Internal { .. } => "internal",
        }
    }

    /// The request field the error is about, when there is one.
    pub fn field(&self) -> Option<&str> {
        match self {
            Error::InvalidInput { field, .. } | Error::UnknownName { field, .. } | Error::LimitExceeded { field, .. } => Some(field),
            Error::PolicyNotFound { .. } => Some("policy"),
            _ => None,
        }
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::InvalidInput { field, message } => write!(f, "`{field}`: {message}"),
            Error::UnknownName { field, given, valid } => {
                write!(f, "`{field}`: unknown value {given:?}; valid values: {}", valid.join(", "))
            }
            Error::PolicyFormat { message } => write!(f, "policy file: {message}"),
            Error::PolicyNotFound { id } => write!(f, "no policy with id {id:?} is loaded"),
            Error::LimitExceeded { field, message } => write!(f, "`{field}`: {message}"),
            Error::BudgetViolation { message } => write!(f, "budget check failed: {message}"),
            Error::Cancelled { message } => write!(f, "{message}"),
            Error::Internal { message } => write!(f, "internal error: {message}"),
        }
    }
}

impl std::error::Error for Error {}

pub type Result<T> = std::result::Result<T, Error>;
