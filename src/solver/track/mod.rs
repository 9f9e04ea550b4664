//! The `track` method: every frame of a noisy tip track fitted at once.
//!
//! # Why not frame by frame
//!
//! Per frame, two tip coordinates fix a two-parameter shape exactly, noise
//! included: 0.05 mm of camera noise becomes 0.1-0.2 mm of shape error and
//! angular velocities that are mostly noise. Across a track, though, the
//! *profile* of the bend (how curvature is spread along the actuator)
//! changes slowly while the noise is independent from frame to frame; so
//! the profile is identified from the whole track and each frame's
//! amplitude from its own tip and its neighbours.
//!
//! # The model
//!
//! Frame `k`'s curvature along `u = s / L` is
//!
//! ```text
//! κ_k(s) = (α_k / L) · (1 + Σ_j b_kj P_j(2u − 1)),   j = 1..p
//! ```
//!
//! with `P_j` the Legendre polynomials (`p = 2` by default: curvature
//! quadratic in s, which holds arcs, tapers, tip loads and gravity). `α_k`
//! is the tip's deflection (rad), the frame's **amplitude**; `b_k` is its
//! **profile** (dimensionless: the `P_j` have zero mean, so `α / L` is the
//! mean curvature). Link `i`'s angle is `θ_i = π/2 + ∫₀^{s_i} κ ds` at its
//! midpoint, integrated exactly.
//!
//! Everything is fitted to all tips at once: the MAP estimate of
//!
//! ```text
//! ½ Σ_k w_k ‖z_k − tip(α_k, b_k)‖² / σ²
//!   + ½ λ_α Σ_m c_m (D²α)_m²                 amplitude: cubic-spline prior
//!   + ½ λ_b Σ_m ‖b_{m+1} − b_m‖² / h_m        profile: random walk (drift)
//!   + ½ λ_s Σ_k Σ_{j≥2} b_kj² + ½ Σ_k ‖b_k‖²   beyond-linear shrinkage, unit scale
//! ```
//!
//! `D²` is the second divided difference over (any) time steps and `c_m` the
//! time it covers: the amplitude moves smoothly; the profile is shared by
//! the track and drifts only as far as the data demand; the quadratic term
//! is kept only where the track supports it; and the unit prior on `b` is
//! the scale the monotone-deflection constraint allows (see
//! `evidence::PROFILE_RIDGE`). The unknowns couple neighbouring frames only, so
//! Gauss-Newton's normal equations are banded (half-bandwidth `2 (p + 1)`):
//! every solve is `O(frames)`, no `frames × frames` matrix exists.
//!
//! # Choosing the prior's strength from the data
//!
//! `λ_α`, `λ_b`, `λ_s` and the fit's `σ` (never below the tip smoother's
//! noise estimate, [`super::smoothing`], or the user's, nor below the
//! noise-free level [`NOISE_FREE_PER_LENGTH`]; on a track the smoother
//! read as noise-free, this σ is the noise where the fit's residuals hold
//! noise, see `NOISE_SEEN_RATIO`) maximise the
//! **marginal likelihood** of the tips, in its Laplace approximation at the
//! MAP (the improper amplitude prior handled as in REML):
//!
//! ```text
//! log p(z | λ) ≈ −Φ(û) − ½ log det H(û) + ½ log det⁺ P(λ) − n_data log σ
//! ```
//!
//! with `H` the Gauss-Newton matrix and `P` the prior precision. Its
//! stationary point is found by MacKay's fixed point (`λ ← γ / uᵀQu`, `γ`
//! the number of parameters that prior still determines), alternated with
//! Gauss-Newton steps and accelerated by Aitken extrapolation: each round is
//! one banded factorisation and the band of its inverse, no grid over λ.
//! The priors are stated per unit of time, so their strength does not
//! depend on the sampling: on a long track it is chosen on an evenly
//! decimated copy of at most [`SELECTION_FRAMES`] frames and then used for
//! the whole. A unit test checks that the fixed point is a maximum of the
//! Laplace evidence. Where the misfit it ends at lies along the shapes'
//! tip path (motion the fit did not follow, not noise), it is run once
//! more from each frame's own tip, and the mode of decisively higher
//! evidence kept. Where it ends with one profile for the whole track and a
//! σ far above the tips' noise, it is run once more from the same start
//! with the shapes at the MAP of every round's weights (`evidence::Pace`),
//! and again the mode of decisively higher evidence kept.
//!
//! # Outliers and uncertainty
//!
//! Frames whose residual exceeds the outlier radius (`≈ 5.26 σ`, see
//! [`super::smoothing`]) get weight 0 and are refitted from the model: the
//! prior interpolates them from their neighbours. One whose tip the shapes
//! reach (within that radius) at an amplitude between its neighbours' is
//! motion caught mid-step, not a glitch: it takes the amplitude nearest
//! its tip, keeps the interpolated profile and, conservatively, the
//! interpolated uncertainty. The posterior covariance of each frame's
//! parameters is a diagonal block of `H⁻¹`, read off the
//! band of the inverse; mapped through the joints' Jacobian it gives each
//! joint's standard deviation.
//!
//! # Where the parts are
//!
//! `family` is the shape family (each frame's angles, tip and Jacobian
//! from its parameters); `evidence` the posterior above, its MAP by
//! Gauss-Newton and its weights by the evidence; this module runs the two
//! passes (weights on a decimated copy, then the whole track) and turns the
//! fit into frames: constraints, outliers, noise-free tips, uncertainty.

use std::ops::ControlFlow;

use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::angleopt::Finish;
use super::constraints::{self, BendDirection, FrameConstraints};
use super::smoothing::{self, TipSmoothing};
use super::{
    halved_until_closer, AngleOpt, AngleOptOptions, Checkpoint, FrameFit, FrameSolution,
    FrameStatus, Method, SolveOptions, TrackSolution, REACHED_MM,
};
use crate::error::InputError;
use crate::kinematics::{arc_turn_rad, Chain, Point};
use crate::track::TipTrack;

mod evidence;
mod family;

pub use evidence::Smoothing;
use evidence::{Chosen, Pace, Problem, MAX_ITERATIONS};
pub use family::ProfileFamily;

/// The `track` method's options.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct TrackOptions {
    /// The tip noise σ per coordinate (mm), when known; `null` (default)
    /// estimates it from the track (from its smoothing-spline residuals,
    /// or the shape fit's where the spline interpolates them).
    #[schema(minimum = 0)]
    pub noise_mm: Option<f64>,
    /// Profile terms `p` beyond the uniform bend: 1 is a linear curvature
    /// profile, 2 (default) a quadratic one, at most 4.
    #[schema(minimum = 1, maximum = 4)]
    pub profile_terms: usize,
    /// Tracks with fewer frames run per-frame `angleopt` instead (the noise
    /// and the prior cannot be estimated from a handful of frames).
    #[schema(minimum = 8)]
    pub min_frames: usize,
}

impl Default for TrackOptions {
    fn default() -> Self {
        Self {
            noise_mm: None,
            profile_terms: 2,
            min_frames: 12,
        }
    }
}

impl TrackOptions {
    /// Checks the options.
    pub fn validate(&self) -> Result<(), InputError> {
        if let Some(s) = self.noise_mm {
            if !(s.is_finite() && s >= 0.0) {
                return Err(InputError::invalid(
                    "noise_mm",
                    format!("must be a finite noise level ≥ 0 mm, got {s}"),
                ));
            }
        }
        if !(1..=MAX_PROFILE_TERMS).contains(&self.profile_terms) {
            return Err(InputError::invalid(
                "profile_terms",
                format!(
                    "must be 1 to {MAX_PROFILE_TERMS}, got {}",
                    self.profile_terms
                ),
            ));
        }
        if self.min_frames < 8 {
            return Err(InputError::invalid(
                "min_frames",
                format!(
                    "must be at least 8 (the noise needs frames to be estimated), got {}",
                    self.min_frames
                ),
            ));
        }
        Ok(())
    }
}

/// What the `track` method found about a track as a whole.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct TrackSummary {
    /// Tip noise σ per coordinate, mm (estimated, or the user's).
    pub noise_mm: f64,
    /// `estimated` or `given`.
    pub noise_source: NoiseSource,
    /// Tip noise σ per coordinate the track's own tips show, mm (the tip
    /// smoother's estimate), whether or not σ was given: beside a given
    /// `noise_mm`, what the track says of it. (Where σ is estimated,
    /// `noise_mm` is this or, where the joint fit saw noise the smoother
    /// missed, the fit's reading.) `null` only on results stored before
    /// the field was reported.
    pub tips_noise_mm: Option<f64>,
    /// `noise_mm` split between the axes, `[σ_x, σ_y]` mm, as the fit
    /// weighed them (their root mean square is `noise_mm`): equal where
    /// the track cannot tell the axes' noise apart. `null` only on
    /// results stored before the field was reported.
    #[schema(value_type = Option<crate::json::Xy>)]
    pub noise_xy_mm: Option<[f64; 2]>,
    /// σ the shape fit used, mm: `noise_mm`, or the shape family's own
    /// misfit where that is larger (on a noise-free track, its model
    /// error).
    pub fit_sigma_mm: f64,
    /// `λ_α`, the amplitude's smoothness (time in median steps).
    pub amplitude_smoothing: f64,
    /// `λ_b`, the profile's drift prior.
    pub profile_smoothing: f64,
    /// `λ_s`, the shrinkage of the profile terms beyond the linear one.
    pub shape_smoothing: f64,
    /// Profile terms `p`.
    pub profile_terms: usize,
    /// Frames left out as outliers.
    pub outliers: usize,
    /// Frames weighed by their own, higher, local noise: a burst of noise
    /// (motion blur, a flicker of the light), see the README.
    pub burst_frames: usize,
    /// Frames whose fitted shape broke a constraint and gave way to an
    /// admissible one (the smoothest through its tip).
    pub projected: usize,
    /// Gauss-Newton iterations over all passes.
    pub iterations: u32,
}

/// Where a track's noise level came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum NoiseSource {
    /// From the track's smoothing-spline residuals, or, where the spline
    /// interpolated the tips and the shape fit's residuals are white, from
    /// those.
    Estimated,
    /// From the options.
    Given,
}

/// Solves a track with the `track` method (options already validated,
/// at least [`TrackOptions::min_frames`] frames). `None` when the track
/// cannot be fitted jointly (its tips cannot be smoothed: see
/// [`smoothing::smooth_tips`]); the caller then solves it frame by frame.
pub(crate) fn solve(
    chain: &Chain,
    track: &TipTrack,
    options: &SolveOptions,
    mut on_checkpoint: impl FnMut(Checkpoint<'_>) -> ControlFlow<()>,
) -> Option<TrackSolution> {
    let total = track.len();
    let stopped = || TrackSolution {
        method: Method::Track,
        frames: Vec::new(),
        fit: None,
    };
    let z: Vec<Point> = (0..total).map(|k| track.point(k)).collect();
    let given = options.track.noise_mm;
    let tips = smoothing::smooth_tips(
        track.times(),
        track.xs(),
        track.ys(),
        chain.length_mm(),
        given,
    )?;
    let fit = fit_track(
        chain,
        track.times(),
        &z,
        &tips,
        given.is_none(),
        options.track.profile_terms,
        |(done, passes)| {
            on_checkpoint(Checkpoint {
                done: done * total / passes,
                total,
                frames: &[],
            })
        },
    );
    let Some(fit) = fit else {
        return Some(stopped());
    };

    // Every AngleOPT constraint on every output frame: a fitted shape that
    // breaks one gives way to the smoothest admissible shape through its
    // tip (on a noise-free track the measured one, met to rounding; else
    // the fitted one, an estimate, met to first order; where none reaches
    // it, the one whose tip comes closest): AngleOPT's own answer for that
    // tip. Where its SQPs do not settle, the admissible shape nearest the
    // fitted angles.
    let c = &options.angleopt.constraints;
    let user_rows = constraints::user_rows(c);
    let mut projected = 0;
    let mut sign = -1.0;
    let mut frames: Vec<FrameSolution> = Vec::with_capacity(total);
    let outliers = fit.frames.iter().filter(|f| f.outlier).count();
    // AngleOPT for the exact problem, made when a frame first needs it.
    let mut smoothest: Option<Option<AngleOpt>> = None;
    let exact = || {
        let options = AngleOptOptions {
            tip_tolerance_mm: 0.0,
            temporal_weight: Some(0.0),
            ..options.angleopt.clone()
        };
        AngleOpt::new(chain, &options).ok()
    };
    for (k, f) in fit.frames.into_iter().enumerate() {
        sign = match c.bend {
            BendDirection::Clockwise => -1.0,
            BendDirection::CounterClockwise => 1.0,
            BendDirection::Auto if f.parameters[0] < 0.0 => -1.0,
            BendDirection::Auto if f.parameters[0] > 0.0 => 1.0,
            BendDirection::Auto => sign,
        };
        let previous = frames
            .last()
            .map(|p| (p.angles.as_slice(), track.times()[k] - track.times()[k - 1]));
        let set = FrameConstraints::for_frame(chain, c, sign, previous, user_rows.as_ref());
        let mut angles = f.angles;
        if set.violation(&angles) > 1e-12 {
            let (tip, finish) = if fit.noise_free && !f.outlier {
                (z[k], Finish::Settled)
            } else {
                (chain.tip(&angles), Finish::FirstAdmissible)
            };
            let onto = smoothest
                .get_or_insert_with(exact)
                .as_ref()
                .and_then(|a| a.smoothest_through(tip, &angles, &set, finish))
                .filter(|a| set.violation(a) <= 1e-9);
            let nearest = || set.nearest(&angles).map(|x| x.as_slice().to_vec());
            if let Some(a) = onto.or_else(nearest) {
                angles = a;
                projected += 1;
            }
        }
        let mut solution = FrameSolution::new(chain, angles, z[k], fit.iterations, FrameStatus::Ok);
        // On a noisy track the residual is the noise; on a noise-free one a
        // tip the shapes cannot meet is unreachable, as for AngleOPT.
        if f.outlier {
            solution.status = FrameStatus::Outlier;
        } else if fit.noise_free && solution.residual_mm > REACHED_MM {
            solution.status = FrameStatus::Unreachable;
        } else if c.at_max_deflection(&solution.angles) {
            solution.status = FrameStatus::AtMaxDeflection;
        }
        solution.fit = Some(FrameFit {
            parameters: f.parameters,
            joints_sd_mm: f.joints_sd_mm,
        });
        frames.push(solution);
    }
    let progress = Checkpoint {
        done: total,
        total,
        frames: &frames,
    };
    if on_checkpoint(progress).is_break() {
        return Some(stopped());
    }
    let summary = TrackSummary {
        noise_mm: fit.noise_mm,
        noise_source: if fit.noise_estimated {
            NoiseSource::Estimated
        } else {
            NoiseSource::Given
        },
        tips_noise_mm: Some(fit.tips_noise_mm),
        noise_xy_mm: Some(per_axis(fit.noise_mm, fit.axis_ratio)),
        fit_sigma_mm: fit.smoothing.sigma_mm,
        amplitude_smoothing: fit.smoothing.amplitude,
        profile_smoothing: fit.smoothing.profile,
        shape_smoothing: fit.smoothing.shape,
        profile_terms: fit.profile_terms,
        outliers,
        burst_frames: fit.burst_frames,
        projected,
        iterations: fit.iterations,
    };
    Some(TrackSolution {
        method: Method::Track,
        frames,
        fit: Some(summary),
    })
}

/// A root mean square noise per coordinate `sigma_mm` split into
/// `[σ_x, σ_y]` with `σ_y / σ_x = ratio`.
fn per_axis(sigma_mm: f64, ratio: f64) -> [f64; 2] {
    let x = sigma_mm * (2.0 / (1.0 + ratio * ratio)).sqrt();
    [x, ratio * x]
}

/// Largest number of frames the prior's strength is chosen on; longer
/// tracks are decimated evenly for the choice (not for the fit).
pub const SELECTION_FRAMES: usize = 600;

/// Largest number of profile terms (curvature up to degree 4 in s).
pub const MAX_PROFILE_TERMS: usize = 4;
/// One frame of the fit.
#[derive(Debug, Clone, PartialEq)]
pub struct FittedFrame {
    /// `[α, b_1, .., b_p]`.
    pub parameters: Vec<f64>,
    /// Link angles of the fitted shape.
    pub angles: Vec<f64>,
    /// Standard deviation of each joint's x and y (n + 1 joints), mm.
    pub joints_sd_mm: Vec<Point>,
    /// Whether the frame was left out as an outlier.
    pub outlier: bool,
}

/// The joint fit of a whole track: every frame's shape parameters with
/// their uncertainties, and what the fit learnt about the track.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackFit {
    /// The frames, in time order.
    pub frames: Vec<FittedFrame>,
    /// Tip noise σ used (estimated or given), mm.
    pub noise_mm: f64,
    /// Whether `noise_mm` was estimated from the track.
    pub noise_estimated: bool,
    /// The tip smoother's estimate of the noise, given σ or not, mm.
    pub tips_noise_mm: f64,
    /// The σ_y / σ_x the tips' axes were weighed by (1: alike).
    pub axis_ratio: f64,
    /// Frames weighed by a burst's local noise ([`burst_weights`]).
    pub burst_frames: usize,
    /// The prior strengths chosen.
    pub smoothing: Smoothing,
    /// Gauss-Newton iterations over all passes.
    pub iterations: u32,
    /// Profile terms `p`.
    pub profile_terms: usize,
    /// Whether the track was taken as noise-free (its shapes then meet
    /// their tips exactly).
    pub noise_free: bool,
}
/// Where a fit is, for progress reports: `(done, total)` in passes.
pub type FitProgress = (usize, usize);

/// Below this tip noise (per mm of actuator: 0.2 µm on 20 mm, far below
/// any camera) a track is taken as noise-free, and each fitted shape is
/// conditioned on its tip exactly.
pub const NOISE_FREE_PER_LENGTH: f64 = 1e-5;

/// A noise-free track's fitted σ counts as noise the tip smoother missed
/// only above this multiple of the noise-free level (below it the evidence's
/// σ sits at its floor, and what little it finds is rounding).
const UNSEEN_NOISE_FACTOR: f64 = 2.0;

/// The von Neumann ratio below which a fit's residuals count as smooth
/// (model error) rather than white (noise), see [`misfit_like_noise`].
/// White residuals give about 1; the family's misfit on clean tracks is
/// near 0 in time order or in amplitude order (figures in
/// docs/accuracy-history.md). For white Gaussian residuals the ratio's
/// spread is 0.25 on 12 frames (the fewest `track` fits) and 0.14 on 40,
/// and it falls below 0.5 on 1.3 % of 12-frame tracks and under 0.1 % from
/// 20 frames (simulated). (Whether a track read as noise-free holds
/// noise is asked at the lower [`NOISE_SEEN_RATIO`].)
const WHITE_RATIO: f64 = 0.5;

/// How far below 1, in units of `1 / √frames`, the von Neumann ratio of
/// white noise ([`misfit_whiteness`], the smaller of two orders) falls
/// once in a thousand draws: simulated (Gaussian residuals in two
/// coordinates, trimmed as [`von_neumann_ratio`] trims), the 0.1 %
/// quantile is 0.35 on 12 frames, 0.64 on 40, 0.71 on 81, 0.82 on 200,
/// 0.89 on 600 and 0.945 on 2,000, within 0.07 of `1 − 2.5 / √frames`
/// everywhere and within 0.01 from 40 frames.
const WHITE_SPREAD: f64 = 2.5;

/// The least von Neumann ratio at which a held profile's misfit on
/// `frames` frames counts as white, so that no second run of the
/// evidence's fixed point starts (`fit_track`): [`WHITE_RATIO`], or, where
/// white noise spreads less, the ratio it falls below once in a thousand
/// draws ([`WHITE_SPREAD`]). That gate errs towards the second run, since
/// a false alarm costs a run and a miss the drift: with the fixed 0.5 a
/// fast sine whose profile drifts, filmed at 2 frames a second, kept its
/// profile held at a misfit of ratio 0.52 on 81 frames, where the floor
/// is 0.72 (white noise's 0.1 % quantile 0.71), and read the held profile's
/// misfit, 0.072 mm, as its noise (0.108 mm from the truth; 0.043 with
/// the second run, on one of 12 noise draws).
fn white_misfit_floor(frames: usize) -> f64 {
    WHITE_RATIO.max(1.0 - WHITE_SPREAD / (frames.max(1) as f64).sqrt())
}

/// The von Neumann ratio above which a misfit the tip smoother did not
/// see holds noise, for a track read as noise-free (see `fit_track`): half
/// [`WHITE_RATIO`], as the two mistakes differ in cost. Taken for noise, a
/// clean track's model error leaves its tips unmet by about that error;
/// taken for model error, noise of 0.05 mm had every shape conditioned on
/// its noisy tip, 0.13 mm from the truth (a 2.5 s sine at 2 frames a
/// second whose misfit's ratio was 0.48). The family's misfit on every
/// clean track of the tests and the unseen-track sweep is at most 0.15.
const NOISE_SEEN_RATIO: f64 = 0.25;

/// The amplitude weight the evidence starts from where it is run from each
/// frame's own tip: loose enough that the first steps follow the tips
/// (the weights then move to their fixed point).
const LOOSE_AMPLITUDE: f64 = 1e-6;

/// How much higher (nats) the evidence of the mode reached from each
/// frame's own tip must be to replace the one reached from the smoothed
/// tips: odds of e¹⁰ ≈ 2·10⁴, far beyond the evidence's own rounding and
/// the small shifts a second start finds on ordinary tracks (0.4 nats on
/// the noisy taper); on the tracks it is for, hundreds.
const DECISIVE_EVIDENCE: f64 = 10.0;

/// Another run of the evidence's fixed point on the same problem, to
/// compare with the mode the first one reached.
struct Run {
    /// Where the shapes start.
    u: Vec<f64>,
    /// Where the weights start.
    start: Smoothing,
    /// The least σ the fit may take.
    sigma_floor: f64,
    /// How far the shapes go between two updates of the weights.
    pace: Pace,
}

impl Run {
    /// Runs to where the weights settle (adding its Gauss-Newton steps to
    /// `iterations`): that mode, where its Laplace evidence is over
    /// [`DECISIVE_EVIDENCE`] above that of `current` (its shapes and
    /// weights).
    fn decisive(
        mut self,
        problem: &Problem,
        current: (&[f64], Smoothing),
        iterations: &mut u32,
    ) -> Option<(Vec<f64>, Chosen)> {
        let chosen = problem.fit_hyper(&mut self.u, self.start, self.sigma_floor, 50, self.pace);
        *iterations += chosen.iterations;
        let gain = problem.log_evidence_at(&self.u, chosen.smoothing)
            - problem.log_evidence_at(current.0, current.1);
        (gain > DECISIVE_EVIDENCE).then_some((self.u, chosen))
    }
}

/// How many standard errors of two noise estimates' log ratio the fit's σ
/// must lie above the tips' noise for [`misfit_beyond_noise`]. The check
/// only decides whether a second run of the evidence's fixed point is
/// worth its cost (the evidence then decides which run is kept), so a
/// false alarm costs time, not accuracy.
const NOISE_AGREEMENT: f64 = 3.0;

/// Whether the fit's σ (`fit_mm`) exceeds the tips' noise `noise_mm` by
/// more than two estimates of one noise level differ, on `kept` frames.
/// Each is a mean square of about `2 · kept` residual coordinates, so the
/// log of its square spreads by `√(1 / kept)` (a noise level the user
/// gave spreads by nothing); the test is [`NOISE_AGREEMENT`] of their
/// combined spread. (The smoother's robust estimate spreads more than a
/// mean square: this errs towards running the check.)
fn misfit_beyond_noise(fit_mm: f64, noise_mm: f64, kept: usize, noise_estimated: bool) -> bool {
    let estimates = if noise_estimated { 2.0 } else { 1.0 };
    let spread = (estimates / kept.max(1) as f64).sqrt();
    2.0 * (fit_mm / noise_mm).ln() > NOISE_AGREEMENT * spread
}

/// Whether the fit's residuals at the kept frames, `z_k − tip(u_k)`, are
/// noise rather than the family's model error. Noise is independent from
/// frame to frame, so its residuals are white in any order of the frames;
/// model error is a smooth function of the frame's shape, so its residuals
/// are smooth in time (where the motion is, at the frame rate) or in the
/// amplitude (where the profile holds still, however fast the motion).
/// Smoothness is measured by the von Neumann ratio, half the mean squared
/// difference of successive residuals over their mean square (trimmed,
/// [`von_neumann_ratio`]): about 1 for white residuals, near 0 for smooth
/// ones. The misfit is noise when both orders give at least
/// [`WHITE_RATIO`] (their smaller ratio is [`misfit_whiteness`]).
fn misfit_like_noise(family: &ProfileFamily, u: &[f64], z: &[Point], outlier: &[bool]) -> bool {
    misfit_whiteness(family, u, z, outlier) >= WHITE_RATIO
}

/// The smaller of the fit's residuals' two von Neumann ratios, in time
/// order and in amplitude order (see [`misfit_like_noise`]): about 1 for
/// white residuals, near 0 where either order finds them smooth.
fn misfit_whiteness(family: &ProfileFamily, u: &[f64], z: &[Point], outlier: &[bool]) -> f64 {
    let m = family.parameters();
    let kept: Vec<usize> = (0..z.len()).filter(|&k| !outlier[k]).collect();
    let residual: Vec<Point> = kept
        .iter()
        .map(|&k| z[k] - family.tip(&u[k * m..(k + 1) * m]))
        .collect();
    let mut by_amplitude: Vec<usize> = (0..kept.len()).collect();
    by_amplitude.sort_by(|&a, &b| u[kept[a] * m].total_cmp(&u[kept[b] * m]));
    let by_time: Vec<usize> = (0..kept.len()).collect();
    von_neumann_ratio(&residual, &by_time).min(von_neumann_ratio(&residual, &by_amplitude))
}

/// The fit's σ (`fit_mm`, its misfit's mean square over the residual
/// degrees of freedom) made robust: the median absolute residual
/// coordinate at the kept frames, scaled to a Gaussian's σ (× 1.4826) and
/// by the same degrees of freedom (`fit_mm` over the residuals' root mean
/// square). A few glitches the flags let through move it little, where
/// the mean square takes in their squares whole (six 0.3-0.6 mm glitches
/// on 81 frames: 0.080 mm against a 0.052 mm draw). On a long track
/// `fit_mm` is the decimated copy's (where the weights were chosen), whose
/// priors leave fewer residual degrees of freedom per datum than the whole
/// track's: the scale then errs high, by the few per cent that copy's
/// degrees-of-freedom correction amounts to.
fn robust_misfit_sigma(
    family: &ProfileFamily,
    u: &[f64],
    z: &[Point],
    outlier: &[bool],
    fit_mm: f64,
) -> f64 {
    let m = family.parameters();
    let mut components: Vec<f64> = (0..z.len())
        .filter(|&k| !outlier[k])
        .flat_map(|k| {
            let r = z[k] - family.tip(&u[k * m..(k + 1) * m]);
            [r.x.abs(), r.y.abs()]
        })
        .collect();
    let rms =
        (components.iter().map(|c| c * c).sum::<f64>() / components.len().max(1) as f64).sqrt();
    if rms == 0.0 {
        return fit_mm;
    }
    let middle = components.len() / 2;
    let median = *components.select_nth_unstable_by(middle, f64::total_cmp).1;
    1.4826 * median * fit_mm / rms
}

/// Frames on either side of a frame in the window its local noise is read
/// over ([`burst_weights`]).
const BURST_HALF_WINDOW: usize = 5;

/// The chance that a track of steady white noise shows a burst anywhere
/// ([`burst_weights`]): shared among its windows, so a long track is not
/// the likelier to fire by chance.
const BURST_FALSE_ALARM: f64 = 1e-3;

/// The standard normal deviate beyond which a tail of probability `p`
/// lies (Abramowitz & Stegun 26.2.23; within 4.5e-4 for p ≤ 0.5).
fn normal_tail_deviate(p: f64) -> f64 {
    let t = (-2.0 * p.ln()).sqrt();
    t - (2.515517 + 0.802853 * t + 0.010328 * t * t)
        / (1.0 + 1.432788 * t + 0.189269 * t * t + 0.001308 * t * t * t)
}

/// The upper `z` quantile of `χ²_w / w` (Wilson-Hilferty).
fn chi2_mean_quantile(w: f64, z: f64) -> f64 {
    let a = 2.0 / (9.0 * w);
    (1.0 - a + z * a.sqrt()).powi(3)
}

/// Each frame's weight where the noise comes in bursts (motion blur over
/// a few seconds, a flicker of the light): 1, or where the tips about a
/// frame scatter far more than the track's do, the other frames' mean
/// square over theirs (`σ² / σ_k²`); `None` where no frame's do.
///
/// Read off the fitted shapes' residuals across the tip path: motion the
/// fit did not follow (a step of the drive) lies along it, noise goes
/// every way. A frame's local level is the mean square over
/// [`BURST_HALF_WINDOW`] frames each side, and it counts where that lies
/// beyond the track's mean square at its `χ²` quantile for
/// [`BURST_FALSE_ALARM`] shared among the track's windows, and the
/// run of such frames has white residuals (a von Neumann ratio of at
/// least [`NOISE_SEEN_RATIO`]: slow noise, correlated from frame to
/// frame, varies in level as much, and stays smooth). Its weight is the
/// mean square of the other frames over its local one.
fn burst_weights(
    family: &ProfileFamily,
    u: &[f64],
    z: &[Point],
    outlier: &[bool],
) -> Option<Vec<f64>> {
    let m = family.parameters();
    let n = z.len();
    let mut jac = vec![0.0; 2 * m];
    let across: Vec<Option<f64>> = (0..n)
        .map(|k| {
            (!outlier[k]).then(|| {
                let tip = family.tip_and_jacobian(&u[k * m..(k + 1) * m], &mut jac);
                let along = Point::new(jac[0], jac[m]);
                let r = z[k] - tip;
                let norm = along.norm();
                if norm > 0.0 {
                    (r.y * along.x - r.x * along.y) / norm
                } else {
                    r.norm() / std::f64::consts::SQRT_2
                }
            })
        })
        .collect();
    let mean_square = |values: &mut dyn Iterator<Item = f64>| {
        let (sum, count) = values.fold((0.0, 0usize), |(s, c), v| (s + v * v, c + 1));
        (sum / count.max(1) as f64, count)
    };
    let (track, used) = mean_square(&mut across.iter().flatten().copied());
    if used < 4 * BURST_HALF_WINDOW || track.sqrt() <= NOISE_FREE_PER_LENGTH * family.length_mm() {
        return None;
    }
    // Running sums of the squares and of the frames in use, for each
    // window's mean square.
    let mut sums = vec![(0.0, 0usize); n + 1];
    for k in 0..n {
        let (square, used) = across[k].map_or((0.0, 0), |a| (a * a, 1));
        sums[k + 1] = (sums[k].0 + square, sums[k].1 + used);
    }
    let windows = (used as f64 / (2 * BURST_HALF_WINDOW + 1) as f64).max(1.0);
    let deviate = normal_tail_deviate(BURST_FALSE_ALARM / windows);
    let mut local: Vec<Option<f64>> = (0..n)
        .map(|k| {
            let (a, b) = (
                k.saturating_sub(BURST_HALF_WINDOW),
                (k + BURST_HALF_WINDOW + 1).min(n),
            );
            let count = sums[b].1 - sums[a].1;
            let level = (sums[b].0 - sums[a].0) / count.max(1) as f64;
            let beyond = !outlier[k]
                && count > BURST_HALF_WINDOW
                && level > track * chi2_mean_quantile(count as f64, deviate);
            beyond.then_some(level)
        })
        .collect();
    let mut k = 0;
    while k < n {
        if local[k].is_none() {
            k += 1;
            continue;
        }
        let start = k;
        while k < n && (local[k].is_some() || outlier[k]) {
            k += 1;
        }
        let run: Vec<f64> = (start..k).filter_map(|j| across[j]).collect();
        let (square, _) = mean_square(&mut run.iter().copied());
        let (steps, _) = mean_square(&mut run.windows(2).map(|w| w[1] - w[0]));
        if square == 0.0 || 0.5 * steps / square < NOISE_SEEN_RATIO {
            local[start..k].fill(None);
        }
    }
    if local.iter().all(Option::is_none) {
        return None;
    }
    let (rest, _) = mean_square(
        &mut (0..n)
            .filter(|&k| local[k].is_none())
            .filter_map(|k| across[k]),
    );
    Some(
        local
            .iter()
            .map(|l| l.map_or(1.0, |level| (rest / level).min(1.0)))
            .collect(),
    )
}

/// Half the mean squared difference of successive `values` in `order`
/// over their mean square, each mean without its largest tenth (not
/// centred: a constant offset is as smooth as model error gets). About 1
/// for white Gaussian residuals, whose squares and successive differences'
/// squares are `σ² χ²₂` and `2 σ² χ²₂`, trimmed alike; near 0 for smooth
/// ones. Trimmed, so that a glitch no one flagged (two differences and one
/// square) does not make a smooth misfit look white; by a tenth, not to
/// the median, which would triple the spread (simulated, 12 white
/// frames: 0.25 trimmed, 0.48 by medians). 0 for fewer than two values or
/// none non-zero.
fn von_neumann_ratio(values: &[Point], order: &[usize]) -> f64 {
    if order.len() < 2 {
        return 0.0;
    }
    let square = trimmed_mean(order.iter().map(|&i| values[i].norm_squared()).collect());
    if square == 0.0 {
        return 0.0;
    }
    let successive = trimmed_mean(
        order
            .windows(2)
            .map(|w| (values[w[1]] - values[w[0]]).norm_squared())
            .collect(),
    );
    0.5 * successive / square
}

/// The mean of `values` (not empty) without their largest tenth.
fn trimmed_mean(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    let kept = values.len() - values.len() / 10;
    values[..kept].iter().sum::<f64>() / kept as f64
}

/// Fits a whole track. `tips` is the tip smoother's result for the same
/// track (noise, outliers, a start); `on_pass` is called between
/// Gauss-Newton iterations and may stop the fit (`None` then).
pub fn fit_track(
    chain: &Chain,
    t: &[f64],
    z: &[Point],
    tips: &TipSmoothing,
    noise_estimated: bool,
    profile_terms: usize,
    mut on_pass: impl FnMut(FitProgress) -> ControlFlow<()>,
) -> Option<TrackFit> {
    let family = ProfileFamily::new(chain, profile_terms);
    let m = family.parameters();
    let n = t.len();
    let length = chain.length_mm();
    let unit = smoothing::median_step(t);
    let times: Vec<f64> = t.iter().map(|v| v / unit).collect();
    let outlier = tips.outlier.clone();
    let weights: Vec<f64> = outlier.iter().map(|&o| if o { 0.0 } else { 1.0 }).collect();

    // Start: the arc through each smoothed tip (its chord makes half the
    // tip's deflection with +y), straight profile.
    let arcs_through = |points: &mut dyn Iterator<Item = &Point>| -> Vec<f64> {
        let mut u = Vec::with_capacity(n * m);
        for p in points {
            u.push(arc_turn_rad(*p));
            u.extend(std::iter::repeat_n(0.0, m - 1));
        }
        u
    };
    let mut u = arcs_through(&mut tips.smoothed.iter());
    // The fit's σ never goes below the tips' noise, nor below the level at
    // which a track counts as noise-free: there the shapes are fitted as
    // smoothly as at that level and then conditioned on each tip exactly,
    // rather than bending model error into the profile.
    // Initial hyperparameters: the tip smoother's λ carried over (x ≈ α L / 2
    // near neutral; both in units of the median step); the profile's
    // priors of unit scale.
    let level = NOISE_FREE_PER_LENGTH * length;
    let sigma0 = tips.sigma_mm.max(level);
    let start_at = |sigma_mm: f64| Smoothing {
        amplitude: (tips.lambda * (0.5 * length).powi(2) / (sigma_mm * sigma_mm)).max(1e-12),
        profile: 1.0,
        shape: 1.0,
        sigma_mm,
    };
    let mut s = start_at(sigma0);

    let total_passes = 4;
    let mut pass = 0;
    let mut iterations = 0;
    let mut progress = |pass: usize| on_pass((pass.min(total_passes - 1), total_passes));
    if progress(pass).is_break() {
        return None;
    }

    // Choose the hyperparameters on the track (decimated when long).
    let stride = n.div_ceil(SELECTION_FRAMES).max(1);
    let pick: Vec<usize> = (0..n).step_by(stride).collect();
    let sub_times: Vec<f64> = pick.iter().map(|&k| times[k]).collect();
    let sub_outlier: Vec<bool> = pick.iter().map(|&k| outlier[k]).collect();
    let mut sub = Problem::new(
        &family,
        &sub_times,
        pick.iter().map(|&k| z[k]).collect(),
        pick.iter().map(|&k| weights[k]).collect(),
    );
    let mut us: Vec<f64> = pick
        .iter()
        .flat_map(|&k| u[k * m..(k + 1) * m].to_vec())
        .collect();
    // Where the fixed point starts, for a run at the other pace (below).
    let start_u = us.clone();
    // A second run of the fixed point, from where the first stopped, when
    // that one did not settle within its rounds. The choice is passes 1
    // and 2 of the four either way.
    let mut map = None;
    for run in 1..=2 {
        let chosen = sub.fit_hyper(&mut us, s, sigma0, 50, Pace::Together);
        s = chosen.smoothing;
        iterations += chosen.iterations;
        if progress(run).is_break() {
            return None;
        }
        if chosen.map.is_some() {
            map = chosen.map;
            break;
        }
    }
    // The fit's σ exceeds the tips' noise only by the family's model
    // error. Where it does by far more than two estimates of one noise
    // level differ, the profile is held constant and the misfit is not
    // white (see `misfit_like_noise`: model error a drifting profile might
    // take), a transient of the fixed point may have taken the drift
    // weight to its limit, where it stays (see `Pace`). On a profile
    // growing from uniform to a distributed load's, the shapes one step
    // after the quadratic term's weight jumped to its limit read as
    // σ = 0.36 mm, and the fit ended with one profile for the whole track
    // at σ = 0.077 mm, the tips' noise 0.045 (0.169 mm from the truth,
    // per-frame AngleOPT 0.107). The fixed point is then run again from the
    // same start with the shapes at the MAP of every round's weights, and
    // that mode kept where its evidence is decisively higher (there by 36
    // nats: 0.062 mm). Where the held profile leaves a white misfit, only
    // noise is left for a drift to explain, and no second run starts (a
    // drive that jumps every frame, whose smoother takes its motion for
    // noise, had paid for one that could not help). White here is what
    // white noise on that many frames gives but once in a thousand draws
    // ([`white_misfit_floor`]), not the fixed [`WHITE_RATIO`]: a false
    // alarm costs a run, a miss the drift.
    //
    // A track the smoother read as noise-free (a motion too fast for its
    // frame rate, which it interpolates) has no noise level to compare
    // with: there the misfit is unexplained beyond the level at which the
    // fit itself sees noise, and the second run starts at the fit's σ,
    // since the first one's start, the noise-free level, was no estimate
    // of it. On a fast sine whose profile drifts (8 frames a period),
    // the first run started there held the profile at σ = 0.083 mm on two
    // noise draws of four, 0.085 mm from the truth; started at that σ, the
    // fixed point finds the drifting profile, 26-32 nats higher.
    let kept = pick.iter().filter(|&&k| weights[k] > 0.0).count();
    let smoother_saw_noise = tips.sigma_mm > level;
    let unexplained = if smoother_saw_noise {
        misfit_beyond_noise(s.sigma_mm, tips.sigma_mm, kept, noise_estimated)
    } else {
        noise_estimated && s.sigma_mm > UNSEEN_NOISE_FACTOR * level
    };
    if unexplained
        && s.profile_held()
        && misfit_whiteness(&family, &us, sub.tips(), &sub_outlier) < white_misfit_floor(kept)
    {
        let guess_mm = if smoother_saw_noise {
            tips.sigma_mm
        } else {
            s.sigma_mm
        };
        let run = Run {
            u: start_u,
            start: start_at(guess_mm),
            sigma_floor: sigma0,
            pace: Pace::ShapesFirst,
        };
        if let Some((alternative, chosen)) = run.decisive(&sub, (&us, s), &mut iterations) {
            us = alternative;
            s = chosen.smoothing;
            map = chosen.map;
        }
        if progress(2).is_break() {
            return None;
        }
    }
    // A drive that moves the tip to a new level at every frame (a
    // pseudo-random test signal whose response is faster than the frame
    // interval) is white in time: the tip smoother takes the motion for
    // noise (1.7 mm on such a track), and the evidence, never below that σ,
    // keeps one shape for every frame. But noise scatters the tips about
    // the shapes' tip path in every direction, and motion moves them along
    // it; where the misfit lies along the path, the evidence is also run
    // from the other end, each frame's arc through its own tip and σ at
    // the noise-free level, and that mode kept where its evidence is
    // decisively higher. Then the smoother's σ says nothing.
    //
    // A σ the user gave says what the smoother cannot, but its λ, which
    // the first run starts from, is the same: where that took the motion
    // for noise, or (a motion too fast for its frame rate) interpolated
    // it, the first run at the given σ ended in the mode of one shape for
    // every frame (fit σ 3.1 mm on a sine of period 2.5 s at 2 frames a
    // second, 2.1 mm from the truth, against 0.023 with σ estimated; 1.5
    // mm on a level every frame). The run from each frame's own tip is
    // tried there too, at the given σ.
    let own_floor = if noise_estimated { level } else { sigma0 };
    let mut from_own_tips = false;
    if sub.misfit_along_path(map.as_ref(), &us) {
        let run = Run {
            u: arcs_through(&mut pick.iter().map(|&k| &z[k])),
            start: Smoothing {
                amplitude: LOOSE_AMPLITUDE,
                profile: 1.0,
                shape: 1.0,
                sigma_mm: own_floor,
            },
            sigma_floor: own_floor,
            pace: Pace::Together,
        };
        if let Some((alternative, chosen)) = run.decisive(&sub, (&us, s), &mut iterations) {
            us = alternative;
            s = chosen.smoothing;
            map = chosen.map;
            from_own_tips = true;
        }
        if progress(2).is_break() {
            return None;
        }
    }
    // Noise that differs between the axes (anisotropic pixels, motion
    // blur along the bend): once the mode is chosen (each mode's evidence
    // is compared at one weighting), the tips' x and y are weighed by the
    // ratio the tip smoother read ([`TipSmoothing::axis_ratio`]) and the
    // priors chosen again from there. With 0.08 mm of noise in x and 0.02
    // in y, the isotropic fit had leant on the noisy x as much as on y
    // (0.026-0.040 mm from the truth over four noise draws). Not on a
    // track fitted from each frame's own tips, whose smoother read its
    // motion, along x, as noise, nor where the smoother read no noise
    // (its residuals are then the motion's, or rounding).
    let axis_ratio = if from_own_tips || tips.own_sigma_mm <= level {
        1.0
    } else {
        tips.axis_ratio
    };
    // The σ floor of the chosen mode, for the choices made again below.
    let mode_floor = if from_own_tips { own_floor } else { sigma0 };
    if axis_ratio != 1.0 {
        sub.weigh_axes(axis_ratio);
        let chosen = sub.fit_hyper(&mut us, s, mode_floor, 50, Pace::Together);
        iterations += chosen.iterations;
        s = chosen.smoothing;
        map = chosen.map;
        if progress(2).is_break() {
            return None;
        }
    }
    let smoother_sigma = if from_own_tips && noise_estimated {
        level
    } else {
        tips.sigma_mm
    };
    pass = 2;
    let mut problem;
    let problem = if stride == 1 {
        u = us;
        &sub
    } else {
        // The decimated solution, interpolated, starts the full fit.
        let mut jac = vec![0.0; 2 * m];
        for k in 0..n {
            let i = (k / stride).min(pick.len() - 1);
            let j = (i + 1).min(pick.len() - 1);
            let f = if j == i {
                0.0
            } else {
                (times[k] - sub_times[i]) / (sub_times[j] - sub_times[i])
            };
            for c in 0..m {
                u[k * m + c] = us[i * m + c] * (1.0 - f) + us[j * m + c] * f;
            }
            // The amplitude moved onto the frame's smoothed tip by one
            // Gauss-Newton step for that profile: the tip is so nearly linear
            // in it that more steps change nothing the full fit would not
            // (on 9,000 frames, four steps instead of one moved no angle by
            // more than 1e-10 rad and saved no full-track step, at three
            // walks a frame).
            let q = &mut u[k * m..(k + 1) * m];
            let anchor = if from_own_tips {
                z[k]
            } else {
                tips.smoothed[k]
            };
            if let Some(step) = family.amplitude_step(q, anchor, &mut jac) {
                q[0] += step;
            }
        }
        problem = Problem::new(&family, &times, z.to_vec(), weights);
        problem.weigh_axes(axis_ratio);
        if from_own_tips {
            // Motion white in time has no time scale for the priors'
            // strength per unit time to carry from the decimated copy
            // (frames 3 steps apart gave the 1,201-frame track an amplitude
            // weight that smoothed its jumps away): chosen again on the
            // whole track, a cost only such tracks pay.
            let chosen = problem.fit_hyper(&mut u, s, mode_floor, 50, Pace::Together);
            iterations += chosen.iterations;
            s = chosen.smoothing;
            map = chosen.map;
            if progress(pass).is_break() {
                return None;
            }
        }
        &problem
    };
    // On a track whose weights settled on all its frames, the choice ended
    // at their MAP.
    let chosen_on_all = stride == 1 || from_own_tips;
    let converged = match map.filter(|_| chosen_on_all) {
        Some(map) => map,
        None => problem
            .converge(&mut u, s, MAX_ITERATIONS, || progress(pass))
            .ok()?,
    };
    iterations += converged.iterations;
    // Noise that comes in bursts (motion blur over a few seconds): where
    // the tips about some frames scatter far more than the track's, those
    // frames are weighed by their local noise and the priors chosen again
    // ([`burst_weights`]). A burst of 0.3 mm for 5 s in a 0.05 mm track,
    // weighed as the rest, had its noise bent into the shapes (up to 0.10
    // mm from the truth over four noise draws; 0.015-0.029 with the true
    // noise of every frame given).
    let mut converged = converged;
    let reweighted;
    let mut problem = problem;
    let mut burst_frames = 0;
    if let Some(scale) = burst_weights(&family, &u, z, &outlier) {
        burst_frames = scale.iter().filter(|&&w| w < 1.0).count();
        let weights = (0..n)
            .map(|k| if outlier[k] { 0.0 } else { scale[k] })
            .collect();
        let mut weighed = Problem::new(&family, &times, z.to_vec(), weights);
        weighed.weigh_axes(axis_ratio);
        reweighted = weighed;
        // (At the mode's own floor: in the mode from each frame's own tip
        // the smoother's σ is its motion.)
        let chosen = reweighted.fit_hyper(&mut u, s, mode_floor, 50, Pace::Together);
        iterations += chosen.iterations;
        s = chosen.smoothing;
        converged = match chosen.map {
            Some(map) => map,
            None => reweighted
                .converge(&mut u, s, MAX_ITERATIONS, || progress(pass))
                .ok()?,
        };
        iterations += converged.iterations;
        problem = &reweighted;
    }
    pass += 1;
    if progress(pass).is_break() {
        return None;
    }

    let inverse = problem
        .hessian_factor(converged, s)
        .map(|f| f.inverse_band());
    // Posterior covariance blocks.
    let covariance = |k: usize| -> Vec<f64> {
        (0..m * m)
            .map(|ab| {
                inverse
                    .as_ref()
                    .map_or(0.0, |i| i.get(k * m + ab / m, k * m + ab % m))
            })
            .collect()
    };
    // The tip smoother sees noise only where the motion is smooth in time
    // at the frame rate: a motion too fast for it (a 0.25 Hz sine filmed
    // at 2 frames a second) it interpolates, noise and all, and such a
    // track read as noise-free had each shape conditioned on its noisy tip
    // (0.085 mm from the truth at σ = 0.05 mm, per-frame AngleOPT's
    // level; 0.024 fitted). The shape family sees the noise whatever the
    // timing: the fit's σ is its misfit (0.041 mm there). That misfit
    // holds noise, not the family's model error alone, when it is white
    // enough; see [`NOISE_SEEN_RATIO`] and [`misfit_whiteness`].
    //
    // The smoother's GCV can also undersmooth a noisy track where it does
    // not interpolate it: on one noise draw (σ 0.049 mm) of rises filmed
    // at 2 frames a second, λ followed the noise (on the large deflection
    // 43.7 effective parameters of 61 frames) and the smoother's
    // estimates, on the few degrees of freedom left, were 0.028-0.036 mm.
    // Where the fit's misfit is white and its robust σ
    // ([`robust_misfit_sigma`], which a glitch the flags let through does
    // not inflate) lies beyond what two estimates of one noise differ by
    // above the smoother's, that σ is the noise. (The shapes are
    // unchanged: the fit's σ was already its misfit's.)
    let kept_frames = outlier.iter().filter(|o| !**o).count();
    let seen_by_the_fit = |fit_mm: f64| {
        noise_estimated
            && if smoother_sigma <= level {
                fit_mm > UNSEEN_NOISE_FACTOR * level
                    && misfit_whiteness(&family, &u, z, &outlier) >= NOISE_SEEN_RATIO
            } else {
                misfit_beyond_noise(fit_mm, smoother_sigma, kept_frames, true)
                    && misfit_like_noise(&family, &u, z, &outlier)
            }
    };
    // (A σ the user gave stands: no robust σ is formed for it.)
    let fit_noise = if smoother_sigma <= level || !noise_estimated {
        s.sigma_mm
    } else {
        robust_misfit_sigma(&family, &u, z, &outlier, s.sigma_mm)
    };
    let noise_mm = if seen_by_the_fit(fit_noise) {
        fit_noise
    } else {
        smoother_sigma
    };
    let noise_free = noise_mm <= level;
    // A flagged frame whose tip the shapes reach on the way between its
    // neighbours' is caught mid-transition, not a glitch (see
    // `reached_between`): within the outlier radius of the track's noise,
    // as the smoother's own check measures it. Beside a given σ, that is
    // the track's own noise where it is larger, as the smoother judges
    // its flags (`smoothing::glitch_scale`): with half a square wave's
    // noise given, a frame just after a step stayed flagged at the given
    // σ, shaped half-way between the levels (0.20 mm from the truth over
    // the track; 0.029 given back, as with σ estimated). (With σ
    // estimated, `noise_mm` is never below the smoother's own; and not on
    // a track fitted from each frame's own tips, whose smoother read its
    // motion as noise.)
    let judged_mm = if from_own_tips {
        noise_mm
    } else {
        noise_mm.max(tips.own_sigma_mm)
    };
    let reach_mm = smoothing::outlier_radius() * smoothing::glitch_sigma(judged_mm, length);
    let kept: Vec<usize> = (0..n).filter(|&k| !outlier[k]).collect();
    let frames = (0..n)
        .map(|k| {
            let cov = covariance(k);
            let mut q = u[k * m..(k + 1) * m].to_vec();
            let mut left_out = outlier[k];
            if left_out {
                let at = kept.partition_point(|&j| j < k);
                let sides = (at.checked_sub(1).map(|i| kept[i]), kept.get(at).copied());
                let amplitude = |j: usize| u[j * m];
                // Between the neighbours; at an end of the track, where
                // the motion may go either way from its one side, anywhere
                // from that side along the path; and anywhere on a track
                // whose motion is white in time (its mode from each
                // frame's own tip), whose neighbours say nothing of a
                // frame's amplitude. (The tip smoother, which cannot follow
                // such motion, flags frames by the σ it was given: with
                // twice a level-every-frame track's noise given, 251 of its
                // 1,201 frames, shaped from their neighbours, 3.3 mm from
                // the truth.)
                let way = match sides {
                    (Some(a), Some(_)) if from_own_tips => Some((amplitude(a), None)),
                    (Some(a), Some(b)) => Some((amplitude(a), Some(amplitude(b)))),
                    (Some(a), None) | (None, Some(a)) => Some((amplitude(a), None)),
                    (None, None) => None,
                };
                if let Some(way) = way {
                    left_out = !reached_between(&family, &mut q, way, z[k], reach_mm);
                }
            }
            if noise_free && !left_out {
                condition_on_tip(&family, &mut q, &DMatrix::from_row_slice(m, m, &cov), z[k]);
            }
            let joints_sd_mm = family.joint_sds(&q, &cov);
            FittedFrame {
                angles: family.angles(&q),
                parameters: q,
                joints_sd_mm,
                outlier: left_out,
            }
        })
        .collect();
    Some(TrackFit {
        frames,
        noise_mm,
        noise_estimated,
        tips_noise_mm: tips.own_sigma_mm,
        axis_ratio,
        burst_frames,
        smoothing: s,
        iterations,
        profile_terms,
        noise_free,
    })
}

/// Whether some amplitude on the `way` between two neighbours' amplitudes
/// (rad; with only one, `(α, None)`: any amplitude, reached from `α`),
/// with the profile of `q`, puts the tip within `reach_mm` of `target`; if
/// so `q`'s amplitude becomes the nearest such one.
///
/// A frame the tip smoother flags may be caught half-way through a step of
/// the drive that takes about a frame interval (a 0.1 s response filmed at
/// 2 frames a second), or at the start of a track, mid-rise: no side of it
/// predicts it, as none predicts a glitch, but its tip lies on the path
/// the actuator's shapes trace from its neighbours, where a glitch, a jump
/// in any direction, lands only by chance (at 2.8 mm within 5.26 σ = 0.26
/// mm of the path about one time in twenty; between neighbours at rest,
/// hardly ever). Left out, such frames were shaped by the model from their
/// neighbours: 0.5 mm from the truth mid-step, 2 mm at a start.
fn reached_between(
    family: &ProfileFamily,
    q: &mut [f64],
    way: (f64, Option<f64>),
    target: Point,
    reach_mm: f64,
) -> bool {
    let m = q.len();
    let (lo, hi, start) = match way {
        (from, None) => (-std::f64::consts::PI, std::f64::consts::PI, from),
        (a, Some(b)) => (a.min(b), a.max(b), 0.5 * (a + b)),
    };
    let mut trial = q.to_vec();
    let mut jac = vec![0.0; 2 * m];
    // Gauss-Newton on the amplitude alone, kept on the way; from its
    // middle, or from the one neighbour (the tip is nearly linear in it).
    trial[0] = start.clamp(lo, hi);
    for _ in 0..20 {
        let Some(step) = family.amplitude_step(&trial, target, &mut jac) else {
            break;
        };
        let next = (trial[0] + step).clamp(lo, hi);
        let moved = (next - trial[0]).abs();
        trial[0] = next;
        if moved < 1e-12 {
            break;
        }
    }
    let reached = (target - family.tip(&trial)).norm() <= reach_mm;
    if reached {
        q[0] = trial[0];
    }
    reached
}

/// The smallest change of `q`, in the metric of its posterior covariance
/// `cov`, that puts the tip on `target`: Gauss-Newton on the constraint,
/// each step `Δ = Σ Jᵀ (J Σ Jᵀ)⁻¹ r` (a Kalman update with a noise-free
/// measurement). Leaves `q` as it is when it does not converge.
fn condition_on_tip(family: &ProfileFamily, q: &mut [f64], cov: &DMatrix<f64>, target: Point) {
    let m = q.len();
    // The posterior metric first; the plain one if that does not get there
    // (a covariance too small to move, or too curved a path).
    // Last, from the straight profile: where the amplitude vanishes the
    // profile is only the prior's, and can leave the tip insensitive.
    let mut uniform = vec![0.0; m];
    uniform[0] = arc_turn_rad(target);
    let identity = DMatrix::identity(m, m);
    let tries = [
        (q.to_vec(), cov),
        (q.to_vec(), &identity),
        (uniform, &identity),
    ];
    for (start, metric) in tries.iter().filter(|(_, c)| c.trace() > 1e-30) {
        if let Some(onto) = project_onto_tip(family, start, metric, target) {
            q.copy_from_slice(&onto);
            return;
        }
    }
}

/// Gauss-Newton onto `tip(q) = target` with steps `Σ Jᵀ (J Σ Jᵀ)⁻¹ r`,
/// halved until the tip error falls; `None` if it does not converge.
fn project_onto_tip(
    family: &ProfileFamily,
    start: &[f64],
    metric: &DMatrix<f64>,
    target: Point,
) -> Option<Vec<f64>> {
    let m = start.len();
    let tolerance = 1e-12 * family.length_mm();
    let mut q = start.to_vec();
    let mut jac = vec![0.0; 2 * m];
    let mut r = target - family.tip_and_jacobian(&q, &mut jac);
    for _ in 0..50 {
        if r.norm() <= tolerance {
            return Some(q);
        }
        let j = DMatrix::from_row_slice(2, m, &jac);
        let sjt = metric * j.transpose();
        let step =
            &sjt * (&j * &sjt).try_inverse()? * nalgebra::DVector::from_column_slice(&[r.x, r.y]);
        ((q, jac), r) = halved_until_closer(r.norm(), 1e-9, |scale| {
            let trial: Vec<f64> = (0..m).map(|a| q[a] + scale * step[a]).collect();
            let mut trial_jac = vec![0.0; 2 * m];
            let r = target - family.tip_and_jacobian(&trial, &mut trial_jac);
            ((trial, trial_jac), r)
        })?;
    }
    (r.norm() <= tolerance).then_some(q)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::solver::smoothing::tests::noise;

    #[test]
    fn the_burst_check_quantiles_match_the_normal_and_chi_square_tables() {
        // Standard normal upper tails: 1.960 at 0.025, 3.090 at 1e-3,
        // 3.719 at 1e-4, 4.753 at 1e-6.
        for (p, z) in [(0.025, 1.960), (1e-3, 3.090), (1e-4, 3.719), (1e-6, 4.753)] {
            assert!((normal_tail_deviate(p) - z).abs() < 1e-3, "{p}");
        }
        // χ² upper quantiles over their degrees of freedom: 11 at 1e-3,
        // 31.26; 6 at 1e-4, 27.86.
        assert!((11.0 * chi2_mean_quantile(11.0, 3.090) - 31.26).abs() < 0.3);
        assert!((6.0 * chi2_mean_quantile(6.0, 3.719) - 27.86).abs() < 0.6);
    }

    #[test]
    fn the_von_neumann_ratio_is_one_for_white_residuals_and_near_zero_for_smooth_ones() {
        let mut seed = 3;
        let white: Vec<Point> = (0..400)
            .map(|_| Point::new(noise(&mut seed), noise(&mut seed)))
            .collect();
        let order: Vec<usize> = (0..400).collect();
        let ratio = von_neumann_ratio(&white, &order);
        assert!((0.85..=1.15).contains(&ratio), "white: {ratio}");
        // In any order.
        let shuffled: Vec<usize> = (0..400).map(|k| (k * 7) % 400).collect();
        let ratio = von_neumann_ratio(&white, &shuffled);
        assert!((0.85..=1.15).contains(&ratio), "white, shuffled: {ratio}");
        let smooth: Vec<Point> = (0..400)
            .map(|k| Point::new((k as f64 / 30.0).sin(), 0.3))
            .collect();
        assert!(von_neumann_ratio(&smooth, &order) < 0.01);
        // A constant offset is as smooth as residuals get; nothing to judge
        // in fewer than two or all zero.
        assert_eq!(
            von_neumann_ratio(&[Point::new(0.2, -0.1); 9], &order[..9]),
            0.0
        );
        assert_eq!(von_neumann_ratio(&white, &order[..1]), 0.0);
        assert_eq!(von_neumann_ratio(&[Point::zeros(); 5], &order[..5]), 0.0);
    }

    /// White residuals fall below the floor about once in a thousand draws
    /// (the smaller ratio of two orders, as `misfit_whiteness` takes it),
    /// the held profile's misfit on the sweep's drifting sine (0.52 on 81
    /// frames) lies below it, and on few frames the floor is the fixed
    /// ratio.
    #[test]
    fn white_noise_seldom_falls_below_the_white_misfit_floor() {
        let mut seed = 11;
        for frames in [40, 81, 300] {
            let floor = white_misfit_floor(frames);
            let by_time: Vec<usize> = (0..frames).collect();
            // An order unrelated to time, as the amplitude's is to noise.
            let shuffled: Vec<usize> = (0..frames).map(|k| (k * 17 + 5) % frames).collect();
            let draws = 2000;
            let below = (0..draws)
                .filter(|_| {
                    let white: Vec<Point> = (0..frames)
                        .map(|_| Point::new(noise(&mut seed), noise(&mut seed)))
                        .collect();
                    let ratio = von_neumann_ratio(&white, &by_time)
                        .min(von_neumann_ratio(&white, &shuffled));
                    ratio < floor
                })
                .count();
            // Expected 2 of 2,000; 10 would be a 0.5 % false alarm.
            assert!(
                below <= 10,
                "{frames} frames: {below} of {draws} below {floor}"
            );
        }
        assert!(white_misfit_floor(81) > 0.52);
        assert!(white_misfit_floor(81) < 0.75);
        assert_eq!(white_misfit_floor(12), WHITE_RATIO);
        assert_eq!(white_misfit_floor(0), WHITE_RATIO);
    }

    /// Two estimates of one noise level, each a root mean square of 162
    /// Gaussian coordinates (81 frames), seldom differ enough to raise the
    /// alarm; the σ a held profile ended at on the sweep's growing profile
    /// does; a noise level the user gave has no spread of its own, so less
    /// excess is enough.
    #[test]
    fn a_fit_sigma_beyond_the_noise_is_told_from_two_estimates_of_one() {
        let mut seed = 11;
        let mut rms = || ((0..162).map(|_| noise(&mut seed).powi(2)).sum::<f64>() / 162.0).sqrt();
        let alarms = (0..400)
            .filter(|_| misfit_beyond_noise(0.05 * rms(), 0.05 * rms(), 81, true))
            .count();
        // Three standard errors: about one draw in 700 one-sided.
        assert!(alarms <= 3, "{alarms} of 400");
        assert!(misfit_beyond_noise(0.077, 0.045, 81, true));
        assert!(!misfit_beyond_noise(0.06, 0.05, 81, true));
        assert!(misfit_beyond_noise(0.06, 0.05, 81, false));
        // A fit below the noise is never beyond it.
        assert!(!misfit_beyond_noise(0.03, 0.05, 81, false));
    }

    /// The robust σ of a misfit is the noise's, scaled by the degrees of
    /// freedom the fit's own σ carries; glitches left in move it little,
    /// where they take the mean square with them.
    #[test]
    fn the_robust_misfit_sigma_is_the_noise_despite_glitches_left_in() {
        let chain = Chain::uniform(16, 20.0).unwrap();
        let family = ProfileFamily::new(&chain, 2);
        let m = family.parameters();
        let frames = 200;
        let u: Vec<f64> = (0..frames)
            .flat_map(|k| [-0.6 * (k as f64 / 50.0).sin(), -0.3, 0.0])
            .collect();
        let mut seed = 17;
        let mut z: Vec<Point> = (0..frames)
            .map(|k| {
                family.tip(&u[k * m..(k + 1) * m])
                    + 0.05 * Point::new(noise(&mut seed), noise(&mut seed))
            })
            .collect();
        let no_outliers = vec![false; frames];
        let rms = |z: &[Point]| {
            let squares: f64 = (0..frames)
                .map(|k| (z[k] - family.tip(&u[k * m..(k + 1) * m])).norm_squared())
                .sum();
            (squares / (2.0 * frames as f64)).sqrt()
        };
        let plain = robust_misfit_sigma(&family, &u, &z, &no_outliers, rms(&z));
        assert!((plain - 0.05).abs() < 0.005, "{plain}");
        // Its degrees of freedom: a fit σ 10 % above the root mean square.
        let scaled = robust_misfit_sigma(&family, &u, &z, &no_outliers, 1.1 * rms(&z));
        assert!((scaled / plain - 1.1).abs() < 1e-12);
        for k in (5..frames).step_by(25) {
            z[k] += Point::new(0.45, -0.45);
        }
        let glitched = robust_misfit_sigma(&family, &u, &z, &no_outliers, rms(&z));
        assert!(rms(&z) > 1.5 * 0.05, "{}", rms(&z));
        // Eight of 200 frames shift the median by 2 % of the
        // distribution: about 5 % up.
        assert!(
            (glitched / plain - 1.0).abs() < 0.1,
            "{glitched} against {plain}"
        );
    }

    /// Frames whose amplitudes jump about from frame to frame (a drive too
    /// fast for the frame rate), the profile a taper: noise on their tips is
    /// noise; a misfit that is a smooth function of the amplitude, or of the
    /// time, is model error; a glitch left out is not judged.
    #[test]
    fn a_misfit_is_noise_only_when_white_in_time_and_in_amplitude() {
        let chain = Chain::uniform(16, 20.0).unwrap();
        let family = ProfileFamily::new(&chain, 2);
        let m = family.parameters();
        let frames = 60;
        let mut seed = 7;
        let amplitude = |k: usize| 0.8 * (2.0 * std::f64::consts::PI * k as f64 / 7.3).sin();
        let u: Vec<f64> = (0..frames)
            .flat_map(|k| [amplitude(k), -0.3, 0.0])
            .collect();
        assert_eq!(m, 3);
        let tip = |k: usize| family.tip(&u[k * m..(k + 1) * m]);
        let mut outlier = vec![false; frames];
        let noisy: Vec<Point> = (0..frames)
            .map(|k| tip(k) + 0.05 * Point::new(noise(&mut seed), noise(&mut seed)))
            .collect();
        assert!(misfit_like_noise(&family, &u, &noisy, &outlier));
        let in_amplitude: Vec<Point> = (0..frames)
            .map(|k| tip(k) + 0.01 * Point::new(amplitude(k).powi(2), amplitude(k)))
            .collect();
        assert!(!misfit_like_noise(&family, &u, &in_amplitude, &outlier));
        let in_time: Vec<Point> = (0..frames)
            .map(|k| tip(k) + 0.01 * Point::new((k as f64 / 20.0).cos(), 0.5))
            .collect();
        assert!(!misfit_like_noise(&family, &u, &in_time, &outlier));
        // Model error is smooth by far more than the bar at which a track
        // read as noise-free is taken to hold noise.
        for smooth in [&in_amplitude, &in_time] {
            let ratio = misfit_whiteness(&family, &u, smooth, &outlier);
            assert!(ratio < 0.5 * NOISE_SEEN_RATIO, "{ratio}");
        }
        // A glitch no one flagged does not make model error white (the
        // ratio is trimmed); glitches on more frames than the trim would,
        // and frames left out are not judged.
        let mut glitched = in_amplitude.clone();
        glitched[30] += Point::new(2.0, -2.0);
        assert!(!misfit_like_noise(&family, &u, &glitched, &outlier));
        for k in [5, 12, 20, 27, 41, 48, 55] {
            glitched[k] += Point::new(-2.0, 1.5);
        }
        assert!(misfit_like_noise(&family, &u, &glitched, &outlier));
        for k in [5, 12, 20, 27, 30, 41, 48, 55] {
            outlier[k] = true;
        }
        assert!(!misfit_like_noise(&family, &u, &glitched, &outlier));
    }
}
