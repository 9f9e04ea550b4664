//! Whether a frame the smoother flags is a glitch: the judgements that
//! keep a flag only where no side of the track continues to the frame and
//! the cubic through its neighbours on both sides refuses it.

use crate::kinematics::Point;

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
pub(super) fn continuing_sides(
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
