//! Request bodies and response formats: JSON or CSV in, JSON or protobuf
//! out, with the body's own errors (too large, not UTF-8, malformed JSON)
//! turned into the API's error responses.

use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use prost::Message;
use serde::de::DeserializeOwned;
use serde::Deserialize;

use super::error::ApiError;
use crate::error::InputError;
use crate::proto;
use crate::report::ShapeReport;
use crate::service::spec::JobSpec;
use crate::service::ServiceError;
use crate::solver::{AngleOptOptions, TrackOptions};
use crate::track::{TipTrack, TipTrackJson};

/// The media type of protobuf bodies.
pub const PROTOBUF: &str = "application/x-protobuf";

/// The bytes of a body, or the error the API answers for them.
pub fn bytes(body: Result<Bytes, BytesRejection>) -> Result<Bytes, ApiError> {
    body.map_err(|rejection| {
        if rejection.status() == StatusCode::PAYLOAD_TOO_LARGE {
            ServiceError::TooLarge(format!(
                "the request body is larger than this server accepts: {rejection}"
            ))
            .into()
        } else {
            ApiError(InputError::invalid("body", rejection.body_text()).into())
        }
    })
}

fn content_type(headers: &HeaderMap) -> String {
    headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .map(|v| {
            v.split(';')
                .next()
                .unwrap_or("")
                .trim()
                .to_ascii_lowercase()
        })
        .unwrap_or_default()
}

/// A JSON body, or a 415 for another content type.
pub fn json<T: DeserializeOwned>(headers: &HeaderMap, body: &[u8]) -> Result<T, ApiError> {
    let ct = content_type(headers);
    if ct != "application/json" {
        return Err(ServiceError::UnsupportedMediaType(format!(
            "expected Content-Type: application/json, got {}",
            if ct.is_empty() {
                "none".to_string()
            } else {
                ct
            }
        ))
        .into());
    }
    parse_json(body)
}

fn parse_json<T: DeserializeOwned>(body: &[u8]) -> Result<T, ApiError> {
    serde_json::from_slice(body).map_err(|e| {
        ApiError(InputError::line(e.line().max(1), format!("invalid JSON body: {e}")).into())
    })
}

/// Parameters of a CSV job, given as query parameters.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CsvParams {
    actuator_id: Option<String>,
    links: Option<usize>,
    length_mm: Option<f64>,
    method: Option<String>,
    tip_tolerance_mm: Option<f64>,
    temporal_weight: Option<f64>,
    noise_mm: Option<f64>,
}

/// A job spec from a JSON body, or from a CSV track (`Content-Type:
/// text/csv`) with its parameters in the query string.
pub fn job_spec(
    headers: &HeaderMap,
    query: Option<&str>,
    body: &[u8],
) -> Result<JobSpec, ApiError> {
    let query = query.filter(|q| !q.is_empty());
    match content_type(headers).as_str() {
        "application/json" => {
            if query.is_some() {
                return Err(ApiError(
                    InputError::invalid(
                        "query",
                        "query parameters apply to text/csv bodies; put them in the JSON body",
                    )
                    .into(),
                ));
            }
            parse_json(body)
        }
        "text/csv" => {
            let params: CsvParams = serde_urlencoded(query.unwrap_or(""))?;
            let text = std::str::from_utf8(body).map_err(|e| {
                ApiError(
                    InputError::invalid("body", format!("the CSV body is not UTF-8: {e}")).into(),
                )
            })?;
            let track = TipTrack::parse_csv(text)?;
            let angleopt = (params.tip_tolerance_mm.is_some() || params.temporal_weight.is_some())
                .then(|| AngleOptOptions {
                    tip_tolerance_mm: params.tip_tolerance_mm.unwrap_or(0.0),
                    temporal_weight: params.temporal_weight,
                    ..AngleOptOptions::default()
                });
            Ok(JobSpec {
                track: Some(TipTrackJson {
                    t: track.times().to_vec(),
                    x: track.xs().to_vec(),
                    y: track.ys().to_vec(),
                }),
                actuator_id: params.actuator_id,
                links: params.links,
                length_mm: params.length_mm,
                method: params.method,
                angleopt,
                track_options: params.noise_mm.map(|n| TrackOptions {
                    noise_mm: Some(n),
                    ..TrackOptions::default()
                }),
                ..JobSpec::default()
            })
        }
        other => Err(ServiceError::UnsupportedMediaType(format!(
            "expected Content-Type: application/json or text/csv, got {}",
            if other.is_empty() { "none" } else { other }
        ))
        .into()),
    }
}

fn serde_urlencoded<T: DeserializeOwned>(query: &str) -> Result<T, ApiError> {
    axum::extract::Query::<T>::try_from_uri(
        &format!("/?{query}")
            .parse()
            .map_err(|_| ApiError(InputError::invalid("query", "malformed query string").into()))?,
    )
    .map(|q| q.0)
    .map_err(|e| ApiError(InputError::invalid("query", e.body_text()).into()))
}

/// True when the client asks for protobuf.
pub fn wants_protobuf(headers: &HeaderMap) -> bool {
    headers
        .get(header::ACCEPT)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.split(',').any(|t| t.trim().starts_with(PROTOBUF)))
}

/// The encoding of a report the client asked for (by `Accept`).
#[derive(Debug, Clone, Copy)]
pub struct ReportFormat {
    protobuf: bool,
}

impl ReportFormat {
    /// JSON, or protobuf when the client accepts it.
    pub fn of(headers: &HeaderMap) -> Self {
        Self {
            protobuf: wants_protobuf(headers),
        }
    }

    /// The encoded report: CPU work for a blocking thread on long reports.
    pub fn encode(self, report: &ShapeReport) -> EncodedReport {
        EncodedReport {
            protobuf: self.protobuf,
            bytes: if self.protobuf {
                proto::ShapeReport::from(report).encode_to_vec()
            } else {
                serde_json::to_vec(report).expect("reports serialise")
            },
        }
    }
}

/// An encoded report, ready to send.
#[derive(Debug)]
pub struct EncodedReport {
    protobuf: bool,
    bytes: Vec<u8>,
}

impl IntoResponse for EncodedReport {
    fn into_response(self) -> Response {
        let media = if self.protobuf {
            PROTOBUF
        } else {
            "application/json"
        };
        ([(header::CONTENT_TYPE, media)], self.bytes).into_response()
    }
}

/// A stored report, encoded on a blocking thread (not on the runtime's).
pub async fn report(headers: &HeaderMap, report: ShapeReport) -> Result<Response, ApiError> {
    let format = ReportFormat::of(headers);
    let encoded = tokio::task::spawn_blocking(move || format.encode(&report))
        .await
        .map_err(|e| ServiceError::Internal(e.to_string()))?;
    Ok(encoded.into_response())
}
