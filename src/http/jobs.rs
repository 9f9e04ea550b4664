//! `/v1/jobs` and `/v1/solve`: tip tracks and voltage steps in, shapes out.

use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::{Path, Query, RawQuery, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Deserialize;

use super::body;
use super::error::ApiError;
use super::AppState;
use crate::error::InputError;

/// Paging and filtering of job listings.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ListParams {
    status: Option<String>,
    after: Option<String>,
    limit: Option<u32>,
}

/// `POST /v1/jobs`: stores the job, then answers 202 with its id.
pub async fn submit(
    State(state): State<AppState>,
    headers: HeaderMap,
    RawQuery(query): RawQuery,
    raw: Result<Bytes, BytesRejection>,
) -> Result<Response, ApiError> {
    let bytes = body::bytes(raw)?;
    let spec = body::job_spec(&headers, query.as_deref(), &bytes)?;
    let key = match headers.get("idempotency-key") {
        Some(v) => Some(
            v.to_str()
                .map_err(|_| {
                    ApiError(InputError::invalid("Idempotency-Key", "must be visible ASCII").into())
                })?
                .to_string(),
        ),
        None => None,
    };
    let job = state.service.submit(spec, key).await?;
    let location = format!("/v1/jobs/{}", job.id);
    let mut response = (
        StatusCode::ACCEPTED,
        Json(serde_json::json!({"id": job.id, "status": job.status})),
    )
        .into_response();
    if let Ok(v) = HeaderValue::from_str(&location) {
        response.headers_mut().insert(header::LOCATION, v);
    }
    Ok(response)
}

/// `GET /v1/jobs`.
pub async fn list(
    State(state): State<AppState>,
    params: Result<Query<ListParams>, axum::extract::rejection::QueryRejection>,
) -> Result<Response, ApiError> {
    let Query(p) =
        params.map_err(|e| ApiError(InputError::invalid("query", e.body_text()).into()))?;
    let page = state
        .service
        .jobs(p.status.as_deref(), p.after.as_deref(), p.limit)
        .await?;
    Ok(Json(serde_json::json!({"jobs": page.items, "next": page.next})).into_response())
}

/// `GET /v1/jobs/{id}`.
pub async fn get(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    Ok(Json(state.service.job(&id).await?).into_response())
}

/// `DELETE /v1/jobs/{id}`: cancels; a running solve stops between frames.
pub async fn cancel(
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    Ok(Json(state.service.cancel(&id).await?).into_response())
}

/// `GET /v1/jobs/{id}/result`: the report, JSON or protobuf by `Accept`.
pub async fn result(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    let report = state.service.result(&id).await?;
    body::report(&headers, report).await
}

/// `POST /v1/solve`: solves a short track and answers with the report.
pub async fn solve(
    State(state): State<AppState>,
    headers: HeaderMap,
    RawQuery(query): RawQuery,
    raw: Result<Bytes, BytesRejection>,
) -> Result<Response, ApiError> {
    let bytes = body::bytes(raw)?;
    let spec = body::job_spec(&headers, query.as_deref(), &bytes)?;
    let format = body::ReportFormat::of(&headers);
    let encoded = state
        .service
        .solve(spec, move |report| format.encode(&report))
        .await?;
    Ok(encoded.into_response())
}
