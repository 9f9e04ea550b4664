//! Request bodies and response formats: JSON or CSV in, JSON, NDJSON or
//! protobuf out (results streamed), with the body's own errors (too large,
//! not UTF-8, malformed JSON) turned into the API's error responses.

use axum::body::{Body, Bytes};
use axum::extract::rejection::BytesRejection;
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use prost::Message;
use serde::de::DeserializeOwned;
use serde::Deserialize;
use tokio_stream::wrappers::ReceiverStream;
use tokio_stream::StreamExt;
use utoipa::IntoParams;

use super::error::ApiError;
use crate::error::InputError;
use crate::proto;
use crate::report::ShapeReport;
use crate::service::spec::JobSpec;
use crate::service::{OpenResult, ServiceError};
use crate::solver::{AngleOptOptions, Method, TrackOptions};
use crate::track::{CsvColumns, TipTrack, TipTrackJson};

/// The media type of protobuf bodies.
pub const PROTOBUF: &str = "application/x-protobuf";

/// The bytes of a body, decoded from its `Content-Encoding`, or the error
/// the API answers for them. `limit` (bytes) bounds the body as sent and,
/// for a gzip body, as decompressed, so a small bomb cannot fill memory.
pub fn bytes(
    headers: &HeaderMap,
    body: Result<Bytes, BytesRejection>,
    limit: usize,
) -> Result<Bytes, ApiError> {
    let body = body.map_err(|rejection| -> ApiError {
        if rejection.status() == StatusCode::PAYLOAD_TOO_LARGE {
            too_large(limit, "").into()
        } else {
            ApiError(InputError::invalid("body", rejection.body_text()).into())
        }
    })?;
    let encoding = headers
        .get(header::CONTENT_ENCODING)
        .map(|v| v.to_str().unwrap_or("?").trim().to_ascii_lowercase())
        .unwrap_or_default();
    match encoding.as_str() {
        "" | "identity" => Ok(body),
        "gzip" | "x-gzip" => gunzip(&body, limit),
        other => Err(ServiceError::UnsupportedMediaType(format!(
            "Content-Encoding \"{other}\" is not supported; send the body as is or gzip-compressed"
        ))
        .into()),
    }
}

fn too_large(limit: usize, what: &str) -> ServiceError {
    ServiceError::TooLarge(format!(
        "the request body{what} is larger than this server accepts ({limit} bytes; the \
         server's --max-body-bytes); send a long track as several jobs"
    ))
}

fn gunzip(body: &[u8], limit: usize) -> Result<Bytes, ApiError> {
    use std::io::Read;
    if !body.starts_with(&[0x1f, 0x8b]) {
        return Err(ApiError(
            InputError::invalid(
                "Content-Encoding",
                "the body is labelled gzip but is not gzip data (no gzip header); send it \
                 compressed or drop the Content-Encoding header",
            )
            .into(),
        ));
    }
    let mut out = Vec::new();
    flate2::read::MultiGzDecoder::new(body)
        .take(limit as u64 + 1)
        .read_to_end(&mut out)
        .map_err(|e| {
            ApiError(
                InputError::invalid("body", format!("the gzip body cannot be decompressed: {e}"))
                    .into(),
            )
        })?;
    if out.len() > limit {
        return Err(too_large(limit, " (decompressed)").into());
    }
    Ok(out.into())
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

/// A JSON body, its errors naming the path (`track.x[1]`) as well as the
/// line and column.
pub fn parse_json<T: DeserializeOwned>(body: &[u8]) -> Result<T, ApiError> {
    Ok(crate::service::spec::parse_json(body, None)?)
}

/// Query parameters, their errors naming the parameter (`links`).
pub fn query<T: DeserializeOwned>(query: Option<&str>) -> Result<T, ApiError> {
    let pairs =
        serde_urlencoded::Deserializer::new(form_urlencoded::parse(query.unwrap_or("").as_bytes()));
    serde_path_to_error::deserialize(pairs).map_err(|e| {
        let path = e.path().to_string();
        let message = e.inner().to_string();
        // An unknown parameter has no path; its name is in the message.
        let field = if path == "." || path.is_empty() {
            message
                .split('`')
                .nth(1)
                .map_or("query".to_string(), str::to_string)
        } else {
            path
        };
        ApiError(InputError::invalid(field, format!("query parameter: {message}")).into())
    })
}

/// The content type of pictures.
pub const SVG: &str = "image/svg+xml";

/// An SVG picture as the answer.
pub fn svg(picture: String) -> Response {
    ([(header::CONTENT_TYPE, SVG)], picture).into_response()
}

/// A protobuf `eapshape.v1.ShapeReport` answer, for the document: bytes.
pub struct ProtobufReport;

impl utoipa::PartialSchema for ProtobufReport {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        use utoipa::openapi::schema::{ObjectBuilder, SchemaFormat, Type};
        ObjectBuilder::new()
            .schema_type(Type::String)
            .format(Some(SchemaFormat::Custom("binary".into())))
            .description(Some("eapshape.v1.ShapeReport (proto/)"))
            .into()
    }
}

impl utoipa::ToSchema for ProtobufReport {}

/// Parameters of a job given in the query string: the way to set them for
/// a CSV body, and accepted beside a JSON body too.
#[derive(Debug, Default, Deserialize, IntoParams)]
#[serde(deny_unknown_fields)]
#[into_params(parameter_in = Query)]
pub struct JobParams {
    /// An actuator whose geometry and defaults apply.
    #[param(max_length = 64)]
    actuator_id: Option<String>,
    /// Links n.
    #[param(minimum = 2, maximum = 256)]
    links: Option<usize>,
    /// Length L, mm.
    #[param(minimum = 0.002, maximum = 10000.0)]
    length_mm: Option<f64>,
    /// The method.
    #[param(value_type = Option<Method>)]
    method: Option<String>,
    /// `angleopt`: the tip tolerance τ, mm.
    #[param(minimum = 0)]
    tip_tolerance_mm: Option<f64>,
    /// `angleopt`: the temporal weight μ.
    #[param(minimum = 0)]
    temporal_weight: Option<f64>,
    /// `track`: the tip noise σ, mm.
    #[param(minimum = 0)]
    noise_mm: Option<f64>,
}

impl JobParams {
    /// Sets the parameters on `spec`. One given both here and in a JSON
    /// body must agree, so that neither silently wins.
    fn apply(self, spec: &mut JobSpec) -> Result<(), InputError> {
        fn set<T: PartialEq + std::fmt::Debug>(
            name: &str,
            from_query: Option<T>,
            in_body: &mut Option<T>,
        ) -> Result<(), InputError> {
            match (from_query, in_body.as_ref()) {
                (Some(q), Some(b)) if q != *b => Err(InputError::invalid(
                    name,
                    format!("given as {q:?} in the query but {b:?} in the body; give it once"),
                )),
                (Some(q), _) => {
                    *in_body = Some(q);
                    Ok(())
                }
                (None, _) => Ok(()),
            }
        }
        set("actuator_id", self.actuator_id, &mut spec.actuator_id)?;
        set("links", self.links, &mut spec.links)?;
        set("length_mm", self.length_mm, &mut spec.length_mm)?;
        set("method", self.method, &mut spec.method)?;
        if self.tip_tolerance_mm.is_some() || self.temporal_weight.is_some() {
            let angleopt = spec.angleopt.get_or_insert_with(AngleOptOptions::default);
            // 0, AngleOPT's default, counts as not given in the body.
            let mut tolerance = Some(angleopt.tip_tolerance_mm).filter(|&t| t != 0.0);
            set("tip_tolerance_mm", self.tip_tolerance_mm, &mut tolerance)?;
            angleopt.tip_tolerance_mm = tolerance.unwrap_or(0.0);
            set(
                "temporal_weight",
                self.temporal_weight,
                &mut angleopt.temporal_weight,
            )?;
        }
        if self.noise_mm.is_some() {
            let track = spec.track_options.get_or_insert_with(TrackOptions::default);
            set("noise_mm", self.noise_mm, &mut track.noise_mm)?;
        }
        Ok(())
    }
}

/// A job spec from a JSON body or a CSV track (`Content-Type: text/csv`),
/// with the parameters of the query string applied (see [`JobParams`]).
///
/// For CSV, also which columns were read (see [`CsvColumns`]).
pub fn job_spec(
    headers: &HeaderMap,
    query: Option<&str>,
    body: &[u8],
) -> Result<(JobSpec, Option<CsvColumns>), ApiError> {
    let (mut spec, columns) = match content_type(headers).as_str() {
        "application/json" => (parse_json::<JobSpec>(body)?, None),
        "text/csv" => {
            let text = std::str::from_utf8(body).map_err(|e| {
                ApiError(
                    InputError::invalid(
                        "body",
                        format!(
                            "the CSV body is not UTF-8: {e} (a compressed body needs \
                             Content-Encoding: gzip)"
                        ),
                    )
                    .into(),
                )
            })?;
            let (track, columns) = TipTrack::read_csv(text)?;
            let spec = JobSpec {
                track: Some(TipTrackJson::from(&track)),
                ..JobSpec::default()
            };
            (spec, Some(columns))
        }
        other => {
            return Err(ServiceError::UnsupportedMediaType(format!(
                "expected Content-Type: application/json or text/csv, got {}",
                if other.is_empty() { "none" } else { other }
            ))
            .into());
        }
    };
    let params: JobParams = self::query(query)?;
    params.apply(&mut spec)?;
    Ok((spec, columns))
}

/// Says in a `Track-Columns` header (JSON, as [`CsvColumns`]) which CSV
/// columns a track was read from, where the names fit in a header.
pub fn tell_columns(response: &mut Response, columns: Option<&CsvColumns>) {
    let Some(columns) = columns else { return };
    let text = serde_json::to_string(columns).expect("columns serialise");
    if let Ok(value) = axum::http::HeaderValue::from_str(&text) {
        response.headers_mut().insert("track-columns", value);
    }
}

/// The media ranges of an `Accept` header with their q-values (1 unless
/// given), lower-cased.
fn media_ranges(accept: &str) -> Vec<(String, f64)> {
    accept
        .split(',')
        .map(|range| {
            let mut parts = range.split(';');
            let media = parts.next().unwrap_or("").trim().to_ascii_lowercase();
            let q = parts
                .filter_map(|p| p.trim().strip_prefix("q=")?.trim().parse::<f64>().ok())
                .next()
                .unwrap_or(1.0);
            (media, q)
        })
        .filter(|(media, _)| !media.is_empty())
        .collect()
}

/// The highest q-value an `Accept` header gives `media`: through the type
/// itself, `type/*` or `*/*`; 0 where it is not allowed.
fn quality(ranges: &[(String, f64)], media: &str) -> f64 {
    let kind = media.split('/').next().unwrap_or("");
    ranges
        .iter()
        .filter(|(range, _)| range == "*/*" || range == media || *range == format!("{kind}/*"))
        .map(|(_, q)| *q)
        .fold(0.0, f64::max)
}

/// True when an `Accept` header allows one of `offered` (media types): a
/// range `*/*`, `type/*` or the type itself with a q-value above 0.
pub fn accepts_any(accept: &str, offered: &[&str]) -> bool {
    let ranges = media_ranges(accept);
    ranges.is_empty() || offered.iter().any(|o| quality(&ranges, o) > 0.0)
}

/// Newline-delimited JSON: a streamed result's summary line, then one line
/// per frame.
pub const NDJSON: &str = "application/x-ndjson";

/// What a result is answered in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ResultFormat {
    /// One JSON document, streamed as it is produced.
    Json,
    /// One JSON line per frame after a summary line, streamed.
    Ndjson,
    /// One protobuf `ShapeReport`, built whole.
    Protobuf,
}

impl ResultFormat {
    /// The format an `Accept` header asks for: NDJSON or protobuf when it
    /// names one with a q-value above 0 and at least JSON's (NDJSON first on
    /// a tie); JSON otherwise.
    pub fn of(headers: &HeaderMap) -> Self {
        let Some(accept) = headers.get(header::ACCEPT).and_then(|v| v.to_str().ok()) else {
            return ResultFormat::Json;
        };
        let ranges = media_ranges(accept);
        let named = |media: &str| {
            ranges
                .iter()
                .filter(|(m, _)| m == media)
                .map(|(_, q)| *q)
                .fold(0.0, f64::max)
        };
        let json = quality(&ranges, "application/json");
        let (ndjson, protobuf) = (named(NDJSON), named(PROTOBUF));
        if ndjson > 0.0 && ndjson >= json && ndjson >= protobuf {
            ResultFormat::Ndjson
        } else if protobuf > 0.0 && protobuf >= json {
            ResultFormat::Protobuf
        } else {
            ResultFormat::Json
        }
    }
}

/// A result's range as one protobuf `ShapeReport`, built whole (so at most
/// [`crate::service::MAX_WHOLE_FRAMES`] frames); its frames keep their
/// indices in the whole track.
pub async fn protobuf_range(result: OpenResult) -> Result<Response, ApiError> {
    let first = result.range().start;
    let report = result.report().await?;
    let bytes = tokio::task::spawn_blocking(move || {
        proto::ShapeReport::of_range(&report, first).encode_to_vec()
    })
    .await
    .map_err(|e| ServiceError::Internal(e.to_string()))?;
    Ok(([(header::CONTENT_TYPE, PROTOBUF)], bytes).into_response())
}

/// A result as one JSON document — the same bytes as the whole report
/// serialised — written piece by piece as the pieces are reported.
pub fn streamed_json(result: OpenResult) -> Response {
    let mut head =
        serde_json::to_vec(&result.summary().report(Vec::new())).expect("reports serialise");
    // `frames` is the report's last field: `…,"frames":[]}` loses its `]}`
    // to open the array the pieces fill.
    debug_assert!(head.ends_with(br#""frames":[]}"#));
    head.truncate(head.len() - 2);
    let first = result.range().start;
    let pieces = result.pieces(move |start, frames| {
        let mut out = Vec::with_capacity(frames.len() * 4096);
        for (k, frame) in frames.iter().enumerate() {
            if start + k > first {
                out.push(b',');
            }
            serde_json::to_writer(&mut out, frame).expect("frames serialise");
        }
        Bytes::from(out)
    });
    streamed("application/json", head, pieces, b"]}")
}

/// A result as NDJSON: a first line with the summary (the report's fields
/// but `frames`, and `frames_total`, `from`, `to`), then one line per frame
/// with its `index` in the whole track.
pub fn streamed_ndjson(result: OpenResult) -> Response {
    let range = result.range();
    let mut head =
        serde_json::to_value(result.summary().report(Vec::new())).expect("reports serialise");
    if let Some(fields) = head.as_object_mut() {
        fields.remove("frames");
        fields.insert("frames_total".into(), result.summary().frames.into());
        fields.insert("from".into(), range.start.into());
        fields.insert("to".into(), range.end.into());
    }
    let mut head = serde_json::to_vec(&head).expect("values serialise");
    head.push(b'\n');
    let pieces = result.pieces(|start, frames| {
        let mut out = Vec::with_capacity(frames.len() * 4096);
        for (k, frame) in frames.iter().enumerate() {
            let json = serde_json::to_vec(frame).expect("frames serialise");
            // `{"index":k,` and the frame's own fields after its `{`.
            out.extend_from_slice(format!("{{\"index\":{},", start + k).as_bytes());
            out.extend_from_slice(&json[1..]);
            out.push(b'\n');
        }
        Bytes::from(out)
    });
    streamed(NDJSON, head, pieces, b"")
}

/// A streamed body: `head`, the pieces, `tail`. A piece that fails (the
/// database went away mid-answer) ends the body early, so the client sees
/// a truncated answer rather than a complete-looking wrong one.
fn streamed(
    media: &'static str,
    head: Vec<u8>,
    pieces: ReceiverStream<Result<Bytes, ServiceError>>,
    tail: &'static [u8],
) -> Response {
    let body = tokio_stream::once(Ok(Bytes::from(head)))
        .chain(pieces.map(|piece| {
            piece.inspect_err(|e| tracing::warn!(error = %e, "result stream ended early"))
        }))
        .chain(tokio_stream::once(Ok(Bytes::from_static(tail))));
    ([(header::CONTENT_TYPE, media)], Body::from_stream(body)).into_response()
}

/// True when the client asks for protobuf: it names it with a q-value
/// above 0 and at least as high as JSON's.
pub fn wants_protobuf(headers: &HeaderMap) -> bool {
    let Some(accept) = headers.get(header::ACCEPT).and_then(|v| v.to_str().ok()) else {
        return false;
    };
    let ranges = media_ranges(accept);
    let named = ranges
        .iter()
        .filter(|(media, _)| media == PROTOBUF)
        .map(|(_, q)| *q)
        .fold(0.0, f64::max);
    named > 0.0 && named >= quality(&ranges, "application/json")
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

#[cfg(test)]
mod tests {
    use super::*;

    fn protobuf(accept: &str) -> bool {
        let mut headers = HeaderMap::new();
        headers.insert(header::ACCEPT, accept.parse().unwrap());
        wants_protobuf(&headers)
    }

    #[test]
    fn accept_headers_choose_the_format_by_q_value() {
        assert!(protobuf("application/x-protobuf"));
        assert!(protobuf("application/x-protobuf, application/json"));
        assert!(protobuf("application/json;q=0.5, application/x-protobuf"));
        assert!(!protobuf("application/x-protobuf;q=0, application/json"));
        assert!(!protobuf("application/x-protobuf;q=0.2, application/json"));
        assert!(!protobuf("*/*"));
        assert!(!protobuf("application/json"));
        let json = ["application/json"];
        assert!(accepts_any("", &json));
        assert!(accepts_any("text/html, */*;q=0.1", &json));
        assert!(accepts_any("application/*", &json));
        assert!(!accepts_any("application/json;q=0, text/html", &json));
        assert!(!accepts_any("text/html", &json));
    }
}
