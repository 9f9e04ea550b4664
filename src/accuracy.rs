//! Accuracy measures of a solved track (paper eqs. 16-17).

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::kinematics::Point;
use crate::solver::{FrameSolution, FrameStatus};

/// RMS tip error per axis (mm): `RMS_x = sqrt(mean_k (X_k − x_k)²)` between
/// the measured tip `X_k` and the tip `x_k` regenerated from the solved
/// angles; likewise y.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Rms {
    /// RMS error in x, mm.
    #[schema(minimum = 0)]
    pub x: f64,
    /// RMS error in y, mm.
    #[schema(minimum = 0)]
    pub y: f64,
}

/// How many frames ended in each status.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
pub struct StatusCounts {
    /// Frames whose tip was reached.
    pub ok: usize,
    /// Frames no admissible shape reaches.
    pub unreachable: usize,
    /// Frames the method gave up on.
    pub not_converged: usize,
    /// (`track`) Frames left out of the fit as tracking glitches.
    #[serde(default)]
    pub outlier: usize,
    /// Frames whose tip was reached only with the tip's deflection at its
    /// bound (`max_tip_deflection_rad`): an actuator curling further than
    /// the bound was met by a less bent shape.
    #[serde(default)]
    pub at_max_deflection: usize,
}

/// The tip-accuracy summary of a track.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TipMetrics {
    /// Per-axis RMS (eqs. 16-17).
    pub rms: Rms,
    /// The largest residual of any frame, mm.
    pub max_residual_mm: f64,
    /// Frames per status.
    pub status_counts: StatusCounts,
}

impl TipMetrics {
    /// Measures solved frames against their targets.
    pub fn measure(targets: &[Point], frames: &[FrameSolution]) -> Self {
        let count = frames.len().max(1) as f64;
        let (mut sx, mut sy, mut max_residual) = (0.0, 0.0, 0.0_f64);
        let mut status_counts = StatusCounts::default();
        for (target, frame) in targets.iter().zip(frames) {
            let d = target - frame.tip;
            sx += d.x * d.x;
            sy += d.y * d.y;
            max_residual = max_residual.max(frame.residual_mm);
            match frame.status {
                FrameStatus::Ok => status_counts.ok += 1,
                FrameStatus::Unreachable => status_counts.unreachable += 1,
                FrameStatus::NotConverged => status_counts.not_converged += 1,
                FrameStatus::Outlier => status_counts.outlier += 1,
                FrameStatus::AtMaxDeflection => status_counts.at_max_deflection += 1,
            }
        }
        Self {
            rms: Rms {
                x: (sx / count).sqrt(),
                y: (sy / count).sqrt(),
            },
            max_residual_mm: max_residual,
            status_counts,
        }
    }
}
