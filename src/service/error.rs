//! The one error type of the service layer, and its one mapping to HTTP
//! status codes and gRPC codes, side by side so the two front ends cannot
//! disagree about what a failure means.

use serde::Serialize;
use utoipa::ToSchema;

use crate::error::InputError;
use crate::storage::StoreError;

/// The machine-readable kind of an error, as HTTP error bodies name it
/// (`error.code`): what a client branches on, where the message is for
/// people.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    /// Malformed or out of range (400).
    InvalidArgument,
    /// No such resource (404).
    NotFound,
    /// Not in a state that allows it (409).
    FailedPrecondition,
    /// Larger than the server takes (413).
    TooLarge,
    /// A body type or encoding the route does not read (415).
    UnsupportedMediaType,
    /// No format the `Accept` header allows (406).
    NotAcceptable,
    /// The route does not take the method (405).
    MethodNotAllowed,
    /// The queue is full or the request rate is too high (429).
    ResourceExhausted,
    /// No valid API key (401).
    Unauthenticated,
    /// A failure on the server's side (500).
    Internal,
    /// Shutting down, or the database is unavailable (503).
    Unavailable,
    /// HTTP only: no route has this path (404).
    NoRoute,
}

/// Why a service operation did not succeed.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The request is malformed; the message names the field, line or frame.
    #[error(transparent)]
    Invalid(#[from] InputError),
    /// No such resource.
    #[error("{what} {id} not found")]
    NotFound {
        /// `actuator`, `job`, ...
        what: &'static str,
        /// The id asked for.
        id: String,
    },
    /// The resource is not in a state that allows the operation (a result
    /// not ready yet, a schedule for an actuator with no model, ...).
    #[error("{0}")]
    Conflict(String),
    /// The request names no tenant the server knows (no API key where
    /// one is needed, or an unknown or revoked one).
    #[error("{0}")]
    Unauthenticated(String),
    /// The queue, or the caller's share of it, holds its limit of waiting
    /// jobs.
    #[error("the job queue is full ({limit} jobs waiting{whose}); retry in {retry_after_s} s")]
    QueueFull {
        /// The configured limit.
        limit: u64,
        /// `""`, or whose share is full (" of this tenant").
        whose: &'static str,
        /// A suggested wait.
        retry_after_s: u64,
    },
    /// The caller's tenant sends requests faster than it may.
    #[error(
        "too many requests: this tenant may send {per_s} a second; retry in {retry_after_s} s"
    )]
    RateLimited {
        /// The tenant's rate.
        per_s: f64,
        /// When the next request will pass.
        retry_after_s: u64,
    },
    /// The request is larger than this server takes.
    #[error("{0}")]
    TooLarge(String),
    /// The body's content type is not one the endpoint reads.
    #[error("{0}")]
    UnsupportedMediaType(String),
    /// The client accepts none of the formats the endpoint answers in.
    #[error("{0}")]
    NotAcceptable(String),
    /// The resource exists but not with this method (HTTP only).
    #[error("{0}")]
    MethodNotAllowed(String),
    /// The server is shutting down and takes no new work.
    #[error("the server is shutting down; retry against another replica or later")]
    ShuttingDown,
    /// The database is out of reach or cannot write just now (an outage,
    /// a full disk, a read-only file). Nothing was changed; the same
    /// request can be sent again. The detail is for the log only, as for
    /// [`ServiceError::Internal`].
    #[error("the database is unavailable; retry in {DATABASE_RETRY_AFTER_S} s")]
    DatabaseUnavailable(String),
    /// Something failed on our side (the database, a stored value). The
    /// detail is for the log only: it can name hosts, users and queries, so
    /// clients get a generic message and an id to quote (see
    /// [`ServiceError::log_internal`]).
    #[error("internal error; the server's log has the details")]
    Internal(String),
}

/// The wait suggested to clients while the database is unavailable: long
/// enough for a restart or fail-over to show, short enough that a client
/// retrying does not notice much of a blip.
pub const DATABASE_RETRY_AFTER_S: u64 = 2;

impl From<StoreError> for ServiceError {
    fn from(e: StoreError) -> Self {
        if e.is_outage() {
            ServiceError::DatabaseUnavailable(e.to_string())
        } else {
            ServiceError::Internal(format!("storage: {e}"))
        }
    }
}

impl ServiceError {
    /// The HTTP status of this error.
    pub fn http_status(&self) -> u16 {
        match self {
            ServiceError::Invalid(_) => 400,
            ServiceError::NotFound { .. } => 404,
            ServiceError::Conflict(_) => 409,
            ServiceError::TooLarge(_) => 413,
            ServiceError::UnsupportedMediaType(_) => 415,
            ServiceError::NotAcceptable(_) => 406,
            ServiceError::MethodNotAllowed(_) => 405,
            ServiceError::QueueFull { .. } | ServiceError::RateLimited { .. } => 429,
            ServiceError::Unauthenticated(_) => 401,
            ServiceError::Internal(_) => 500,
            ServiceError::ShuttingDown | ServiceError::DatabaseUnavailable(_) => 503,
        }
    }

    /// The gRPC code of this error.
    pub fn grpc_code(&self) -> tonic::Code {
        match self {
            ServiceError::Invalid(_)
            | ServiceError::UnsupportedMediaType(_)
            | ServiceError::NotAcceptable(_) => tonic::Code::InvalidArgument,
            ServiceError::MethodNotAllowed(_) => tonic::Code::Unimplemented,
            ServiceError::NotFound { .. } => tonic::Code::NotFound,
            ServiceError::Conflict(_) => tonic::Code::FailedPrecondition,
            ServiceError::TooLarge(_)
            | ServiceError::QueueFull { .. }
            | ServiceError::RateLimited { .. } => tonic::Code::ResourceExhausted,
            ServiceError::Unauthenticated(_) => tonic::Code::Unauthenticated,
            ServiceError::Internal(_) => tonic::Code::Internal,
            ServiceError::ShuttingDown | ServiceError::DatabaseUnavailable(_) => {
                tonic::Code::Unavailable
            }
        }
    }

    /// A stable machine-readable name of the error kind.
    pub fn code(&self) -> ErrorCode {
        match self {
            ServiceError::Invalid(_) => ErrorCode::InvalidArgument,
            ServiceError::NotFound { .. } => ErrorCode::NotFound,
            ServiceError::Conflict(_) => ErrorCode::FailedPrecondition,
            ServiceError::TooLarge(_) => ErrorCode::TooLarge,
            ServiceError::UnsupportedMediaType(_) => ErrorCode::UnsupportedMediaType,
            ServiceError::NotAcceptable(_) => ErrorCode::NotAcceptable,
            ServiceError::MethodNotAllowed(_) => ErrorCode::MethodNotAllowed,
            ServiceError::QueueFull { .. } | ServiceError::RateLimited { .. } => {
                ErrorCode::ResourceExhausted
            }
            ServiceError::Unauthenticated(_) => ErrorCode::Unauthenticated,
            ServiceError::Internal(_) => ErrorCode::Internal,
            ServiceError::ShuttingDown | ServiceError::DatabaseUnavailable(_) => {
                ErrorCode::Unavailable
            }
        }
    }

    /// For an error whose detail clients are not given (internal, or the
    /// database unavailable): logs the detail under `request_id`, which the
    /// client is given instead. The front ends call this as the error
    /// leaves, so every such failure is logged once, with the id the client
    /// can quote.
    pub fn log_internal(&self, request_id: &str) {
        match self {
            ServiceError::Internal(detail) => {
                tracing::error!(request_id, detail = %detail, "internal error")
            }
            ServiceError::DatabaseUnavailable(detail) => {
                tracing::warn!(request_id, detail = %detail, "database unavailable")
            }
            _ => {}
        }
    }

    /// Whether the client gets a request id to quote instead of a detail.
    fn has_hidden_detail(&self) -> bool {
        matches!(
            self,
            ServiceError::Internal(_) | ServiceError::DatabaseUnavailable(_)
        )
    }

    /// Seconds a client should wait before retrying, when that is known.
    pub fn retry_after_s(&self) -> Option<u64> {
        match self {
            ServiceError::QueueFull { retry_after_s, .. }
            | ServiceError::RateLimited { retry_after_s, .. } => Some(*retry_after_s),
            ServiceError::ShuttingDown => Some(1),
            ServiceError::DatabaseUnavailable(_) => Some(DATABASE_RETRY_AFTER_S),
            _ => None,
        }
    }
}

impl From<ServiceError> for tonic::Status {
    fn from(e: ServiceError) -> Self {
        if e.has_hidden_detail() {
            let request_id = uuid::Uuid::now_v7().simple().to_string();
            e.log_internal(&request_id);
            tonic::Status::new(e.grpc_code(), format!("{e} (request {request_id})"))
        } else {
            tonic::Status::new(e.grpc_code(), e.to_string())
        }
    }
}
