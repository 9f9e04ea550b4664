//! The shape report: everything a lab wants per frame, in one document.
//!
//! This is the JSON `eapshape solve` prints and the service returns; its
//! field names are part of the public interface (see the README).

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::accuracy::{Rms, StatusCounts, TipMetrics};
use crate::kinematics::{Chain, Point};
use crate::rates::{self, TipRates};
use crate::solver::track::TrackSummary;
use crate::solver::{FrameSolution, FrameStatus, Method, TrackSolution};

/// One solved frame with its derived quantities: its shape, and the rates
/// that need its neighbours.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[schema(as = Frame)]
pub struct FrameReport {
    /// The frame's shape (its fields appear at the top level of the JSON).
    #[serde(flatten)]
    pub shape: FrameShape,
    /// dθ_i/dt by finite differences, rad/s (n values).
    pub angular_velocity: Vec<f64>,
    /// dω_i/dt by finite differences, rad/s² (n values).
    pub angular_acceleration: Vec<f64>,
    /// ω by the Jacobian method, J⁺ · tip velocity, rad/s (n values).
    pub angular_velocity_jacobian: Vec<f64>,
    /// α by the Jacobian method, rad/s² (n values).
    pub angular_acceleration_jacobian: Vec<f64>,
    /// Tip velocity, mm/s.
    #[schema(value_type = crate::json::Xy)]
    pub tip_velocity: [f64; 2],
    /// Tip acceleration, mm/s².
    #[schema(value_type = crate::json::Xy)]
    pub tip_acceleration: [f64; 2],
    /// (`track`) Standard deviation of each joint's x and y, mm (n + 1
    /// joints, as `joints`): how sure the shape is.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Vec<crate::json::Xy>>)]
    pub joints_sd_mm: Option<Vec<[f64; 2]>>,
    /// (`track`) The identified profile `[b_1, .., b_p]`: curvature along
    /// the actuator is proportional to `1 + Σ b_j P_j(2s/L − 1)` (Legendre
    /// polynomials; all zero is a circular arc).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub profile: Option<Vec<f64>>,
}

/// A frame's shape: all of a [`FrameReport`] that the frame alone decides,
/// and so all that a live stream can send the moment it is solved.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FrameShape {
    /// Time, s.
    pub t: f64,
    /// Measured (or predicted) tip, mm.
    #[schema(value_type = crate::json::Xy)]
    pub target: [f64; 2],
    /// Tip regenerated from `angles`, mm: for `track`, the fitted tip.
    #[schema(value_type = crate::json::Xy)]
    pub tip: [f64; 2],
    /// `|tip − target|`, mm. For `track` on a noisy track this is mostly
    /// the measurement's noise, not an error of the shape.
    #[schema(minimum = 0)]
    pub residual: f64,
    /// `ok`, `unreachable`, `not_converged`, `at_max_deflection` or
    /// (`track`) `outlier`.
    pub status: FrameStatus,
    /// Iterations the method used (for `track`: the whole fit's
    /// Gauss-Newton iterations).
    pub iterations: u32,
    /// Absolute link angles θ_i from +x, rad (n values).
    pub angles: Vec<f64>,
    /// Relative joint angles q_i, rad (n values; q_1 at the clamp).
    pub joint_angles: Vec<f64>,
    /// Joint points from the clamp to the tip, mm (n + 1 points).
    #[schema(value_type = Vec<crate::json::Xy>)]
    pub joints: Vec<[f64; 2]>,
    /// Curvature at the inner joints, 1/mm (n − 1 values; + is
    /// counter-clockwise).
    pub curvature: Vec<f64>,
}

impl FrameShape {
    /// The shape of solution `f` of the frame at `t` aiming at `target`.
    pub fn of(chain: &Chain, t: f64, target: Point, f: &FrameSolution) -> Self {
        Self {
            t,
            target: xy(target),
            tip: xy(f.tip),
            residual: f.residual_mm,
            status: f.status,
            iterations: f.iterations,
            angles: f.angles.clone(),
            joint_angles: chain.joint_angles(&f.angles),
            joints: chain.joints(&f.angles).into_iter().map(xy).collect(),
            curvature: chain.curvature(&f.angles),
        }
    }
}

/// The shape report of a solved track: the document every front end and
/// the CLI return (its field names are public interface).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ShapeReport {
    /// The method's public name.
    pub method: Method,
    /// Number of links n.
    #[schema(minimum = 2, maximum = 256)]
    pub links: usize,
    /// Total length L, mm.
    pub length_mm: f64,
    /// Link lengths, base to tip, mm.
    pub link_lengths_mm: Vec<f64>,
    /// Per-axis RMS tip error (paper eqs. 16-17), mm.
    pub rms: Rms,
    /// Largest frame residual, mm.
    #[schema(minimum = 0)]
    pub max_residual_mm: f64,
    /// Frames per status.
    pub status_counts: StatusCounts,
    /// (`track`) Tip noise σ per coordinate, mm: estimated from the track
    /// or given. The tip RMS of a good fit is about this.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 0)]
    pub noise_mm: Option<f64>,
    /// (`track`) What the fit found about the track as a whole.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub track_fit: Option<TrackSummary>,
    /// The frames, in time order.
    pub frames: Vec<FrameReport>,
}

impl ShapeReport {
    /// Builds the report of a solved track at `times` with measured tips
    /// `targets`. Tip rates come from `tip_rates` when given, else from
    /// finite differences of the tips: the measured ones for the per-frame
    /// methods, the fitted (smooth) ones for `track`, whose angular rates
    /// are likewise derivatives of its fitted trajectory.
    pub fn build(
        chain: &Chain,
        times: &[f64],
        targets: &[Point],
        solution: &TrackSolution,
        tip_rates: Option<&TipRates>,
    ) -> Self {
        let frames = &solution.frames;
        let times = &times[..frames.len()];
        let targets = &targets[..frames.len()];
        let angles: Vec<Vec<f64>> = frames.iter().map(|f| f.angles.clone()).collect();
        let fd = rates::finite_difference_rates(times, &angles);
        let owned;
        let tip = match tip_rates {
            Some(r) => r,
            None => {
                let fitted: Vec<Point>;
                let source = if solution.fit.is_some() {
                    fitted = frames.iter().map(|f| f.tip).collect();
                    &fitted
                } else {
                    targets
                };
                let velocity = rates::derivative_points(times, source);
                let acceleration = rates::derivative_points(times, &velocity);
                owned = TipRates {
                    velocity,
                    acceleration,
                };
                &owned
            }
        };
        let jac = rates::jacobian_rates(chain, &angles, &tip.velocity, &tip.acceleration);
        let metrics = TipMetrics::measure(targets, frames);
        let frames = frames
            .iter()
            .enumerate()
            .map(|(k, f)| FrameReport {
                shape: FrameShape::of(chain, times[k], targets[k], f),
                angular_velocity: fd.velocity[k].clone(),
                angular_acceleration: fd.acceleration[k].clone(),
                angular_velocity_jacobian: jac.velocity[k].clone(),
                angular_acceleration_jacobian: jac.acceleration[k].clone(),
                tip_velocity: xy(tip.velocity[k]),
                tip_acceleration: xy(tip.acceleration[k]),
                joints_sd_mm: f
                    .fit
                    .as_ref()
                    .map(|fit| fit.joints_sd_mm.iter().copied().map(xy).collect()),
                profile: f.fit.as_ref().map(|fit| fit.parameters[1..].to_vec()),
            })
            .collect();
        Self {
            method: solution.method,
            links: chain.links(),
            length_mm: chain.length_mm(),
            link_lengths_mm: chain.lengths_mm().to_vec(),
            rms: metrics.rms,
            max_residual_mm: metrics.max_residual_mm,
            status_counts: metrics.status_counts,
            noise_mm: solution.fit.as_ref().map(|f| f.noise_mm),
            track_fit: solution.fit.clone(),
            frames,
        }
    }

    /// The report as CSV: one row per frame with the tip, residual, status
    /// and every absolute angle (`theta_1..theta_n`, rad).
    pub fn to_csv(&self) -> String {
        let mut out = String::from("t,target_x,target_y,tip_x,tip_y,residual_mm,status,iterations");
        for i in 1..=self.links {
            out.push_str(&format!(",theta_{i}"));
        }
        out.push('\n');
        for f in self.frames.iter().map(|f| &f.shape) {
            // `{:?}` is the shortest round-trip form, in exponent notation
            // for tiny residuals.
            out.push_str(&format!(
                "{:?},{:?},{:?},{:?},{:?},{:?},{},{}",
                f.t,
                f.target[0],
                f.target[1],
                f.tip[0],
                f.tip[1],
                f.residual,
                f.status.name(),
                f.iterations
            ));
            for a in &f.angles {
                out.push_str(&format!(",{a:?}"));
            }
            out.push('\n');
        }
        out
    }
}

fn xy(p: Point) -> [f64; 2] {
    [p.x, p.y]
}
