//! One-dimensional searches for the fits' hyperparameters.

/// The maximiser of `f` on `[lo, hi]`, to `tolerance` in the argument: a
/// scan of `steps + 1` evenly spaced points picks the bracket around the
/// best one (never past `lo` or `hi`), golden sections refine it, and the better of the refined
/// point and the best scanned point is returned (so a wrong bracket can
/// never lose the scan's answer). `f` need only be unimodal near its top.
pub(crate) fn maximise(
    lo: f64,
    hi: f64,
    steps: usize,
    tolerance: f64,
    mut f: impl FnMut(f64) -> f64,
) -> f64 {
    let grid: Vec<f64> = (0..=steps)
        .map(|i| lo + (hi - lo) * i as f64 / steps as f64)
        .collect();
    let values: Vec<f64> = grid.iter().map(|&x| f(x)).collect();
    let best = (0..grid.len())
        .max_by(|&a, &b| values[a].total_cmp(&values[b]))
        .unwrap_or(0);
    let width = (hi - lo) / steps as f64;
    let (mut a, mut b) = ((grid[best] - width).max(lo), (grid[best] + width).min(hi));
    let g = 0.5 * (5f64.sqrt() - 1.0);
    let (mut c, mut d) = (b - g * (b - a), a + g * (b - a));
    let (mut fc, mut fd) = (f(c), f(d));
    while b - a > tolerance {
        if fc > fd {
            b = d;
            d = c;
            fd = fc;
            c = b - g * (b - a);
            fc = f(c);
        } else {
            a = c;
            c = d;
            fc = fd;
            d = a + g * (b - a);
            fd = f(d);
        }
    }
    let mid = 0.5 * (a + b);
    if values[best] > f(mid) {
        grid[best]
    } else {
        mid
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_the_top_of_a_skewed_peak_and_keeps_an_edge_maximum() {
        let x = maximise(-6.0, 10.0, 16, 1e-3, |x| {
            -(x - 2.3_f64).powi(2) * (1.0 + 0.1 * x.abs())
        });
        assert!((x - 2.3).abs() < 2e-3, "{x}");
        // Increasing everywhere: the scan's best point, the upper end.
        assert_eq!(maximise(0.0, 1.0, 4, 1e-3, |x| x), 1.0);
    }
}
