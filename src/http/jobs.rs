//! `/v1/jobs` and `/v1/solve`: tip tracks and voltage steps in, shapes out.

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
use crate::error::InputError;
use crate::service::{FrameRange, ServiceError};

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
    Caller(tenant): Caller,
    headers: HeaderMap,
    RawQuery(query): RawQuery,
    raw: Result<Bytes, BytesRejection>,
) -> Result<Response, ApiError> {
    let bytes = body::bytes(&headers, raw, state.max_body_bytes)?;
    let (spec, columns) = body::job_spec(&headers, query.as_deref(), &bytes)?;
    let key = headers
        .get("idempotency-key")
        .map(|v| idempotency_key(v.as_bytes()))
        .transpose()?;
    let job = state.service.submit(&tenant, spec, key).await?;
    let location = format!("/v1/jobs/{}", job.id);
    let mut answer = serde_json::json!({"id": job.id, "status": job.status});
    if let Some(columns) = &columns {
        answer["track_columns"] = serde_json::json!(columns);
    }
    let mut response = (StatusCode::ACCEPTED, Json(answer)).into_response();
    if let Ok(v) = HeaderValue::from_str(&location) {
        response.headers_mut().insert(header::LOCATION, v);
    }
    body::tell_columns(&mut response, columns.as_ref());
    Ok(response)
}

/// Longest `Idempotency-Key`, characters.
pub const MAX_IDEMPOTENCY_KEY: usize = 200;

/// An `Idempotency-Key`: printable ASCII, at most [`MAX_IDEMPOTENCY_KEY`].
fn idempotency_key(bytes: &[u8]) -> Result<String, ApiError> {
    let printable = bytes.iter().all(|b| (0x20..=0x7e).contains(b));
    if !printable || bytes.len() > MAX_IDEMPOTENCY_KEY {
        return Err(ApiError(
            InputError::invalid(
                "Idempotency-Key",
                format!("must be printable ASCII of at most {MAX_IDEMPOTENCY_KEY} characters"),
            )
            .into(),
        ));
    }
    Ok(String::from_utf8_lossy(bytes).into_owned())
}

/// `GET /v1/jobs`.
pub async fn list(
    State(state): State<AppState>,
    Caller(tenant): Caller,
    RawQuery(query): RawQuery,
) -> Result<Response, ApiError> {
    let p: ListParams = body::query(query.as_deref())?;
    let page = state
        .service
        .jobs(&tenant, p.status.as_deref(), p.after.as_deref(), p.limit)
        .await?;
    Ok(Json(serde_json::json!({"jobs": page.items, "next": page.next})).into_response())
}

/// `GET /v1/jobs/{id}`.
pub async fn get(
    State(state): State<AppState>,
    Caller(tenant): Caller,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    Ok(Json(state.service.job(&tenant, &id).await?).into_response())
}

/// `DELETE /v1/jobs/{id}`: cancels; a running solve stops between frames.
pub async fn cancel(
    State(state): State<AppState>,
    Caller(tenant): Caller,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    Ok(Json(state.service.cancel(&tenant, &id).await?).into_response())
}

/// `?from=&to=` of a result: frames `from` up to but not including `to`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RangeParams {
    from: Option<u64>,
    to: Option<u64>,
}

/// `GET /v1/jobs/{id}/result[?from=&to=]`: the report, or a range of its
/// frames; JSON (streamed), NDJSON (streamed) or protobuf (built whole, so
/// at most [`crate::service::MAX_WHOLE_FRAMES`] frames) by `Accept`.
pub async fn result(
    State(state): State<AppState>,
    Caller(tenant): Caller,
    headers: HeaderMap,
    Path(id): Path<String>,
    RawQuery(query): RawQuery,
) -> Result<Response, ApiError> {
    let p: RangeParams = body::query(query.as_deref())?;
    let range = FrameRange::new(p.from, p.to, ["from", "to"]).map_err(ServiceError::from)?;
    Ok(match body::ResultFormat::of(&headers) {
        body::ResultFormat::Protobuf => {
            body::protobuf_range(state.service.open_result(&tenant, &id, range).await?).await?
        }
        body::ResultFormat::Json => {
            body::streamed_json(state.service.open_result(&tenant, &id, range).await?)
        }
        body::ResultFormat::Ndjson => {
            body::streamed_ndjson(state.service.open_result(&tenant, &id, range).await?)
        }
    })
}

/// `POST /v1/solve`: solves a short track and answers with the report.
pub async fn solve(
    State(state): State<AppState>,
    Caller(tenant): Caller,
    headers: HeaderMap,
    RawQuery(query): RawQuery,
    raw: Result<Bytes, BytesRejection>,
) -> Result<Response, ApiError> {
    let bytes = body::bytes(&headers, raw, state.max_body_bytes)?;
    let (spec, columns) = body::job_spec(&headers, query.as_deref(), &bytes)?;
    let format = body::ReportFormat::of(&headers);
    let encoded = state
        .service
        .solve(&tenant, spec, move |report| format.encode(&report))
        .await?;
    let mut response = encoded.into_response();
    body::tell_columns(&mut response, columns.as_ref());
    Ok(response)
}
