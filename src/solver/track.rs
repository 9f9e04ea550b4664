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
//! `PROFILE_RIDGE`). The unknowns couple neighbouring frames only, so
//! Gauss-Newton's normal equations are banded (half-bandwidth `2 (p + 1)`):
//! every solve is `O(frames)`, no `frames × frames` matrix exists.
//!
//! # Choosing the prior's strength from the data
//!
//! `λ_α`, `λ_b`, `λ_s` and the fit's `σ` (never below the tip smoother's
//! noise estimate, [`super::smoothing`], or the user's, nor below the
//! noise-free level [`NOISE_FREE_PER_LENGTH`]) maximise the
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
//! Laplace evidence.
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

use std::ops::ControlFlow;

use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::angleopt::Finish;
use super::banded::{Factor, SymBanded};
use super::constraints::{self, BendDirection, FrameConstraints};
use super::smoothing::{self, TipSmoothing};
use super::{
    dot, AngleOpt, AngleOptOptions, Checkpoint, FrameFit, FrameSolution, FrameStatus, Method,
    SolveOptions, TrackSolution, REACHED_MM,
};
use crate::error::InputError;
use crate::kinematics::{Chain, Heading, Point, NEUTRAL_ANGLE};
use crate::track::TipTrack;

/// The `track` method's options.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct TrackOptions {
    /// The tip noise σ per coordinate (mm), when known; `null` (default)
    /// estimates it from the track (from its smoothing-spline residuals).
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
    /// σ the shape fit used, mm: `noise_mm`, or the shape family's own
    /// misfit where that is larger (noise-free tracks).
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
    /// From the track's smoothing-spline residuals.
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
        fit_sigma_mm: fit.smoothing.sigma_mm,
        amplitude_smoothing: fit.smoothing.amplitude,
        profile_smoothing: fit.smoothing.profile,
        shape_smoothing: fit.smoothing.shape,
        profile_terms: fit.profile_terms,
        outliers,
        projected,
        iterations: fit.iterations,
    };
    Some(TrackSolution {
        method: Method::Track,
        frames,
        fit: Some(summary),
    })
}

/// Largest number of frames the prior's strength is chosen on; longer
/// tracks are decimated evenly for the choice (not for the fit).
pub const SELECTION_FRAMES: usize = 600;

/// Largest number of profile terms (curvature up to degree 4 in s).
pub const MAX_PROFILE_TERMS: usize = 4;

/// Prior precision of each profile coefficient about 0 (the uniform
/// bend): a unit standard deviation, the scale the default
/// monotone-deflection constraint allows: curvature of one sign along the
/// actuator, `1 + Σ_j b_j P_j ≥ 0` on `[0, 1]`, bounds `|b_1|` by 1 for a
/// linear profile and by 1.5 with the quadratic term (a distributed load,
/// `κ ∝ (1 − u)²`, has `b = (−1.5, 0.5)`). It also defines the profile
/// where the actuator does not bend, and keeps `α → 0, b → ∞` (a zero-mean
/// curvature reached through a vanishing amplitude) out of reach.
const PROFILE_RIDGE: f64 = 1.0;

/// The largest prior weight: a component this stiff does not move (a
/// profile drift of 10⁻⁵ per step already costs as much as a misfit of
/// one σ), and the banded factorisations stay well conditioned.
const MAX_WEIGHT: f64 = 1e10;

/// Gauss-Newton iterations towards the MAP of the starting weights before
/// the weights are first updated: enough for the profile to leave the
/// straight start, since the rounds after converge shapes and weights
/// together. (Eight gave the same fits on every test track and cost up to
/// 8 % of a whole solve.)
const START_ITERATIONS: u32 = 2;

/// A Gauss-Newton step whose predicted gain in the negative log posterior
/// is below this has converged: the posterior's own spread is a gain of ½
/// per standard deviation, so 10⁻³ moves the shapes by about 4.5 % of their
/// uncertainty. A run of steps at fixed weights ([`Problem::converge`])
/// reads it per frame: on a noisy 9,000-frame tapered arc the whole-track
/// figure had asked for two more steps of the full track (predicted 7.2
/// and 0.24 nats, 20 % of the solve) that moved no joint by more than
/// 9 µm and took the joints no closer to the arc (0.0112 mm RMS before
/// them, 0.0142 after). The evidence rounds, which update the weights
/// between their steps, read it for the whole track: read per frame there,
/// the 81-frame taper example took seven times the instructions and its
/// backbone went from 0.0109 to 0.0129 mm against the truth. (10⁻⁴ cost one
/// more Gauss-Newton step of the whole track and changed no truth test's
/// backbone RMS by more than 0.5 µm. The objective at σ = 1 is σ² times
/// the negative log posterior, hence the σ² where it is used.)
const NEGLIGIBLE_GAIN: f64 = 1e-3;

/// Levenberg-Marquardt's first relative damping of the diagonal: next to
/// none, so that a step from close to the MAP is the full Gauss-Newton
/// step.
const START_DAMPING: f64 = 1e-9;

/// The least damping after a rejected step: the customary first damping
/// for a start far from the minimum, `τ = 10⁻³` (Madsen, Nielsen &
/// Tingleff 2004, §3.2). A step rejected at [`START_DAMPING`] had left its
/// quadratic model far behind; climbing from there by factors of ten cost
/// five or six rejected trials (each a walk of the track) on the first
/// steps from the straight profile, and on the first after the weights'
/// first update. Starting every run at `τ` instead cost clean tracks,
/// whose full steps are all accepted, half as much again (+49 %
/// instructions on the 81-frame example).
const REJECTED_DAMPING: f64 = 1e-3;

/// Gauss-Newton iterations at most per fit.
const MAX_ITERATIONS: u32 = 60;

/// The shape family: link `i`'s angle is `π/2 + α (U_i + Σ_j b_j Φ_ij)`.
#[derive(Debug, Clone)]
pub struct ProfileFamily {
    lengths: Vec<f64>,
    /// Per link, `parameters()` values: `[U_i, Φ_i1, .., Φ_ip]`, the
    /// integrals of the basis from the clamp to the link's midpoint.
    integrals: Vec<f64>,
    terms: usize,
}

impl ProfileFamily {
    /// The family of `terms` profile coefficients on `chain`.
    pub fn new(chain: &Chain, terms: usize) -> Self {
        let length = chain.length_mm();
        let integrals = chain
            .lengths_mm()
            .iter()
            .zip(chain.cumulative_mm())
            .flat_map(|(l, s)| {
                let u = (s - 0.5 * l) / length;
                (0..=terms).map(move |j| legendre_integral(j, u))
            })
            .collect();
        Self {
            lengths: chain.lengths_mm().to_vec(),
            integrals,
            terms,
        }
    }

    /// Parameters per frame: `1 + terms`.
    pub fn parameters(&self) -> usize {
        self.terms + 1
    }

    /// Link angles of parameters `q = [α, b_1, .., b_p]`.
    pub fn angles(&self, q: &[f64]) -> Vec<f64> {
        self.integrals
            .chunks_exact(self.parameters())
            .map(|g| NEUTRAL_ANGLE + q[0] * self.shape_factor(g, q))
            .collect()
    }

    /// `U_i + Σ_j b_j Φ_ij` of link `i`'s integrals `g` (`q[0]` is the
    /// amplitude, so its term is `g[0]` alone).
    #[inline]
    fn shape_factor(&self, g: &[f64], q: &[f64]) -> f64 {
        g[1..]
            .iter()
            .zip(&q[1..])
            .fold(g[0], |f, (gj, bj)| f + bj * gj)
    }

    /// The tip of parameters `q`.
    pub fn tip(&self, q: &[f64]) -> Point {
        let mut p = Point::zeros();
        let mut heading = Heading::neutral();
        let m = self.parameters();
        for (l, g) in self.lengths.iter().zip(self.integrals.chunks_exact(m)) {
            let (s, c) = heading.to(NEUTRAL_ANGLE + q[0] * self.shape_factor(g, q));
            p += *l * Point::new(c, s);
        }
        p
    }

    /// The tip and `∂tip/∂q` (2 rows, `parameters()` columns, row-major
    /// into `jac`).
    pub fn tip_and_jacobian(&self, q: &[f64], jac: &mut [f64]) -> Point {
        let m = self.parameters();
        let tip = match m {
            2 => self.walk_with::<2>(q, jac, |_, _, _| {}),
            3 => self.walk_with::<3>(q, jac, |_, _, _| {}),
            4 => self.walk_with::<4>(q, jac, |_, _, _| {}),
            5 => self.walk_with::<5>(q, jac, |_, _, _| {}),
            m => unreachable!("{m} parameters: at most {MAX_PROFILE_TERMS} profile terms"),
        };
        let (jx, jy) = jac[..2 * m].split_at_mut(m);
        for v in jx[1..].iter_mut().chain(&mut jy[1..]) {
            *v *= q[0];
        }
        tip
    }

    /// The Gauss-Newton step of the amplitude alone (the profile held) that
    /// takes the tip towards `target` (`jac`: scratch of `2 m`); `None`
    /// where the tip does not move with the amplitude.
    fn amplitude_step(&self, q: &[f64], target: Point, jac: &mut [f64]) -> Option<f64> {
        let m = self.parameters();
        let r = target - self.tip_and_jacobian(q, jac);
        let (gx, gy) = (jac[0], jac[m]);
        let norm = gx * gx + gy * gy;
        (norm > 1e-300).then(|| (gx * r.x + gy * r.y) / norm)
    }

    /// The standard deviation of each joint's x and y (n + 1 joints) when
    /// `q` has covariance `cov` (m × m, row-major), to first order.
    fn joint_sds(&self, q: &[f64], cov: &[f64]) -> Vec<Point> {
        match self.parameters() {
            2 => self.joint_sds_with::<2>(q, cov),
            3 => self.joint_sds_with::<3>(q, cov),
            4 => self.joint_sds_with::<4>(q, cov),
            5 => self.joint_sds_with::<5>(q, cov),
            m => unreachable!("{m} parameters: at most {MAX_PROFILE_TERMS} profile terms"),
        }
    }

    /// [`Self::joint_sds`] for `M` parameters known to the compiler (as
    /// [`Self::walk_with`]).
    fn joint_sds_with<const M: usize>(&self, q: &[f64], cov: &[f64]) -> Vec<Point> {
        // The walk leaves the profile columns of `J` without their factor
        // α: put it into the covariance instead, `c = S Σ S` with
        // `S = diag(1, α, .., α)`, once per frame, and keep its lower
        // triangle with the off-diagonal doubled, so that each joint's
        // `J c Jᵀ` is `Σ_a J_a (c_aa J_a + Σ_{b<a} 2 c_ab J_b)`.
        let scale = |a: usize| if a == 0 { 1.0 } else { q[0] };
        let mut c = [[0.0; M]; M];
        for (a, row) in c.iter_mut().enumerate() {
            for (b, v) in row.iter_mut().enumerate().take(a + 1) {
                let twice = if b < a { 2.0 } else { 1.0 };
                *v = twice * scale(a) * scale(b) * cov[a * M + b];
            }
        }
        let mut jac = [0.0; 2 * (MAX_PROFILE_TERMS + 1)];
        let mut out = Vec::with_capacity(self.lengths.len() + 1);
        out.push(Point::zeros());
        let variance = |row: &[f64]| {
            let mut v = 0.0;
            for a in 0..M {
                let mut inner = c[a][a] * row[a];
                for b in 0..a {
                    inner += c[a][b] * row[b];
                }
                v += row[a] * inner;
            }
            v.max(0.0).sqrt()
        };
        self.walk_with::<M>(q, &mut jac, |_, jx, jy| {
            out.push(Point::new(variance(jx), variance(jy)));
        });
        out
    }

    /// Walks the chain from the clamp, calling `each(joint, Jx, Jy)` after
    /// every link (`J` the joint's Jacobian, x and y rows); returns the tip,
    /// whose `J` is left in `jac` (row-major). `J` is `∂joint/∂q` with the
    /// profile columns' common factor α left out
    /// (`∂joint/∂b_j = α Σ_i l_i (−sin θ_i, cos θ_i) Φ_ij`), so that the
    /// tip's Jacobian, which most walks are for, pays for it once.
    ///
    /// The number of parameters `M` is known to the compiler (callers
    /// match `parameters()` to a literal): the loops over the parameters
    /// are unrolled and the Jacobian kept in registers, which halves the
    /// instructions of a walk (most of the fit's time is walks). The sums
    /// are taken in the same order as [`Self::shape_factor`]'s.
    #[inline(always)]
    fn walk_with<const M: usize>(
        &self,
        q: &[f64],
        jac: &mut [f64],
        mut each: impl FnMut(Point, &[f64], &[f64]),
    ) -> Point {
        let q: &[f64; M] = q[..M].try_into().expect("M parameters");
        let (mut jx, mut jy) = ([0.0; M], [0.0; M]);
        let mut p = Point::zeros();
        let mut heading = Heading::neutral();
        for (l, g) in self.lengths.iter().zip(self.integrals.chunks_exact(M)) {
            let g: &[f64; M] = g.try_into().expect("M integrals per link");
            let f = (1..M).fold(g[0], |f, j| f + q[j] * g[j]);
            let (s, c) = heading.to(NEUTRAL_ANGLE + q[0] * f);
            p += *l * Point::new(c, s);
            let (dx, dy) = (-l * s, l * c);
            jx[0] += dx * f;
            jy[0] += dy * f;
            for j in 1..M {
                jx[j] += dx * g[j];
                jy[j] += dy * g[j];
            }
            each(p, &jx, &jy);
        }
        jac[..M].copy_from_slice(&jx);
        jac[M..2 * M].copy_from_slice(&jy);
        p
    }
}

/// `∫₀^u P_j(2v − 1) dv` (shifted Legendre polynomials; `j = 0` gives `u`).
fn legendre_integral(j: usize, u: f64) -> f64 {
    match j {
        0 => u,
        1 => u * u - u,
        2 => 2.0 * u.powi(3) - 3.0 * u * u + u,
        3 => 5.0 * u.powi(4) - 10.0 * u.powi(3) + 6.0 * u * u - u,
        4 => 14.0 * u.powi(5) - 35.0 * u.powi(4) + 30.0 * u.powi(3) - 10.0 * u * u + u,
        _ => unreachable!("at most {MAX_PROFILE_TERMS} profile terms"),
    }
}

/// The prior's strengths and the noise level of the fit, all chosen by
/// the marginal likelihood.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Smoothing {
    /// `λ_α`: of the amplitude's curvature in time (time in units of the
    /// track's median step).
    pub amplitude: f64,
    /// `λ_b`: of the profile's drift in time (a random walk: any change
    /// costs).
    pub profile: f64,
    /// `λ_s`: of the profile's terms beyond the linear one (shrinks the
    /// curvature towards a linear one unless the track says otherwise).
    pub shape: f64,
    /// `σ` the fit used, mm: the tip noise, or the family's own misfit
    /// where that is larger (a noise-free track).
    pub sigma_mm: f64,
}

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

/// The problem on one time grid.
struct Problem<'a> {
    family: &'a ProfileFamily,
    z: Vec<Point>,
    w: Vec<f64>,
    /// `Σ c_m (D²·)²` on the grid (the amplitude's prior).
    curvature: SymBanded,
    /// `Σ (Δ·)² / h` on the grid (the profile's prior).
    drift: SymBanded,
}

/// The data term linearised at an iterate, for `σ = 1`.
struct Linear {
    /// `JᵀWJ`: frames share no data, so it is one `m × m` block per frame,
    /// each block's lower triangle row by row (under a third of the band
    /// it is added into: on a long track, hundreds of kilobytes per
    /// linearisation instead of megabytes).
    blocks: Vec<f64>,
    /// Gradient of the data term.
    grad: Vec<f64>,
    /// Data term value `½ Σ w ‖r‖²`.
    misfit: f64,
}

/// Where [`Problem::converge`] ended.
struct Converged {
    /// Gauss-Newton steps taken.
    iterations: u32,
    /// The data term linearised at the final iterate.
    lin: Linear,
    /// The prior precision it converged under.
    prior: SymBanded,
    /// The damping it ended with, and its buffers, for steps that follow.
    descent: Descent,
}

/// Where [`Problem::fit_hyper`] ended.
struct Chosen {
    /// The prior weights and σ it chose.
    smoothing: Smoothing,
    /// Gauss-Newton steps taken.
    iterations: u32,
    /// When the weights settled: the MAP for them, which the rounds' last
    /// (negligible) step has already found, so a fit on the same frames
    /// need not look for it again (on the 81-frame noisy taper that had
    /// been a walk of the track and a factorisation, 4.5 % of its solve).
    map: Option<Converged>,
}

impl Chosen {
    fn unsettled(smoothing: Smoothing, iterations: u32) -> Self {
        Self {
            smoothing,
            iterations,
            map: None,
        }
    }
}

/// What a run of Gauss-Newton steps carries from one step to the next:
/// the Levenberg-Marquardt damping, and the buffers a step works in. On a
/// long track the buffers are hundreds of kilobytes to megabytes each, and
/// fresh ones cost more in page faults than the arithmetic done in them.
#[derive(Default)]
struct Descent {
    /// Relative damping of the normal matrix's diagonal.
    damping: f64,
    /// Storage for the damped normal matrix and its factor.
    normal: Option<SymBanded>,
    /// Storage for the data term at a trial point.
    trial: Option<Linear>,
    /// The objective's gradient at the current point.
    grad: Vec<f64>,
    /// The step.
    step: Vec<f64>,
    /// The trial point.
    point: Vec<f64>,
    /// The prior precision times the trial point.
    product: Vec<f64>,
}

impl Descent {
    fn new(damping: f64) -> Self {
        Self {
            damping,
            ..Self::default()
        }
    }
}

impl<'a> Problem<'a> {
    fn new(family: &'a ProfileFamily, t: &[f64], z: Vec<Point>, w: Vec<f64>) -> Self {
        Self {
            family,
            z,
            w,
            curvature: smoothing::curvature_penalty(t, 1.0),
            drift: smoothing::drift_penalty(t, 1.0),
        }
    }

    fn frames(&self) -> usize {
        self.z.len()
    }

    fn m(&self) -> usize {
        self.family.parameters()
    }

    fn used(&self) -> f64 {
        self.w.iter().sum()
    }

    /// A zero data term of this problem's size.
    fn linear(&self) -> Linear {
        let m = self.m();
        Linear {
            blocks: vec![0.0; self.frames() * m * (m + 1) / 2],
            grad: vec![0.0; self.frames() * m],
            misfit: 0.0,
        }
    }

    /// The normal matrix `JᵀWJ + P` of the data term `lin` and the prior
    /// precision `prior`, into `out` (of the prior's size).
    fn normal_into(&self, lin: &Linear, prior: &SymBanded, out: &mut SymBanded) {
        out.assign(prior);
        self.add_data(lin, out);
    }

    /// [`Self::normal_into`], into a new matrix.
    fn normal(&self, lin: &Linear, prior: &SymBanded) -> SymBanded {
        let mut out = prior.clone();
        self.add_data(lin, &mut out);
        out
    }

    /// Adds the data term's blocks to `h`.
    fn add_data(&self, lin: &Linear, h: &mut SymBanded) {
        let m = self.m();
        let mut entries = lin.blocks.iter();
        for k in 0..self.frames() {
            for a in 0..m {
                for b in 0..=a {
                    if let Some(v) = entries.next() {
                        h.add(k * m + a, k * m + b, *v);
                    }
                }
            }
        }
    }

    fn linearise(&self, u: &[f64]) -> Linear {
        let mut lin = self.linear();
        self.linearise_into(u, &mut lin);
        lin
    }

    /// The data term at `u`, into `lin`'s storage.
    fn linearise_into(&self, u: &[f64], lin: &mut Linear) {
        let m = self.m();
        let n = self.frames();
        let Linear {
            blocks,
            grad,
            misfit,
        } = lin;
        blocks.fill(0.0);
        grad.fill(0.0);
        *misfit = 0.0;
        let per_frame = m * (m + 1) / 2;
        let mut jac = [0.0; 2 * (MAX_PROFILE_TERMS + 1)];
        for k in 0..n {
            let wk = self.w[k];
            if wk == 0.0 {
                continue;
            }
            let q = &u[k * m..(k + 1) * m];
            let tip = self.family.tip_and_jacobian(q, &mut jac);
            let r = self.z[k] - tip;
            *misfit += 0.5 * wk * r.norm_squared();
            let mut block = blocks[k * per_frame..(k + 1) * per_frame].iter_mut();
            for a in 0..m {
                grad[k * m + a] -= wk * (jac[a] * r.x + jac[m + a] * r.y);
                for b in 0..=a {
                    if let Some(e) = block.next() {
                        *e = wk * (jac[a] * jac[b] + jac[m + a] * jac[m + b]);
                    }
                }
            }
        }
    }

    /// Component `c`'s prior precision over the frames.
    fn component_prior(&self, c: usize, s: Smoothing) -> SymBanded {
        let n = self.frames();
        let mut p = SymBanded::zeros(n, 2);
        if c == 0 {
            p.add_scaled(&self.curvature, s.amplitude);
        } else {
            p.add_scaled(&self.drift, s.profile);
            let ridge = PROFILE_RIDGE + if c >= 2 { s.shape } else { 0.0 };
            for k in 0..n {
                p.add(k, k, ridge);
            }
        }
        p
    }

    /// The prior precision over all parameters (scaled by `σ²`, so that
    /// the data term can be used at `σ = 1`).
    fn prior(&self, s: Smoothing) -> SymBanded {
        let parts: Vec<SymBanded> = (0..self.m()).map(|c| self.component_prior(c, s)).collect();
        SymBanded::interleave(&parts, s.sigma_mm * s.sigma_mm)
    }

    /// Gauss-Newton (Levenberg-Marquardt damped) to convergence at fixed
    /// hyperparameters, at most `max_iterations` steps: where it ended
    /// (what the weights' update and the covariance start from); `Err`
    /// when `stop` says so.
    fn converge(
        &self,
        u: &mut [f64],
        s: Smoothing,
        max_iterations: u32,
        mut stop: impl FnMut() -> ControlFlow<()>,
    ) -> Result<Converged, ()> {
        let prior = self.prior(s);
        let mut descent = Descent::new(START_DAMPING);
        let negligible = NEGLIGIBLE_GAIN * self.frames() as f64 * s.sigma_mm * s.sigma_mm;
        let mut lin = self.linearise(u);
        let mut iterations = max_iterations;
        for it in 0..max_iterations {
            if stop().is_break() {
                return Err(());
            }
            match self.step(u, &mut lin, &prior, &mut descent, negligible) {
                Some(predicted) if predicted > negligible => {}
                _ => {
                    iterations = it + 1;
                    break;
                }
            }
        }
        Ok(Converged {
            iterations,
            lin,
            prior,
            descent,
        })
    }

    /// One damped Gauss-Newton step from `u`, linearised there as `lin`:
    /// the damping grows until the objective falls. Returns the decrease
    /// the model predicted, or `None` when no step lowers the objective.
    /// A step taken leaves `lin` linearised at the new `u` (the trial's
    /// objective is read off that linearisation, so the next step needs no
    /// walk of its own).
    ///
    /// A step whose predicted gain is at most `negligible` ends the
    /// search at once, not taken (it would move the shapes by a few per
    /// cent of their uncertainty): at the optimum the objective's rounding,
    /// not the model, decides whether it falls, so neither its trial's walk
    /// nor raising the damping step by step to its limit (twenty
    /// factorisations) would buy anything.
    fn step(
        &self,
        u: &mut [f64],
        lin: &mut Linear,
        prior: &SymBanded,
        descent: &mut Descent,
        negligible: f64,
    ) -> Option<f64> {
        let d = descent;
        // The objective and its gradient at `u`: `P u` first, in `grad`.
        prior.mul_into(u, &mut d.grad);
        let phi = lin.misfit + 0.5 * dot(u, &d.grad);
        for (g, l) in d.grad.iter_mut().zip(&lin.grad) {
            *g += l;
        }
        loop {
            let mut damped = d
                .normal
                .take()
                .unwrap_or_else(|| SymBanded::zeros(prior.dim(), 2 * self.m()));
            self.normal_into(lin, prior, &mut damped);
            for i in 0..damped.dim() {
                let v = damped.get(i, i);
                damped.add(i, i, d.damping * v.max(1e-300));
            }
            if let Some(f) = damped.into_factor() {
                f.solve_into(&d.grad, &mut d.step);
                for v in &mut d.step {
                    *v = -*v;
                }
                d.normal = Some(f.into_storage());
                let small = d.step.iter().fold(0.0_f64, |a, b| a.max(b.abs())) < 1e-12;
                let predicted = if small {
                    0.0
                } else {
                    -0.5 * dot(&d.grad, &d.step)
                };
                if predicted <= negligible {
                    return Some(0.0);
                }
                d.point.clear();
                d.point.extend(u.iter().zip(&d.step).map(|(a, b)| a + b));
                let mut at_trial = d.trial.take().unwrap_or_else(|| self.linear());
                self.linearise_into(&d.point, &mut at_trial);
                prior.mul_into(&d.point, &mut d.product);
                if at_trial.misfit + 0.5 * dot(&d.point, &d.product) <= phi {
                    u.copy_from_slice(&d.point);
                    d.trial = Some(std::mem::replace(lin, at_trial));
                    d.damping = (d.damping * 0.1).max(1e-12);
                    return Some(predicted);
                }
                d.trial = Some(at_trial);
            }
            d.damping = (d.damping * 10.0).max(REJECTED_DAMPING);
            if d.damping > 1e12 {
                return None;
            }
        }
    }

    /// Laplace log evidence of `s` on the model linearised at `u` (what
    /// [`Self::evidence_step`] makes stationary; the tests check that).
    #[cfg(test)]
    fn log_evidence(&self, lin: &Linear, u: &[f64], s: Smoothing) -> f64 {
        let prior = self.prior(s);
        let pu = prior.mul(u);
        let grad: Vec<f64> = lin.grad.iter().zip(&pu).map(|(a, b)| a + b).collect();
        let Some(f) = self.normal(lin, &prior).into_factor() else {
            return f64::NEG_INFINITY;
        };
        let step = f.solve(&grad);
        // Everything at σ = 1 scaled by 1/σ²: the MAP objective, H = (·)/σ².
        let var = s.sigma_mm * s.sigma_mm;
        let phi = (lin.misfit + 0.5 * dot(u, &pu) - 0.5 * dot(&grad, &step)) / var;
        let m = self.m();
        let n = self.frames() as f64;
        let log_det_h = f.log_det() - n * m as f64 * var.ln();
        // The amplitude's prior is improper (rank n − 2): its log
        // pseudo-determinant is (n − 2) log λ_α plus a constant.
        let mut log_det_prior = (n - 2.0).max(0.0) * s.amplitude.ln();
        for c in 1..m {
            log_det_prior += self
                .component_prior(c, s)
                .factor()
                .map_or(f64::NEG_INFINITY, |f| f.log_det());
        }
        -phi - 0.5 * log_det_h + 0.5 * log_det_prior - self.used() * 2.0 * s.sigma_mm.ln()
    }

    /// One step of MacKay's evidence fixed point at `u` (the MAP for `s`):
    /// each prior weight becomes `λ ← γ / (uᵀ Q u)`, with `γ` the number of
    /// parameters that weight's prior still determines,
    /// `γ = tr(P_c⁻¹ λ Q) − tr(H⁻¹ λ Q)`, and the noise
    /// `σ² ← Σ w ‖r‖² / (n_data − (N − tr(H⁻¹ P)))`, never below
    /// `sigma_floor²`. Its fixed point is where the Laplace evidence is
    /// stationary in every weight (the derivative of `log_evidence` is
    /// zero), so no grid over λ is needed: one banded factorisation and the
    /// band of its inverse per step. `prior` is `s`'s prior precision (the
    /// caller has it from the step before).
    fn evidence_step(
        &self,
        lin: &Linear,
        u: &[f64],
        s: Smoothing,
        prior: &SymBanded,
        sigma_floor: f64,
    ) -> Option<Smoothing> {
        let m = self.m();
        let n = self.frames();
        // H (at σ = 1 scaling) and its inverse band: H_true⁻¹ = σ² H⁻¹.
        let inverse = self.normal(lin, prior).into_factor()?.inverse_band();
        let var = s.sigma_mm * s.sigma_mm;
        // tr(H_true⁻¹ λ Q) for structure `q` on component `c`, from H⁻¹'s
        // block of that component.
        let blocks: Vec<SymBanded> = (0..m).map(|c| inverse.component(c, m)).collect();
        let trace_h =
            |c: usize, q: &SymBanded, lambda: f64| var * lambda * blocks[c].trace_product(q);
        let quad = |c: usize, q: &SymBanded| {
            let uc: Vec<f64> = (0..n).map(|k| u[k * m + c]).collect();
            dot(&uc, &q.mul(&uc))
        };
        let mut next = s;
        // The amplitude: its prior is the curvature penalty alone (rank n − 2).
        let gamma = (n as f64 - 2.0) - trace_h(0, &self.curvature, s.amplitude);
        next.amplitude = gamma.max(1e-3) / quad(0, &self.curvature).max(1e-300);
        // The profile: drift weight shared by the components, and the
        // shrinkage of the terms beyond the linear one.
        let identity = {
            let mut i = SymBanded::zeros(n, 2);
            for k in 0..n {
                i.add(k, k, 1.0);
            }
            i
        };
        let (mut gamma_b, mut quad_b, mut gamma_s, mut quad_s) = (0.0, 0.0, 0.0, 0.0);
        for c in 1..m {
            let own = self.component_prior(c, s).factor()?.inverse_band();
            let within = |q: &SymBanded, lambda: f64| lambda * own.trace_product(q);
            gamma_b += within(&self.drift, s.profile) - trace_h(c, &self.drift, s.profile);
            quad_b += quad(c, &self.drift);
            if c >= 2 {
                gamma_s += within(&identity, s.shape) - trace_h(c, &identity, s.shape);
                quad_s += quad(c, &identity);
            }
        }
        // A prior that leaves the data less than half a parameter (γ < ½)
        // goes to its limit at once (a constant profile, a linear one).
        // There γ and λ uᵀQu both fall as 1/λ, so the fixed point's ratio
        // γ / (λ uᵀQu) no longer changes: above 1 it marches to the limit
        // by the same factor every round (the noisy taper's drift weight:
        // ×1.6 a round from γ = 0.30, five rounds of the eight it took),
        // below 1 it settles where γ* = λ uᵀQu. Either way the rest of the
        // way, ½ ∫ (γ − λ uᵀQu) d ln λ, changes the log evidence by less
        // than γ/2 (a quarter of a nat) and frees less than half a
        // parameter. (At γ < 0.1, as before, the noisy taper example
        // took eight rounds instead of six for the same fit: no joint
        // moved by more than 3e-5 rad, and the truth tests' table is the
        // same to 0.1 µm.) That limit is where such a weight stays:
        // letting it fall again when the fixed point asks (γ/q below the
        // weight) took the clean tip load's backbone from 0.022 to 0.092
        // mm against the truth (the noisy taper's from 0.011 to 0.019 mm).
        let limit = |gamma: f64, quad: f64| {
            if gamma < 0.5 {
                MAX_WEIGHT
            } else {
                gamma / quad.max(1e-300)
            }
        };
        if m > 1 {
            next.profile = limit(gamma_b, quad_b);
        }
        if m > 2 {
            next.shape = limit(gamma_s, quad_s);
        }
        // The noise: the data determine N − tr(H⁻¹ P) parameters.
        let used = (n * m) as f64 - inverse.trace_product(prior);
        let data = 2.0 * self.used();
        let sigma2 = 2.0 * lin.misfit / (data - used).max(1.0);
        next.sigma_mm = sigma2.sqrt().max(sigma_floor);
        // Keep every weight within a range the factorisations can hold.
        for v in [&mut next.amplitude, &mut next.profile, &mut next.shape] {
            *v = v.clamp(1e-12, MAX_WEIGHT);
        }
        Some(next)
    }

    /// Alternates Gauss-Newton and [`Self::evidence_step`] until the
    /// weights settle (to 5 % in each, or `rounds` steps).
    fn fit_hyper(
        &self,
        u: &mut [f64],
        mut s: Smoothing,
        sigma_floor: f64,
        rounds: usize,
    ) -> Chosen {
        // Towards the MAP of the starting weights: the weights' first update
        // must see shapes fitted to the data, not the start's straight
        // profile (which every profile prior would explain perfectly).
        // The rounds' steps go on from the damping (and the buffers) these
        // steps ended with: a start far from the MAP has raised it, and
        // starting again from the least damping would cost a rejected
        // trial, a walk of the track, to climb back.
        let Ok(Converged {
            mut iterations,
            mut lin,
            mut prior,
            mut descent,
        }) = self.converge(u, s, START_ITERATIONS, || ControlFlow::Continue(()))
        else {
            return Chosen::unsettled(s, 0); // never: nothing here stops it
        };
        // The fixed point converges geometrically, slowly where a weight is
        // large; every other round each prior weight's last two steps in
        // log space are extrapolated to the limit of their geometric series
        // ([`aitken_factor`]): steps that do not shrink are a weight
        // marching through the evidence's flat tail towards its limit. The
        // noise σ is not extrapolated: every residual determines it, so it
        // has no flat tail to march through, and steps of it that grow
        // mean the shapes are still leaving the start (a step of it after
        // one of zero, the noise held at its floor, had already read as a
        // march on the noisy taper example and doubled σ for a round,
        // 0.050 → 0.098 mm). Extrapolated as a march, such steps (+0.05,
        // then +0.17 in log σ) had multiplied σ by 24 for a round on a
        // noisy track bending both ways whose profile changes sign (0.048
        // → 1.36 mm, with the drift weight ×148 in the same round): misfit
        // read as noise then took both profile weights to their limits,
        // where they stay, and the changing profile was averaged away
        // (0.106 mm against the truth, `tests/data/bothways_flip`; 0.024 mm
        // with σ left alone, and no case of the truth table moved by more
        // than 0.1 µm). (A weight that lands where its prior
        // leaves less than half a parameter goes to its limit in the next
        // round and stays there: see `evidence_step`.)
        let mut previous: Option<[f64; 4]> = None;
        // Extrapolations that overshot bound the later ones (`Overshoots`).
        let mut overshoots = Overshoots::default();
        // One linearisation a round serves the weights' update and then
        // one Gauss-Newton step: shapes and weights converge together.
        for round in 0..rounds {
            let Some(mut next) = self.evidence_step(&lin, u, s, &prior, sigma_floor) else {
                return Chosen::unsettled(s, iterations);
            };
            let steps = [
                (next.amplitude / s.amplitude).ln(),
                (next.profile / s.profile).ln(),
                (next.shape / s.shape).ln(),
                (next.sigma_mm / s.sigma_mm).ln(),
            ];
            let settled = steps.iter().all(|d| d.abs() < 0.05);
            overshoots.observe(&steps);
            if let Some(before) = previous.take() {
                // The three prior weights; σ (the last step) is left as the
                // fixed point put it.
                let weights: [&mut f64; 3] =
                    [&mut next.amplitude, &mut next.profile, &mut next.shape];
                let mut jumps = [(0.0, 0.0); 3];
                for (i, ((value, d), b)) in weights.into_iter().zip(steps).zip(before).enumerate() {
                    let from = value.ln();
                    *value *= overshoots.bound(i, from, aitken_factor(b, d));
                    *value = value.clamp(1e-12, MAX_WEIGHT);
                    jumps[i] = (from, value.ln());
                }
                overshoots.jumped = Some(jumps);
            } else {
                previous = Some(steps);
            }
            s = next;
            prior = self.prior(s);
            let negligible = NEGLIGIBLE_GAIN * s.sigma_mm * s.sigma_mm;
            let moved = self.step(u, &mut lin, &prior, &mut descent, negligible);
            iterations += 1;
            // No step taken: `u` is the MAP of the final weights, and `lin`
            // is linearised there.
            if round > 0 && settled && moved.is_none_or(|p| p <= negligible) {
                return Chosen {
                    smoothing: s,
                    iterations,
                    map: Some(Converged {
                        iterations: 0,
                        lin,
                        prior,
                        descent,
                    }),
                };
            }
        }
        Chosen::unsettled(s, iterations)
    }

    /// The Gauss-Newton matrix (for `σ`) where `at` ended, factored in the
    /// prior's storage.
    fn hessian_factor(&self, at: Converged, s: Smoothing) -> Option<Factor> {
        let mut h = at.prior;
        self.add_data(&at.lin, &mut h);
        h.scale(1.0 / (s.sigma_mm * s.sigma_mm));
        h.into_factor()
    }
}

/// What the evidence's extrapolations (in [`Problem::fit_hyper`]) have
/// overshot. A jump the fixed point then walks back (its next step goes
/// the other way) overshot: that weight's fixed point lies between where
/// the jump left and where it landed, and a later jump that would land
/// beyond that bracket lands halfway to its end instead. On tips rounded
/// to 0.2 mm pixels, the noise held at the rounding's floor, the profile
/// weight's plain steps were slow (+7 % and −5 % a round), each pair of
/// them was extrapolated ×2.3 past the fixed point, and the weight cycled
/// between 1.8·10⁴ and 5.2·10⁴ through both runs of 50 rounds (65 M
/// instructions against 7.8 M once bounded).
#[derive(Debug, Clone, Copy)]
struct Overshoots {
    /// Per prior weight, the range of its log its fixed point lies in.
    bracket: [(f64, f64); 3],
    /// Where the last round's jumps took each weight's log, from and to.
    jumped: Option<[(f64, f64); 3]>,
}

impl Default for Overshoots {
    fn default() -> Self {
        Self {
            bracket: [(f64::NEG_INFINITY, f64::INFINITY); 3],
            jumped: None,
        }
    }
}

impl Overshoots {
    /// Reads the round's plain steps in log space (the three weights, then
    /// σ) against the jumps of the round before.
    fn observe(&mut self, steps: &[f64; 4]) {
        let Some(jumps) = self.jumped.take() else {
            return;
        };
        for ((range, (from, to)), d) in self.bracket.iter_mut().zip(jumps).zip(steps) {
            if (to - from) * d < 0.0 {
                let (low, high) = (from.min(to), from.max(to));
                *range = if range.0 <= high && low <= range.1 {
                    (range.0.max(low), range.1.min(high))
                } else {
                    (low, high)
                };
            }
        }
    }

    /// The extrapolation `factor` for weight `i`, whose log is `from`,
    /// kept inside its bracket. A weight the plain steps took out of its
    /// bracket has left a fixed point that has since moved (the shapes
    /// were still leaving the start when it turned back): it is free again.
    fn bound(&mut self, i: usize, from: f64, factor: f64) -> f64 {
        let range = &mut self.bracket[i];
        if !(range.0..=range.1).contains(&from) {
            *range = (f64::NEG_INFINITY, f64::INFINITY);
        }
        let (low, high) = *range;
        let to = from + factor.ln();
        if to > high {
            (0.5 * (high - from)).max(0.0).exp()
        } else if to < low {
            (0.5 * (low - from)).min(0.0).exp()
        } else {
            factor
        }
    }
}

/// The factor that takes a weight from where its last log step `d` left
/// it to the limit of the geometric series that step and the one before,
/// `b`, begin (Aitken's Δ² in log space): 1 unless both go the same way;
/// a ratio of at least 0.95 (steps that do not shrink) counts as 0.95, and
/// the jump is at most e⁵ either way. A step after one of zero has no
/// ratio and is not extrapolated.
fn aitken_factor(b: f64, d: f64) -> f64 {
    let ratio = d / b;
    if ratio > 0.0 && ratio.is_finite() {
        let ratio = ratio.min(0.95);
        (d * ratio / (1.0 - ratio)).clamp(-5.0, 5.0).exp()
    } else {
        1.0
    }
}

/// Where a fit is, for progress reports: `(done, total)` in passes.
pub type FitProgress = (usize, usize);

/// Below this tip noise (per mm of actuator: 0.2 µm on 20 mm, far below
/// any camera) a track is taken as noise-free, and each fitted shape is
/// conditioned on its tip exactly.
pub const NOISE_FREE_PER_LENGTH: f64 = 1e-5;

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
    let mut u = vec![0.0; n * m];
    for (k, p) in tips.smoothed.iter().enumerate() {
        u[k * m] = 2.0 * (p.y.atan2(p.x) - NEUTRAL_ANGLE);
    }
    // The fit's σ never goes below the tips' noise, nor below the level at
    // which a track counts as noise-free: there the shapes are fitted as
    // smoothly as at that level and then conditioned on each tip exactly,
    // rather than bending model error into the profile.
    // Initial hyperparameters: the tip smoother's λ carried over (x ≈ α L / 2
    // near neutral; both in units of the median step); the profile's
    // priors of unit scale.
    let sigma0 = tips.sigma_mm.max(NOISE_FREE_PER_LENGTH * length);
    let mut s = Smoothing {
        amplitude: (tips.lambda * (0.5 * length).powi(2) / (sigma0 * sigma0)).max(1e-12),
        profile: 1.0,
        shape: 1.0,
        sigma_mm: sigma0,
    };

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
    let sub = Problem::new(
        &family,
        &sub_times,
        pick.iter().map(|&k| z[k]).collect(),
        pick.iter().map(|&k| weights[k]).collect(),
    );
    let mut us: Vec<f64> = pick
        .iter()
        .flat_map(|&k| u[k * m..(k + 1) * m].to_vec())
        .collect();
    // A second run of the fixed point, from where the first stopped, when
    // that one did not settle within its rounds. The choice is passes 1
    // and 2 of the four either way.
    let mut map = None;
    for run in 1..=2 {
        let chosen = sub.fit_hyper(&mut us, s, sigma0, 50);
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
    pass = 2;
    let problem;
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
            if let Some(step) = family.amplitude_step(q, tips.smoothed[k], &mut jac) {
                q[0] += step;
            }
        }
        problem = Problem::new(&family, &times, z.to_vec(), weights);
        &problem
    };
    // On an undecimated track whose weights settled, the choice ended at
    // their MAP.
    let converged = match map.filter(|_| stride == 1) {
        Some(map) => map,
        None => problem
            .converge(&mut u, s, MAX_ITERATIONS, || progress(pass))
            .ok()?,
    };
    iterations += converged.iterations;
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
    let noise_free = tips.sigma_mm <= NOISE_FREE_PER_LENGTH * length;
    // A flagged frame whose tip the shapes reach on the way between its
    // neighbours' is caught mid-transition, not a glitch (see
    // `reached_between`): within the outlier radius of the noise, as the
    // smoother's own check measures it.
    let reach_mm = smoothing::outlier_radius() * smoothing::glitch_sigma(tips.sigma_mm, length);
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
                // from that side along the path.
                let way = match sides {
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
        noise_mm: tips.sigma_mm,
        noise_estimated,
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
    uniform[0] = 2.0 * (target.y.atan2(target.x) - NEUTRAL_ANGLE);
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
    let tolerance = 1e-12 * family.lengths.iter().sum::<f64>();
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
        let mut scale = 1.0;
        loop {
            let trial: Vec<f64> = (0..m).map(|a| q[a] + scale * step[a]).collect();
            let mut trial_jac = vec![0.0; 2 * m];
            let trial_r = target - family.tip_and_jacobian(&trial, &mut trial_jac);
            if trial_r.norm() < r.norm() {
                q = trial;
                r = trial_r;
                jac = trial_jac;
                break;
            }
            scale *= 0.5;
            if scale < 1e-9 {
                return None;
            }
        }
    }
    (r.norm() <= tolerance).then_some(q)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn aitken_extrapolates_a_geometric_series_and_nothing_after_a_zero_step() {
        // Steps 0.4 then 0.2 (ratio ½): the series has 0.2 more to go.
        let f = aitken_factor(0.4, 0.2);
        assert!((f.ln() - 0.2).abs() < 1e-12, "{f}");
        // A step back, or a step after none (a weight held at its floor):
        // no series, no jump.
        assert_eq!(aitken_factor(0.4, -0.2), 1.0);
        assert_eq!(aitken_factor(0.0, 0.03), 1.0);
        assert_eq!(aitken_factor(0.0, 0.0), 1.0);
        // Steps that do not shrink count as shrinking by 0.95, and a jump
        // is at most e⁵.
        let march = aitken_factor(0.1, 0.1);
        assert!((march.ln() - 0.1 * 0.95 / 0.05).abs() < 1e-12, "{march}");
        assert_eq!(aitken_factor(0.5, 0.5), 5f64.exp());
        assert_eq!(aitken_factor(-0.5, -0.5), (-5f64).exp());
    }

    #[test]
    fn an_overshot_extrapolation_bounds_the_later_ones_until_the_weight_leaves() {
        let mut o = Overshoots::default();
        // No overshoot seen: any factor stands.
        assert_eq!(o.bound(1, 1.0, 20.0), 20.0);
        // The profile weight's log jumped 1 → 3 and the next plain step
        // walked it back: its fixed point lies in (1, 3). The others went
        // on the way they had jumped, or did not jump.
        o.jumped = Some([(5.0, 6.0), (1.0, 3.0), (2.0, 2.0)]);
        o.observe(&[0.1, -0.05, 0.3, 0.0]);
        assert_eq!(o.bracket[0], (f64::NEG_INFINITY, f64::INFINITY));
        assert_eq!(o.bracket[1], (1.0, 3.0));
        assert_eq!(o.bracket[2], (f64::NEG_INFINITY, f64::INFINITY));
        // From 2.5, a jump past 3 lands halfway there; one inside stands,
        // and so does the other way within the bracket.
        assert!((o.bound(1, 2.5, 2.0).ln() - 0.25).abs() < 1e-12);
        assert_eq!(o.bound(1, 2.5, 1.2), 1.2);
        assert!((o.bound(1, 2.5, (-3.0f64).exp()).ln() + 0.75).abs() < 1e-12);
        // Plain steps that took the weight beyond 3 free it again.
        assert_eq!(o.bound(1, 3.5, 20.0), 20.0);
        assert_eq!(o.bracket[1], (f64::NEG_INFINITY, f64::INFINITY));
    }

    #[test]
    fn joint_sds_are_the_square_roots_of_the_propagated_covariance() {
        // First-order propagation J Σ Jᵀ with J by central differences of
        // the joints (`Chain::joints` of the family's angles), on an uneven
        // chain, for every number of profile terms, against the walk's.
        let chain = Chain::from_lengths(vec![1.0, 2.5, 0.75, 3.0, 1.5, 2.0, 1.25, 4.0]).unwrap();
        for terms in 1..=MAX_PROFILE_TERMS {
            let family = ProfileFamily::new(&chain, terms);
            let m = family.parameters();
            let q: Vec<f64> = (0..m).map(|a| [0.9, -0.4, 0.3, -0.2, 0.1][a]).collect();
            // Σ = A Aᵀ with a fixed, full A: correlated, positive definite.
            let a = DMatrix::from_fn(m, m, |i, j| 0.01 * (1.0 + i as f64 + 0.5 * (i * j) as f64));
            let cov = &a * a.transpose();
            let joints = |q: &[f64]| chain.joints(&family.angles(q));
            let h = 1e-6;
            let mut jac = DMatrix::zeros(2 * (chain.links() + 1), m);
            for c in 0..m {
                let (mut up, mut down) = (q.clone(), q.clone());
                up[c] += h;
                down[c] -= h;
                for (k, (p, n)) in joints(&up).iter().zip(joints(&down)).enumerate() {
                    jac[(2 * k, c)] = (p.x - n.x) / (2.0 * h);
                    jac[(2 * k + 1, c)] = (p.y - n.y) / (2.0 * h);
                }
            }
            let propagated = &jac * &cov * jac.transpose();
            let cov_rows: Vec<f64> = cov.transpose().iter().copied().collect();
            let sds = family.joint_sds(&q, &cov_rows);
            assert_eq!(sds.len(), chain.links() + 1);
            for (k, sd) in sds.iter().enumerate() {
                for (axis, got) in [sd.x, sd.y].into_iter().enumerate() {
                    let want = propagated[(2 * k + axis, 2 * k + axis)].max(0.0).sqrt();
                    assert!(
                        (got - want).abs() <= 1e-7 * (1.0 + want),
                        "{terms} terms, joint {k}, axis {axis}: {got} vs {want}"
                    );
                }
            }
        }
    }

    #[test]
    fn the_evidence_fixed_point_is_a_maximum_of_the_laplace_evidence() {
        // A taper actuator's step response with seeded 0.05 mm noise.
        let chain = Chain::uniform(16, 20.0).unwrap();
        let family = ProfileFamily::new(&chain, 2);
        let mut seed = 3u64;
        let mut normal = move || 0.05 * smoothing::tests::noise(&mut seed);
        let t: Vec<f64> = (0..60).map(|k| k as f64 * 0.5).collect();
        let z: Vec<Point> = t
            .iter()
            .map(|t| {
                let q = [-0.8 * (1.0 - (-t / 6.0).exp()), -0.25, 0.05];
                let mut jac = vec![0.0; 6];
                family.tip_and_jacobian(&q, &mut jac) + Point::new(normal(), normal())
            })
            .collect();
        let problem = Problem::new(&family, &t, z.clone(), vec![1.0; t.len()]);
        let mut u = vec![0.0; t.len() * 3];
        for (k, p) in z.iter().enumerate() {
            u[k * 3] = 2.0 * (p.y.atan2(p.x) - NEUTRAL_ANGLE);
        }
        let start = Smoothing {
            amplitude: 1e3,
            profile: 1.0,
            shape: 1.0,
            sigma_mm: 0.05,
        };
        let chosen = problem.fit_hyper(&mut u, start, 1e-3, 500);
        let s = chosen.smoothing;
        let lin = chosen.map.expect("the weights settle").lin;
        let best = problem.log_evidence(&lin, &u, s);
        let fields: [fn(&mut Smoothing) -> &mut f64; 4] = [
            |s| &mut s.amplitude,
            |s| &mut s.profile,
            |s| &mut s.shape,
            |s| &mut s.sigma_mm,
        ];
        for (i, field) in fields.iter().enumerate() {
            for factor in [0.5, 2.0] {
                let mut other = s;
                let v = field(&mut other);
                if *v >= MAX_WEIGHT {
                    continue; // at its limit: the evidence is flat there
                }
                *v *= factor;
                let e = problem.log_evidence(&lin, &u, other);
                assert!(
                    e <= best + 1e-6 * best.abs(),
                    "weight {i} × {factor}: {e} > {best} ({s:?})"
                );
            }
        }
        // σ comes out at the noise that was added.
        assert!((s.sigma_mm - 0.05).abs() < 0.01, "{s:?}");
    }
}
