//! Jobs as values: what a job is asked to solve ([`ResolvedJob`]), where it
//! is in its life ([`JobStatus`], [`Progress`]), and what it produced
//! ([`SolvedJob`]).
//!
//! These are the nouns every layer above the solvers shares — storage
//! stores them, the pool runs them, the service reports them — so they live
//! here, below all of those, and know nothing of SQL, threads or protocols.

use std::ops::Range;
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::accuracy::TipMetrics;
use crate::error::InputError;
use crate::kinematics::{Chain, Point};
use crate::rates::TipRates;
use crate::report::{FrameReport, ShapeReport};
use crate::solver::track::TrackSummary;
use crate::solver::{Method, SolveOptions, TrackSolution};
use crate::track::{TipTrack, TipTrackJson};

/// The life of a job.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum JobStatus {
    /// Stored, waiting for a worker.
    Queued,
    /// A worker holds its lease and is solving.
    Running,
    /// Solved; the result is stored.
    Succeeded,
    /// The solve could not run (the error says why).
    Failed,
    /// Cancelled by a client.
    Cancelled,
}

impl JobStatus {
    /// Every status, in life order.
    pub const ALL: [JobStatus; 5] = [
        JobStatus::Queued,
        JobStatus::Running,
        JobStatus::Succeeded,
        JobStatus::Failed,
        JobStatus::Cancelled,
    ];

    /// The stored and public name.
    pub fn name(self) -> &'static str {
        match self {
            JobStatus::Queued => "queued",
            JobStatus::Running => "running",
            JobStatus::Succeeded => "succeeded",
            JobStatus::Failed => "failed",
            JobStatus::Cancelled => "cancelled",
        }
    }

    /// True once the job can no longer change.
    pub fn is_final(self) -> bool {
        matches!(
            self,
            JobStatus::Succeeded | JobStatus::Failed | JobStatus::Cancelled
        )
    }
}

impl FromStr for JobStatus {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        JobStatus::ALL
            .into_iter()
            .find(|j| j.name() == s)
            .ok_or_else(|| format!("unknown job status \"{s}\"; expected queued, running, succeeded, failed or cancelled"))
    }
}

/// How far a job has come, in frames: what a client polling a long job
/// wants to see move.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, ToSchema)]
pub struct Progress {
    /// Frames solved.
    pub done: u64,
    /// Frames in all.
    pub total: u64,
}

/// A job as stored and as clients see it, without its (possibly large)
/// input.
#[derive(Debug, Clone, PartialEq, Serialize, ToSchema)]
#[schema(as = Job)]
pub struct JobInfo {
    /// UUID v7, time-ordered (listings page by it).
    pub id: String,
    /// queued, running, succeeded, failed, cancelled.
    pub status: JobStatus,
    /// Frames solved of all.
    pub progress: Progress,
    /// Why it failed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// `track` or `schedule`.
    #[schema(value_type = JobKind)]
    pub kind: String,
    /// The actuator it was submitted for, if any.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub actuator_id: Option<String>,
    /// ms since the epoch.
    pub created_at_ms: i64,
    /// ms since the epoch.
    pub updated_at_ms: i64,
}

/// `track` or `schedule`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum JobKind {
    /// A measured tip track.
    Track,
    /// A voltage step predicted by the actuator's model.
    Schedule,
}

impl JobKind {
    /// The stored name.
    pub fn name(self) -> &'static str {
        match self {
            JobKind::Track => "track",
            JobKind::Schedule => "schedule",
        }
    }
}

/// A job as stored and solved: everything resolved (the actuator's
/// geometry and defaults, a schedule's predicted track), nothing left to
/// look up, so a worker of any replica can solve it years later.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResolvedJob {
    /// What was asked for.
    pub kind: JobKind,
    /// The actuator, if any.
    pub actuator_id: Option<String>,
    /// The chain's link lengths, mm.
    pub link_lengths_mm: Vec<f64>,
    /// The method and its options.
    pub options: SolveOptions,
    /// The track to solve (measured, or predicted).
    pub track: TipTrackJson,
    /// Analytic tip rates of a predicted track.
    pub tip_rates: Option<StoredTipRates>,
    /// The step voltage of a prediction.
    pub voltage: Option<f64>,
    /// Whether a prediction extrapolated.
    pub extrapolated: bool,
}

/// Tip rates as a resolved job keeps them (plain pairs, for JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StoredTipRates {
    /// mm/s per frame.
    pub velocity: Vec<[f64; 2]>,
    /// mm/s² per frame.
    pub acceleration: Vec<[f64; 2]>,
}

/// A resolved job's values, checked and ready for the solver.
#[derive(Debug, Clone, PartialEq)]
pub struct JobInput {
    /// The chain.
    pub chain: Chain,
    /// The track.
    pub track: TipTrack,
    /// Analytic tip rates (a prediction's), if any.
    pub tip_rates: Option<TipRates>,
}

impl ResolvedJob {
    /// The chain, the track and the tip rates, ready to solve.
    pub fn input(&self) -> Result<JobInput, InputError> {
        let chain = Chain::from_lengths(self.link_lengths_mm.clone())?;
        let track = TipTrack::try_from(self.track.clone())?;
        let points = |v: &[[f64; 2]]| v.iter().map(|p| Point::new(p[0], p[1])).collect();
        let tip_rates = self.tip_rates.as_ref().map(|r| TipRates {
            velocity: points(&r.velocity),
            acceleration: points(&r.acceleration),
        });
        Ok(JobInput {
            chain,
            track,
            tip_rates,
        })
    }

    /// Number of frames.
    pub fn frames(&self) -> usize {
        self.track.t.len()
    }
}

/// What a solve produced, as it is stored: the input it answers and the
/// solver's raw answer, nothing derived. The report (joints, curvatures,
/// rates, accuracy) is rebuilt from it by [`SolvedJob::report`], by the
/// same code at solve time and at load time, so a stored result can never
/// disagree with itself.
#[derive(Debug, Clone, PartialEq)]
pub struct SolvedJob {
    /// The chain, the track and any analytic tip rates.
    pub input: JobInput,
    /// The solver's answer (possibly fewer frames than the track, if the
    /// solve was stopped).
    pub solution: TrackSolution,
}

impl SolvedJob {
    /// Reports of frames `keep` (indices into this solve's frames), their
    /// rates computed over every frame here. A solve that is a window of a
    /// longer one, holding [`crate::rates::REACH_FRAMES`] frames either side
    /// of `keep`, gives exactly the frames the whole solve's report has.
    pub fn frame_reports(&self, keep: Range<usize>) -> Vec<FrameReport> {
        let mut frames = self.report().frames;
        frames.truncate(keep.end);
        frames.drain(..keep.start.min(frames.len()));
        frames
    }

    /// The shape report of this solve.
    pub fn report(&self) -> ShapeReport {
        let track = &self.input.track;
        let targets: Vec<Point> = (0..track.len()).map(|k| track.point(k)).collect();
        ShapeReport::build(
            &self.input.chain,
            track.times(),
            &targets,
            &self.solution,
            self.input.tip_rates.as_ref(),
        )
    }
}

/// What a stored result says of its whole track, without the frames: what
/// heads the report of any range of them (the tip summary is always the
/// whole track's).
#[derive(Debug, Clone, PartialEq)]
pub struct ResultSummary {
    /// The method that ran.
    pub method: Method,
    /// The chain solved.
    pub chain: Chain,
    /// (`track`) What the fit found.
    pub fit: Option<TrackSummary>,
    /// Tip accuracy over every frame.
    pub metrics: TipMetrics,
    /// Frames in all.
    pub frames: usize,
}

impl ResultSummary {
    /// The summary of a solve.
    pub fn of(solved: &SolvedJob) -> Self {
        let track = &solved.input.track;
        let frames = &solved.solution.frames;
        let targets: Vec<Point> = (0..frames.len()).map(|k| track.point(k)).collect();
        Self {
            method: solved.solution.method,
            chain: solved.input.chain.clone(),
            fit: solved.solution.fit.clone(),
            metrics: TipMetrics::measure(&targets, frames),
            frames: frames.len(),
        }
    }

    /// The report of `frames` (some range of this result's) under this
    /// summary.
    pub fn report(&self, frames: Vec<FrameReport>) -> ShapeReport {
        ShapeReport {
            method: self.method,
            links: self.chain.links(),
            length_mm: self.chain.length_mm(),
            link_lengths_mm: self.chain.lengths_mm().to_vec(),
            rms: self.metrics.rms,
            max_residual_mm: self.metrics.max_residual_mm,
            status_counts: self.metrics.status_counts,
            noise_mm: self.fit.as_ref().map(|f| f.noise_mm),
            track_fit: self.fit.clone(),
            frames,
        }
    }
}
