//! `/v1/jobs` and `/v1/solve`: tip tracks and voltage steps in, shapes out.

use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::{Path, RawQuery, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use super::body::{self, JobParams};
use super::error::{ApiError, ErrorBody};
use super::{AppState, Caller};
use crate::error::InputError;
use crate::job::JobStatus;
use crate::plot::PlotKind;
use crate::report::ShapeReport;
use crate::service::spec::JobSpec;
use crate::service::{FrameRange, JobInfo, ServiceError};
use crate::track::CsvColumns;

/// Paging and filtering of job listings.
#[derive(Debug, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub struct ListParams {
    /// Only jobs of this status.
    #[param(value_type = Option<JobStatus>)]
    status: Option<String>,
    /// The cursor: the `next` of the previous page.
    after: Option<String>,
    /// Page size (default 100); a page also stops at 1 MiB.
    #[param(minimum = 1, maximum = 1000)]
    limit: Option<u32>,
}

/// A page of jobs, newest first.
#[derive(Debug, Serialize, ToSchema)]
pub struct JobPage {
    /// The jobs.
    pub jobs: Vec<JobInfo>,
    /// The cursor of the next page (`after=`); null on the last page.
    pub next: Option<String>,
}

/// The answer to a submitted job.
#[derive(Debug, Serialize, ToSchema)]
pub struct JobAccepted {
    /// The job's id.
    pub id: String,
    /// `queued` (or, for a retried idempotent request, where the job is
    /// now).
    pub status: JobStatus,
    /// For a CSV body: the columns read.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub track_columns: Option<CsvColumns>,
}

/// A CSV job body that works, for the document (JSON's example is on
/// [`JobSpec`]).
fn csv_example() -> &'static str {
    "t,x,y\n0,0,20\n0.5,0.4,19.99\n1,0.8,19.96\n"
}

/// A job body: a JSON job spec, or a CSV tip track.
const JOB_BODY: &str = "a JobSpec as JSON, or a tip track as CSV: a header naming the \
    columns t, x, y (any order and case, quoted or not, other columns ignored), then one \
    frame per line; either may be sent gzip-compressed with Content-Encoding: gzip";

/// `POST /v1/jobs`: stores the job, then answers 202 with its id.
#[utoipa::path(
    post,
    path = "/v1/jobs",
    operation_id = "submitJob",
    summary = "Submit a job: stored before the answer, then solved by the worker pool",
    params(JobParams, IdempotencyKey),
    request_body(description = JOB_BODY, content(
        (JobSpec = "application/json"),
        (String = "text/csv", example = csv_example),
    )),
    responses(
        (status = 202, description = "stored and queued", body = JobAccepted,
         headers(
            ("Location" = String, description = "the job"),
            ("Track-Columns" = String, description = "for a CSV body: the columns read, as CsvColumns JSON"),
         ),
         links(
            ("GetJob" = (operation_id = "getJob", parameters(("id" = "$response.body#/id")))),
            ("CancelJob" = (operation_id = "cancelJob", parameters(("id" = "$response.body#/id")))),
            ("GetResult" = (operation_id = "getResult", parameters(("id" = "$response.body#/id")))),
         )),
        (status = 404, description = "the actuator_id names no actuator", body = ErrorBody),
        (status = 409, description = "a schedule for an actuator with no model, or an idempotency key reused with another body", body = ErrorBody),
    ),
)]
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
    let answer = JobAccepted {
        id: job.id,
        status: job.status,
        track_columns: columns.clone(),
    };
    let mut response = (StatusCode::ACCEPTED, Json(answer)).into_response();
    if let Ok(v) = HeaderValue::from_str(&location) {
        response.headers_mut().insert(header::LOCATION, v);
    }
    body::tell_columns(&mut response, columns.as_ref());
    Ok(response)
}

/// The `Idempotency-Key` header, for the document (the handler reads it
/// with [`idempotency_key`]).
#[derive(IntoParams)]
#[into_params(parameter_in = Header)]
#[allow(dead_code)]
struct IdempotencyKey {
    /// A retried request with the same key and body returns the same job.
    #[param(
        rename = "Idempotency-Key",
        max_length = 200,
        pattern = r"^[\x20-\x7e]*$",
        required = false
    )]
    key: String,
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
#[utoipa::path(
    get,
    path = "/v1/jobs",
    operation_id = "listJobs",
    summary = "List jobs, newest first",
    params(ListParams),
    responses((status = 200, description = "a page of jobs", body = JobPage)),
)]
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
    Ok(Json(JobPage {
        jobs: page.items,
        next: page.next,
    })
    .into_response())
}

/// `GET /v1/jobs/{id}`.
#[utoipa::path(
    get,
    path = "/v1/jobs/{id}",
    operation_id = "getJob",
    summary = "A job's status and progress",
    params(("id" = String, Path, description = "the job's id")),
    responses((status = 200, description = "the job", body = JobInfo)),
)]
pub async fn get(
    State(state): State<AppState>,
    Caller(tenant): Caller,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    Ok(Json(state.service.job(&tenant, &id).await?).into_response())
}

/// `DELETE /v1/jobs/{id}`: cancels; a running solve stops between frames.
#[utoipa::path(
    delete,
    path = "/v1/jobs/{id}",
    operation_id = "cancelJob",
    summary = "Cancel a queued or running job (a running solve stops between frames); the job stays readable",
    params(("id" = String, Path, description = "the job's id")),
    responses(
        (status = 200, description = "the job after the cancel", body = JobInfo),
        (status = 409, description = "the job has already ended", body = ErrorBody),
    ),
)]
pub async fn cancel(
    State(state): State<AppState>,
    Caller(tenant): Caller,
    Path(id): Path<String>,
) -> Result<Response, ApiError> {
    Ok(Json(state.service.cancel(&tenant, &id).await?).into_response())
}

/// `?from=&to=` of a result: frames `from` up to but not including `to`.
#[derive(Debug, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub struct RangeParams {
    /// First frame (default 0); past the last frame, the answer has no
    /// frames.
    #[param(maximum = 9007199254740991_u64)]
    from: Option<u64>,
    /// One past the last frame (default: every frame; larger is cut to the
    /// frame count); at or below `from`, the answer has no frames.
    #[param(maximum = 9007199254740991_u64)]
    to: Option<u64>,
}

/// `GET /v1/jobs/{id}/result[?from=&to=]`: the report, or a range of its
/// frames; JSON (streamed), NDJSON (streamed) or protobuf (built whole, so
/// at most [`crate::service::MAX_WHOLE_FRAMES`] frames) by `Accept`.
#[utoipa::path(
    get,
    path = "/v1/jobs/{id}/result",
    operation_id = "getResult",
    summary = "The shapes of a succeeded job, or a range of its frames (409 while not finished)",
    description = "JSON and NDJSON answers are streamed as they are produced, so a result of \
        any length is read with bounded memory on both sides; protobuf answers are built whole \
        and carry at most 20000 frames (413 beyond: ask for a range). A range's frames keep \
        their rates and indices in the whole track, and its summary fields (rms, status_counts, \
        track_fit) are the whole track's. NDJSON: a first line with the report's fields but \
        frames, plus frames_total, from and to; then one Frame per line with its index.",
    params(("id" = String, Path, description = "the job's id"), RangeParams),
    responses(
        (status = 200, description = "the shape report: JSON (streamed), NDJSON (streamed) or protobuf (eapshape.v1.ShapeReport, proto/), by Accept",
         content(
            (ShapeReport = "application/json"),
            (String = "application/x-ndjson"),
            (body::ProtobufReport = "application/x-protobuf"),
         )),
        (status = 409, description = "the job has not succeeded (yet)", body = ErrorBody),
        (status = 413, description = "a protobuf answer of more than 20000 frames: ask for a range, or take JSON or NDJSON", body = ErrorBody),
    ),
)]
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

/// The pictures of a job, as the document names them (the handler reads
/// the name with [`PlotKind`]'s parser).
#[derive(ToSchema)]
#[allow(dead_code)]
pub enum JobPlotFile {
    /// `shapes.svg`.
    #[schema(rename = "shapes.svg")]
    Shapes,
    /// `tip.svg`.
    #[schema(rename = "tip.svg")]
    Tip,
    /// `angles.svg`.
    #[schema(rename = "angles.svg")]
    Angles,
    /// `rates.svg`.
    #[schema(rename = "rates.svg")]
    Rates,
}

/// `GET /v1/jobs/{id}/plots/{kind}.svg`: a picture of the result.
#[utoipa::path(
    get,
    path = "/v1/jobs/{id}/plots/{file}",
    operation_id = "getJobPlot",
    summary = "A picture of a succeeded job's result (409 while not finished)",
    description = "shapes.svg: the chain at every k-th frame coloured by time, the final shape \
        with its ±2σ joint band (track method), measured and model tip paths, flagged frames \
        marked, one scale on both axes. tip.svg: measured and model x(t), y(t) with the RMS. \
        angles.svg: the joint angles per link. rates.svg: angular velocity and acceleration \
        per link, finite differences against the Jacobian method. A long result is drawn from \
        a sample of its frames (at most 25 shapes and 1500 points per series; the caption \
        says how many).",
    params(
        ("id" = String, Path, description = "the job's id"),
        ("file" = JobPlotFile, Path, description = "the picture"),
    ),
    responses(
        (status = 200, description = "the picture", body = String, content_type = "image/svg+xml"),
        (status = 409, description = "the job has not succeeded (yet)", body = ErrorBody),
    ),
)]
pub async fn plot(
    State(state): State<AppState>,
    Caller(tenant): Caller,
    Path((id, file)): Path<(String, String)>,
) -> Result<Response, ApiError> {
    let kind = file
        .strip_suffix(".svg")
        .and_then(|k| k.parse::<PlotKind>().ok())
        .filter(|k| PlotKind::OF_JOBS.contains(k))
        .ok_or_else(|| ServiceError::NotFound {
            what: "plot",
            id: format!(
                "{file} (a job's plots are {})",
                PlotKind::OF_JOBS
                    .map(|k| format!("{}.svg", k.name()))
                    .join(", ")
            ),
        })?;
    let svg = state.service.job_plot(&tenant, &id, kind).await?;
    Ok(body::svg(svg))
}

/// `POST /v1/solve`: solves a short track and answers with the report.
#[utoipa::path(
    post,
    path = "/v1/solve",
    operation_id = "solve",
    summary = "Solve a short track directly (more frames or computing time than the server's limits: 413, submit a job)",
    params(JobParams),
    request_body(description = JOB_BODY, content(
        (JobSpec = "application/json"),
        (String = "text/csv", example = csv_example),
    )),
    responses(
        (status = 200, description = "the shape report, JSON or protobuf (eapshape.v1.ShapeReport, proto/) by Accept",
         content(
            (ShapeReport = "application/json"),
            (body::ProtobufReport = "application/x-protobuf"),
         ),
         headers(("Track-Columns" = String, description = "for a CSV body: the columns read, as CsvColumns JSON"))),
        (status = 404, description = "the actuator_id names no actuator", body = ErrorBody),
        (status = 409, description = "a schedule for an actuator with no model", body = ErrorBody),
    ),
)]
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
