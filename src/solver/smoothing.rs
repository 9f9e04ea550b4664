//! The tip track seen as a noisy signal: a robust smoothing spline, the
//! noise level it implies, and the frames it cannot explain.
//!
//! # The smoother
//!
//! Each tip coordinate `z_k` at time `t_k` (any spacing) is fitted by the
//! sequence `f` that minimises
//!
//! ```text
//! Σ_k w_k (z_k − f_k)²  +  λ Σ_m c_m (D²f)_m²
//! ```
//!
//! where `(D²f)_m` is the second divided difference at interior frame `m`
//! and `c_m` half the time span it covers: the discrete form of a cubic
//! smoothing spline's `∫ f''(t)² dt`. x and y share `λ`, chosen by
//! generalised cross-validation (GCV, Craven & Wahba 1979): the `λ` that
//! minimises `RSS / (1 − tr H / K')²`, with `H` the influence matrix
//! (its diagonal is read off the band of the inverse, never a dense matrix).
//! On a long track the scan over every decade runs on a decimated copy
//! ([`SCAN_FRAMES`]) and the whole track refines its λ.
//!
//! # Noise and outliers
//!
//! The noise level is the classical estimate from the smoother's residuals,
//! `σ̂² = RSS / (2 (K' − tr H))` over the `K'` frames in use (two coordinates
//! each), checked against an estimate from second differences that steps
//! of the drive and glitches do not reach: where one global λ has missed
//! the motion (interpolated a step, noise and all, or smoothed through a
//! train of them) the two disagree, and the smoother's estimates on short
//! windows, each with its own λ, decide (`checked_against_differences`).
//! Neither estimate sees the error of tips rounded to a grid (a tracker
//! that reports whole pixels) where the tip rests or moves slowly: the
//! rounded tip then holds still for frames on end. So where each
//! coordinate's values lie on one grid of step `q`, the estimate is never
//! below the rounding's own `q / √12` ([`rounding_sigma`]).
//! A frame is an **outlier** when its standardised residual
//! `‖r_k‖ / √(1 − H_kk)` exceeds `T σ̂` with `T = √(−2 ln p)`: the radius a
//! 2-D Gaussian error exceeds with probability `p = 10⁻⁶` (T ≈ 5.26), so a
//! 100,000-frame track of pure noise flags about one frame in ten. Outlier
//! frames get weight 0 and the fit is repeated until the set is stable; a
//! tracking glitch thus stops pulling on its neighbours, and during the
//! robust passes `σ̂` comes from the median absolute residual, which the
//! glitches themselves cannot inflate (and the difference estimate is
//! taken again without the frames flagged). GCV itself is not robust: where its
//! first λ interpolates a track whose second differences are noise's (a
//! glitch at either end, or two in a row, are cheaper to interpolate than
//! to smooth past), its score is taken again with each residual capped at
//! the outlier radius. A flag stands only where no side of the frame
//! continues to it, each side grown a frame at a time through a run of
//! flags (`continuing_sides`: the frames beside a step continue their own
//! side), and the frame also disagrees with the cubic through its
//! neighbours on both sides (`far_from_neighbours`); the frames beside a
//! glitch are judged too, as the spline may have followed one between two.

use crate::kinematics::Point;

use super::banded::SymBanded;
use super::search;

/// Probability that a frame of pure Gaussian noise is flagged as an outlier.
pub const OUTLIER_PROBABILITY: f64 = 1e-6;

/// The outlier radius in units of σ (see the module docs).
pub fn outlier_radius() -> f64 {
    (-2.0 * OUTLIER_PROBABILITY.ln()).sqrt()
}

/// The smallest noise level reported (mm per mm of actuator): below it a
/// track counts as noise-free and the fits interpolate it.
pub const NOISE_FLOOR_PER_LENGTH: f64 = 1e-7;

/// The smallest scale (per mm of actuator) an outlier is measured against:
/// on a noise-free track a frame is a glitch only when it jumps by more
/// than the outlier radius times 1e-4 L (about 0.01 mm on 20 mm), never for
/// the micrometre misfits of a smoothing spline at a sharp start.
pub const GLITCH_FLOOR_PER_LENGTH: f64 = 1e-4;

/// The noise level (mm) a glitch is measured against on an actuator of
/// `length_mm`: `sigma_mm` (given or estimated), never below the glitch
/// floor ([`GLITCH_FLOOR_PER_LENGTH`]).
pub fn glitch_sigma(sigma_mm: f64, length_mm: f64) -> f64 {
    sigma_mm.max(GLITCH_FLOOR_PER_LENGTH * length_mm)
}

/// The noise a track's own resolution implies (mm per coordinate): where
/// each coordinate's values all lie on one grid (a tracker that reports
/// whole pixels, or few decimals), rounding to a grid of step `q` adds an
/// error of standard deviation `q / √12` (uniform over a cell) that no
/// estimate from the track itself sees where the tip rests: there the
/// rounded tip holds still, its differences are nothing, and on a slow
/// track the differences and the smoother took 0.2 mm pixels (0.058 mm of
/// rounding) for a noise-free track (σ̂ 2·10⁻⁶ mm; each pixel step then
/// an outlier, 29 of 81 frames, 0.067 mm against the truth, 0.027 with
/// the rounding's σ given). The two coordinates' rounding variances are
/// averaged (σ is per coordinate); a coordinate with too few distinct
/// values to show a grid of its own (a tip that hardly moves across) is
/// taken on the other's step where its values fit it, and one on no grid
/// counts nothing.
pub fn rounding_sigma(x: &[f64], y: &[f64]) -> f64 {
    let (qx, qy) = (grid_step(x), grid_step(y));
    let qx = qx.or_else(|| qy.filter(|&q| on_grid(&distinct(x), q)));
    let qy = qy.or_else(|| qx.filter(|&q| on_grid(&distinct(y), q)));
    let variance = |q: Option<f64>| q.map_or(0.0, |q| q * q / 12.0);
    (0.5 * (variance(qx) + variance(qy))).sqrt()
}

/// The finite values of `z` in increasing order, values closer than 10⁻⁹
/// of their scale taken as one (a grid point printed or computed twice).
fn distinct(z: &[f64]) -> Vec<f64> {
    let mut v: Vec<f64> = z.iter().copied().filter(|a| a.is_finite()).collect();
    v.sort_unstable_by(f64::total_cmp);
    let same = 1e-9 * v.iter().fold(1.0_f64, |a, b| a.max(b.abs()));
    v.dedup_by(|b, a| *b - *a <= same);
    v
}

/// Whether every one of the increasing values `v` is a whole number of
/// steps `q` (to a hundredth of one) from the smallest.
fn on_grid(v: &[f64], q: f64) -> bool {
    v.iter().all(|a| {
        let cells = (a - v[0]) / q;
        (cells - cells.round()).abs() <= 0.01
    })
}

/// The step of the grid every value of `z` lies on, if there is one: the
/// largest of the smallest gap between distinct values and its parts
/// (halves, thirds, .. eighths: a tip that moves several cells a frame
/// need not visit neighbouring ones) that every value fits
/// ([`on_grid`]). Needs [`GRID_VALUES`] distinct values: each value
/// beyond the two whose gap sets the step fits a given step by chance
/// with odds 1 in 50, so values at full precision (noisy, or a
/// noise-free track's few distinct levels, a drive switched between
/// rests) pass one of the eight steps with odds below 10⁻⁹.
fn grid_step(z: &[f64]) -> Option<f64> {
    let v = distinct(z);
    if v.len() < GRID_VALUES {
        return None;
    }
    let gap = v
        .windows(2)
        .map(|w| w[1] - w[0])
        .fold(f64::INFINITY, f64::min);
    (1..=8)
        .map(|parts| gap / parts as f64)
        .find(|&q| on_grid(&v, q))
}

/// Distinct values a coordinate needs before [`grid_step`] calls them a
/// grid.
const GRID_VALUES: usize = 8;

/// The robust smoothing of a tip track.
#[derive(Debug, Clone)]
pub struct TipSmoothing {
    /// Estimated (or given) tip noise σ per coordinate, mm.
    pub sigma_mm: f64,
    /// The smoothing weight chosen by GCV (time in units of the median
    /// step, so it is dimensionless).
    pub lambda: f64,
    /// Effective degrees of freedom of the fit per coordinate, `tr H`.
    pub effective_dof: f64,
    /// The smoothed tips.
    pub smoothed: Vec<Point>,
    /// Frames the smoother flags as outliers: frames no side of the track
    /// explains, tracking glitches and (where the drive steps about as
    /// fast as the frame rate) frames caught mid-step, which the tip
    /// signal cannot tell apart; the track method tells them apart with
    /// the shapes (`track::reached_between`).
    pub outlier: Vec<bool>,
}

/// The second-difference penalty `Σ c_m (D²f)_m²` on a time grid, as a
/// banded matrix (half-bandwidth 2), with time scaled by `unit`.
pub(crate) fn curvature_penalty(t: &[f64], unit: f64) -> SymBanded {
    let n = t.len();
    let mut p = SymBanded::zeros(n, 2);
    for_each_second_difference(t, unit, |m, row, c| {
        for a in 0..3 {
            for b in 0..=a {
                p.add(m - 1 + a, m - 1 + b, c * row[a] * row[b]);
            }
        }
    });
    p
}

/// The first-difference penalty `Σ_m (f_{m+1} − f_m)² / h_m` (a random
/// walk's precision: constant is free, any change costs), time scaled by
/// `unit`, as a banded matrix of half-bandwidth 2.
pub(crate) fn drift_penalty(t: &[f64], unit: f64) -> SymBanded {
    let n = t.len();
    let mut p = SymBanded::zeros(n, 2);
    for m in 0..n.saturating_sub(1) {
        let c = unit / (t[m + 1] - t[m]);
        p.add(m, m, c);
        p.add(m + 1, m + 1, c);
        p.add(m + 1, m, -c);
    }
    p
}

/// Calls `f(m, [d_{m−1}, d_m, d_{m+1}], c_m)` for each interior frame `m`:
/// the second divided difference's coefficients and its weight.
pub(crate) fn for_each_second_difference(
    t: &[f64],
    unit: f64,
    mut f: impl FnMut(usize, [f64; 3], f64),
) {
    for m in 1..t.len().saturating_sub(1) {
        let h1 = (t[m] - t[m - 1]) / unit;
        let h2 = (t[m + 1] - t[m]) / unit;
        let row = [
            2.0 / (h1 * (h1 + h2)),
            -2.0 / (h1 * h2),
            2.0 / (h2 * (h1 + h2)),
        ];
        f(m, row, 0.5 * (h1 + h2));
    }
}

/// The median time step: the unit in which the smoothing weights are
/// dimensionless.
pub(crate) fn median_step(t: &[f64]) -> f64 {
    let mut steps: Vec<f64> = t.windows(2).map(|w| w[1] - w[0]).collect();
    if steps.is_empty() {
        return 1.0;
    }
    let middle = steps.len() / 2;
    *steps.select_nth_unstable_by(middle, f64::total_cmp).1
}

/// One weighted fit for a given λ.
struct Fit {
    fx: Vec<f64>,
    fy: Vec<f64>,
    /// Diagonal of the influence matrix.
    leverage: Vec<f64>,
    rss: f64,
    /// The residual sum of squares GCV scores: each frame's squared
    /// residual capped at the square of `clip`.
    scored: f64,
    used: f64,
    trace: f64,
}

impl Fit {
    fn gcv(&self) -> f64 {
        let free = (1.0 - self.trace / self.used).max(1e-12);
        self.scored / (self.used * free * free)
    }
}

fn fit(
    penalty: &SymBanded,
    w: &[f64],
    x: &[f64],
    y: &[f64],
    lambda: f64,
    clip: f64,
) -> Option<Fit> {
    let n = w.len();
    let mut a = SymBanded::zeros(n, 2);
    a.add_scaled(penalty, lambda);
    for (k, wk) in w.iter().enumerate() {
        a.add(k, k, *wk);
    }
    let factor = a.into_factor()?;
    let wx: Vec<f64> = (0..n).map(|k| w[k] * x[k]).collect();
    let wy: Vec<f64> = (0..n).map(|k| w[k] * y[k]).collect();
    let fx = factor.solve(&wx);
    let fy = factor.solve(&wy);
    let inv = factor.inverse_band();
    let leverage: Vec<f64> = (0..n).map(|k| w[k] * inv.get(k, k)).collect();
    let cap = clip * clip;
    let (mut rss, mut scored) = (0.0, 0.0);
    for k in 0..n {
        let square = (x[k] - fx[k]).powi(2) + (y[k] - fy[k]).powi(2);
        rss += w[k] * square;
        scored += w[k] * square.min(cap);
    }
    Some(Fit {
        scored,
        fx,
        fy,
        trace: leverage.iter().sum(),
        leverage,
        rss,
        used: w.iter().sum(),
    })
}

/// GCV's λ: a scan over decades from 10⁻⁶ to 10¹⁰, then a parabolic
/// refinement in quarter decades of log λ from the best of them
/// ([`search::maximise`]); with `near` (the last pass's λ, or a long
/// track's decimated copy's) the same refinement from there
/// ([`search::refine`]), without the scan: the robust passes
/// change a few weights, not the motion, and the copy sees the same
/// motion, so the top is close and four fits usually find it.
fn best_lambda(
    penalty: &SymBanded,
    w: &[f64],
    x: &[f64],
    y: &[f64],
    near: Option<f64>,
    clip: f64,
) -> (f64, Option<Fit>) {
    // The best fit seen, kept: the search ends on it more often than not,
    // and a long track's fit is worth not making twice.
    let mut kept: Option<(f64, f64, Fit)> = None;
    let mut score = |log_l: f64| {
        let Some(f) = fit(penalty, w, x, y, 10f64.powf(log_l), clip) else {
            return f64::INFINITY;
        };
        let gcv = f.gcv();
        if kept.as_ref().is_none_or(|(_, best, _)| gcv < *best) {
            kept = Some((log_l, gcv, f));
        }
        gcv
    };
    let best = match near {
        None => search::maximise(-6.0, 10.0, 16, |x| -score(x)),
        Some(l) => search::refine(l.log10(), 0.25, 8, |x| -score(x)),
    };
    let fit = kept.filter(|(at, _, _)| *at == best).map(|(_, _, f)| f);
    (10f64.powf(best), fit)
}

/// Longest track whose first GCV scan runs on every frame. A longer one
/// is scanned on an evenly decimated copy of at most this many frames
/// (the weight is per unit of time, so the copy's λ is the whole track's
/// up to the little the sampling changes it), and the whole track refines
/// that λ by a parabolic search from it.
pub const SCAN_FRAMES: usize = 600;

/// The first pass's starting point for λ: `None` (scan every decade) on a
/// track of at most [`SCAN_FRAMES`] frames, else the λ of its decimated
/// copy, with time in the same `unit`.
fn decimated_lambda(t: &[f64], x: &[f64], y: &[f64], unit: f64, clip: f64) -> Option<f64> {
    if t.len() <= SCAN_FRAMES {
        return None;
    }
    let stride = t.len().div_ceil(SCAN_FRAMES);
    let pick = |v: &[f64]| -> Vec<f64> { v.iter().step_by(stride).copied().collect() };
    let (ts, xs, ys) = (pick(t), pick(x), pick(y));
    let w = vec![1.0; ts.len()];
    Some(best_lambda(&curvature_penalty(&ts, unit), &w, &xs, &ys, None, clip).0)
}

/// Whether frame `k` is farther than `threshold` (scaled by the
/// prediction's own noise gain) from the cubic through its nearest two
/// `kept` neighbours on each side (fewer on one side near the ends of the
/// track; at the ends, where all four lie on one side, `true`: see the
/// body). `None` where fewer than four neighbours are kept.
fn far_from_neighbours(
    t: &[f64],
    x: &[f64],
    y: &[f64],
    kept: &[usize],
    k: usize,
    threshold: f64,
) -> Option<bool> {
    // The kept frames before `k` end at `at`, those after it start at
    // `next` (`k` itself, if kept, is neither).
    let at = kept.partition_point(|&j| j < k);
    let next = at + usize::from(kept.get(at) == Some(&k));
    let mut picked: Vec<usize> = Vec::with_capacity(4);
    let (mut left, mut right) = (at, next);
    while picked.len() < 4 && (left > 0 || right < kept.len()) {
        let take_left =
            left > 0 && (right >= kept.len() || picked.iter().filter(|&&j| j < k).count() < 2);
        if take_left {
            left -= 1;
            picked.push(kept[left]);
        } else {
            picked.push(kept[right]);
            right += 1;
        }
    }
    if picked.len() < 4 {
        return None;
    }
    // At an end of the track there is nothing across: the cubic would only
    // extrapolate, less surely (noise gain √70 a step out on an even grid)
    // than the side's own quadratic (√20) that has refused the frame.
    let across = picked.iter().any(|&j| j < k) && picked.iter().any(|&j| j > k);
    Some(!across || far_from_prediction(t, x, y, &picked, k, threshold))
}

/// Which `flagged` frames continue a side of their run (a maximal run of
/// consecutive flagged frames): the quadratic through the three frames
/// before the run predicts its first frame within `threshold` (scaled by
/// the prediction's noise gain), that frame joins the side, the quadratic
/// through the new last three predicts the next, and so on until one is
/// not predicted; the same from the three frames after the run, backwards.
///
/// A glitch is a frame that neither side explains. A step of the drive (a
/// voltage switched on or off, filmed at 1-2 frames a second) is not: the
/// frames on each side of the jump continue their own side, though they
/// disagree with the cubic across it, which had flagged every frame at
/// every step of a square-wave drive as a glitch and left their shapes to
/// the model, 0.6-1.7 mm from the truth. The one-step quadratic (noise
/// gain √20 on an even grid) still refuses a 2 mm jump at σ = 0.05 mm
/// (radius 5.26 σ: 1.2 mm). Growing each side a frame at a time keeps
/// every prediction one step ahead: a burst of two or three glitches had
/// each been judged against the far side's quadratic extrapolated across
/// the rest of the burst (noise gain 10.5 two steps out, 19 three steps
/// out: 2.9 and 5.2 mm at σ = 0.05 mm), which "explained" 2.8 mm glitches.
fn continuing_sides(
    t: &[f64],
    x: &[f64],
    y: &[f64],
    flagged: &[bool],
    threshold: f64,
) -> Vec<bool> {
    let n = flagged.len();
    let mut continues = vec![false; n];
    let mut start = 0;
    while start < n {
        if !flagged[start] {
            start += 1;
            continue;
        }
        let end = (start..n).find(|&j| !flagged[j]).unwrap_or(n);
        let mut side: Vec<usize> = (0..start).rev().filter(|&j| !flagged[j]).take(3).collect();
        side.reverse();
        for k in start..end {
            if side.len() < 3 || far_from_prediction(t, x, y, &side, k, threshold) {
                break;
            }
            continues[k] = true;
            side.remove(0);
            side.push(k);
        }
        let mut side: Vec<usize> = (end..n).filter(|&j| !flagged[j]).take(3).collect();
        for k in (start..end).rev() {
            if side.len() < 3 || far_from_prediction(t, x, y, &side, k, threshold) {
                break;
            }
            continues[k] = true;
            side.pop();
            side.insert(0, k);
        }
        start = end;
    }
    continues
}

/// Whether frame `k` is farther than `threshold` times the prediction's
/// noise gain from the polynomial through the frames `through` (Lagrange
/// interpolation, or extrapolation where they all lie on one side).
fn far_from_prediction(
    t: &[f64],
    x: &[f64],
    y: &[f64],
    through: &[usize],
    k: usize,
    threshold: f64,
) -> bool {
    let weights: Vec<f64> = through
        .iter()
        .map(|&j| {
            through
                .iter()
                .filter(|&&i| i != j)
                .map(|&i| (t[k] - t[i]) / (t[j] - t[i]))
                .product()
        })
        .collect();
    let gain = (1.0 + weights.iter().map(|c| c * c).sum::<f64>()).sqrt();
    let px: f64 = through.iter().zip(&weights).map(|(&j, c)| c * x[j]).sum();
    let py: f64 = through.iter().zip(&weights).map(|(&j, c)| c * y[j]).sum();
    Point::new(x[k] - px, y[k] - py).norm() > threshold * gain
}

/// The noise σ from second differences (Rice 1984; Gasser, Sroka &
/// Jennen-Steinmetz 1986 for uneven steps): each interior frame's distance
/// from the line through its two neighbours, scaled to unit noise gain,
/// over both coordinates; robustly, the root mean square of the smallest
/// [`DIFFERENCE_KEPT`] of them, corrected for that truncation of a
/// Gaussian. A jump of the drive or a glitch spoils the two or three
/// values beside it, which fall in the discarded tail; a motion too fast
/// for its frame rate adds its own second differences, so the estimate
/// errs high there, and low only by its sampling error: a relative
/// standard deviation of [`DIFFERENCE_SPREAD`]`/√K` over `K` values
/// (simulated white noise, 20 to 300 frames: 1.11-1.15; the median
/// absolute value's is 1.35-1.39). It also says whether the values kept
/// correlate with their neighbours as noise's do.
///
/// The frames `left_out` marks (glitches found) take no part: a value
/// touching one is not formed. (A glitch spoils three values; at 15 % of
/// the frames glitched, 45 % of them, more than the tail discarded, and
/// the estimate had come out at ten times the noise.)
fn difference_sigma(t: &[f64], x: &[f64], y: &[f64], left_out: &[bool]) -> Differences {
    let formed = |k: usize| !(left_out[k - 1] || left_out[k] || left_out[k + 1]);
    // Each coordinate's scaled second differences, in frame order (`None`
    // where one is not formed).
    let scaled = |z: &[f64]| -> Vec<Option<f64>> {
        (1..t.len().saturating_sub(1))
            .map(|k| {
                let a = (t[k + 1] - t[k]) / (t[k + 1] - t[k - 1]);
                let b = 1.0 - a;
                formed(k)
                    .then(|| (z[k] - a * z[k - 1] - b * z[k + 1]) / (1.0 + a * a + b * b).sqrt())
            })
            .collect()
    };
    let (ex, ey) = (scaled(x), scaled(y));
    let mut e2: Vec<f64> = ex.iter().chain(&ey).flatten().map(|e| e * e).collect();
    if e2.is_empty() {
        return Differences {
            sigma_mm: 0.0,
            values: 0,
            like_noise: false,
        };
    }
    let kept = ((DIFFERENCE_KEPT * e2.len() as f64) as usize).clamp(1, e2.len());
    // The smallest `kept` first (in no order): a selection, not a sort.
    let (_, &mut cut, _) = e2.select_nth_unstable_by(kept - 1, f64::total_cmp);
    let mean = e2[..kept].iter().sum::<f64>() / kept as f64;
    // Neighbouring second differences of white noise share two frames and
    // correlate at −2/3; those of a smooth motion at nearly +1. Over the
    // pairs the truncation keeps, their sign says which the values are.
    let (mut lagged, mut square) = (0.0, 0.0);
    for e in [&ex, &ey] {
        for w in e.windows(2) {
            if let [Some(a), Some(b)] = *w {
                if a * a <= cut && b * b <= cut {
                    lagged += a * b;
                    square += 0.5 * (a * a + b * b);
                }
            }
        }
    }
    Differences {
        sigma_mm: (mean / truncated_variance(DIFFERENCE_KEPT)).sqrt(),
        values: e2.len(),
        like_noise: square > 0.0 && lagged < 0.0,
    }
}

/// The difference estimate without the frames `left_out` marks; `all`
/// (the estimate with every frame) where none is.
fn without(t: &[f64], x: &[f64], y: &[f64], left_out: &[bool], all: Differences) -> Differences {
    if left_out.contains(&true) {
        difference_sigma(t, x, y, left_out)
    } else {
        all
    }
}

/// The share of the second differences [`difference_sigma`] keeps.
const DIFFERENCE_KEPT: f64 = 0.8;

/// The variance of a standard Gaussian truncated to its central `share`:
/// `1 − 2 q φ(q) / share` with `P(|Z| < q) = share`.
fn truncated_variance(share: f64) -> f64 {
    // q by bisection on the Gaussian's central share erf(q / √2).
    let (mut lo, mut hi) = (0.0_f64, 10.0_f64);
    for _ in 0..100 {
        let q = 0.5 * (lo + hi);
        if erf(q / std::f64::consts::SQRT_2) < share {
            lo = q;
        } else {
            hi = q;
        }
    }
    let q = 0.5 * (lo + hi);
    let density = (-0.5 * q * q).exp() / (2.0 * std::f64::consts::PI).sqrt();
    1.0 - 2.0 * q * density / share
}

/// The error function (Abramowitz & Stegun 7.1.26, |error| < 1.5e-7).
fn erf(x: f64) -> f64 {
    let t = 1.0 / (1.0 + 0.327_591_1 * x.abs());
    let poly = t
        * (0.254_829_592
            + t * (-0.284_496_736
                + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
    (1.0 - poly * (-x * x).exp()).copysign(x)
}

/// The difference estimate of the noise, how many values it has, and
/// whether they correlate as noise does (neighbours negatively) rather
/// than as a motion's own second differences (positively).
#[derive(Debug, Clone, Copy)]
struct Differences {
    sigma_mm: f64,
    values: usize,
    like_noise: bool,
}

/// The difference estimate's relative standard deviation times `√K`.
const DIFFERENCE_SPREAD: f64 = 1.15;

/// Frames a window of [`checked_against_differences`] spans.
const NOISE_WINDOW_FRAMES: usize = 16;

/// The smoother's noise estimate `global`, checked against the difference
/// estimate. Where the two agree the smoother's stands: it is the
/// efficient one. They disagree where one global λ has missed the motion:
/// a sharp transient (a voltage step filmed at 2 frames a second) is
/// interpolated, leaving residuals of nothing (σ̂ 10⁻⁵ mm on a 0.05 mm
/// track, which then counted as noise-free and had its noise bent into
/// the shapes), or a train of steps is smoothed through, its misfit read
/// as noise (+45 %). Below, only a shortfall to half the difference
/// estimate counts (that one errs high on a fast motion); above, three
/// of its standard errors. Then σ is the median of the smoother's own
/// estimates on consecutive windows of about [`NOISE_WINDOW_FRAMES`]
/// frames, each with its own λ (a transient spoils only its own window;
/// one above the band smoothed through a step, one without residual
/// freedom interpolated, and both are left out), never above the
/// difference estimate; where steps spoil every window, the difference
/// estimate itself. Measured on step-driven tracks at σ = 0.05 mm
/// (square waves, 0.02-0.8 s responses at 2 frames a second, a 0.4 s rise
/// then rest): 0.036-0.069 mm, against 10⁻⁵ mm before. `w` holds the
/// frames' weights (0 for a glitch), as the smoother's.
fn checked_against_differences(
    t: &[f64],
    x: &[f64],
    y: &[f64],
    w: &[f64],
    global: f64,
    differences: Differences,
) -> f64 {
    let d = differences.sigma_mm;
    let spread = DIFFERENCE_SPREAD / (differences.values.max(1) as f64).sqrt();
    let high = d * (1.0 + 3.0 * spread);
    // Below the band the smoother may have interpolated a step, or the
    // differences may be a smooth motion's own (every noise-free track):
    // only differences that correlate as noise say the former. (Without
    // this the windows ran on every noise-free track, for nothing: +12 %
    // of the 81-frame example's solve, +22 % on 3,000 frames.)
    let below_explained = global < 0.5 * d && !differences.like_noise;
    if (0.5 * d..=high).contains(&global) || below_explained {
        return global;
    }
    let n = t.len();
    let windows = (n / NOISE_WINDOW_FRAMES).max(1);
    let mut local = Vec::with_capacity(windows);
    let mut spoiled = 0;
    for i in 0..windows {
        let (a, b) = (i * n / windows, (i + 1) * n / windows);
        let ts = &t[a..b];
        let penalty = curvature_penalty(ts, median_step(ts));
        if let (_, Some(f)) =
            best_lambda(&penalty, &w[a..b], &x[a..b], &y[a..b], None, f64::INFINITY)
        {
            let free = f.used - f.trace;
            let sigma = (f.rss / (2.0 * free)).sqrt();
            // A window above the band smoothed through a step; one with no
            // residual freedom interpolated its frames: neither says what
            // the noise is.
            if free > 0.5 && sigma <= high {
                local.push(sigma);
            } else if free > 0.5 {
                spoiled += 1;
            }
        }
    }
    match (local.is_empty(), spoiled > 0) {
        // Steps in every window: the difference estimate, which they spoil
        // least.
        (true, true) => d,
        // Every window interpolated: a motion too fast for its frame rate
        // everywhere, whose second differences are its own, not noise.
        (true, false) => global.min(d),
        (false, _) => median(local).min(d),
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let middle = v.len() / 2;
    *v.select_nth_unstable_by(middle, f64::total_cmp).1
}

/// Smooths a track (times `t`, tips `x`, `y`, mm) robustly and estimates
/// its noise; `given_sigma_mm` replaces the estimate when the user knows
/// it. `length_mm` sets the noise floor. Needs at least 4 frames; `None`
/// where the smoothing system cannot be factored (time steps so uneven —
/// microseconds beside minutes — that its band loses definiteness).
pub fn smooth_tips(
    t: &[f64],
    x: &[f64],
    y: &[f64],
    length_mm: f64,
    given_sigma_mm: Option<f64>,
) -> Option<TipSmoothing> {
    let n = t.len();
    // An estimate is never below the noise floor, nor below what rounding
    // the tips to their own grid adds; a given σ stands.
    let floor = (NOISE_FLOOR_PER_LENGTH * length_mm).max(rounding_sigma(x, y));
    let unit = median_step(t);
    let penalty = curvature_penalty(t, unit);
    let radius = outlier_radius();
    let mut w = vec![1.0; n];
    let mut outlier = vec![false; n];
    let mut lambda = 1.0;
    let mut robust_sigma = floor;
    // The flags' scale never falls below half the difference estimate
    // (taken, after the first pass, without the frames the pass before
    // flagged): a smoother that interpolates a step has residuals of
    // nothing, against which every frame of the noise would be a glitch.
    let differences = difference_sigma(t, x, y, &vec![false; n]);
    // The same estimate without the frames `outlier` marks, formed again
    // whenever they change.
    let mut unflagged = differences;
    // GCV's score, a residual sum of squares, is not robust: a glitch at
    // either end of the track, or two in a row, is cheaper to interpolate
    // than to smooth past, and the first pass's λ then interpolated every
    // frame (its noise too), leaving the passes nothing to flag. Where that
    // pass interpolates a track whose second differences are noise's, the
    // score is taken again with each frame's residual capped at the outlier
    // radius of the difference estimate, and so on in the passes after.
    let mut clip = f64::INFINITY;
    // Interpolated: residuals below half the difference estimate.
    let interpolated = |f: &Fit| f.rss < 0.5 * (f.used - f.trace) * differences.sigma_mm.powi(2);
    // The last fit, while the weights are still the ones it was made with.
    let mut current: Option<Fit> = None;
    for pass in 0..6 {
        let near = if pass == 0 {
            decimated_lambda(t, x, y, unit, clip)
        } else {
            Some(lambda)
        };
        let (mut best, mut made) = best_lambda(&penalty, &w, x, y, near, clip);
        if pass == 0 && differences.like_noise && made.as_ref().is_some_and(interpolated) {
            clip = radius * glitch_sigma(given_sigma_mm.unwrap_or(differences.sigma_mm), length_mm);
            // A long track's decimated copy is scored the same way.
            let near = decimated_lambda(t, x, y, unit, clip);
            (best, made) = best_lambda(&penalty, &w, x, y, near, clip);
        }
        lambda = best;
        let Some(f) = made.or_else(|| fit(&penalty, &w, x, y, lambda, clip)) else {
            break;
        };
        // Standardised residual components of the frames in use.
        let standardised = |k: usize| {
            let s = (1.0 - f.leverage[k]).max(1e-6).sqrt();
            Point::new((x[k] - f.fx[k]) / s, (y[k] - f.fy[k]) / s)
        };
        let components: Vec<f64> = (0..n)
            .filter(|&k| w[k] > 0.0)
            .flat_map(|k| {
                let e = standardised(k);
                [e.x.abs(), e.y.abs()]
            })
            .collect();
        robust_sigma = (1.4826 * median(components)).max(floor);
        let sigma = glitch_sigma(
            given_sigma_mm.unwrap_or(robust_sigma.max(0.5 * unflagged.sigma_mm)),
            length_mm,
        );
        let flags: Vec<bool> = (0..n)
            .map(|k| standardised(k).norm() > radius * sigma)
            .collect();
        // Never drop so many frames that the rest cannot be smoothed.
        if flags.iter().filter(|o| !**o).count() < 4 || flags == outlier {
            current = Some(f);
            break;
        }
        outlier = flags;
        unflagged = without(t, x, y, &outlier, differences);
        for k in 0..n {
            w[k] = if outlier[k] { 0.0 } else { 1.0 };
        }
    }
    // A global λ may miss a sharp feature of the motion (the start of a
    // step) by more than the noise; a glitch, unlike that, disagrees with
    // its own neighbours. Keep a flag only where no side of the frame's run
    // of flags continues to it (`continuing_sides`) and the frame is also
    // far from the cubic through its nearest two neighbours on each side
    // (`far_from_neighbours`), measured against the difference estimate
    // where that is larger (the passes' median, taken without the frames
    // they flagged, both frames of every step of a square-wave drive, fell
    // to 0.6 σ there). A frame caught mid-jump (a drive switched about as
    // fast as the frame rate) is as far from both sides as a glitch and
    // keeps its flag here; the track method gives it back
    // (`track::reached_between`). The difference estimate is taken again
    // without the frames the passes flagged: its discarded tail holds the
    // values a few glitches spoil, not those of glitches on 15 % of the
    // frames (each spoils three), which had set the scale at ten times the
    // noise and given every flag back.
    let sigma = glitch_sigma(
        given_sigma_mm.unwrap_or(robust_sigma.max(unflagged.sigma_mm)),
        length_mm,
    );
    let judge = |flagged: &[bool]| -> Vec<bool> {
        let continues = continuing_sides(t, x, y, flagged, radius * sigma);
        // Frames that continue a side are motion, and neighbours like any.
        let kept: Vec<usize> = (0..n).filter(|&k| !flagged[k] || continues[k]).collect();
        (0..n)
            .map(|k| {
                flagged[k]
                    && !continues[k]
                    && far_from_neighbours(t, x, y, &kept, k, radius * sigma).unwrap_or(true)
            })
            .collect()
    };
    let mut judged = judge(&outlier);
    // A glitch between glitches can be masked: the spline, its neighbours
    // left out, follows it. The frames beside each glitch are judged too,
    // until no more are found (of three 2 mm glitches in a row the middle
    // one had gone unflagged, 0.058 mm against the truth).
    // (A round per frame at most, should the set not settle.)
    for _ in 0..n {
        if !judged.contains(&true) {
            break;
        }
        let beside: Vec<bool> = (0..n)
            .map(|k| judged[k] || (k > 0 && judged[k - 1]) || judged.get(k + 1) == Some(&true))
            .collect();
        let next = judge(&beside);
        if next == judged {
            break;
        }
        judged = next;
    }
    // Never so many that the rest cannot be smoothed.
    if judged != outlier && judged.iter().filter(|o| !**o).count() >= 4 {
        outlier = judged;
        for k in 0..n {
            w[k] = if outlier[k] { 0.0 } else { 1.0 };
        }
        unflagged = without(t, x, y, &outlier, differences);
        current = None;
        // The capped score served to find the glitches; the frames given
        // back are motion, and the plain score chooses λ with them.
        if clip.is_finite() {
            (lambda, current) = best_lambda(&penalty, &w, x, y, None, f64::INFINITY);
        }
    }
    let f = match current {
        Some(f) => f,
        None => fit(&penalty, &w, x, y, lambda, f64::INFINITY)?,
    };
    let free = (f.used - f.trace).max(1.0);
    let classical = (f.rss / (2.0 * free)).sqrt();
    // The classical estimate is the efficient one; the robust one guards
    // against a tail of near-outliers the flags let through.
    let global = if classical.is_finite() {
        classical.min(2.0 * robust_sigma)
    } else {
        robust_sigma
    };
    // A given σ stands; only an estimate is checked (the check may run a
    // GCV search on every window).
    let sigma_mm = match given_sigma_mm {
        Some(given) => given.max(NOISE_FLOOR_PER_LENGTH * length_mm),
        None => checked_against_differences(t, x, y, &w, global, unflagged).max(floor),
    };
    Some(TipSmoothing {
        sigma_mm,
        lambda,
        effective_dof: f.trace,
        smoothed: (0..n).map(|k| Point::new(f.fx[k], f.fy[k])).collect(),
        outlier,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A seeded standard normal source (SplitMix64 + Box-Muller), for the
    /// solvers' unit tests.
    pub(crate) fn noise(seed: &mut u64) -> f64 {
        let mut u = || {
            *seed = seed.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = *seed;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        };
        let (a, b) = (u().max(1e-300), u());
        (-2.0 * a.ln()).sqrt() * (2.0 * std::f64::consts::PI * b).cos()
    }

    #[test]
    fn a_long_tracks_decimated_scan_finds_the_whole_tracks_gcv_optimum() {
        // 3,000 frames at 30 fps of a slow periodic motion with 0.05 mm
        // noise: the two-decade search around the decimated copy's λ ends
        // where the scan of every decade over all frames ends.
        let mut seed = 5;
        let t: Vec<f64> = (0..3000).map(|k| k as f64 / 30.0).collect();
        let x: Vec<f64> = t
            .iter()
            .map(|t| 4.0 * (t / 3.0).sin() + 0.05 * noise(&mut seed))
            .collect();
        let y: Vec<f64> = t
            .iter()
            .map(|t| 19.5 - 0.4 * (t / 3.0).sin().powi(2) + 0.05 * noise(&mut seed))
            .collect();
        let unit = median_step(&t);
        let penalty = curvature_penalty(&t, unit);
        let w = vec![1.0; t.len()];
        let everywhere = best_lambda(&penalty, &w, &x, &y, None, f64::INFINITY).0;
        let near = decimated_lambda(&t, &x, &y, unit, f64::INFINITY).expect("a long track");
        let refined = best_lambda(&penalty, &w, &x, &y, Some(near), f64::INFINITY).0;
        let gcv = |l: f64| fit(&penalty, &w, &x, &y, l, f64::INFINITY).unwrap().gcv();
        assert!(
            gcv(refined) <= gcv(everywhere) * 1.001,
            "λ {refined} (from the copy's {near}) against {everywhere}"
        );
        assert!((refined / everywhere).log10().abs() < 0.2);
    }

    /// A bend switched on and off every 10 s (a square-wave voltage),
    /// filmed at 2 frames a second: the tip jumps 7 mm between two frames
    /// and rests between the jumps; `rise_s` is the actuator's response
    /// time.
    fn step_drive(rise_s: f64, sigma: f64, seed: &mut u64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let t: Vec<f64> = (0..80).map(|k| k as f64 * 0.5).collect();
        // Switched on at 9.9 s, off at 19.9 s, on at 29.9 s.
        let level = |t: f64| -> f64 {
            [(9.9, 1.0), (19.9, -1.0), (29.9, 1.0)]
                .iter()
                .filter(|(at, _)| t >= *at)
                .map(|(at, sign)| sign * (1.0 - (-(t - at) / rise_s).exp()))
                .sum()
        };
        let (mut x, mut y) = (Vec::new(), Vec::new());
        for &tk in &t {
            let a = level(tk);
            x.push(7.0 * a + sigma * noise(seed));
            y.push(20.0 - 1.3 * a + sigma * noise(seed));
        }
        (t, x, y)
    }

    #[test]
    fn second_differences_tell_noise_from_a_motion_too_fast_for_them() {
        // A noise-free motion sampled coarsely leaves second differences
        // of its own, which correlate with their neighbours; white noise's
        // anti-correlate (−2/3), also on an uneven grid and beside a motion.
        let mut seed = 21;
        let t: Vec<f64> = (0..80)
            .map(|k| 0.5 * k as f64 + if k % 3 == 1 { 0.2 } else { 0.0 })
            .collect();
        let x: Vec<f64> = t.iter().map(|t| 7.0 * (t / 3.0).sin()).collect();
        let y: Vec<f64> = t.iter().map(|t| 20.0 - (t / 3.0).sin().powi(2)).collect();
        let none = vec![false; t.len()];
        let smooth = difference_sigma(&t, &x, &y, &none);
        assert!(!smooth.like_noise && smooth.sigma_mm > 0.01, "{smooth:?}");
        let slow = |v: &[f64], seed: &mut u64| -> Vec<f64> {
            v.iter().map(|v| 0.02 * v + 0.05 * noise(seed)).collect()
        };
        let (xn, yn) = (slow(&x, &mut seed), slow(&y, &mut seed));
        let noisy = difference_sigma(&t, &xn, &yn, &none);
        assert!(noisy.like_noise, "{noisy:?}");
        assert!((noisy.sigma_mm - 0.05).abs() < 0.01, "{noisy:?}");
    }

    #[test]
    fn steps_of_the_drive_are_not_glitches_and_their_noise_is_found() {
        // Both a sharp step (response 0.1 s: one frame from rest to rest)
        // and a quick one (0.4 s). Before the one-sided checks and the
        // difference estimate, σ̂ = 1.7e-5 mm at 0.1 s: the smoother
        // interpolated the steps.
        let sigma = 0.05;
        for rise in [0.1, 0.4] {
            let mut seed = 3;
            let (t, x, y) = step_drive(rise, sigma, &mut seed);
            let s = smooth_tips(&t, &x, &y, 20.0, None).unwrap();
            assert!(
                (s.sigma_mm - sigma).abs() < 0.25 * sigma,
                "rise {rise} s: σ̂ = {}",
                s.sigma_mm
            );
            // Frames caught during a step (5-95 % of the way: at 0.1 s
            // those 0.1 s after each switch, at 63 %) may be flagged: no
            // side predicts them, as none predicts a glitch, and the tip
            // signal alone cannot tell them apart; the track method gives
            // them back, as their tips lie on the shapes' path between
            // their neighbours' (`track::reached_between`). No other frame.
            let mid_jump: Vec<usize> = (0..t.len())
                .filter(|&k| {
                    [9.9, 19.9, 29.9].iter().any(|at| {
                        let progress = (t[k] - at) / rise;
                        progress > 0.05 && progress < 3.0
                    })
                })
                .collect();
            let flagged: Vec<usize> = (0..t.len()).filter(|&k| s.outlier[k]).collect();
            assert!(
                flagged.iter().all(|k| mid_jump.contains(k)),
                "rise {rise} s: flagged {flagged:?}"
            );
            // A real glitch among the steps is one too (beside it, at 0.1 s,
            // none or some of the frames caught mid-jump).
            let (mut xg, mut yg) = (x.clone(), y.clone());
            xg[35] += 1.5;
            yg[35] -= 1.5;
            let s = smooth_tips(&t, &xg, &yg, 20.0, None).unwrap();
            let flagged: Vec<usize> = (0..t.len()).filter(|&k| s.outlier[k]).collect();
            assert!(flagged.contains(&35), "rise {rise} s: flagged {flagged:?}");
            assert!(
                flagged.iter().all(|k| *k == 35 || mid_jump.contains(k)),
                "rise {rise} s: flagged {flagged:?}"
            );
        }
    }

    #[test]
    fn a_noise_free_step_drive_stays_noise_free() {
        // Without noise the same tracks must still read as noise-free (the
        // track method then meets every tip exactly), with no glitch.
        for rise in [0.1, 0.4] {
            let mut seed = 3;
            let (t, x, y) = step_drive(rise, 0.0, &mut seed);
            let s = smooth_tips(&t, &x, &y, 20.0, None).unwrap();
            assert!(
                s.sigma_mm <= crate::solver::track::NOISE_FREE_PER_LENGTH * 20.0,
                "rise {rise} s: σ̂ = {}",
                s.sigma_mm
            );
            assert!(s.outlier.iter().all(|o| !o), "rise {rise} s");
        }
    }

    #[test]
    fn a_rise_faster_than_the_frame_rate_is_not_read_as_noise_free() {
        // A step response whose 0.4 s rise is over within two frames at
        // 2 Hz, then 29 s of rest: one global λ interpolates the rise and
        // had reported σ̂ = 7e-6 mm for 0.05 mm of noise.
        let mut seed = 9;
        let sigma = 0.05;
        let t: Vec<f64> = (0..61).map(|k| k as f64 * 0.5).collect();
        let a: Vec<f64> = t.iter().map(|t| 1.0 - (-t / 0.4).exp()).collect();
        let x: Vec<f64> = a
            .iter()
            .map(|a| 7.7 * a + sigma * noise(&mut seed))
            .collect();
        let y: Vec<f64> = a
            .iter()
            .map(|a| 20.0 - 2.0 * a + sigma * noise(&mut seed))
            .collect();
        let s = smooth_tips(&t, &x, &y, 20.0, None).unwrap();
        assert!(
            (s.sigma_mm - sigma).abs() < 0.25 * sigma,
            "σ̂ = {}",
            s.sigma_mm
        );
    }

    #[test]
    fn noise_level_and_a_glitch_are_found_on_an_uneven_grid() {
        let mut seed = 11;
        let mut t: Vec<f64> = Vec::new();
        let mut k = 0.0_f64;
        while t.len() < 300 {
            k += if t.len() % 7 == 3 { 0.5 } else { 0.25 };
            t.push(k);
        }
        let sigma = 0.05;
        let mut x: Vec<f64> = t.iter().map(|t| 5.0 * (t / 6.0).sin()).collect();
        let mut y: Vec<f64> = t
            .iter()
            .map(|t| 20.0 - 0.5 * (t / 6.0).sin().powi(2))
            .collect();
        for k in 0..t.len() {
            x[k] += sigma * noise(&mut seed);
            y[k] += sigma * noise(&mut seed);
        }
        x[100] += 2.5;
        let s = smooth_tips(&t, &x, &y, 20.0, None).unwrap();
        assert!(
            (s.sigma_mm - sigma).abs() < 0.15 * sigma,
            "σ̂ = {}",
            s.sigma_mm
        );
        assert!(s.outlier[100]);
        assert_eq!(s.outlier.iter().filter(|o| **o).count(), 1);
        let given = smooth_tips(&t, &x, &y, 20.0, Some(0.07)).unwrap();
        assert_eq!(given.sigma_mm, 0.07);
    }

    /// A rise filmed at 2 frames a second for 40 s (81 frames), with
    /// σ = 0.05 mm of noise drawn from `seed`: times, x, y.
    fn noisy_rise(mut seed: u64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let t: Vec<f64> = (0..81).map(|k| 0.5 * k as f64).collect();
        let rise = |t: f64| 1.0 - (-t / 8.0).exp();
        let (mut x, mut y) = (Vec::new(), Vec::new());
        for &t in &t {
            x.push(8.0 * rise(t) + 0.05 * noise(&mut seed));
            y.push(20.0 - 1.5 * rise(t).powi(2) + 0.05 * noise(&mut seed));
        }
        (t, x, y)
    }

    #[test]
    fn a_glitch_at_either_end_or_a_few_in_a_row_are_found() {
        // A rise filmed at 2 frames a second, σ = 0.05 mm. Before GCV's
        // score was capped where its first λ interpolates a noisy track,
        // and before each side of a run of flagged frames grew a frame at
        // a time, the first of these glitches was not flagged (nor, in the
        // unseen-track sweep, a glitch at either end or two in a row:
        // λ = 10⁻⁶ interpolated each track, noise and glitches alone,
        // 0.07-0.13 mm from the truth; of three in a row the middle one
        // was masked until the frames beside each glitch were judged too).
        let jump = Point::new(2.0, -2.0);
        for glitches in [vec![0], vec![80], vec![30, 31], vec![30, 31, 32]] {
            let (t, mut x, mut y) = noisy_rise(23);
            for &k in &glitches {
                x[k] += jump.x;
                y[k] += jump.y;
            }
            let s = smooth_tips(&t, &x, &y, 20.0, None).unwrap();
            let flagged: Vec<usize> = (0..t.len()).filter(|&k| s.outlier[k]).collect();
            assert_eq!(flagged, glitches);
            assert!(
                (s.sigma_mm - 0.05).abs() < 0.25 * 0.05,
                "{glitches:?}: σ̂ = {}",
                s.sigma_mm
            );
        }
    }

    /// `glitches`' frames of [`noisy_rise`] jumped by 2-3 mm, alternately
    /// towards +x and −x (and the other way in y).
    fn glitched_rise(seed: u64, glitches: &[usize]) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let (t, mut x, mut y) = noisy_rise(seed);
        for (i, &k) in glitches.iter().enumerate() {
            let size = 2.0 + (i % 13) as f64 * 0.08;
            let sign = if i % 2 == 0 { 1.0 } else { -1.0 };
            x[k] += sign * size;
            y[k] -= sign * 0.7 * size;
        }
        (t, x, y)
    }

    /// Checks that the smoother flags exactly `glitches` on
    /// [`glitched_rise`] and finds its noise.
    fn all_found(seed: u64, glitches: &[usize]) {
        let (t, x, y) = glitched_rise(seed, glitches);
        let s = smooth_tips(&t, &x, &y, 20.0, None).unwrap();
        let flagged: Vec<usize> = (0..t.len()).filter(|&k| s.outlier[k]).collect();
        assert_eq!(flagged, glitches);
        assert!(
            (s.sigma_mm - 0.05).abs() < 0.25 * 0.05,
            "σ̂ = {}",
            s.sigma_mm
        );
    }

    #[test]
    fn glitches_on_a_sixth_of_the_frames_are_all_found() {
        // 13 of 81 frames jump by 2-3 mm, σ = 0.05 mm. Each glitch spoils
        // three second differences, half of them here: the difference
        // estimate, taken with the glitches, came out far above the noise,
        // and the judgement at that scale (a flag stands beyond 5.26 of it
        // from the cubic across) gave back every glitch the passes had
        // found; nothing was flagged, and the track method followed them
        // (`glitches_15pct` in bench/unseen_tracks.py: 0.195 mm against
        // the truth, noise_mm 0.54; 0.024 mm once found).
        let glitches = [3, 7, 9, 16, 25, 31, 43, 44, 52, 62, 65, 70, 78];
        all_found(29, &glitches);
    }

    #[test]
    fn glitches_on_three_frames_in_ten_are_all_found() {
        // 24 of 81 frames glitched: the passes' flags had been measured
        // against half the difference estimate taken with the glitches
        // (they spoil 67 % of its values here), and none was flagged; the
        // passes now take it without the frames the pass before flagged.
        // (Measured on a noisy taper in the unseen-track sweep's way: at
        // 25 % and 30 % 0.16-0.25 mm before, nothing or not all found;
        // 0.019-0.027 mm after, all found; at 40 % still nothing, 0.21-0.32
        // mm.) The frames are drawn at random, in runs and gaps: glitches
        // every third frame would spoil every second difference, where
        // this estimate has nothing left to stand on.
        let glitches = [
            3, 6, 9, 10, 11, 13, 27, 29, 30, 32, 36, 37, 38, 41, 44, 46, 47, 54, 56, 62, 66, 69,
            72, 73,
        ];
        all_found(31, &glitches);
    }

    #[test]
    fn a_trackers_pixel_grid_is_found_and_full_precision_values_lie_on_none() {
        // Whole pixels of 0.2 mm about an origin off the clamp, as a
        // tracker scaled to mm writes them: a slow coordinate visits
        // neighbouring pixels, a fast one (5 pixels a frame and more)
        // never does.
        let pixel = |k: f64| -3.137 + 0.2 * k;
        let slow: Vec<f64> = (0..81).map(|k| pixel((k as f64 / 3.0).floor())).collect();
        let fast: Vec<f64> = (0..81).map(|k| pixel((5 * k + k * k % 7) as f64)).collect();
        for z in [&slow, &fast] {
            let q = grid_step(z).expect("a grid");
            assert!((q - 0.2).abs() < 1e-9, "step {q}");
        }
        // A noisy track's values and a noise-free one's few levels (a
        // drive switched between four rests) lie on no grid.
        let mut seed = 3;
        let noisy: Vec<f64> = (0..81)
            .map(|k| 0.1 * k as f64 + 0.05 * noise(&mut seed))
            .collect();
        assert_eq!(grid_step(&noisy), None);
        let levels = [0.0, 1.734_512_9, 2.911_048_3, 0.402_881_7];
        let rests: Vec<f64> = (0..80).map(|k| levels[k / 20]).collect();
        assert_eq!(grid_step(&rests), None);
        assert_eq!(rounding_sigma(&noisy, &rests), 0.0);
        // A coordinate of four pixels (the tip hardly moves across) is
        // taken on the other's step: both round, q / √12 each.
        let across: Vec<f64> = (0..81).map(|k| pixel(90.0 + (k / 21) as f64)).collect();
        assert_eq!(grid_step(&across), None);
        let sigma = rounding_sigma(&slow, &across);
        assert!((sigma - 0.2 / 12f64.sqrt()).abs() < 1e-9, "{sigma}");
    }

    #[test]
    fn tips_rounded_to_pixels_are_not_read_as_noise_free() {
        // A slow rise rounded to 0.2 mm pixels, nothing else: the rounded
        // tip holds still for frames on end, and the smoother had read the
        // track as noise-free (σ̂ at the floor) with each pixel step an
        // outlier.
        let t: Vec<f64> = (0..81).map(|k| 0.5 * k as f64).collect();
        let round = |v: f64| ((v + 0.071) / 0.2).round() * 0.2 - 0.071;
        let x: Vec<f64> = t
            .iter()
            .map(|&t| round(7.0 * (1.0 - (-t / 8.0).exp())))
            .collect();
        let y: Vec<f64> = t
            .iter()
            .map(|&t| round(20.0 - 1.3 * (1.0 - (-t / 8.0).exp())))
            .collect();
        let s = smooth_tips(&t, &x, &y, 20.0, None).unwrap();
        let rounding = 0.2 / 12f64.sqrt();
        assert!(
            (0.99 * rounding..=1.25 * rounding).contains(&s.sigma_mm),
            "σ̂ {} against the rounding's {rounding}",
            s.sigma_mm
        );
        assert!(!s.outlier.contains(&true), "{:?}", s.outlier);
    }
}
