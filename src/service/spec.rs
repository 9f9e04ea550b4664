//! What clients send (the HTTP JSON bodies; gRPC messages are converted to
//! these) and the resolved form a job is stored and solved in.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::error::InputError;
use crate::job::{JobKind, ResolvedJob, StoredTipRates};
use crate::kinematics::{Chain, DEFAULT_LENGTH_MM, DEFAULT_LINKS};
use crate::model::{Sampling, VoltageModel, VoltageSchedule, VoltageStep};
use crate::solver::{AngleOptOptions, BaselineOptions, Method, SolveOptions, TrackOptions};
use crate::track::{TipTrack, TipTrackJson};

/// A request to solve: a tip track, or a voltage step for a calibrated
/// actuator, with geometry and options. Query parameters may set the same
/// scalars.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(example = json!({
    "track": {"t": [0, 0.5, 1], "x": [0, 0.4, 0.8], "y": [20, 19.99, 19.96]},
    "method": "angleopt"
}))]
pub struct JobSpec {
    /// The measured tip track.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "crate::json::optional_object"
    )]
    pub track: Option<TipTrackJson>,
    /// A voltage step to predict (needs `actuator_id` with a model).
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "crate::json::optional_object"
    )]
    pub schedule: Option<ScheduleSpec>,
    /// An actuator whose geometry and defaults apply.
    #[schema(max_length = 64)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub actuator_id: Option<String>,
    /// Links n (default 16, or the actuator's).
    #[schema(minimum = 2, maximum = 256)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub links: Option<usize>,
    /// Length L, mm (default 20; not with `actuator_id`); each link at
    /// least 0.001 mm.
    #[schema(minimum = 0.002, maximum = 10000.0)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub length_mm: Option<f64>,
    /// Custom link lengths, base to tip, mm (not with `actuator_id`).
    #[schema(min_items = 2, max_items = 256, minimum = 0.001, maximum = 10000.0)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub link_lengths_mm: Option<Vec<f64>>,
    /// The method (default `track`, which falls back to `angleopt` on
    /// short tracks; or the actuator's).
    #[schema(value_type = Option<Method>)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub method: Option<String>,
    /// AngleOPT's options (see the README).
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "crate::json::optional_object"
    )]
    pub angleopt: Option<AngleOptOptions>,
    /// The baselines' options.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "crate::json::optional_object"
    )]
    pub baseline: Option<BaselineOptions>,
    /// The `track` method's options (`noise_mm`, `profile_terms`,
    /// `min_frames`; see the README). Named apart from `track`, the tip
    /// track itself.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "crate::json::optional_object"
    )]
    pub track_options: Option<TrackOptions>,
}

/// A voltage step: `voltage` (or one entry of `steps`) at t = 0, sampled at
/// `times` or from 0 to `duration_s` at `rate_hz`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(as = Schedule)]
pub struct ScheduleSpec {
    /// The step voltage, V (shorthand for one step at t = 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub voltage: Option<f64>,
    /// The steps of a schedule; only one step at t = 0 can be predicted.
    #[schema(min_items = 1, max_items = 1)]
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "crate::json::optional_objects"
    )]
    pub steps: Option<Vec<VoltageStep>>,
    /// Sample times, s from the step, strictly increasing.
    #[schema(min_items = 1, minimum = 0, maximum = 1e9)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub times: Option<Vec<f64>>,
    /// Length of the prediction, s (with `rate_hz`): samples from 0 to
    /// `duration_s`.
    #[schema(minimum = 0, maximum = 1e9)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub duration_s: Option<f64>,
    /// Samples per second (with `duration_s`).
    #[schema(exclusive_minimum = 0, maximum = 1e7)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rate_hz: Option<f64>,
    /// Predict outside the calibrated voltages or window (flagged).
    #[serde(default)]
    pub allow_extrapolation: bool,
}

impl ScheduleSpec {
    /// The step voltage and the sampling, validated.
    pub fn resolve(&self) -> Result<(f64, Sampling), InputError> {
        let voltage = match (&self.voltage, &self.steps) {
            (Some(v), None) => VoltageSchedule {
                steps: vec![VoltageStep {
                    t_s: 0.0,
                    voltage: *v,
                }],
            }
            .step_voltage(),
            (None, Some(steps)) => VoltageSchedule {
                steps: steps.clone(),
            }
            .step_voltage(),
            (Some(_), Some(_)) => Err(InputError::invalid(
                "schedule",
                "give either voltage or steps, not both",
            )),
            (None, None) => Err(InputError::invalid(
                "schedule.voltage",
                "a schedule needs a voltage",
            )),
        }
        .map_err(|e| e.within("schedule"))?;
        let sampling = match (&self.times, self.duration_s, self.rate_hz) {
            (Some(t), None, None) => Sampling::Times(t.clone()),
            (None, Some(duration_s), Some(rate_hz)) => Sampling::Rate {
                duration_s,
                rate_hz,
            },
            _ => {
                return Err(InputError::invalid(
                    "schedule",
                    "give the samples as times, or as duration_s with rate_hz",
                ))
            }
        };
        sampling.times().map_err(|e| e.within("schedule"))?;
        Ok((voltage, sampling))
    }
}

/// Reads a JSON request part; an error names its path from `root`
/// (`track.x[1]`, `options_json.angleopt.tip_tolerance_mm`) and, for a
/// syntax error, the line.
pub fn parse_json<T: serde::de::DeserializeOwned>(
    text: &[u8],
    root: Option<&str>,
) -> Result<T, InputError> {
    let what = root.unwrap_or("JSON body");
    let invalid = |path: String, e: serde_json::Error| {
        let message = format!("invalid {what}: {e}");
        // serde_path_to_error writes `?` where a syntax error left no key.
        let known = path.split(".?").next().unwrap_or("");
        let path = (!matches!(known, "" | "." | "?")).then(|| known.to_string());
        match (root, path) {
            (Some(root), Some(path)) => InputError::invalid(format!("{root}.{path}"), message),
            (None, Some(path)) => InputError::invalid(path, message),
            (Some(root), None) => InputError::invalid(root, message),
            (None, None) => InputError::line(e.line().max(1), message),
        }
    };
    let mut de = serde_json::Deserializer::from_slice(text);
    let value = serde_path_to_error::deserialize(&mut de).map_err(|e| {
        let path = e.path().to_string();
        invalid(path, e.into_inner())
    })?;
    de.end().map_err(|e| invalid(String::new(), e))?;
    Ok(value)
}

/// Longest actuator name, characters: a label, not a document.
pub const MAX_NAME_CHARS: usize = 200;

/// A new actuator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
#[schema(example = json!({"name": "PPy tri-layer #7", "length_mm": 20, "width_mm": 3, "thickness_mm": 0.17}))]
pub struct ActuatorSpec {
    /// The lab's name for it: up to 200 characters, not blank, no control
    /// characters.
    #[schema(
        min_length = 1,
        max_length = 200,
        pattern = r"^[^\u0000-\u001f\u007f-\u009f]*[^\s\u0000-\u001f\u007f-\u009f][^\u0000-\u001f\u007f-\u009f]*$"
    )]
    pub name: String,
    /// Length L, mm.
    #[schema(minimum = 0.002, maximum = 10000.0)]
    pub length_mm: f64,
    /// Width, mm.
    #[schema(exclusive_minimum = 0)]
    pub width_mm: f64,
    /// Thickness, mm.
    #[schema(exclusive_minimum = 0)]
    pub thickness_mm: f64,
    /// Links of its chain model (default 16).
    #[schema(minimum = 2, maximum = 256)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub links: Option<usize>,
    /// Default method.
    #[schema(value_type = Option<Method>)]
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub method: Option<String>,
    /// Default AngleOPT options.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "crate::json::optional_object"
    )]
    pub angleopt: Option<AngleOptOptions>,
    /// Default baseline options.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "crate::json::optional_object"
    )]
    pub baseline: Option<BaselineOptions>,
    /// Default `track` options.
    #[serde(
        default,
        skip_serializing_if = "Option::is_none",
        deserialize_with = "crate::json::optional_object"
    )]
    pub track_options: Option<TrackOptions>,
}

impl ActuatorSpec {
    /// Checks the geometry and options; the default options it implies.
    pub fn validate(&self) -> Result<SolveOptions, InputError> {
        let name = self.name.trim();
        if name.is_empty() {
            return Err(InputError::invalid("name", "must not be empty"));
        }
        if name.chars().count() > MAX_NAME_CHARS {
            return Err(InputError::invalid(
                "name",
                format!(
                    "must be at most {MAX_NAME_CHARS} characters, got {}",
                    name.chars().count()
                ),
            ));
        }
        if let Some(c) = name.chars().find(|c| c.is_control()) {
            return Err(InputError::invalid(
                "name",
                format!("must not contain control characters, got {c:?}"),
            ));
        }
        for (field, v) in [
            ("length_mm", self.length_mm),
            ("width_mm", self.width_mm),
            ("thickness_mm", self.thickness_mm),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(InputError::invalid(
                    field,
                    format!("must be a positive finite size in mm, got {v}"),
                ));
            }
        }
        let chain = Chain::uniform(self.links.unwrap_or(DEFAULT_LINKS), self.length_mm)?;
        let options = options_from(
            self.method.as_deref(),
            self.angleopt.clone(),
            self.baseline.clone(),
            self.track_options.clone(),
            None,
        )?;
        options.validate(&chain)?;
        Ok(options)
    }
}

/// A calibration request: step responses and their voltages.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CalibrationSpec {
    /// One step response per voltage.
    #[schema(min_items = 1)]
    #[serde(deserialize_with = "crate::json::objects")]
    pub calibrations: Vec<CalibrationTrack>,
    /// Pin every fit to the neutral tip at t = 0.
    #[serde(default)]
    pub start_at_neutral: bool,
}

/// One step response.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CalibrationTrack {
    /// The step voltage, V.
    pub voltage: f64,
    /// Its tip track.
    #[serde(deserialize_with = "crate::json::object")]
    pub track: TipTrackJson,
}

/// Solve options from a method name and option blocks, over `base`.
pub fn options_from(
    method: Option<&str>,
    angleopt: Option<AngleOptOptions>,
    baseline: Option<BaselineOptions>,
    track: Option<TrackOptions>,
    base: Option<&SolveOptions>,
) -> Result<SolveOptions, InputError> {
    let mut options = base.cloned().unwrap_or_default();
    if let Some(m) = method {
        options.method = m.parse()?;
    }
    if let Some(a) = angleopt {
        options.angleopt = a;
    }
    if let Some(b) = baseline {
        options.baseline = b;
    }
    if let Some(t) = track {
        options.track = t;
    }
    Ok(options)
}

/// The geometry and defaults of a job's actuator, as the resolver needs them.
#[derive(Debug, Clone)]
pub struct ActuatorDefaults {
    /// Its id, recorded with the job.
    pub id: String,
    /// Length L, mm.
    pub length_mm: f64,
    /// Links of its chain, unless the request overrides them.
    pub links: usize,
    /// Default solve options.
    pub options: SolveOptions,
}

/// Resolves a spec against its actuator (if any) and that actuator's
/// model (needed for a schedule).
pub fn resolve(
    spec: &JobSpec,
    actuator: Option<&ActuatorDefaults>,
    model: Option<&VoltageModel>,
) -> Result<ResolvedJob, InputError> {
    if let Some(a) = actuator {
        if spec.length_mm.is_some() || spec.link_lengths_mm.is_some() {
            return Err(InputError::invalid(
                if spec.length_mm.is_some() {
                    "length_mm"
                } else {
                    "link_lengths_mm"
                },
                format!(
                    "the geometry comes from actuator {}; leave it out or drop actuator_id",
                    a.id
                ),
            ));
        }
    }
    let chain = match (&spec.link_lengths_mm, actuator) {
        (Some(lengths), _) => Chain::from_lengths(lengths.clone())?,
        (None, Some(a)) => Chain::uniform(spec.links.unwrap_or(a.links), a.length_mm)?,
        (None, None) => Chain::uniform(
            spec.links.unwrap_or(DEFAULT_LINKS),
            spec.length_mm.unwrap_or(DEFAULT_LENGTH_MM),
        )?,
    };
    let options = options_from(
        spec.method.as_deref(),
        spec.angleopt.clone(),
        spec.baseline.clone(),
        spec.track_options.clone(),
        actuator.map(|a| &a.options),
    )?;
    options.validate(&chain)?;
    let base = |kind, track: TipTrackJson| ResolvedJob {
        kind,
        actuator_id: actuator.map(|a| a.id.clone()),
        link_lengths_mm: chain.lengths_mm().to_vec(),
        options: options.clone(),
        track,
        tip_rates: None,
        voltage: None,
        extrapolated: false,
    };
    match (&spec.track, &spec.schedule) {
        (Some(track), None) => {
            let track = TipTrack::try_from(track.clone())
                .and_then(|t| t.check_scale(chain.length_mm()).map(|()| t))
                .map_err(|e| e.within("track"))?;
            Ok(base(JobKind::Track, TipTrackJson::from(&track)))
        }
        (None, Some(schedule)) => {
            let (voltage, sampling) = schedule.resolve()?;
            let model = model.ok_or_else(|| {
                InputError::invalid(
                    "schedule",
                    "a voltage schedule needs an actuator with a fitted model",
                )
            })?;
            let p = model
                .predict(voltage, &sampling, schedule.allow_extrapolation)
                .map_err(|e| e.within("schedule"))?;
            let pair = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| [*x, *y]).collect();
            let track = p
                .track()
                .and_then(|t| t.check_scale(chain.length_mm()).map(|()| t))
                .map_err(|e| e.within("schedule"))?;
            let mut job = base(JobKind::Schedule, TipTrackJson::from(&track));
            job.tip_rates = Some(StoredTipRates {
                velocity: pair(&p.vx, &p.vy),
                acceleration: pair(&p.ax, &p.ay),
            });
            job.voltage = Some(voltage);
            job.extrapolated = p.extrapolated;
            Ok(job)
        }
        (Some(_), Some(_)) => Err(InputError::invalid(
            "track",
            "give either a track or a schedule, not both",
        )),
        (None, None) => Err(InputError::invalid(
            "track",
            "a job needs a track or a schedule",
        )),
    }
}
