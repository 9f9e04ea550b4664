//! The HTTP front end (axum): JSON and CSV in, JSON and protobuf out.
//!
//! Handlers are grouped by resource ([`actuators`], [`jobs`], [`ops`], and
//! the browser [`viewer`]) and
//! only translate: every decision is the [`Service`]'s, every error an
//! [`error::ApiError`] built from its one mapping.

pub mod actuators;
pub mod body;
pub mod error;
pub mod jobs;
pub mod openapi;
pub mod ops;
pub mod serve;
pub mod viewer;

use std::sync::Arc;
use std::time::Instant;

use axum::extract::{DefaultBodyLimit, FromRequestParts, MatchedPath, Request, State};
use axum::http::request::Parts;
use axum::http::{header, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use tracing::Instrument;

use crate::service::{Service, ServiceError};
use crate::tenant::Tenant;
use error::ApiError;

/// What every handler gets.
#[derive(Clone)]
pub struct AppState {
    /// The shared service layer.
    pub service: Arc<Service>,
    /// The largest request body taken, bytes (also after decompression).
    pub max_body_bytes: usize,
}

/// Every route and its methods; `openapi.json` documents exactly these
/// (a test holds the two together).
pub const ROUTES: &[(&str, &[&str])] = &[
    ("/v1/actuators", &["get", "post"]),
    ("/v1/actuators/{id}", &["get"]),
    ("/v1/actuators/{id}/calibrations", &["post"]),
    ("/v1/actuators/{id}/model", &["get"]),
    ("/v1/jobs", &["get", "post"]),
    ("/v1/jobs/{id}", &["get", "delete"]),
    ("/v1/jobs/{id}/result", &["get"]),
    ("/v1/jobs/{id}/plots/{file}", &["get"]),
    ("/v1/actuators/{id}/plots/model.svg", &["get"]),
    ("/v1/solve", &["post"]),
    ("/healthz", &["get"]),
    ("/readyz", &["get"]),
    ("/metrics", &["get"]),
    ("/openapi.json", &["get"]),
];

/// The router, with a span and a metric per request and the body limit.
pub fn router(service: Arc<Service>, max_body_bytes: usize) -> Router {
    let state = AppState {
        service,
        max_body_bytes,
    };
    Router::new()
        .route(
            "/v1/actuators",
            get(actuators::list).post(actuators::create),
        )
        .route("/v1/actuators/{id}", get(actuators::get))
        .route(
            "/v1/actuators/{id}/calibrations",
            post(actuators::calibrate),
        )
        .route("/v1/actuators/{id}/model", get(actuators::model))
        .route("/v1/jobs", get(jobs::list).post(jobs::submit))
        .route("/v1/jobs/{id}", get(jobs::get).delete(jobs::cancel))
        .route("/v1/jobs/{id}/result", get(jobs::result))
        .route("/v1/jobs/{id}/plots/{file}", get(jobs::plot))
        .route(
            "/v1/actuators/{id}/plots/model.svg",
            get(actuators::model_plot),
        )
        .route("/v1/solve", post(jobs::solve))
        .route("/healthz", get(ops::healthz))
        .route("/readyz", get(ops::readyz))
        .route("/metrics", get(ops::metrics))
        .route("/openapi.json", get(ops::openapi))
        .route("/", get(viewer::index))
        .route("/jobs/{id}", get(viewer::job))
        .route("/upload", get(viewer::upload))
        .route("/viewer/viewer.js", get(viewer::script))
        .route("/viewer/viewer.css", get(viewer::style))
        .fallback(no_route)
        .layer(middleware::from_fn(negotiate))
        .layer(middleware::from_fn_with_state(state.clone(), observe))
        .layer(DefaultBodyLimit::max(max_body_bytes))
        .with_state(state)
}

/// The tenant a request acts for, from its `Authorization: Bearer KEY`
/// header (see [`Service::authenticate`]): taken by every `/v1` handler,
/// and by none of the operational routes, which stay open.
pub struct Caller(pub Tenant);

impl FromRequestParts<AppState> for Caller {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, ApiError> {
        let value = parts
            .headers
            .get(header::AUTHORIZATION)
            .map(|v| v.as_bytes());
        Ok(Caller(state.service.authenticate_bearer(value).await?))
    }
}

async fn no_route(request: Request) -> Response {
    let message = format!(
        "no route {} {}; see /openapi.json",
        request.method(),
        request.uri().path()
    );
    let body = error::ErrorBody {
        error: error::ErrorDetail {
            code: crate::service::ErrorCode::NoRoute,
            message,
            field: None,
            line: None,
            request_id: request_id(),
        },
    };
    (StatusCode::NOT_FOUND, Json(body)).into_response()
}

/// What a route answers in, best first.
fn produces(route: &str) -> &'static [&'static str] {
    match route {
        "/v1/jobs/{id}/result" => &["application/json", body::NDJSON, body::PROTOBUF],
        "/v1/solve" => &["application/json", body::PROTOBUF],
        "/metrics" => &["text/plain"],
        "/" | "/jobs/{id}" | "/upload" => &["text/html"],
        "/viewer/viewer.js" => &["text/javascript"],
        "/viewer/viewer.css" => &["text/css"],
        "/v1/jobs/{id}/plots/{file}" | "/v1/actuators/{id}/plots/model.svg" => &[body::SVG],
        _ => &["application/json"],
    }
}

/// Content negotiation and axum's own bodiless answers: an `Accept` that
/// excludes every format the route produces gets 406, and a 405 gets the
/// API's JSON error body (its `Allow` header kept).
async fn negotiate(request: Request, next: Next) -> Response {
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map(|m| m.as_str().to_string());
    let method = request.method().clone();
    let path = request.uri().path().to_string();
    if let (Some(route), Some(accept)) = (&route, request.headers().get(header::ACCEPT)) {
        let offered = produces(route);
        if !body::accepts_any(accept.to_str().unwrap_or("*/*"), offered) {
            return ApiError(ServiceError::NotAcceptable(format!(
                "{path} answers in {}; the Accept header allows none of them",
                offered.join(" or ")
            )))
            .into_response();
        }
    }
    let response = next.run(request).await;
    if response.status() == StatusCode::METHOD_NOT_ALLOWED
        && !response.headers().contains_key(header::CONTENT_TYPE)
    {
        let allow = response.headers().get(header::ALLOW).cloned();
        let allowed = allow
            .as_ref()
            .and_then(|a| a.to_str().ok())
            .unwrap_or("")
            .to_string();
        let mut answer = ApiError(ServiceError::MethodNotAllowed(format!(
            "{path} does not take {method}; it takes {allowed}"
        )))
        .into_response();
        if let Some(allow) = allow {
            answer.headers_mut().insert(header::ALLOW, allow);
        }
        return answer;
    }
    response
}

// The id of the request being handled (its span's `id`).
tokio::task_local! {
    static REQUEST_ID: String;
}

/// The id of the request this task is handling, if any.
fn request_id() -> Option<String> {
    REQUEST_ID.try_with(Clone::clone).ok()
}

/// The method as a metric label: the standard ones by name, anything else
/// as `other`, so made-up methods cannot add series without bound.
fn method_label(method: &axum::http::Method) -> &str {
    use axum::http::Method;
    match *method {
        Method::GET
        | Method::POST
        | Method::PUT
        | Method::DELETE
        | Method::PATCH
        | Method::HEAD
        | Method::OPTIONS => method.as_str(),
        _ => "other",
    }
}

/// A span per request (method, route, a request id, also sent back as
/// `x-request-id`), its outcome logged, and counted for `/metrics`.
async fn observe(State(state): State<AppState>, request: Request, next: Next) -> Response {
    // A matched route is one of ROUTES; anything else is one label.
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map_or("unmatched".to_string(), |m| m.as_str().to_string());
    let method = request.method().clone();
    let id = uuid::Uuid::now_v7().simple().to_string();
    let span = tracing::info_span!("request", %method, %route, %id);
    let started = Instant::now();
    let mut response = REQUEST_ID
        .scope(id.clone(), next.run(request).instrument(span.clone()))
        .await;
    if let Ok(value) = header::HeaderValue::from_str(&id) {
        response.headers_mut().insert("x-request-id", value);
    }
    let status = response.status().as_u16();
    span.in_scope(|| {
        tracing::info!(
            status,
            ms = started.elapsed().as_secs_f64() * 1e3,
            "handled"
        );
    });
    state
        .service
        .telemetry()
        .request(&route, method_label(&method), status);
    response
}
