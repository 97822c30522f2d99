//! The one JSON error body of the service and the status each error class maps to.
//!
//! Every failure (validation, malformed JSON, wrong content type, unknown route or method, a body
//! over the limit, overload, a deadline, a panic) answers with [`ErrorBody`]. Internal details
//! (panic payloads, I/O errors) are logged, never sent.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// `{"error": "...", "error_type": "...", "field"?: "..."}`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(example = json!({"error": "`alpha`: must be > 0, got 0", "error_type": "invalid_input", "field": "alpha"}))]
pub struct ErrorBody {
    /// What went wrong, for a person.
    pub error: String,
    /// A stable class: `invalid_json` (400), `unauthorized` (401), `not_found`, `policy_not_found`
    /// (404), `method_not_allowed` (405), `body_timeout` (408), `limit_exceeded`, `body_too_large` (413),
    /// `unsupported_media_type` (415), `invalid_input`, `unknown_name`, `policy_format` (422),
    /// `overloaded` (429), `cancelled`, `deadline_exceeded`, `not_ready` (503), `internal` (500).
    pub error_type: String,
    /// The request field the error is about (`observations[3][7]`, `alpha`, `policy`, `body`, ...).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
}

/// An error answer: a status, the body, and `Retry-After` for overload.
#[derive(Debug, Clone)]
pub struct ApiError {
    pub status: StatusCode,
    pub body: ErrorBody,
    pub retry_after_s: Option<u64>,
    /// Send `Connection: close` (the body was not read to its end).
    pub close: bool,
}

impl ApiError {
    pub fn new(status: StatusCode, error_type: &str, error: impl Into<String>, field: Option<&str>) -> Self {
        ApiError {
            status,
            body: ErrorBody { error: error.into(), error_type: error_type.into(), field: field.map(str::to_string) },
            retry_after_s: None,
            close: false,
        }
    }

    /// A body that is not valid JSON for the endpoint's schema (400); keeps the field path. A
    /// batch whose rows differ in length fits the schema but breaks a rule: 422, as other rules.
    pub fn from_parse(e: crate::Error) -> Self {
        if crate::api::matrix::is_ragged(&e) {
            return Self::from(e);
        }
        let field = e.field().map(str::to_string);
        let message = match &e {
            crate::Error::InvalidInput { message, .. } => message.clone(),
            other => other.to_string(),
        };
        let message = match &field {
            Some(f) => format!("`{f}`: {message}"),
            None => message,
        };
        ApiError::new(StatusCode::BAD_REQUEST, "invalid_json", message, field.as_deref())
    }

    /// A binary (safetensors) body that does not decode, or whose parameters do not (400
    /// `invalid_body`, naming the tensor or `request.<field>`).
    pub fn from_binary(e: crate::Error) -> Self {
        let mut a = Self::from_parse(e);
        a.body.error_type = "invalid_body".into();
        a
    }

    pub fn overloaded(limit: usize) -> Self {
        let mut e = ApiError::new(
            StatusCode::TOO_MANY_REQUESTS,
            "overloaded",
            format!("the service is at its limit of {limit} concurrent engine requests; retry after the Retry-After seconds"),
            None,
        );
        e.retry_after_s = Some(1);
        e
    }

    pub fn internal(message: impl Into<String>) -> Self {
        ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", message, None)
    }
}

impl From<crate::Error> for ApiError {
    fn from(e: crate::Error) -> Self {
        use crate::Error as E;
        let status = match &e {
            E::InvalidInput { .. } | E::UnknownName { .. } | E::PolicyFormat { .. } => StatusCode::UNPROCESSABLE_ENTITY,
            E::PolicyNotFound { .. } => StatusCode::NOT_FOUND,
            E::LimitExceeded { .. } => StatusCode::PAYLOAD_TOO_LARGE,
            E::Cancelled { .. } => StatusCode::SERVICE_UNAVAILABLE,
            E::BudgetViolation { .. } | E::Internal { .. } => StatusCode::INTERNAL_SERVER_ERROR,
        };
        if status == StatusCode::INTERNAL_SERVER_ERROR {
            tracing::error!(error = %e, "internal error");
        }
        ApiError::new(status, e.error_type(), e.to_string(), e.field())
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let mut resp = (self.status, axum::Json(self.body)).into_response();
        if let Some(s) = self.retry_after_s {
            resp.headers_mut().insert(header::RETRY_AFTER, HeaderValue::from(s));
        }
        if self.close {
            resp.headers_mut().insert(header::CONNECTION, HeaderValue::from_static("close"));
        }
        resp
    }
}

pub type ApiResult<T> = std::result::Result<T, ApiError>;
