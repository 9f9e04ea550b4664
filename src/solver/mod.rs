//! Inverse kinematics: from a tip track to whole shapes, frame by frame.
//!
//! Every method shares one result type, [`FrameSolution`], and one driver,
//! [`TrackSolver`], which carries the state a method needs from one frame to
//! the next (warm starts, the previous shape for adaptive bounds, the
//! open-loop Jacobian's memory). A bad frame never fails a track: it gets a
//! [`FrameStatus`] and the best shape the method could find.
//!
//! Methods (selectable by name, see [`Method`]):
//! - [`Method::Track`], the default: every frame fitted at once, with the
//!   noise, the prior's strength and the outliers taken from the track
//!   itself ([`track`]); short tracks fall back to AngleOPT;
//! - [`Method::AngleOpt`], the paper's constrained optimisation ([`angleopt`]);
//! - [`Method::Jacobian`], the paper's open-loop pseudo-inverse (eqs. 19-21);
//! - [`Method::JacobianDls`], closed-loop damped least squares;
//! - [`Method::Analytic2`], the closed-form two-link solution (eqs. 13-15);
//! - [`Method::ConstantCurvature`], the arc of length L nearest the tip.

mod active_set;
pub mod angleopt;
mod banded;
mod cholesky;
pub mod closed_form;
pub mod constraints;
mod family;
pub mod jacobian;
mod qp;
mod search;
pub mod smoothing;
pub mod track;

use std::fmt;
use std::ops::ControlFlow;
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::error::InputError;
use crate::kinematics::{Chain, Point};
use crate::track::TipTrack;

pub use angleopt::{AngleOpt, AngleOptOptions};
pub use constraints::{AdaptiveBounds, BendDirection, ConstraintOptions, LinearConstraints};
pub use track::TrackOptions;

/// A tip residual at or below this (mm) counts as "the tip is reached".
pub const REACHED_MM: f64 = 1e-6;

/// `aᵀb` of two slices (of the shorter's length), summed in order: the one
/// dot product the solvers' flat-slice algebra shares.
pub(crate) fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Backtracking along a Newton step towards a tip: the first trial at
/// `scale` = 1, ½, ¼, … (no smaller than `floor`) whose tip residual is
/// shorter than `current_mm`, with that residual; `None` when none is.
/// `at(scale)` makes the trial and its residual. The one step-halving rule
/// of the families' Newton iterations onto a tip (the linear-curvature
/// family's `reach`, the track fit's conditioning on a noise-free tip).
pub(crate) fn halved_until_closer<T>(
    current_mm: f64,
    floor: f64,
    mut at: impl FnMut(f64) -> (T, Point),
) -> Option<(T, Point)> {
    let mut scale = 1.0;
    loop {
        let (trial, r) = at(scale);
        if r.norm() < current_mm {
            return Some((trial, r));
        }
        scale *= 0.5;
        if scale < floor {
            return None;
        }
    }
}

/// `y += a x` over the shorter slice's length, the solvers' one axpy. The
/// loop runs over two slices cut to one length, so the compiler drops the
/// bounds checks and vectorises it (a zip of the two had cost a third more
/// instructions in the Cholesky factorisation).
#[inline(always)]
pub(crate) fn axpy(y: &mut [f64], a: f64, x: &[f64]) {
    let n = y.len().min(x.len());
    let (y, x) = (&mut y[..n], &x[..n]);
    for i in 0..n {
        y[i] += a * x[i];
    }
}

/// An inverse-kinematics method, by its public name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
pub enum Method {
    /// `track`: the whole track fitted at once (see [`track`]); tracks of
    /// fewer than [`TrackOptions::min_frames`] frames run `angleopt`.
    #[default]
    #[serde(rename = "track")]
    Track,
    /// `angleopt`: constrained optimisation with adaptive bounds, frame by
    /// frame.
    #[serde(rename = "angleopt")]
    AngleOpt,
    /// `jacobian`: the paper's open-loop pseudo-inverse, drift and all.
    #[serde(rename = "jacobian")]
    Jacobian,
    /// `jacobian-dls`: closed-loop damped least squares.
    #[serde(rename = "jacobian-dls")]
    JacobianDls,
    /// `analytic2`: closed-form two-link IK; needs exactly 2 links.
    #[serde(rename = "analytic2")]
    Analytic2,
    /// `constant-curvature`: the arc of length L whose tip is nearest.
    #[serde(rename = "constant-curvature")]
    ConstantCurvature,
}

impl Method {
    /// Every method, in the order the docs list them.
    pub const ALL: [Method; 6] = [
        Method::Track,
        Method::AngleOpt,
        Method::Jacobian,
        Method::JacobianDls,
        Method::Analytic2,
        Method::ConstantCurvature,
    ];

    /// The public name (`angleopt`, `jacobian`, ...).
    pub fn name(self) -> &'static str {
        match self {
            Method::Track => "track",
            Method::AngleOpt => "angleopt",
            Method::Jacobian => "jacobian",
            Method::JacobianDls => "jacobian-dls",
            Method::Analytic2 => "analytic2",
            Method::ConstantCurvature => "constant-curvature",
        }
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Method {
    type Err = InputError;
    fn from_str(s: &str) -> Result<Self, InputError> {
        Method::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| {
                let names: Vec<_> = Method::ALL.iter().map(|m| m.name()).collect();
                InputError::invalid(
                    "method",
                    format!(
                        "unknown method \"{s}\"; expected one of {}",
                        names.join(", ")
                    ),
                )
            })
    }
}

/// How a frame ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum FrameStatus {
    /// The tip was reached (within the tip tolerance) under every constraint.
    Ok,
    /// No admissible shape reaches the tip; the frame holds the closest one.
    Unreachable,
    /// The method stopped at its iteration limit before converging.
    NotConverged,
    /// (`track`) The measured tip is not explained by a smooth motion plus
    /// the track's noise (a tracking glitch): the frame was left out of the
    /// fit and its shape comes from its neighbours through the model.
    Outlier,
    /// The tip was reached (for `track`: fitted) only with the tip's
    /// deflection at its bound, `max_tip_deflection_rad`: the bound shaped
    /// this frame. An actuator that curls further than the bound is met by
    /// another, less bent shape, so a lab whose actuator can curl that far
    /// raises the bound. `unreachable`, `not_converged` and `outlier` say
    /// more and take precedence.
    AtMaxDeflection,
}

impl FrameStatus {
    /// The public name.
    pub fn name(self) -> &'static str {
        match self {
            FrameStatus::Ok => "ok",
            FrameStatus::Unreachable => "unreachable",
            FrameStatus::NotConverged => "not_converged",
            FrameStatus::Outlier => "outlier",
            FrameStatus::AtMaxDeflection => "at_max_deflection",
        }
    }
}

/// The solved shape of one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameSolution {
    /// Absolute link angles θ (rad, from +x).
    pub angles: Vec<f64>,
    /// The tip regenerated from `angles` by forward kinematics (mm).
    pub tip: Point,
    /// Distance from `tip` to the target (mm).
    pub residual_mm: f64,
    /// Iterations the method used on this frame.
    pub iterations: u32,
    /// How the frame ended.
    pub status: FrameStatus,
    /// What the `track` method knows beyond the shape; `None` for the
    /// per-frame methods.
    pub fit: Option<FrameFit>,
}

/// A `track` frame's fitted parameters and their uncertainty.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameFit {
    /// `[α, b_1, .., b_p]`: the tip deflection (rad) and the profile
    /// coefficients (see [`track`]).
    pub parameters: Vec<f64>,
    /// Standard deviation of each joint's x and y (n + 1 joints), mm.
    pub joints_sd_mm: Vec<Point>,
}

/// A solved track: the method that ran, its frames, and (for `track`)
/// what the fit found about the track as a whole.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackSolution {
    /// The method that ran (`angleopt` when `track` fell back).
    pub method: Method,
    /// The frames, in time order (fewer than the track's when stopped).
    pub frames: Vec<FrameSolution>,
    /// The `track` method's summary.
    pub fit: Option<track::TrackSummary>,
}

/// Where a solve is, at a point where it may be stopped: `done` of `total`
/// frames, and the frames solved so far (the per-frame methods add one a
/// call; `track` gives them all at once when its last pass ends, and only
/// progress before that).
#[derive(Debug)]
pub struct Checkpoint<'a> {
    /// Frames done (for `track`, the share of its passes done, in frames).
    pub done: usize,
    /// Frames in the track.
    pub total: usize,
    /// Every frame solved so far.
    pub frames: &'a [FrameSolution],
}

impl FrameSolution {
    /// A solution for `angles`, with the tip and residual recomputed so they
    /// can never disagree with the angles.
    pub fn new(
        chain: &Chain,
        angles: Vec<f64>,
        target: Point,
        iterations: u32,
        status: FrameStatus,
    ) -> Self {
        let tip = chain.tip(&angles);
        Self {
            residual_mm: (tip - target).norm(),
            tip,
            angles,
            iterations,
            status,
            fit: None,
        }
    }
}

/// Options of the baselines.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct BaselineOptions {
    /// Damping λ of `jacobian-dls` (mm): larger is steadier near the
    /// straight, singular configuration, smaller converges faster.
    #[schema(exclusive_minimum = 0)]
    pub dls_damping_mm: f64,
    /// Iteration limit per frame of `jacobian-dls` and the curvature fit.
    #[schema(minimum = 1, maximum = 10000)]
    pub max_iterations: u32,
}

impl Default for BaselineOptions {
    fn default() -> Self {
        Self {
            dls_damping_mm: 0.5,
            max_iterations: 200,
        }
    }
}

/// Everything that selects and tunes a method.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct SolveOptions {
    /// The method.
    pub method: Method,
    /// AngleOPT's options (ignored by the other methods).
    pub angleopt: AngleOptOptions,
    /// The baselines' options.
    pub baseline: BaselineOptions,
    /// The `track` method's options (its constraints are AngleOPT's).
    pub track: TrackOptions,
}

impl SolveOptions {
    /// Checks the options against a chain.
    pub fn validate(&self, chain: &Chain) -> Result<(), InputError> {
        if self.method == Method::Analytic2 && chain.links() != 2 {
            return Err(InputError::invalid(
                "method",
                format!(
                    "analytic2 is the closed-form two-link solution and needs links = 2, got {}",
                    chain.links()
                ),
            ));
        }
        if !(self.baseline.dls_damping_mm.is_finite() && self.baseline.dls_damping_mm > 0.0) {
            return Err(InputError::invalid(
                "baseline.dls_damping_mm",
                format!(
                    "must be positive and finite, got {}",
                    self.baseline.dls_damping_mm
                ),
            ));
        }
        if !(1..=angleopt::MAX_ITERATIONS).contains(&self.baseline.max_iterations) {
            return Err(InputError::invalid(
                "baseline.max_iterations",
                format!(
                    "must be 1 to {}, got {}",
                    angleopt::MAX_ITERATIONS,
                    self.baseline.max_iterations
                ),
            ));
        }
        // Named as in a request: `track_options.noise_mm`, `angleopt.…`.
        self.track
            .validate()
            .map_err(|e| e.within("track_options"))?;
        self.angleopt
            .validate(chain)
            .map_err(|e| e.within("angleopt"))
    }
}

/// A method with its per-track state; feed it frames in time order.
pub struct TrackSolver {
    chain: Chain,
    inner: Inner,
}

enum Inner {
    AngleOpt(Box<AngleOpt>),
    Jacobian(jacobian::OpenLoop),
    Dls(jacobian::DampedLeastSquares),
    Analytic2,
    ConstantCurvature(closed_form::ConstantCurvature),
}

impl TrackSolver {
    /// Validates the options and prepares the method.
    pub fn new(chain: &Chain, options: &SolveOptions) -> Result<Self, InputError> {
        options.validate(chain)?;
        let inner = match options.method {
            // `track` frame by frame is its fallback, AngleOPT.
            Method::Track | Method::AngleOpt => {
                Inner::AngleOpt(Box::new(AngleOpt::new(chain, &options.angleopt)?))
            }
            Method::Jacobian => Inner::Jacobian(jacobian::OpenLoop::new(chain)),
            Method::JacobianDls => Inner::Dls(jacobian::DampedLeastSquares::new(
                chain,
                options.baseline.dls_damping_mm,
                options.baseline.max_iterations,
            )),
            Method::Analytic2 => Inner::Analytic2,
            Method::ConstantCurvature => Inner::ConstantCurvature(
                closed_form::ConstantCurvature::new(chain, options.baseline.max_iterations),
            ),
        };
        Ok(Self {
            chain: chain.clone(),
            inner,
        })
    }

    /// The chain being solved.
    pub fn chain(&self) -> &Chain {
        &self.chain
    }

    /// Solves the next frame, at time `t_s`, for the measured tip `target`.
    pub fn solve_frame(&mut self, t_s: f64, target: Point) -> FrameSolution {
        match &mut self.inner {
            Inner::AngleOpt(a) => a.solve_frame(t_s, target),
            Inner::Jacobian(j) => j.solve_frame(target),
            Inner::Dls(j) => j.solve_frame(target),
            Inner::Analytic2 => closed_form::analytic2(&self.chain, target),
            Inner::ConstantCurvature(c) => c.solve_frame(target),
        }
    }
}

/// A solve that may have been stopped, and why.
#[derive(Debug, Clone, PartialEq)]
pub struct Solved<S> {
    /// The frames solved (all of them unless stopped).
    pub solution: TrackSolution,
    /// Why the solve stopped early: the reason the callback gave.
    pub stopped: Option<S>,
}

/// [`solve_track`] with a callback that stops the solve with a reason of
/// its own (a cancelled job, a shutdown), returned with the frames solved
/// so far.
pub fn solve_track_until<S>(
    chain: &Chain,
    track: &TipTrack,
    options: &SolveOptions,
    mut on_checkpoint: impl FnMut(Checkpoint<'_>) -> ControlFlow<S>,
) -> Result<Solved<S>, InputError> {
    let mut stopped = None;
    let solution = solve_track(chain, track, options, |c| match on_checkpoint(c) {
        ControlFlow::Continue(()) => ControlFlow::Continue(()),
        ControlFlow::Break(reason) => {
            stopped = Some(reason);
            ControlFlow::Break(())
        }
    })?;
    Ok(Solved { solution, stopped })
}

/// Solves a whole track. `on_checkpoint` is called as the solve goes on
/// (after every frame for the per-frame methods, between passes for
/// `track`); returning `ControlFlow::Break(())` stops it (a cancelled job)
/// and the frames solved so far are returned. A `track` solve that cannot
/// fit the track jointly (see [`track`]) runs frame by frame, as a short
/// track does, and the solution's `method` says so.
pub fn solve_track(
    chain: &Chain,
    track: &TipTrack,
    options: &SolveOptions,
    mut on_checkpoint: impl FnMut(Checkpoint<'_>) -> ControlFlow<()>,
) -> Result<TrackSolution, InputError> {
    options.validate(chain)?;
    track.check_scale(chain.length_mm())?;
    if options.method == Method::Track && track.len() >= options.track.min_frames {
        if let Some(solution) = track::solve(chain, track, options, &mut on_checkpoint) {
            return Ok(solution);
        }
    }
    let method = match options.method {
        Method::Track => Method::AngleOpt,
        m => m,
    };
    let mut solver = TrackSolver::new(chain, options)?;
    let total = track.len();
    let mut frames = Vec::with_capacity(total);
    for k in 0..total {
        frames.push(solver.solve_frame(track.times()[k], track.point(k)));
        let progress = Checkpoint {
            done: k + 1,
            total,
            frames: &frames,
        };
        if on_checkpoint(progress).is_break() {
            break;
        }
    }
    Ok(TrackSolution {
        method,
        frames,
        fit: None,
    })
}
