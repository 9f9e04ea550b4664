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
use serde_json::json;

use crate::error::InputError;
use crate::service::ServiceError;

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
        let mut body = json!({"code": e.code_name(), "message": e.to_string()});
        if let Some(id) = super::request_id() {
            e.log_internal(&id);
            body["request_id"] = json!(id);
        }
        match &e {
            ServiceError::Invalid(InputError::Invalid { field, .. }) => {
                body["field"] = json!(field)
            }
            ServiceError::Invalid(InputError::Line { line, .. }) => body["line"] = json!(line),
            _ => {}
        }
        let mut response = (status, Json(json!({ "error": body }))).into_response();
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
