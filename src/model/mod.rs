//! The parametric voltage model (paper §4, eqs. 22-23): a step of V volts
//! at t = 0 moves the tip along quintics in time whose coefficients depend
//! on V, so shapes can be predicted where nothing was filmed.
//!
//! - [`VoltageModel::fit`] fits `A_0..A_5` (x) and `B_0..B_5` (y) per
//!   calibrated voltage from one step-response track each ([`quintic`]).
//! - [`VoltageModel::response`] gives the coefficients at any voltage by the
//!   **interpolation rule**: piecewise-linear in V between neighbouring
//!   calibrated voltages, with the actuator at rest — tip fixed at (0, L) —
//!   as the response to 0 V. Because the polynomial is linear in its
//!   coefficients, this blends the two neighbouring *responses* themselves:
//!   it reproduces every calibrated voltage exactly, never overshoots
//!   between them (a cubic spline through four voltages can), needs no more
//!   than two calibrations, and the physics supplies the 0 V end for free.
//!   Voltages above the largest calibrated one, negative voltages, and
//!   times outside the calibrated window are refused unless the caller
//!   allows extrapolation; then the nearest segment is extended linearly and
//!   the result says it extrapolated.
//! - [`VoltageModel::predict`] samples the response (with analytic velocity
//!   and acceleration) for a [`VoltageSchedule`] that the step model can
//!   represent: one step at t = 0.

pub mod quintic;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::error::InputError;
use crate::kinematics::{Point, DEFAULT_LINKS};
use crate::rates::TipRates;
use crate::track::TipTrack;
use quintic::Quintic;

/// The version tag of the model document.
pub const MODEL_FORMAT: &str = "eapshape-quintic/1";

/// How far (as a fraction of L) a calibration track's tip may stray from
/// what an actuator of the model's length can do before the track is taken
/// to come from a different actuator.
pub const GEOMETRY_TOLERANCE: f64 = 0.03;

/// One step-response track and the voltage that produced it.
#[derive(Debug, Clone)]
pub struct Calibration {
    /// The step voltage, V.
    pub voltage: f64,
    /// The tip track of the response, t from the step.
    pub track: TipTrack,
}

/// The fitted response to one calibrated voltage, with its fit quality.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct StepFit {
    /// The step voltage, V.
    pub voltage: f64,
    /// `A_0..A_5` of `X(t)`, mm/s^k.
    #[schema(value_type = Vec<f64>, min_items = 6, max_items = 6)]
    pub a: Quintic,
    /// `B_0..B_5` of `Y(t)`, mm/s^k.
    #[schema(value_type = Vec<f64>, min_items = 6, max_items = 6)]
    pub b: Quintic,
    /// RMS of the fit in x, mm.
    pub rms_x_mm: f64,
    /// RMS of the fit in y, mm.
    pub rms_y_mm: f64,
    /// The time window the calibration track covers, s.
    #[schema(value_type = crate::json::Xy)]
    pub window_s: [f64; 2],
    /// Number of samples fitted.
    pub samples: usize,
}

/// Options of a fit.
#[derive(Debug, Clone, PartialEq)]
pub struct FitOptions {
    /// The actuator's length L, mm.
    pub length_mm: f64,
    /// Links to use when shapes are solved from predictions.
    pub links: usize,
    /// Pin every fit to the neutral tip (0, L) at t = 0.
    pub start_at_neutral: bool,
}

impl Default for FitOptions {
    fn default() -> Self {
        Self {
            length_mm: crate::kinematics::DEFAULT_LENGTH_MM,
            links: DEFAULT_LINKS,
            start_at_neutral: false,
        }
    }
}

/// A calibrated actuator: its geometry, its valid time window and one
/// fitted step response per calibrated voltage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct VoltageModel {
    /// Always [`MODEL_FORMAT`].
    pub format: String,
    /// The actuator's length L, mm.
    pub length_mm: f64,
    /// Links to use when shapes are solved from predictions.
    pub links: usize,
    /// Times every calibration covers, s: predictions are valid inside.
    #[schema(value_type = crate::json::Xy)]
    pub window_s: [f64; 2],
    /// Whether the fits were pinned to the neutral tip at t = 0.
    pub starts_at_neutral: bool,
    /// The calibrated responses, by increasing voltage.
    pub steps: Vec<StepFit>,
}

/// The response to one voltage: the coefficients in force and where they
/// came from.
#[derive(Debug, Clone, PartialEq)]
pub struct StepResponse {
    /// The voltage asked for, V.
    pub voltage: f64,
    /// `X(t)`.
    pub x: Quintic,
    /// `Y(t)`.
    pub y: Quintic,
    /// The voltages blended (0 stands for the rest response).
    pub from_voltages: Vec<f64>,
    /// True when the voltage lies outside the calibrated range.
    pub extrapolated: bool,
}

/// How a prediction is sampled in time.
#[derive(Debug, Clone, PartialEq)]
pub enum Sampling {
    /// At these times (s from the step), strictly increasing, ≥ 0.
    Times(Vec<f64>),
    /// From 0 to `duration_s` inclusive at `rate_hz`.
    Rate {
        /// Length of the prediction, s.
        duration_s: f64,
        /// Samples per second.
        rate_hz: f64,
    },
}

impl Sampling {
    /// The sample times, validated.
    pub fn times(&self) -> Result<Vec<f64>, InputError> {
        match self {
            Sampling::Times(t) => {
                if t.is_empty() {
                    return Err(InputError::invalid("times", "at least one time is needed"));
                }
                for (k, x) in t.iter().enumerate() {
                    if !x.is_finite() {
                        return Err(InputError::invalid(format!("times[{k}]"), "must be finite"));
                    }
                    if *x < 0.0 {
                        return Err(InputError::invalid(
                            format!("times[{k}]"),
                            format!("{x} s is before the step at t = 0; times must be ≥ 0"),
                        ));
                    }
                    if k > 0 && *x <= t[k - 1] {
                        return Err(InputError::invalid(
                            format!("times[{k}]"),
                            format!(
                                "times must be strictly increasing, but {x} follows {}",
                                t[k - 1]
                            ),
                        ));
                    }
                }
                Ok(t.clone())
            }
            Sampling::Rate {
                duration_s,
                rate_hz,
            } => {
                if !(duration_s.is_finite() && *duration_s >= 0.0) {
                    return Err(InputError::invalid(
                        "duration_s",
                        format!("must be a finite, non-negative time, got {duration_s}"),
                    ));
                }
                if !(rate_hz.is_finite() && *rate_hz > 0.0) {
                    return Err(InputError::invalid(
                        "rate_hz",
                        format!("must be a positive finite rate, got {rate_hz}"),
                    ));
                }
                let count = (duration_s * rate_hz + 1e-9).floor() as usize + 1;
                if count > 10_000_000 {
                    return Err(InputError::invalid(
                        "rate_hz",
                        format!("{count} samples is too many (at most 10,000,000)"),
                    ));
                }
                Ok((0..count).map(|k| k as f64 / rate_hz).collect())
            }
        }
    }
}

/// A voltage schedule: steps of voltage at times. The quintic step model
/// describes the response to *one* step from rest at t = 0, so only such
/// schedules are accepted; anything else is refused with the reason.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VoltageSchedule {
    /// The steps, in time order.
    pub steps: Vec<VoltageStep>,
}

/// One step of a schedule.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct VoltageStep {
    /// When the voltage is applied, s.
    pub t_s: f64,
    /// The voltage from then on, V.
    pub voltage: f64,
}

impl VoltageSchedule {
    /// The voltage of the schedule's single step at t = 0.
    pub fn step_voltage(&self) -> Result<f64, InputError> {
        match self.steps.as_slice() {
            [] => Err(InputError::invalid("steps", "a schedule needs one step")),
            [step] if step.t_s == 0.0 && step.voltage.is_finite() => Ok(step.voltage),
            [step] if !step.voltage.is_finite() => Err(InputError::invalid(
                "steps[0].voltage",
                "must be a finite voltage",
            )),
            [step] => Err(InputError::invalid(
                "steps[0].t_s",
                format!(
                    "the step model predicts the response to a step applied at t = 0; shift \
                     the schedule so the step is at 0 (got {} s)",
                    step.t_s
                ),
            )),
            [_, second, ..] => Err(InputError::invalid(
                "steps[1]",
                format!(
                    "the quintic step model describes one step from rest at t = 0; a change \
                     of voltage mid-way (to {} V at {} s) depends on the actuator's state \
                     then, which the model does not have. Ask for each step separately",
                    second.voltage, second.t_s
                ),
            )),
        }
    }
}

/// A predicted tip track with its analytic rates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Prediction {
    /// The step voltage, V.
    pub voltage: f64,
    /// True when the voltage or any time lies outside what was calibrated.
    pub extrapolated: bool,
    /// The calibrated voltages blended (0 stands for the rest response).
    pub from_voltages: Vec<f64>,
    /// Times, s.
    pub t: Vec<f64>,
    /// Tip x, mm.
    pub x: Vec<f64>,
    /// Tip y, mm.
    pub y: Vec<f64>,
    /// Tip velocity x, mm/s (analytic).
    pub vx: Vec<f64>,
    /// Tip velocity y, mm/s (analytic).
    pub vy: Vec<f64>,
    /// Tip acceleration x, mm/s² (analytic).
    pub ax: Vec<f64>,
    /// Tip acceleration y, mm/s² (analytic).
    pub ay: Vec<f64>,
}

impl Prediction {
    /// The predicted tips as a track. Fails (naming the sample) where the
    /// samples are closer than a track's frames may be, or where a quintic
    /// extrapolated far outside its window leaves any physical range.
    pub fn track(&self) -> Result<TipTrack, InputError> {
        TipTrack::new(self.t.clone(), self.x.clone(), self.y.clone()).map_err(|e| {
            InputError::invalid(
                "prediction",
                format!("the predicted tips are not a track a chain can follow: {e}"),
            )
        })
    }

    /// The analytic tip rates, for the shape report.
    pub fn tip_rates(&self) -> TipRates {
        let points =
            |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| Point::new(*x, *y)).collect();
        TipRates {
            velocity: points(&self.vx, &self.vy),
            acceleration: points(&self.ax, &self.ay),
        }
    }
}

impl VoltageModel {
    /// Fits one quintic pair per calibration.
    pub fn fit(calibrations: &[Calibration], options: &FitOptions) -> Result<Self, InputError> {
        let l = options.length_mm;
        if !(l.is_finite() && l > 0.0) {
            return Err(InputError::invalid(
                "length_mm",
                format!("must be positive and finite, got {l}"),
            ));
        }
        if !(crate::kinematics::MIN_LINKS..=crate::kinematics::MAX_LINKS).contains(&options.links) {
            return Err(InputError::invalid(
                "links",
                format!("must be between 2 and 256, got {}", options.links),
            ));
        }
        if calibrations.is_empty() {
            return Err(InputError::invalid(
                "tracks",
                "at least one calibration track is needed",
            ));
        }
        let mut steps = Vec::with_capacity(calibrations.len());
        for (i, cal) in calibrations.iter().enumerate() {
            let field = format!("tracks[{i}] ({} V)", cal.voltage);
            let v = cal.voltage;
            if !(v.is_finite() && v > 0.0) {
                return Err(InputError::invalid(
                    format!("tracks[{i}].voltage"),
                    format!("must be a positive finite voltage, got {v}"),
                ));
            }
            if let Some(j) = calibrations[..i].iter().position(|c| c.voltage == v) {
                return Err(InputError::invalid(
                    format!("tracks[{i}].voltage"),
                    format!("{v} V is given twice (also tracks[{j}]); fit one track per voltage"),
                ));
            }
            let track = &cal.track;
            if track.len() < quintic::TERMS {
                return Err(InputError::invalid(
                    field,
                    format!("has {} samples; a quintic needs at least 6", track.len()),
                ));
            }
            check_geometry(track, l).map_err(|m| InputError::invalid(field.clone(), m))?;
            let neutral = options.start_at_neutral;
            let a = quintic::fit(track.times(), track.xs(), neutral.then_some(0.0));
            let b = quintic::fit(track.times(), track.ys(), neutral.then_some(l));
            let rms = |p: &Quintic, v: &[f64]| {
                let s: f64 = track
                    .times()
                    .iter()
                    .zip(v)
                    .map(|(t, x)| (p.value(*t) - x).powi(2))
                    .sum();
                (s / track.len() as f64).sqrt()
            };
            let times = track.times();
            steps.push(StepFit {
                voltage: v,
                rms_x_mm: rms(&a, track.xs()),
                rms_y_mm: rms(&b, track.ys()),
                a,
                b,
                window_s: [times[0], times[times.len() - 1]],
                samples: track.len(),
            });
        }
        steps.sort_by(|p, q| p.voltage.total_cmp(&q.voltage));
        let window_s = common_window(&steps)?;
        Ok(Self {
            format: MODEL_FORMAT.to_string(),
            length_mm: l,
            links: options.links,
            window_s,
            starts_at_neutral: options.start_at_neutral,
            steps,
        })
    }

    /// Parses and checks a model document.
    pub fn from_json(text: &str) -> Result<Self, InputError> {
        let model: Self = serde_json::from_str(text)
            .map_err(|e| InputError::line(e.line().max(1), format!("invalid model JSON: {e}")))?;
        model.validate()?;
        Ok(model)
    }

    /// Checks a model that came from outside (a file, a database).
    pub fn validate(&self) -> Result<(), InputError> {
        if self.format != MODEL_FORMAT {
            return Err(InputError::invalid(
                "format",
                format!("expected \"{MODEL_FORMAT}\", got \"{}\"", self.format),
            ));
        }
        if !(self.length_mm.is_finite() && self.length_mm > 0.0) {
            return Err(InputError::invalid(
                "length_mm",
                "must be positive and finite",
            ));
        }
        if self.steps.is_empty() {
            return Err(InputError::invalid(
                "steps",
                "a model needs at least one calibrated voltage",
            ));
        }
        for (i, s) in self.steps.iter().enumerate() {
            let finite = s.a.0.iter().chain(&s.b.0).all(|c| c.is_finite());
            if !(s.voltage.is_finite() && s.voltage > 0.0 && finite) {
                return Err(InputError::invalid(
                    format!("steps[{i}]"),
                    "voltage and coefficients must be finite, voltage > 0",
                ));
            }
            if i > 0 && s.voltage <= self.steps[i - 1].voltage {
                return Err(InputError::invalid(
                    format!("steps[{i}].voltage"),
                    "calibrated voltages must be distinct and increasing",
                ));
            }
        }
        let [start, end] = self.window_s;
        if !(start.is_finite() && end.is_finite() && start <= end) {
            return Err(InputError::invalid(
                "window_s",
                "must be [start, end] with start ≤ end",
            ));
        }
        Ok(())
    }

    /// The calibrated voltages, increasing.
    pub fn voltages(&self) -> Vec<f64> {
        self.steps.iter().map(|s| s.voltage).collect()
    }

    /// The response to a step of `voltage` (see the module docs for the rule).
    pub fn response(
        &self,
        voltage: f64,
        allow_extrapolation: bool,
    ) -> Result<StepResponse, InputError> {
        if !voltage.is_finite() {
            return Err(InputError::invalid(
                "voltage",
                format!("must be finite, got {voltage}"),
            ));
        }
        let rest = StepFit {
            voltage: 0.0,
            a: Quintic::constant(0.0),
            b: Quintic::constant(self.length_mm),
            rms_x_mm: 0.0,
            rms_y_mm: 0.0,
            window_s: self.window_s,
            samples: 0,
        };
        // The knots: the rest response at 0 V, then the calibrations.
        let knots: Vec<&StepFit> = std::iter::once(&rest).chain(&self.steps).collect();
        let top = knots[knots.len() - 1].voltage;
        let extrapolated = !(0.0..=top).contains(&voltage);
        if extrapolated && !allow_extrapolation {
            return Err(InputError::invalid(
                "voltage",
                format!(
                    "{voltage} V is outside the calibrated range 0..={top} V (calibrated: {:?}); \
                     allow extrapolation to predict it anyway",
                    self.voltages()
                ),
            ));
        }
        // The segment [lo, hi] holding V, or the nearest one outside.
        let seg = (1..knots.len())
            .find(|&i| voltage <= knots[i].voltage)
            .unwrap_or(knots.len() - 1);
        let (lo, hi) = (knots[seg - 1], knots[seg]);
        let w = (voltage - lo.voltage) / (hi.voltage - lo.voltage);
        let from_voltages = if w == 0.0 {
            vec![lo.voltage]
        } else if w == 1.0 {
            vec![hi.voltage]
        } else {
            vec![lo.voltage, hi.voltage]
        };
        Ok(StepResponse {
            voltage,
            x: lo.a.blend(&hi.a, w),
            y: lo.b.blend(&hi.b, w),
            from_voltages,
            extrapolated,
        })
    }

    /// Predicts the tip track of a step of `voltage` at the given samples.
    pub fn predict(
        &self,
        voltage: f64,
        sampling: &Sampling,
        allow_extrapolation: bool,
    ) -> Result<Prediction, InputError> {
        let response = self.response(voltage, allow_extrapolation)?;
        let t = sampling.times()?;
        let [w0, w1] = self.window_s;
        let outside = t.iter().any(|x| *x < w0 - 1e-9 || *x > w1 + 1e-9);
        if outside && !allow_extrapolation {
            return Err(InputError::invalid(
                "times",
                format!(
                    "the model is calibrated for {w0}..={w1} s but the schedule asks for {}..={} s; \
                     allow extrapolation to predict outside the window anyway",
                    t[0],
                    t[t.len() - 1]
                ),
            ));
        }
        let map = |f: &dyn Fn(f64) -> f64| t.iter().map(|x| f(*x)).collect::<Vec<_>>();
        let (px, py) = (response.x, response.y);
        Ok(Prediction {
            voltage,
            extrapolated: response.extrapolated || outside,
            from_voltages: response.from_voltages,
            x: map(&|s| px.value(s)),
            y: map(&|s| py.value(s)),
            vx: map(&|s| px.derivative(s)),
            vy: map(&|s| py.derivative(s)),
            ax: map(&|s| px.second_derivative(s)),
            ay: map(&|s| py.second_derivative(s)),
            t,
        })
    }
}

/// A step response starts at rest, straight, so its first tip is about L
/// from the clamp; no tip of an inextensible actuator is ever farther.
fn check_geometry(track: &TipTrack, length_mm: f64) -> Result<(), String> {
    let tol = GEOMETRY_TOLERANCE * length_mm;
    let first = track.point(0).norm();
    if (first - length_mm).abs() > tol {
        return Err(format!(
            "starts {first:.3} mm from the clamp, but a step response of a {length_mm} mm actuator \
             starts straight, {length_mm} mm away: a track of a different actuator, or a wrong length_mm"
        ));
    }
    if let Some(k) = (0..track.len()).find(|&k| track.point(k).norm() > length_mm + tol) {
        return Err(format!(
            "frame {k}: the tip is {:.3} mm from the clamp, farther than the actuator's length \
             {length_mm} mm: a track of a different actuator, or a wrong length_mm",
            track.point(k).norm()
        ));
    }
    Ok(())
}

fn common_window(steps: &[StepFit]) -> Result<[f64; 2], InputError> {
    let start = steps
        .iter()
        .map(|s| s.window_s[0])
        .fold(f64::NEG_INFINITY, f64::max);
    let end = steps
        .iter()
        .map(|s| s.window_s[1])
        .fold(f64::INFINITY, f64::min);
    if start > end {
        return Err(InputError::invalid(
            "tracks",
            format!("the calibration tracks share no time window (latest start {start} s, earliest end {end} s)"),
        ));
    }
    Ok([start, end])
}
