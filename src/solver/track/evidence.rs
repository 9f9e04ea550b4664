//! The joint fit of a whole track as one posterior: the tips' misfit
//! weighted by σ, with priors on the amplitudes' curvature in time, the
//! profile's drift and its terms beyond the linear one. Gauss-Newton
//! (Levenberg-Marquardt damped, one banded solve a step) finds its MAP for
//! given prior weights ([`Problem::converge`]); MacKay's evidence fixed
//! point, alternated with those steps, chooses the weights and σ
//! ([`Problem::fit_hyper`]). Pure numerics: no I/O, no frames' output.

use std::ops::ControlFlow;

use super::family::ProfileFamily;
use super::MAX_PROFILE_TERMS;
use crate::kinematics::Point;
use crate::solver::banded::{Factor, SymBanded};
use crate::solver::{dot, smoothing};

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

/// How many times the misfit's squares along the tip path must exceed
/// those across it for the misfit to count as motion the fit did not
/// follow ([`Problem::misfit_along_path`]). For noise the two are about
/// equal (their ratio's spread about `2 / √K` on `K` frames, 0.6 on 12
/// frames); for a tip that jumps along its path, the across part is the
/// path's own bend over the jumps.
const ALONG_PATH: f64 = 4.0;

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
pub(super) const MAX_ITERATIONS: u32 = 60;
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

impl Smoothing {
    /// Whether the profile's drift weight is at its limit: one profile
    /// for the whole track, where the weight stays once there (see
    /// `evidence_step`).
    pub fn profile_held(&self) -> bool {
        self.profile >= MAX_WEIGHT
    }
}

/// The problem on one time grid.
pub(super) struct Problem<'a> {
    family: &'a ProfileFamily,
    z: Vec<Point>,
    w: Vec<f64>,
    /// `Σ c_m (D²·)²` on the grid (the amplitude's prior).
    curvature: SymBanded,
    /// `Σ (Δ·)² / h` on the grid (the profile's prior).
    drift: SymBanded,
    /// The weights of each tip's x and y residual ([`Problem::weigh_axes`]).
    axes: (f64, f64),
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
pub(super) struct Converged {
    /// Gauss-Newton steps taken.
    pub(super) iterations: u32,
    /// The data term linearised at the final iterate.
    lin: Linear,
    /// The prior precision it converged under.
    prior: SymBanded,
    /// The damping it ended with, and its buffers, for steps that follow.
    descent: Descent,
}

/// How far the shapes go towards the MAP of one round's weights before
/// [`Problem::fit_hyper`] updates the weights again.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Pace {
    /// One Gauss-Newton step a round: shapes and weights converge
    /// together, one linearisation serving both (the first choice, and
    /// the cheapest).
    Together,
    /// Steps until the shapes are at the MAP of the round's weights, where
    /// MacKay's update is exact. One step a round can leave the shapes far
    /// from it where a weight has just jumped (to its limit, or by an
    /// extrapolation): the noise level then read off their misfit can be
    /// several times the noise, and a profile weight that leaves the data
    /// less than half a parameter at that level goes to its limit, where
    /// it stays. So the mode this pace reaches can differ.
    ShapesFirst,
}

/// Where [`Problem::fit_hyper`] ended.
pub(super) struct Chosen {
    /// The prior weights and σ it chose.
    pub(super) smoothing: Smoothing,
    /// Gauss-Newton steps taken.
    pub(super) iterations: u32,
    /// When the weights settled: the MAP for them, which the rounds' last
    /// (negligible) step has already found, so a fit on the same frames
    /// need not look for it again (on the 81-frame noisy taper that had
    /// been a walk of the track and a factorisation, 4.5 % of its solve).
    pub(super) map: Option<Converged>,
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
    pub(super) fn new(family: &'a ProfileFamily, t: &[f64], z: Vec<Point>, w: Vec<f64>) -> Self {
        Self {
            family,
            z,
            w,
            curvature: smoothing::curvature_penalty(t, 1.0),
            drift: smoothing::drift_penalty(t, 1.0),
            axes: (1.0, 1.0),
        }
    }

    /// Weighs the tips' x and y by noise whose σ_y / σ_x is `ratio`. The
    /// weights `(1 + r²) / 2` and `(1 + r²) / (2 r²)` keep σ the noise's
    /// root mean square per coordinate, as the tips' noise is reported,
    /// so every level it is compared with keeps its meaning.
    pub(super) fn weigh_axes(&mut self, ratio: f64) {
        let r2 = ratio * ratio;
        self.axes = (0.5 * (1.0 + r2), 0.5 * (1.0 + r2) / r2);
    }

    fn frames(&self) -> usize {
        self.z.len()
    }

    /// The measured tips it fits, frame by frame.
    pub(super) fn tips(&self) -> &[Point] {
        &self.z
    }

    fn m(&self) -> usize {
        self.family.parameters()
    }

    /// Frames in use: every frame of nonzero weight (a frame weighed down
    /// by its own noise still counts whole towards σ's degrees of
    /// freedom, its weight being that noise's share of σ).
    fn used(&self) -> f64 {
        self.w.iter().filter(|&&w| w > 0.0).count() as f64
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
            let (ax, ay) = self.axes;
            *misfit += 0.5 * wk * (ax * r.x * r.x + ay * r.y * r.y);
            let mut block = blocks[k * per_frame..(k + 1) * per_frame].iter_mut();
            for a in 0..m {
                grad[k * m + a] -= wk * (ax * jac[a] * r.x + ay * jac[m + a] * r.y);
                for b in 0..=a {
                    if let Some(e) = block.next() {
                        *e = wk * (ax * jac[a] * jac[b] + ay * jac[m + a] * jac[m + b]);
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
    pub(super) fn converge(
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

    /// Whether the misfit at `u` lies along the shapes' tip path rather
    /// than about it: the residuals' squares along each frame's amplitude
    /// direction `∂tip/∂α` exceed those across it [`ALONG_PATH`]-fold.
    /// Noise scatters tips alike in every direction (the two are about
    /// equal, the along part a little less where the amplitudes follow
    /// it); motion the fit did not follow moves them along the path. Read
    /// off the data term's linearisation (`at`'s where the weights settled
    /// there): the amplitude's gradient is `J_αᵀ r` and its diagonal entry
    /// `‖J_α‖²`, so the part along is their quotient's sum.
    pub(super) fn misfit_along_path(&self, at: Option<&Converged>, u: &[f64]) -> bool {
        let fresh;
        let lin = match at {
            Some(c) => &c.lin,
            None => {
                fresh = self.linearise(u);
                &fresh
            }
        };
        let m = self.m();
        let per_frame = m * (m + 1) / 2;
        let along: f64 = (0..self.frames())
            .filter(|&k| self.w[k] > 0.0 && lin.blocks[k * per_frame] > 0.0)
            .map(|k| lin.grad[k * m].powi(2) / (self.w[k] * lin.blocks[k * per_frame]))
            .sum();
        let across = 2.0 * lin.misfit - along;
        along > ALONG_PATH * across
    }

    /// Laplace log evidence of `s` with the model linearised at `u`, its
    /// MAP for `s`: what compares two modes of the evidence that the fixed
    /// point reached from different starts (see `fit_track`).
    pub(super) fn log_evidence_at(&self, u: &[f64], s: Smoothing) -> f64 {
        self.log_evidence(&self.linearise(u), u, s)
    }

    /// Laplace log evidence of `s` on the model linearised at `u` (what
    /// [`Self::evidence_step`] makes stationary; the tests check that).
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

    /// Alternates Gauss-Newton, at `pace`, and [`Self::evidence_step`]
    /// until the weights settle (to 5 % in each, or `rounds` steps).
    pub(super) fn fit_hyper(
        &self,
        u: &mut [f64],
        mut s: Smoothing,
        sigma_floor: f64,
        rounds: usize,
        pace: Pace,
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
                for (i, ((value, d), b)) in weights.into_iter().zip(steps).zip(before).enumerate() {
                    *value = overshoots.jump(i, *value, aitken_factor(b, d));
                }
            } else {
                previous = Some(steps);
            }
            s = next;
            prior = self.prior(s);
            let negligible = NEGLIGIBLE_GAIN * s.sigma_mm * s.sigma_mm;
            let mut moved = self.step(u, &mut lin, &prior, &mut descent, negligible);
            iterations += 1;
            if pace == Pace::ShapesFirst {
                // At the MAP by `converge`'s measure: negligible per frame.
                let at_map = negligible * self.frames() as f64;
                for _ in 1..MAX_ITERATIONS {
                    if moved.is_none_or(|p| p <= at_map) {
                        break;
                    }
                    moved = self.step(u, &mut lin, &prior, &mut descent, negligible);
                    iterations += 1;
                }
            }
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
    pub(super) fn hessian_factor(&self, at: Converged, s: Smoothing) -> Option<Factor> {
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

    /// Weight `i` at `value` moved on by the extrapolation `factor`, kept
    /// inside its bracket and within the weights' range; the jump is
    /// recorded for the next round's [`Self::observe`]. A weight the plain
    /// steps took out of its bracket has left a fixed point that has since
    /// moved (the shapes were still leaving the start when it turned
    /// back): it is free again.
    fn jump(&mut self, i: usize, value: f64, factor: f64) -> f64 {
        let from = value.ln();
        let range = &mut self.bracket[i];
        if !(range.0..=range.1).contains(&from) {
            *range = (f64::NEG_INFINITY, f64::INFINITY);
        }
        let (low, high) = *range;
        let to = from + factor.ln();
        let factor = if to > high {
            (0.5 * (high - from)).max(0.0).exp()
        } else if to < low {
            (0.5 * (low - from)).min(0.0).exp()
        } else {
            factor
        };
        let next = (value * factor).clamp(1e-12, MAX_WEIGHT);
        self.jumped.get_or_insert([(0.0, 0.0); 3])[i] = (from, next.ln());
        next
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::{arc_turn_rad, Chain};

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
        let e = f64::exp;
        let mut o = Overshoots::default();
        // No overshoot seen: any factor stands, and the jump is recorded.
        assert_eq!(o.jump(1, e(1.0), 20.0), e(1.0) * 20.0);
        assert_eq!(o.jumped.unwrap()[1], (1.0, (e(1.0) * 20.0).ln()));
        // The profile weight's log jumped 1 → 3 and the next plain step
        // walked it back: its fixed point lies in (1, 3). The others went
        // on the way they had jumped, or did not jump.
        o.jumped = Some([(5.0, 6.0), (1.0, 3.0), (2.0, 2.0)]);
        o.observe(&[0.1, -0.05, 0.3, 0.0]);
        assert_eq!(o.jumped, None);
        assert_eq!(o.bracket[0], (f64::NEG_INFINITY, f64::INFINITY));
        assert_eq!(o.bracket[1], (1.0, 3.0));
        assert_eq!(o.bracket[2], (f64::NEG_INFINITY, f64::INFINITY));
        // From 2.5, a jump past 3 lands halfway there; one inside stands,
        // and so does the other way within the bracket.
        assert!((o.jump(1, e(2.5), 2.0).ln() - 2.75).abs() < 1e-12);
        assert_eq!(o.jump(1, e(2.5), 1.2), e(2.5) * 1.2);
        assert!((o.jump(1, e(2.5), e(-3.0)).ln() - 1.75).abs() < 1e-12);
        // Plain steps that took the weight beyond 3 free it again.
        assert_eq!(o.jump(1, e(3.5), 20.0), e(3.5) * 20.0);
        assert_eq!(o.bracket[1], (f64::NEG_INFINITY, f64::INFINITY));
        // The weights' range holds whatever the factor.
        assert_eq!(o.jump(0, 1e9, 1e3), MAX_WEIGHT);
    }

    /// Tips about one shape: scattered by noise in every direction, the
    /// misfit is not along the path; moved by a drive to a new amplitude
    /// at every frame, it is (the path's bend over the jumps is across).
    #[test]
    fn a_misfit_of_motion_lies_along_the_tip_path_and_noise_does_not() {
        let chain = Chain::uniform(16, 20.0).unwrap();
        let family = ProfileFamily::new(&chain, 2);
        let mut seed = 5u64;
        let frames = 40;
        let t: Vec<f64> = (0..frames).map(|k| k as f64).collect();
        let rest = [-0.5, -0.2, 0.0];
        let u: Vec<f64> = (0..frames).flat_map(|_| rest).collect();
        let misfit = |z: Vec<Point>| {
            Problem::new(&family, &t, z, vec![1.0; frames]).misfit_along_path(None, &u)
        };
        let at_rest = family.tip(&rest);
        let noisy: Vec<Point> = (0..frames)
            .map(|_| {
                let mut d = || 0.05 * smoothing::tests::noise(&mut seed);
                at_rest + Point::new(d(), d())
            })
            .collect();
        assert!(!misfit(noisy));
        let jumping: Vec<Point> = (0..frames)
            .map(|k| family.tip(&[-0.5 + 0.6 * ((k * 7) % 11) as f64 / 11.0 - 0.3, -0.2, 0.0]))
            .collect();
        assert!(misfit(jumping));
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
        // At either pace (the shapes at each round's MAP or not).
        for pace in [Pace::Together, Pace::ShapesFirst] {
            let mut u = vec![0.0; t.len() * 3];
            for (k, p) in z.iter().enumerate() {
                u[k * 3] = arc_turn_rad(*p);
            }
            evidence_is_at_a_maximum(&problem, &mut u, pace);
        }
    }

    fn evidence_is_at_a_maximum(problem: &Problem, u: &mut [f64], pace: Pace) {
        let start = Smoothing {
            amplitude: 1e3,
            profile: 1.0,
            shape: 1.0,
            sigma_mm: 0.05,
        };
        let chosen = problem.fit_hyper(u, start, 1e-3, 500, pace);
        let s = chosen.smoothing;
        let lin = chosen.map.expect("the weights settle").lin;
        let best = problem.log_evidence(&lin, u, s);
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
                let e = problem.log_evidence(&lin, u, other);
                assert!(
                    e <= best + 1e-6 * best.abs(),
                    "{pace:?}: weight {i} × {factor}: {e} > {best} ({s:?})"
                );
            }
        }
        // σ comes out at the noise that was added.
        assert!((s.sigma_mm - 0.05).abs() < 0.01, "{pace:?}: {s:?}");
    }
}
