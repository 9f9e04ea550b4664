//! The shape report: everything a lab wants per frame, in one document.
//!
//! This is the JSON `eapshape solve` prints and the service returns; its
//! field names are part of the public interface (see the README).

use serde::{Deserialize, Serialize};

use crate::kinematics::{Chain, Point};
use crate::metrics::{Rms, StatusCounts, TipMetrics};
use crate::rates;
use crate::solver::{FrameSolution, FrameStatus, Method};

/// One solved frame with its derived quantities.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameReport {
    /// Time, s.
    pub t: f64,
    /// Measured (or predicted) tip, mm.
    pub target: [f64; 2],
    /// Tip regenerated from `angles`, mm.
    pub tip: [f64; 2],
    /// `|tip − target|`, mm.
    pub residual: f64,
    /// `ok`, `unreachable` or `not_converged`.
    pub status: FrameStatus,
    /// Iterations the method used.
    pub iterations: u32,
    /// Absolute link angles θ_i from +x, rad (n values).
    pub angles: Vec<f64>,
    /// Relative joint angles q_i, rad (n values; q_1 at the clamp).
    pub joint_angles: Vec<f64>,
    /// Joint points from the clamp to the tip, mm (n + 1 points).
    pub joints: Vec<[f64; 2]>,
    /// Curvature at the inner joints, 1/mm (n − 1 values; + is
    /// counter-clockwise).
    pub curvature: Vec<f64>,
    /// dθ_i/dt by finite differences, rad/s (n values).
    pub angular_velocity: Vec<f64>,
    /// dω_i/dt by finite differences, rad/s² (n values).
    pub angular_acceleration: Vec<f64>,
    /// ω by the Jacobian method, J⁺ · tip velocity, rad/s (n values).
    pub angular_velocity_jacobian: Vec<f64>,
    /// α by the Jacobian method, rad/s² (n values).
    pub angular_acceleration_jacobian: Vec<f64>,
    /// Tip velocity, mm/s.
    pub tip_velocity: [f64; 2],
    /// Tip acceleration, mm/s².
    pub tip_acceleration: [f64; 2],
}

/// A solved track.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShapeReport {
    /// The method's public name.
    pub method: Method,
    /// Number of links n.
    pub links: usize,
    /// Total length L, mm.
    pub length_mm: f64,
    /// Link lengths, base to tip, mm.
    pub link_lengths_mm: Vec<f64>,
    /// Per-axis RMS tip error (paper eqs. 16-17), mm.
    pub rms: Rms,
    /// Largest frame residual, mm.
    pub max_residual_mm: f64,
    /// Frames per status.
    pub status_counts: StatusCounts,
    /// The frames, in time order.
    pub frames: Vec<FrameReport>,
}

/// Tip velocity and acceleration at each frame, when known better than by
/// finite differences (the parametric model's analytic derivatives).
#[derive(Debug, Clone, PartialEq)]
pub struct TipRates {
    /// mm/s per frame.
    pub velocity: Vec<Point>,
    /// mm/s² per frame.
    pub acceleration: Vec<Point>,
}

impl ShapeReport {
    /// Builds the report of solved `frames` of a track at `times` with
    /// measured tips `targets`. Tip rates come from `tip_rates` when given,
    /// else from finite differences of the targets.
    pub fn build(
        chain: &Chain,
        method: Method,
        times: &[f64],
        targets: &[Point],
        frames: &[FrameSolution],
        tip_rates: Option<&TipRates>,
    ) -> Self {
        let times = &times[..frames.len()];
        let targets = &targets[..frames.len()];
        let angles: Vec<Vec<f64>> = frames.iter().map(|f| f.angles.clone()).collect();
        let fd = rates::finite_difference_rates(times, &angles);
        let owned;
        let tip = match tip_rates {
            Some(r) => r,
            None => {
                let velocity = rates::derivative_points(times, targets);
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
                t: times[k],
                target: xy(targets[k]),
                tip: xy(f.tip),
                residual: f.residual_mm,
                status: f.status,
                iterations: f.iterations,
                joint_angles: chain.joint_angles(&f.angles),
                joints: chain.joints(&f.angles).into_iter().map(xy).collect(),
                curvature: chain.curvature(&f.angles),
                angles: f.angles.clone(),
                angular_velocity: fd.velocity[k].clone(),
                angular_acceleration: fd.acceleration[k].clone(),
                angular_velocity_jacobian: jac.velocity[k].clone(),
                angular_acceleration_jacobian: jac.acceleration[k].clone(),
                tip_velocity: xy(tip.velocity[k]),
                tip_acceleration: xy(tip.acceleration[k]),
            })
            .collect();
        Self {
            method,
            links: chain.links(),
            length_mm: chain.length_mm(),
            link_lengths_mm: chain.lengths_mm().to_vec(),
            rms: metrics.rms,
            max_residual_mm: metrics.max_residual_mm,
            status_counts: metrics.status_counts,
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
        for f in &self.frames {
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
