//! The tip noise seen without the smoother: from second differences, which
//! steps of the drive and glitches do not reach; from the grid the tips
//! were rounded to; and the smoother's own estimate checked against the
//! differences on windows where one global λ has missed the motion.

use super::spline::{best_lambda, curvature_penalty, median_step};

/// The noise a track's own resolution implies (mm per coordinate): where
/// the tips lie on a grid (a tracker that reports whole pixels, or few
/// decimals), rounding to a grid of step `q` adds an error of standard
/// deviation `q / √12` (uniform over a cell) that no estimate from the
/// track itself sees where the tip rests: there the rounded tip holds
/// still and its differences are nothing. (The elastica taper of the
/// truth tests rounded to 0.2 mm pixels, 0.058 mm of rounding, had read as
/// noise-free, σ̂ 2·10⁻⁶ mm, with 26 of its 81 frames outliers and the
/// shapes 0.166 mm from the truth; 0.039 mm at this floor.) Both
/// coordinates must be on a grid, as a tracker rounds both: a coordinate
/// with too few distinct values to show one of its own (a tip that hardly
/// moves across) counts when its values fit the other's step; their
/// rounding variances are averaged (σ is per coordinate). Otherwise 0.
pub fn rounding_sigma(x: &[f64], y: &[f64]) -> f64 {
    let (vx, vy) = (distinct(x), distinct(y));
    let (qx, qy) = (grid_step(&vx), grid_step(&vy));
    let qx = qx.or_else(|| qy.filter(|&q| on_grid(&vx, q)));
    let qy = qy.or_else(|| qx.filter(|&q| on_grid(&vy, q)));
    match (qx, qy) {
        (Some(a), Some(b)) => ((a * a + b * b) / 24.0).sqrt(),
        _ => 0.0,
    }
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

/// The step of the grid every one of the distinct values `v` (as
/// [`distinct`] gives them) lies on, if there is one: the
/// largest of the smallest gap between distinct values and its parts
/// (halves, thirds, .. eighths: a tip that moves several cells a frame
/// need not visit neighbouring ones) that every value fits
/// ([`on_grid`]). Needs [`GRID_VALUES`] distinct values: each value
/// beyond the two whose gap sets the step fits a given step by chance
/// with odds 1 in 50, so values at full precision (noisy, or a
/// noise-free track's few distinct levels, a drive switched between
/// rests) pass one of the eight steps with odds below 10⁻⁹.
fn grid_step(v: &[f64]) -> Option<f64> {
    if v.len() < GRID_VALUES {
        return None;
    }
    let gap = v
        .windows(2)
        .map(|w| w[1] - w[0])
        .fold(f64::INFINITY, f64::min);
    (1..=8)
        .map(|parts| gap / parts as f64)
        .find(|&q| on_grid(v, q))
}

/// Distinct values a coordinate needs before [`grid_step`] calls them a
/// grid.
const GRID_VALUES: usize = 8;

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
pub(super) fn difference_sigma(t: &[f64], x: &[f64], y: &[f64], left_out: &[bool]) -> Differences {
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

/// [`difference_sigma`] taken on each axis alone and pooled as the root
/// mean square per coordinate, for noise that differs between the axes:
/// pooled, the truncation discards mostly the noisier axis's values and
/// the estimate errs low (0.038-0.049 mm where σ = (0.08, 0.02) has a
/// root mean square of 0.058). Its count and correlation are those of
/// `pooled`, the pooled estimate with the same frames left out. (An axis
/// taken twice gives the trimmed mean of that axis alone, to within one
/// value at the trim.)
pub(super) fn difference_sigma_by_axis(
    t: &[f64],
    x: &[f64],
    y: &[f64],
    left_out: &[bool],
    pooled: Differences,
) -> Differences {
    let sx = difference_sigma(t, x, x, left_out).sigma_mm;
    let sy = difference_sigma(t, y, y, left_out).sigma_mm;
    Differences {
        sigma_mm: (0.5 * (sx * sx + sy * sy)).sqrt(),
        ..pooled
    }
}

/// The difference estimate without the frames `left_out` marks; `all`
/// (the estimate with every frame) where none is.
pub(super) fn without(
    t: &[f64],
    x: &[f64],
    y: &[f64],
    left_out: &[bool],
    all: Differences,
) -> Differences {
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
pub(super) struct Differences {
    pub(super) sigma_mm: f64,
    pub(super) values: usize,
    pub(super) like_noise: bool,
}

/// The difference estimate's relative standard deviation times `√K`.
const DIFFERENCE_SPREAD: f64 = 1.15;

impl Differences {
    /// The estimate's relative standard deviation over its values.
    pub(super) fn spread(&self) -> f64 {
        DIFFERENCE_SPREAD / (self.values.max(1) as f64).sqrt()
    }
}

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
/// frames' weights (0 for a glitch), as the smoother's; `windows`, where
/// known, the windows' estimates with those weights ([`window_sigmas`]).
pub(super) fn checked_against_differences(
    t: &[f64],
    x: &[f64],
    y: &[f64],
    w: &[f64],
    global: f64,
    differences: Differences,
    windows: Option<Vec<f64>>,
) -> f64 {
    let d = differences.sigma_mm;
    let high = d * (1.0 + 3.0 * differences.spread());
    // Below the band the smoother may have interpolated a step, or the
    // differences may be a smooth motion's own (every noise-free track):
    // only differences that correlate as noise say the former. (Without
    // this the windows ran on every noise-free track, for nothing: +12 %
    // of the 81-frame example's solve, +22 % on 3,000 frames.)
    let below_explained = global < 0.5 * d && !differences.like_noise;
    if (0.5 * d..=high).contains(&global) || below_explained {
        return global;
    }
    // A window above the band smoothed through a step: not an estimate.
    let (local, spoiled): (Vec<f64>, Vec<f64>) = windows
        .unwrap_or_else(|| window_sigmas(t, x, y, w))
        .into_iter()
        .partition(|&sigma| sigma <= high);
    let spoiled = spoiled.len();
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

/// The smoother's own noise estimates on consecutive windows of about
/// [`NOISE_WINDOW_FRAMES`] frames, each with its own λ, of the windows
/// with residual freedom left (one without interpolated its frames and
/// says nothing of the noise).
pub(super) fn window_sigmas(t: &[f64], x: &[f64], y: &[f64], w: &[f64]) -> Vec<f64> {
    let n = t.len();
    let windows = (n / NOISE_WINDOW_FRAMES).max(1);
    (0..windows)
        .filter_map(|i| {
            let (a, b) = (i * n / windows, (i + 1) * n / windows);
            let ts = &t[a..b];
            let penalty = curvature_penalty(ts, median_step(ts));
            let (_, f) = best_lambda(&penalty, &w[a..b], &x[a..b], &y[a..b], None, f64::INFINITY);
            let f = f?;
            let free = f.used - f.trace;
            (free > 0.5).then(|| (f.rss / (2.0 * free)).sqrt())
        })
        .collect()
}

pub(super) fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let middle = v.len() / 2;
    *v.select_nth_unstable_by(middle, f64::total_cmp).1
}

#[cfg(test)]
mod tests {
    use super::super::tests::noise;
    use super::*;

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
            let q = grid_step(&distinct(z)).expect("a grid");
            assert!((q - 0.2).abs() < 1e-9, "step {q}");
        }
        // A noisy track's values and a noise-free one's few levels (a
        // drive switched between four rests) lie on no grid.
        let mut seed = 3;
        let noisy: Vec<f64> = (0..81)
            .map(|k| 0.1 * k as f64 + 0.05 * noise(&mut seed))
            .collect();
        assert_eq!(grid_step(&distinct(&noisy)), None);
        let levels = [0.0, 1.734_512_9, 2.911_048_3, 0.402_881_7];
        let rests: Vec<f64> = (0..80).map(|k| levels[k / 20]).collect();
        assert_eq!(grid_step(&distinct(&rests)), None);
        assert_eq!(rounding_sigma(&noisy, &rests), 0.0);
        // One coordinate on a grid is not a tracker's rounding (a
        // synthetic ramp in whole steps beside a computed y).
        assert_eq!(rounding_sigma(&slow, &noisy), 0.0);
        // A coordinate of four pixels (the tip hardly moves across) is
        // taken on the other's step: both round, q / √12 each.
        let across: Vec<f64> = (0..81).map(|k| pixel(90.0 + (k / 21) as f64)).collect();
        assert_eq!(grid_step(&distinct(&across)), None);
        let sigma = rounding_sigma(&slow, &across);
        assert!((sigma - 0.2 / 12f64.sqrt()).abs() < 1e-9, "{sigma}");
    }
}
