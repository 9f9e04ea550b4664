//! One-dimensional searches for the fits' hyperparameters.

/// The maximiser of `f` on `[lo, hi]`: a scan of `steps + 1` evenly
/// spaced points finds the best one (never past `lo` or `hi`), and
/// [`refine`] in quarter steps takes it to the top of the parabola there
/// (the scan's answer when that is no better, so a wrong bracket can never
/// lose it). `f` need only be unimodal near its top. (Golden sections to a
/// twentieth of a step had taken 11 evaluations after the scan, the
/// parabola takes 4 to 6; as the tip smoother's GCV search the noise
/// estimates of the example tracks moved by at most 0.06 %.)
pub(crate) fn maximise(lo: f64, hi: f64, steps: usize, mut f: impl FnMut(f64) -> f64) -> f64 {
    let grid: Vec<f64> = (0..=steps)
        .map(|i| lo + (hi - lo) * i as f64 / steps as f64)
        .collect();
    let values: Vec<f64> = grid.iter().map(|&x| f(x)).collect();
    let best = (0..grid.len())
        .max_by(|&a, &b| values[a].total_cmp(&values[b]))
        .unwrap_or(0);
    let width = (hi - lo) / steps as f64;
    // Within a step of the best scanned point, inside the range.
    let (from, to) = ((grid[best] - width).max(lo), (grid[best] + width).min(hi));
    refine(grid[best], 0.25 * width, 4, |x| {
        if x == grid[best] {
            values[best] // scanned already
        } else if (from..=to).contains(&x) {
            f(x)
        } else {
            f64::NEG_INFINITY
        }
    })
}

/// The maximiser of a smooth `f` known to lie near `start`, to a small
/// fraction of `step`: `f` at `start` and `start ± step`; the three points
/// moved by `step` towards the better end while an end is the best of them
/// (at most `reach` moves); then the vertex of the parabola through them.
/// Returns the better of the vertex and the best point evaluated. Where
/// `start` is within a step of the top that is four evaluations: the
/// refinement of a hyperparameter on a long track, where every evaluation
/// is a fit of all its frames, and the end of [`maximise`]'s scan.
pub(crate) fn refine(start: f64, step: f64, reach: usize, mut f: impl FnMut(f64) -> f64) -> f64 {
    let mut x = [start - step, start, start + step];
    let mut v = [f(x[0]), f(x[1]), f(x[2])];
    for _ in 0..reach {
        if v[0] > v[1] && v[0] >= v[2] {
            x = [x[0] - step, x[0], x[1]];
            v = [f(x[0]), v[0], v[1]];
        } else if v[2] > v[1] {
            x = [x[1], x[2], x[2] + step];
            v = [v[1], v[2], f(x[2])];
        } else {
            break;
        }
    }
    let best = (0..3).max_by(|&a, &b| v[a].total_cmp(&v[b])).unwrap_or(1);
    // Through (−h, v0), (0, v1), (h, v2): the top at h (v0 − v2) / (2 c),
    // c = v0 − 2 v1 + v2 < 0, inside the three points when v1 is the best.
    let curvature = v[0] - 2.0 * v[1] + v[2];
    if best == 1 && curvature < 0.0 {
        let vertex = x[1] + 0.5 * step * (v[0] - v[2]) / curvature;
        if vertex.is_finite() && f(vertex) > v[1] {
            return vertex;
        }
    }
    x[best]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_the_top_of_a_skewed_peak_and_keeps_an_edge_maximum() {
        let x = maximise(-6.0, 10.0, 16, |x| {
            -(x - 2.3_f64).powi(2) * (1.0 + 0.1 * x.abs())
        });
        assert!((x - 2.3).abs() < 5e-3, "{x}");
        // Increasing everywhere: the scan's best point, the upper end.
        assert_eq!(maximise(0.0, 1.0, 4, |x| x), 1.0);
    }

    #[test]
    fn refine_walks_to_a_nearby_top_in_few_evaluations() {
        let peak = |x: f64| -(x - 2.3_f64).powi(2) * (1.0 + 0.1 * x.abs());
        for start in [2.2, 2.5, 1.4, 3.3] {
            let mut calls = 0;
            let x = refine(start, 0.25, 8, |x| {
                calls += 1;
                peak(x)
            });
            assert!((x - 2.3).abs() < 5e-3, "from {start}: {x}");
            assert!(calls <= 4 + 4, "from {start}: {calls} evaluations");
        }
        // Out of reach: the farthest point it got to, never past it.
        assert_eq!(refine(0.0, 0.25, 2, |x| x), 0.75);
        // A failed evaluation (−∞) is never chosen.
        let x = refine(
            1.0,
            0.5,
            4,
            |x| if x < 1.0 { f64::NEG_INFINITY } else { -x },
        );
        assert_eq!(x, 1.0);
    }
}
