//! `/v1/actuators`: registered actuators and their voltage models.

use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::{Path, RawQuery, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Deserialize;

use super::body;
use super::error::ApiError;
use super::{AppState, Caller};
use crate::service::spec::{ActuatorSpec, CalibrationSpec};

/// Paging of actuator listings.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ListParams {
    after: Option<String>,
    limit: Option<u32>,
}

fn created(location: String, body: impl serde::Serialize) -> Response {
    let mut response = (StatusCode::CREATED, Json(body)).into_response();
    if let Ok(v) = HeaderValue::from_str(&location) {
        response.headers_mut().insert(header::LOCATION, v);
    }
    response
}

/// `POST /v1/actuators` → 201 with the actuator.
pub async fn create(
    State(state): State<AppState>,
    Caller(tenant): Caller,
    headers: HeaderMap,
    raw: Result<Bytes, BytesRejection>,
) -> Result<Response, ApiError> {
    let spec: ActuatorSpec =
        body::json(&headers, &body::bytes(&headers, raw, state.max_body_bytes)?)?;
    let actuator = state.service.create_actuator(&tenant, spec).await?;
    Ok(created(format!("/v1/actuators/{}", actuator.id), actuator))
}

/// `GET /v1/actuators`.
pub async fn list(
    State(state): State<AppState>,
    Caller(tenant): Caller,
    RawQuery(query): RawQuery,
) -> Result<Response, ApiError> {
    let p: ListParams = body::query(query.as_deref())?;
    let page = state
        .service
        .actuators(&tenant, p.after.as_deref(), p.limit)
        .await?;
    Ok(Json(serde_json::json!({"actuators": page.items, "next": page.next})).into_response())
}

/// `GET /v1/actuators/{id}`.
pub async fn get(
    State(state): State<AppState>,
    Caller(tenant): Caller,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    Ok(Json(state.service.actuator(&tenant, &id).await?).into_response())
}

/// `POST /v1/actuators/{id}/calibrations` → 201 with the fitted model.
pub async fn calibrate(
    State(state): State<AppState>,
    Caller(tenant): Caller,
    headers: HeaderMap,
    Path(id): Path<String>,
    raw: Result<Bytes, BytesRejection>,
) -> Result<Response, ApiError> {
    let spec: CalibrationSpec =
        body::json(&headers, &body::bytes(&headers, raw, state.max_body_bytes)?)?;
    let model = state.service.calibrate(&tenant, &id, spec).await?;
    Ok(created(format!("/v1/actuators/{id}/model"), model))
}

/// `GET /v1/actuators/{id}/model`: the current model (404 if none).
pub async fn model(
    State(state): State<AppState>,
    Caller(tenant): Caller,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    Ok(Json(state.service.model(&tenant, &id).await?).into_response())
}
