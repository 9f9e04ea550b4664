//! Inverse kinematics: from a tip track to whole shapes, frame by frame.
//!
//! Every method shares one result type, [`FrameSolution`], and one driver,
//! [`TrackSolver`], which carries the state a method needs from one frame to
//! the next (warm starts, the previous shape for adaptive bounds, the
//! open-loop Jacobian's memory). A bad frame never fails a track: it gets a
//! [`FrameStatus`] and the best shape the method could find.
//!
//! Methods (selectable by name, see [`Method`]):
//! - [`Method::AngleOpt`], the paper's constrained optimisation ([`angleopt`]);
//! - [`Method::Jacobian`], the paper's open-loop pseudo-inverse (eqs. 19-21);
//! - [`Method::JacobianDls`], closed-loop damped least squares;
//! - [`Method::Analytic2`], the closed-form two-link solution (eqs. 13-15);
//! - [`Method::ConstantCurvature`], the arc of length L nearest the tip.

pub mod angleopt;
pub mod closed_form;
pub mod constraints;
mod family;
pub mod jacobian;
mod qp;

use std::fmt;
use std::ops::ControlFlow;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::error::InputError;
use crate::kinematics::{Chain, Point};
use crate::track::TipTrack;

pub use angleopt::{AngleOpt, AngleOptOptions};
pub use constraints::{AdaptiveBounds, BendDirection, ConstraintOptions, LinearConstraints};

/// A tip residual at or below this (mm) counts as "the tip is reached".
pub const REACHED_MM: f64 = 1e-6;

/// An inverse-kinematics method, by its public name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum Method {
    /// `angleopt`: constrained optimisation with adaptive bounds.
    #[default]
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
    pub const ALL: [Method; 5] = [
        Method::AngleOpt,
        Method::Jacobian,
        Method::JacobianDls,
        Method::Analytic2,
        Method::ConstantCurvature,
    ];

    /// The public name (`angleopt`, `jacobian`, ...).
    pub fn name(self) -> &'static str {
        match self {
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
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FrameStatus {
    /// The tip was reached (within the tip tolerance) under every constraint.
    Ok,
    /// No admissible shape reaches the tip; the frame holds the closest one.
    Unreachable,
    /// The method stopped at its iteration limit before converging.
    NotConverged,
}

impl FrameStatus {
    /// The public name.
    pub fn name(self) -> &'static str {
        match self {
            FrameStatus::Ok => "ok",
            FrameStatus::Unreachable => "unreachable",
            FrameStatus::NotConverged => "not_converged",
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
        }
    }
}

/// Options of the baselines.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BaselineOptions {
    /// Damping λ of `jacobian-dls` (mm): larger is steadier near the
    /// straight, singular configuration, smaller converges faster.
    pub dls_damping_mm: f64,
    /// Iteration limit per frame of `jacobian-dls` and the curvature fit.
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
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SolveOptions {
    /// The method.
    pub method: Method,
    /// AngleOPT's options (ignored by the other methods).
    pub angleopt: AngleOptOptions,
    /// The baselines' options.
    pub baseline: BaselineOptions,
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
                "dls_damping_mm",
                format!(
                    "must be positive and finite, got {}",
                    self.baseline.dls_damping_mm
                ),
            ));
        }
        if self.baseline.max_iterations == 0 {
            return Err(InputError::invalid("max_iterations", "must be at least 1"));
        }
        self.angleopt.validate(chain)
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
            Method::AngleOpt => Inner::AngleOpt(Box::new(AngleOpt::new(chain, &options.angleopt)?)),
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

/// Solves a whole track. `on_frame(done, total)` is called after every
/// frame; returning `ControlFlow::Break(())` stops between frames (a
/// cancelled job) and the frames solved so far are returned.
pub fn solve_track(
    chain: &Chain,
    track: &TipTrack,
    options: &SolveOptions,
    mut on_frame: impl FnMut(usize, usize) -> ControlFlow<()>,
) -> Result<Vec<FrameSolution>, InputError> {
    let mut solver = TrackSolver::new(chain, options)?;
    let total = track.len();
    let mut frames = Vec::with_capacity(total);
    for k in 0..total {
        frames.push(solver.solve_frame(track.times()[k], track.point(k)));
        if on_frame(k + 1, total).is_break() {
            break;
        }
    }
    Ok(frames)
}
