//! The HTTP front end (axum): JSON and CSV in, JSON and protobuf out.
//!
//! Handlers are grouped by resource ([`actuators`], [`jobs`], [`ops`]) and
//! only translate: every decision is the [`Service`]'s, every error an
//! [`error::ApiError`] built from its one mapping.

pub mod actuators;
pub mod body;
pub mod error;
pub mod jobs;
pub mod ops;

use std::sync::Arc;
use std::time::Instant;

use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::StatusCode;
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use tracing::Instrument;

use crate::service::Service;

/// What every handler gets.
#[derive(Clone)]
pub struct AppState {
    /// The shared service layer.
    pub service: Arc<Service>,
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
    ("/v1/solve", &["post"]),
    ("/healthz", &["get"]),
    ("/readyz", &["get"]),
    ("/metrics", &["get"]),
    ("/openapi.json", &["get"]),
];

/// The router, with a span and a metric per request and the body limit.
pub fn router(service: Arc<Service>, max_body_bytes: usize) -> Router {
    let state = AppState { service };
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
        .route("/v1/solve", post(jobs::solve))
        .route("/healthz", get(ops::healthz))
        .route("/readyz", get(ops::readyz))
        .route("/metrics", get(ops::metrics))
        .route("/openapi.json", get(ops::openapi))
        .fallback(no_route)
        .layer(middleware::from_fn_with_state(state.clone(), observe))
        .layer(DefaultBodyLimit::max(max_body_bytes))
        .with_state(state)
}

async fn no_route(request: Request) -> Response {
    let message = format!(
        "no route {} {}; see /openapi.json",
        request.method(),
        request.uri().path()
    );
    (
        StatusCode::NOT_FOUND,
        Json(serde_json::json!({"error": {"code": "no_route", "message": message}})),
    )
        .into_response()
}

/// A span per request (method, route, a request id), its outcome logged,
/// and counted for `/metrics`.
async fn observe(State(state): State<AppState>, request: Request, next: Next) -> Response {
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map_or("unmatched".to_string(), |m| m.as_str().to_string());
    let method = request.method().clone();
    let span = tracing::info_span!("request", %method, %route, id = %uuid::Uuid::now_v7());
    let started = Instant::now();
    let response = next.run(request).instrument(span.clone()).await;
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
        .request(&route, method.as_str(), status);
    response
}
