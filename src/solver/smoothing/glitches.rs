//! Whether a frame the smoother flags is a glitch: the judgements that
//! keep a flag only where no side of the track continues to the frame and
//! the cubic through its neighbours on both sides refuses it.

use nalgebra::{Matrix3, Vector3};

use crate::kinematics::Point;

use super::outlier_radius;

/// Whether frame `k` is farther than `threshold` (scaled by the
/// prediction's own noise gain) from the cubic through its nearest two
/// `kept` neighbours on each side (fewer on one side near the ends of the
/// track; at the ends, where all four lie on one side, `true`: see the
/// body). `None` where fewer than four neighbours are kept.
pub(super) fn far_from_neighbours(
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
/// consecutive flagged frames), the tip noise being `sigma`: the side's
/// quadratic (see [`side_predicts`]) predicts the run's first frame within
/// the outlier radius (scaled by the prediction's noise gain), that frame
/// joins the side, the side's quadratic through its new nearest frames
/// predicts the next, and so on until one is not predicted; the same from
/// the frames after the run, backwards.
///
/// A glitch is a frame that neither side explains. A step of the drive (a
/// voltage switched on or off, filmed at 1-2 frames a second) is not: the
/// frames on each side of the jump continue their own side, though they
/// disagree with the cubic across it, which had flagged every frame at
/// every step of a square-wave drive as a glitch and left their shapes to
/// the model, 0.6-1.7 mm from the truth. Growing each side a frame at a
/// time keeps every prediction one step ahead: a burst of two or three
/// glitches had each been judged against the far side's quadratic
/// extrapolated across the rest of the burst (noise gain 10.5 two steps
/// out, 19 three steps out: 2.9 and 5.2 mm at σ = 0.05 mm), which
/// "explained" 2.8 mm glitches.
pub(super) fn continuing_sides(
    t: &[f64],
    x: &[f64],
    y: &[f64],
    flagged: &[bool],
    sigma: f64,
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
        // Each side nearest frame first.
        let mut side: Vec<usize> = (0..start)
            .rev()
            .filter(|&j| !flagged[j])
            .take(SIDE_FRAMES)
            .collect();
        for k in start..end {
            if !side_predicts(t, x, y, &side, k, sigma) {
                break;
            }
            continues[k] = true;
            side.insert(0, k);
            side.truncate(SIDE_FRAMES);
        }
        let mut side: Vec<usize> = (end..n)
            .filter(|&j| !flagged[j])
            .take(SIDE_FRAMES)
            .collect();
        for k in (start..end).rev() {
            if !side_predicts(t, x, y, &side, k, sigma) {
                break;
            }
            continues[k] = true;
            side.insert(0, k);
            side.truncate(SIDE_FRAMES);
        }
        start = end;
    }
    continues
}

/// The most frames of a side its quadratic is fitted through.
const SIDE_FRAMES: usize = 16;

/// How far a longer window's prediction may lie from a shorter one's, in
/// standard deviations of the shorter one's, and still count as unbiased:
/// three, within the customary range of Lepski's rule. Noise alone puts it
/// farther about once in a hundred comparisons (a 2-D Gaussian's tail
/// beyond 3 σ, `e^{−4.5}`; less, as the difference's spread is below the
/// shorter window's), and the bias a chosen window can carry stays inside
/// the outlier radius (5.26 σ) its prediction is then judged by. Measured
/// on noisy rises (160 glitches each size): two of the difference's
/// standard deviations fell back to short windows so often that 8 of 160
/// glitches of 1 mm were still explained (0 at three); at 5.26 the windows
/// grew into a motion's sharp start, the first frames of a tip-loaded
/// rise, whose long quadratic then refused the first frame.
const AGREEMENT: f64 = 3.0;

/// Whether the frames of `side` (nearest to `k` first) predict frame `k`
/// within the outlier radius of noise `sigma` times the prediction's noise
/// gain (`false` with fewer than three).
///
/// The prediction is the least-squares quadratic in time through the
/// side's nearest `W` frames, `W` chosen by Lepski's method (Lepski,
/// Mammen & Spokoiny 1997): the largest `W` up to [`SIDE_FRAMES`] whose
/// prediction lies within [`AGREEMENT`] standard deviations of that of
/// every shorter window (from 3 frames, the quadratic through them). A
/// longer window averages the noise (gain √20 through 3 frames of an even
/// grid, 2.1 through 6, 1.3 through 16) until the motion is no longer a
/// quadratic across it, which the shorter windows then tell. Through 3
/// frames alone a side had "explained" glitches of up to 1.2 mm at σ =
/// 0.05 mm (5.26 σ times √20): of 160 glitches of 0.8 mm (16 σ) on noisy
/// rises one was flagged (now all), and 0.5-0.75 mm glitches were bent
/// into the shapes (0.046 mm from the truth in the unseen-track sweep,
/// 0.025 with them found).
fn side_predicts(t: &[f64], x: &[f64], y: &[f64], side: &[usize], k: usize, sigma: f64) -> bool {
    let windows: Vec<(Vec<f64>, Point)> = (3..=side.len())
        .map_while(|w| {
            let weights = quadratic_weights(t, &side[..w], t[k])?;
            let p = side[..w]
                .iter()
                .zip(&weights)
                .fold(Point::zeros(), |p, (&j, c)| p + *c * Point::new(x[j], y[j]));
            Some((weights, p))
        })
        .collect();
    // The noise gain of a window's prediction.
    let gain = |weights: &[f64]| weights.iter().map(|c| c * c).sum::<f64>().sqrt();
    let chosen = (0..windows.len()).rev().find(|&i| {
        windows[..i]
            .iter()
            .all(|(short, q)| (windows[i].1 - q).norm() <= AGREEMENT * sigma * gain(short))
    });
    let Some((weights, p)) = chosen.map(|i| &windows[i]) else {
        return false;
    };
    // The frame's own noise and the prediction's.
    let gain = (1.0 + gain(weights).powi(2)).sqrt();
    (Point::new(x[k], y[k]) - p).norm() <= outlier_radius() * sigma * gain
}

/// The weights `c_j` of frames `through` (at least three) in the value at
/// time `at` of the least-squares quadratic in time through them, `Σ c_j
/// z_j` (through three frames, Lagrange's). `None` where the times do not
/// fix a quadratic.
fn quadratic_weights(t: &[f64], through: &[usize], at: f64) -> Option<Vec<f64>> {
    let scale = through
        .iter()
        .map(|&j| (t[j] - at).abs())
        .fold(0.0, f64::max);
    if scale <= 0.0 {
        return None;
    }
    let basis = |j: usize| {
        let u = (t[j] - at) / scale;
        Vector3::new(1.0, u, u * u)
    };
    let normal: Matrix3<f64> = through
        .iter()
        .map(|&j| basis(j) * basis(j).transpose())
        .sum();
    let inverse = normal.try_inverse()?;
    let row = inverse.row(0);
    Some(through.iter().map(|&j| (row * basis(j))[0]).collect())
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
