//! `/v1/actuators`: registered actuators and their voltage models.

use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::{Path, RawQuery, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use super::body;
use super::error::ApiError;
use super::{AppState, Caller};
use crate::service::spec::{ActuatorSpec, CalibrationSpec};
use crate::service::{Actuator, StoredModel};

/// Paging of actuator listings.
#[derive(Debug, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub struct ListParams {
    /// The cursor: the `next` of the previous page.
    after: Option<String>,
    /// Page size (default 100); a page also stops at 1 MiB.
    #[param(minimum = 1, maximum = 1000)]
    limit: Option<u32>,
}

/// A page of actuators, oldest first.
#[derive(Debug, Serialize, ToSchema)]
pub struct ActuatorPage {
    /// The actuators.
    pub actuators: Vec<Actuator>,
    /// The cursor of the next page (`after=`); null on the last page.
    pub next: Option<String>,
}

fn created(location: String, body: impl serde::Serialize) -> Response {
    let mut response = (StatusCode::CREATED, Json(body)).into_response();
    if let Ok(v) = HeaderValue::from_str(&location) {
        response.headers_mut().insert(header::LOCATION, v);
    }
    response
}

/// `POST /v1/actuators` → 201 with the actuator.
#[utoipa::path(
    post,
    path = "/v1/actuators",
    operation_id = "createActuator",
    summary = "Register an actuator",
    request_body = ActuatorSpec,
    responses(
        (status = 201, description = "the actuator", body = Actuator,
         links(
            ("GetActuator" = (operation_id = "getActuator", parameters(("id" = "$response.body#/id")))),
            ("Calibrate" = (operation_id = "calibrate", parameters(("id" = "$response.body#/id")))),
         )),
    ),
)]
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
#[utoipa::path(
    get,
    path = "/v1/actuators",
    operation_id = "listActuators",
    summary = "List actuators",
    params(ListParams),
    responses((status = 200, description = "a page of actuators", body = ActuatorPage)),
)]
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
    Ok(Json(ActuatorPage {
        actuators: page.items,
        next: page.next,
    })
    .into_response())
}

/// `GET /v1/actuators/{id}`.
#[utoipa::path(
    get,
    path = "/v1/actuators/{id}",
    operation_id = "getActuator",
    summary = "One actuator",
    params(("id" = String, Path, description = "the actuator's id")),
    responses((status = 200, description = "the actuator", body = Actuator)),
)]
pub async fn get(
    State(state): State<AppState>,
    Caller(tenant): Caller,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    Ok(Json(state.service.actuator(&tenant, &id).await?).into_response())
}

/// `POST /v1/actuators/{id}/calibrations` → 201 with the fitted model.
#[utoipa::path(
    post,
    path = "/v1/actuators/{id}/calibrations",
    operation_id = "calibrate",
    summary = "Fit and store the actuator's quintic voltage model (a refit replaces it; history is kept)",
    params(("id" = String, Path, description = "the actuator's id")),
    request_body = CalibrationSpec,
    responses((status = 201, description = "the fitted model", body = StoredModel)),
)]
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
#[utoipa::path(
    get,
    path = "/v1/actuators/{id}/model",
    operation_id = "getModel",
    summary = "The actuator's current voltage model (404 until it is calibrated)",
    params(("id" = String, Path, description = "the actuator's id")),
    responses((status = 200, description = "the model", body = StoredModel)),
)]
pub async fn model(
    State(state): State<AppState>,
    Caller(tenant): Caller,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    Ok(Json(state.service.model(&tenant, &id).await?).into_response())
}

/// `GET /v1/actuators/{id}/plots/model.svg`: the model over its
/// calibration tracks.
#[utoipa::path(
    get,
    path = "/v1/actuators/{id}/plots/model.svg",
    operation_id = "getModelPlot",
    summary = "A picture of the actuator's voltage model: the fitted quintics per voltage over the calibration tracks (404 until it is calibrated)",
    params(("id" = String, Path, description = "the actuator's id")),
    responses((status = 200, description = "the picture", body = String, content_type = "image/svg+xml")),
)]
pub async fn model_plot(
    State(state): State<AppState>,
    Caller(tenant): Caller,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    Ok(body::svg(state.service.model_plot(&tenant, &id).await?))
}
