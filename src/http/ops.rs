//! Operations endpoints: health, readiness, metrics, the API description.

use axum::extract::State;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde_json::json;

use super::AppState;

/// The OpenAPI 3 description of this API.
pub const OPENAPI: &str = include_str!("openapi.json");

/// `GET /healthz`: the process is up.
pub async fn healthz() -> Response {
    Json(json!({"status": "ok"})).into_response()
}

/// `GET /readyz`: the database answers and every worker is alive.
pub async fn readyz(State(state): State<AppState>) -> Response {
    match state.service.ready().await {
        Ok(()) => Json(json!({"status": "ready"})).into_response(),
        Err(reason) => (
            StatusCode::SERVICE_UNAVAILABLE,
            Json(json!({"status": "unavailable", "reason": reason})),
        )
            .into_response(),
    }
}

/// `GET /metrics`: Prometheus text.
pub async fn metrics(State(state): State<AppState>) -> Response {
    let text = state.service.metrics_text().await;
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], text).into_response()
}

/// `GET /openapi.json`.
pub async fn openapi() -> Response {
    ([(header::CONTENT_TYPE, "application/json")], OPENAPI).into_response()
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeSet;

    use serde_json::Value;

    use crate::model::VoltageStep;
    use crate::service::spec::{
        ActuatorSpec, CalibrationSpec, CalibrationTrack, JobSpec, ScheduleSpec,
    };
    use crate::solver::{AngleOptOptions, BaselineOptions, TrackOptions};
    use crate::track::TipTrackJson;

    fn documented(doc: &Value, schema: &str) -> BTreeSet<String> {
        doc["components"]["schemas"][schema]["properties"]
            .as_object()
            .unwrap_or_else(|| panic!("no schema {schema}"))
            .keys()
            .cloned()
            .collect()
    }

    fn fields(value: impl serde::Serialize) -> BTreeSet<String> {
        serde_json::to_value(value)
            .unwrap()
            .as_object()
            .unwrap()
            .keys()
            .cloned()
            .collect()
    }

    /// Every field of every request type is in the document, and the
    /// document has no field the types lack; request schemas are closed
    /// (`additionalProperties: false`) as the types deny unknown fields.
    #[test]
    fn request_schemas_name_exactly_the_fields_of_the_request_types() {
        let doc: Value = serde_json::from_str(super::OPENAPI).unwrap();
        let track = TipTrackJson {
            t: vec![0.0],
            x: vec![0.0],
            y: vec![20.0],
        };
        let schedule = ScheduleSpec {
            voltage: Some(0.5),
            steps: Some(vec![VoltageStep {
                t_s: 0.0,
                voltage: 0.5,
            }]),
            times: Some(vec![0.0]),
            duration_s: Some(1.0),
            rate_hz: Some(1.0),
            allow_extrapolation: false,
        };
        let job = JobSpec {
            track: Some(track.clone()),
            schedule: Some(schedule.clone()),
            actuator_id: Some("a".into()),
            links: Some(16),
            length_mm: Some(20.0),
            link_lengths_mm: Some(vec![10.0, 10.0]),
            method: Some("track".into()),
            angleopt: Some(AngleOptOptions::default()),
            baseline: Some(BaselineOptions::default()),
            track_options: Some(TrackOptions::default()),
        };
        let actuator = ActuatorSpec {
            name: "a".into(),
            length_mm: 20.0,
            width_mm: 3.0,
            thickness_mm: 0.17,
            links: Some(16),
            method: Some("track".into()),
            angleopt: Some(AngleOptOptions::default()),
            baseline: Some(BaselineOptions::default()),
            track_options: Some(TrackOptions::default()),
        };
        let calibration = CalibrationSpec {
            calibrations: vec![CalibrationTrack {
                voltage: 0.5,
                track: track.clone(),
            }],
            start_at_neutral: false,
        };
        let cases = [
            ("TipTrack", fields(&track)),
            ("Schedule", fields(&schedule)),
            (
                "VoltageStep",
                fields(VoltageStep {
                    t_s: 0.0,
                    voltage: 0.5,
                }),
            ),
            ("JobSpec", fields(&job)),
            ("ActuatorSpec", fields(&actuator)),
            ("CalibrationSpec", fields(&calibration)),
            ("CalibrationTrack", fields(&calibration.calibrations[0])),
            ("AngleOptOptions", fields(AngleOptOptions::default())),
            (
                "AdaptiveBounds",
                fields(crate::solver::AdaptiveBounds::default()),
            ),
            ("BaselineOptions", fields(BaselineOptions::default())),
            ("TrackOptions", fields(TrackOptions::default())),
        ];
        for (schema, fields) in cases {
            assert_eq!(documented(&doc, schema), fields, "{schema}");
            assert_eq!(
                doc["components"]["schemas"][schema]["additionalProperties"],
                Value::Bool(false),
                "{schema}"
            );
        }
    }
}
