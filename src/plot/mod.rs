//! Pictures of results: the paper's figures as SVG, drawn with `plotters`.
//!
//! People judge a shape estimate by looking at it, so a finished job can be
//! drawn five ways ([`PlotKind`]): its shapes over time on the actuator
//! (Figs. 7-10), the tip's x(t) and y(t), the joint angles, the angular
//! rates by both methods (Figs. 13-14), and for a calibrated actuator its
//! voltage model against the calibration tracks (Figs. 11-12).
//!
//! Pure: frames in, SVG text out. A result of any length is drawn from a
//! bounded sample of its frames ([`Sampler`]), so a picture of a
//! million-frame job is as small and as quick as one of a thousand frames;
//! the caption says how many frames are drawn.

mod draw;
mod job;
mod model;

use std::str::FromStr;

use crate::accuracy::Rms;
use crate::error::InputError;
use crate::report::{FrameReport, ShapeReport};
use crate::solver::{FrameStatus, Method};

pub use model::render_model;

/// Shapes drawn at most in a `shapes` picture (every k-th frame, plus the
/// last): more hide each other.
pub const MAX_SHAPES: usize = 25;

/// Points per time series at most (every k-th frame): about one per pixel
/// of a picture's width.
pub const MAX_POINTS: usize = 1500;

/// Flagged frames (outlier, unreachable, not converged, at the
/// tip-deflection bound) marked at most.
pub const MAX_MARKED: usize = 500;

/// What to draw.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlotKind {
    /// The chain at every k-th frame, coloured by time, over the measured
    /// and the model's tip paths.
    Shapes,
    /// Measured and model tip x(t) and y(t).
    Tip,
    /// The joint angles q_i(t), one line per link.
    Angles,
    /// Angular velocity and acceleration per link, finite differences
    /// against the Jacobian method.
    Rates,
    /// An actuator's voltage model: calibration tracks and fitted quintics.
    Model,
}

impl PlotKind {
    /// Every kind, in the order the README and the viewer show them.
    pub const ALL: [PlotKind; 5] = [
        PlotKind::Shapes,
        PlotKind::Tip,
        PlotKind::Angles,
        PlotKind::Rates,
        PlotKind::Model,
    ];

    /// The kinds drawn from a job's result (all but `model`).
    pub const OF_JOBS: [PlotKind; 4] = [
        PlotKind::Shapes,
        PlotKind::Tip,
        PlotKind::Angles,
        PlotKind::Rates,
    ];

    /// The public name (`shapes`, ...; the file is `NAME.svg`).
    pub fn name(self) -> &'static str {
        match self {
            PlotKind::Shapes => "shapes",
            PlotKind::Tip => "tip",
            PlotKind::Angles => "angles",
            PlotKind::Rates => "rates",
            PlotKind::Model => "model",
        }
    }
}

impl FromStr for PlotKind {
    type Err = InputError;

    fn from_str(s: &str) -> Result<Self, InputError> {
        PlotKind::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| {
                InputError::invalid(
                    "kind",
                    format!(
                        "unknown plot kind {s:?}; the kinds are {}",
                        PlotKind::ALL.map(PlotKind::name).join(", ")
                    ),
                )
            })
    }
}

/// Which frames of a track of `total` a picture draws: every
/// `series_stride`-th for the time series, every `shape_stride`-th for the
/// shapes, the last always, and every flagged frame up to [`MAX_MARKED`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sampler {
    total: usize,
    series_stride: usize,
    shape_stride: usize,
}

impl Sampler {
    /// The sample of a track of `total` frames.
    pub fn new(total: usize) -> Self {
        Self {
            total,
            series_stride: total.div_ceil(MAX_POINTS).max(1),
            shape_stride: total.saturating_sub(1).div_ceil(MAX_SHAPES - 1).max(1),
        }
    }

    /// Whether frame `index` is drawn in the time series.
    pub fn in_series(&self, index: usize) -> bool {
        index % self.series_stride == 0 || index + 1 == self.total
    }

    /// Whether frame `index` is drawn as a shape.
    pub fn is_shape(&self, index: usize) -> bool {
        index % self.shape_stride == 0 || index + 1 == self.total
    }

    /// Whether a picture may draw frame `index` ending in `status`: as a
    /// point of the series, as a shape, or as a flagged frame (those are
    /// capped at [`MAX_MARKED`] by [`JobPlot::push`], which counts them).
    pub fn keeps(&self, index: usize, status: FrameStatus) -> bool {
        status != FrameStatus::Ok || self.in_series(index) || self.is_shape(index)
    }
}

/// A result as a picture needs it: its summary and a sample of its frames
/// (gathered with [`JobPlot::push`] while the frames stream past, so it
/// never holds more than a few thousand).
#[derive(Debug, Clone)]
pub struct JobPlot {
    /// The method that ran.
    pub method: Method,
    /// Links n.
    pub links: usize,
    /// Per-axis tip RMS over every frame, mm.
    pub rms: Rms,
    /// (`track`) The tip noise σ, mm.
    pub noise_mm: Option<f64>,
    /// Frames in all.
    pub total: usize,
    sampler: Sampler,
    /// The frames kept, with their indices, in order.
    frames: Vec<(usize, FrameReport)>,
    marked: usize,
}

impl JobPlot {
    /// An empty sample of a result of `total` frames.
    pub fn new(
        method: Method,
        links: usize,
        rms: Rms,
        noise_mm: Option<f64>,
        total: usize,
    ) -> Self {
        Self {
            method,
            links,
            rms,
            noise_mm,
            total,
            sampler: Sampler::new(total),
            frames: Vec::new(),
            marked: 0,
        }
    }

    /// The sample of a whole report (the CLI's input).
    pub fn of_report(report: &ShapeReport) -> Self {
        let mut plot = Self::new(
            report.method,
            report.links,
            report.rms,
            report.noise_mm,
            report.frames.len(),
        );
        for (k, frame) in report.frames.iter().enumerate() {
            plot.push(k, frame);
        }
        plot
    }

    /// Offers frame `index`; it is kept if the picture draws it. Frames
    /// must come in order.
    pub fn push(&mut self, index: usize, frame: &FrameReport) {
        let sampled = self.sampler.in_series(index) || self.sampler.is_shape(index);
        let flagged = frame.shape.status != FrameStatus::Ok && self.marked < MAX_MARKED;
        self.marked += usize::from(flagged);
        if sampled || flagged {
            self.frames.push((index, frame.clone()));
        }
    }

    /// Which frames this picture draws (for a caller that thins frames
    /// before offering them).
    pub fn sampler(&self) -> Sampler {
        self.sampler
    }

    /// The frames of the time series.
    fn series(&self) -> impl Iterator<Item = &FrameReport> {
        self.frames
            .iter()
            .filter(|(k, _)| self.sampler.in_series(*k))
            .map(|(_, f)| f)
    }

    /// The frames drawn as shapes.
    fn shapes(&self) -> impl Iterator<Item = &FrameReport> {
        self.frames
            .iter()
            .filter(|(k, _)| self.sampler.is_shape(*k))
            .map(|(_, f)| f)
    }

    /// The flagged frames kept.
    fn flagged(&self) -> impl Iterator<Item = &FrameReport> {
        self.frames
            .iter()
            .map(|(_, f)| f)
            .filter(|f| f.shape.status != FrameStatus::Ok)
    }

    /// The picture of `kind` (any kind but `model`, which is an actuator's).
    pub fn render(&self, kind: PlotKind) -> Result<String, PlotError> {
        match kind {
            PlotKind::Shapes => job::shapes(self),
            PlotKind::Tip => job::tip(self),
            PlotKind::Angles => job::angles(self),
            PlotKind::Rates => job::rates(self),
            PlotKind::Model => Err(PlotError::Kind(
                "model is drawn from an actuator's voltage model, not from a job".into(),
            )),
        }
    }
}

/// Why a picture could not be drawn.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The kind does not apply to what was given.
    #[error("{0}")]
    Kind(String),
    /// There is nothing to draw.
    #[error("{0}")]
    Empty(String),
    /// The drawing library failed (a bug: SVG text cannot fail to write).
    #[error("drawing failed: {0}")]
    Draw(String),
}
