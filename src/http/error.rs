//! Errors as HTTP responses: the status from [`ServiceError::http_status`]
//! and a JSON body that says what and where, with the request's id (also
//! in the `x-request-id` header; an internal error's detail is logged under
//! it and never sent).
//!
//! ```json
//! {"error": {"code": "invalid_argument", "message": "line 3: column 2 (\"x\"): not a number: \"abc\"", "line": 3}}
//! ```

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Serialize;
use utoipa::ToSchema;

use crate::error::InputError;
use crate::service::{ErrorCode, ServiceError};

/// The body of every error answer.
#[derive(Debug, Serialize, ToSchema)]
#[schema(as = Error)]
pub struct ErrorBody {
    /// What went wrong.
    pub error: ErrorDetail,
}

/// What went wrong, and where.
#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorDetail {
    /// The kind, for programs.
    pub code: ErrorCode,
    /// What is wrong and where, for people: the field (a JSON path such as
    /// `track.x[1]`, or a query parameter), the CSV line and column, or the
    /// frame.
    pub message: String,
    /// The field, JSON path or query parameter at fault.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
    /// The CSV or JSON line at fault, from 1.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 1)]
    pub line: Option<usize>,
    /// The request's id (also the `x-request-id` header): quote it to the
    /// operator; an internal error's detail is in the server's log under
    /// it, never in the answer.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub request_id: Option<String>,
}

/// A [`ServiceError`] on its way out as an HTTP response.
#[derive(Debug)]
pub struct ApiError(pub ServiceError);

impl<E: Into<ServiceError>> From<E> for ApiError {
    fn from(e: E) -> Self {
        ApiError(e.into())
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let e = self.0;
        let status =
            StatusCode::from_u16(e.http_status()).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR);
        let request_id = super::request_id();
        if let Some(id) = &request_id {
            e.log_internal(id);
        }
        let (field, line) = match &e {
            ServiceError::Invalid(InputError::Invalid { field, .. }) => (Some(field.clone()), None),
            ServiceError::Invalid(InputError::Line { line, .. }) => (None, Some(*line)),
            _ => (None, None),
        };
        let body = ErrorBody {
            error: ErrorDetail {
                code: e.code(),
                message: e.to_string(),
                field,
                line,
                request_id,
            },
        };
        let mut response = (status, Json(body)).into_response();
        if matches!(e, ServiceError::Unauthenticated(_)) {
            response.headers_mut().insert(
                header::WWW_AUTHENTICATE,
                HeaderValue::from_static("Bearer realm=\"eapshape\""),
            );
        }
        if let Some(s) = e.retry_after_s() {
            response
                .headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from(s));
        }
        response
    }
}
