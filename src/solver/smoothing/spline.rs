//! The cubic smoothing spline of a tip coordinate over time, on any time
//! steps: its banded penalties, one weighted fit for a given λ, and λ by
//! generalised cross-validation (on a decimated copy first, for a long
//! track).

use super::super::banded::SymBanded;
use super::super::search;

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
fn for_each_second_difference(t: &[f64], unit: f64, mut f: impl FnMut(usize, [f64; 3], f64)) {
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
pub(super) struct Fit {
    pub(super) fx: Vec<f64>,
    pub(super) fy: Vec<f64>,
    /// Diagonal of the influence matrix.
    pub(super) leverage: Vec<f64>,
    pub(super) rss: f64,
    /// The residual sum of squares GCV scores: each frame's squared
    /// residual capped at the square of `clip`.
    pub(super) scored: f64,
    pub(super) used: f64,
    pub(super) trace: f64,
}

impl Fit {
    fn gcv(&self) -> f64 {
        let free = (1.0 - self.trace / self.used).max(1e-12);
        self.scored / (self.used * free * free)
    }
}

pub(super) fn fit(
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
pub(super) fn best_lambda(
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
pub(super) fn decimated_lambda(
    t: &[f64],
    x: &[f64],
    y: &[f64],
    unit: f64,
    clip: f64,
) -> Option<f64> {
    if t.len() <= SCAN_FRAMES {
        return None;
    }
    let stride = t.len().div_ceil(SCAN_FRAMES);
    let pick = |v: &[f64]| -> Vec<f64> { v.iter().step_by(stride).copied().collect() };
    let (ts, xs, ys) = (pick(t), pick(x), pick(y));
    let w = vec![1.0; ts.len()];
    Some(best_lambda(&curvature_penalty(&ts, unit), &w, &xs, &ys, None, clip).0)
}

#[cfg(test)]
mod tests {
    use super::super::tests::noise;
    use super::*;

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
}
