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
//! frames (and the frames of any gap of one or two between them, which
//! the spline, their neighbours left out, is free to follow) get weight 0
//! and the fit is repeated until the set is stable; a tracking glitch thus
//! stops pulling on its neighbours, and during the robust passes `σ̂`
//! comes from the median absolute residual, which the glitches themselves
//! cannot inflate (and the difference estimate is taken again without the
//! frames flagged). GCV itself is not robust: where its first λ interpolates a
//! track whose second differences are noise's (a glitch at either end, or
//! two in a row, are cheaper to interpolate than to smooth past), its
//! score is taken again with each residual capped at the outlier radius.
//! A flag stands only where no side of the frame continues to it, each
//! side grown a frame at a time through a run of flags
//! (`continuing_sides`: the frames beside a step continue their own side;
//! each side predicts by the least-squares quadratic through the
//! longest of its windows, up to 16 frames, that agrees with every
//! shorter one, Lepski's rule), and the frame also disagrees with the
//! cubic through its neighbours on both sides (`far_from_neighbours`); the
//! frames beside a glitch are judged too, as the spline may have followed
//! one between two.
//!
//! # Where the parts are
//!
//! `spline` is the smoothing spline and GCV; `noise` the estimates of the
//! noise that do not come from it (second differences, the tips' grid) and
//! the check of its own against them; `glitches` the judgement of the
//! flags; this module runs the robust passes ([`smooth_tips`]).

mod glitches;
mod noise;
mod spline;

use crate::kinematics::Point;

use glitches::{continuing_sides, far_from_neighbours};
pub use noise::rounding_sigma;
use noise::{
    checked_against_differences, difference_sigma, difference_sigma_by_axis, median, window_sigmas,
    without,
};
pub use spline::SCAN_FRAMES;
use spline::{best_lambda, decimated_lambda, fit, Fit};
pub(crate) use spline::{curvature_penalty, drift_penalty, median_step};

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

/// The robust smoothing of a tip track.
#[derive(Debug, Clone)]
pub struct TipSmoothing {
    /// Estimated (or given) tip noise σ per coordinate, mm.
    pub sigma_mm: f64,
    /// The noise σ the track's own tips show, mm: `sigma_mm` where none
    /// was given; beside a given σ, what the track says of it.
    pub own_sigma_mm: f64,
    /// The ratio σ_y / σ_x of the noise along the two axes, 1 where the
    /// track cannot tell them apart ([`significant_ratio`]).
    pub axis_ratio: f64,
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

/// The noise scale (mm) a frame is judged a glitch at: the track's own
/// (`own_mm`), or a given σ where that is larger. A given σ says how far
/// each tip lies from the truth, but a glitch is a tip the track's own
/// scatter does not explain: judged at half the noise, ordinary frames
/// had been flagged, and each flag had let the spline, freed of that
/// frame, bend to the next (on 81 frames with 12 glitches, 71 flagged,
/// every frame from the 13th on, and the shapes of the track's second half
/// extrapolated from its first: 0.79 mm from the truth, against 0.023 mm
/// with the noise estimated or given right).
fn glitch_scale(given_mm: Option<f64>, own_mm: f64) -> f64 {
    given_mm.map_or(own_mm, |given| given.max(own_mm))
}

/// How many standard errors the log ratio of the two axes' noise levels
/// must lie from 0 for the axes to count as noisy differently: an
/// isotropic track reads as anisotropic about once in a thousand.
const AXIS_RATIO_Z: f64 = 3.29;

/// Frame `k`'s residual from the spline fit `f`, each coordinate over
/// `√(1 − leverage)`: of one scale with every frame's under white noise.
fn standardised(f: &Fit, x: &[f64], y: &[f64], k: usize) -> Point {
    let s = (1.0 - f.leverage[k]).max(1e-6).sqrt();
    Point::new((x[k] - f.fx[k]) / s, (y[k] - f.fy[k]) / s)
}

/// The tips' noise σ along x and along y, from the median absolute
/// standardised residual of each (robust to the odd frame of motion the
/// spline missed), never below `floor`.
fn axis_sigmas(f: &Fit, x: &[f64], y: &[f64], w: &[f64], floor: f64) -> (f64, f64) {
    let (mut ex, mut ey) = (Vec::new(), Vec::new());
    for k in (0..x.len()).filter(|&k| w[k] > 0.0) {
        let e = standardised(f, x, y, k);
        ex.push(e.x.abs());
        ey.push(e.y.abs());
    }
    (
        (1.4826 * median(ex)).max(floor),
        (1.4826 * median(ey)).max(floor),
    )
}

/// The ratio σ_y / σ_x of the noise along the two axes ([`axis_sigmas`]
/// over `frames` frames); 1 where it lies within [`AXIS_RATIO_Z`]
/// standard errors of 1 (each median's σ has a relative variance of 1.36
/// / n over n frames, so their log ratio one of 2.72 / n). A camera's
/// noise need not be the same along both axes: anisotropic pixels, or
/// motion blur along the bend.
fn significant_ratio(sigma_x: f64, sigma_y: f64, frames: usize) -> f64 {
    let ratio = sigma_y / sigma_x;
    if ratio.ln().abs() > AXIS_RATIO_Z * (2.72 / frames.max(1) as f64).sqrt() {
        ratio
    } else {
        1.0
    }
}

/// The most frames between two flagged ones that a pass leaves out with
/// them ([`fill_gaps`]).
const MAX_GAP: usize = 2;

/// Flags the frames of every gap of at most [`MAX_GAP`] frames between two
/// flagged ones. A run of glitches shows to a pass by its edges: the
/// spline follows the run's middle part way, and the frames beside the
/// run and its first and last glitch stand out. Left out, those frames
/// leave the middle an island the spline is free to bend to, and the next
/// λ interpolates it, its glitches and the track's noise with it. Of
/// three 2.5-3.1 mm glitches in a row the middle one had been followed so
/// (on a quarter of the noise draws none of the three was found); of four
/// in a row, the middle two on 2 of 40 draws (0.07-0.08 mm from the
/// truth, one of the four found). The flags are provisional: the judgement
/// after the passes gives back the frames that are motion.
fn fill_gaps(flags: &mut [bool]) {
    let mut last: Option<usize> = None;
    for k in 0..flags.len() {
        if flags[k] {
            if let Some(p) = last.filter(|&p| k - p - 1 <= MAX_GAP) {
                flags[p + 1..k].iter_mut().for_each(|o| *o = true);
            }
            last = Some(k);
        }
    }
}

/// Smooths a track (times `t`, tips `x`, `y`, mm) robustly and estimates
/// its noise; `given_sigma_mm` replaces the estimate when the user knows
/// it. `length_mm` sets the noise floor. Needs at least 4 frames; `None`
/// where the smoothing system cannot be factored (time steps so uneven —
/// microseconds beside minutes — that its band loses definiteness).
///
/// A given σ is the noise; glitches are still judged at the track's own
/// scale where that is larger ([`glitch_scale`]).
pub fn smooth_tips(
    t: &[f64],
    x: &[f64],
    y: &[f64],
    length_mm: f64,
    given_sigma_mm: Option<f64>,
) -> Option<TipSmoothing> {
    let n = t.len();
    // An estimate is never below the noise floor, nor below what rounding
    // the tips to their own grid adds; a given σ stands (and the rounding
    // floor serves only the estimate).
    let noise_floor = NOISE_FLOOR_PER_LENGTH * length_mm;
    let floor = noise_floor.max(rounding_sigma(x, y));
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
            clip = radius
                * glitch_sigma(
                    glitch_scale(given_sigma_mm, differences.sigma_mm),
                    length_mm,
                );
            // A long track's decimated copy is scored the same way.
            let near = decimated_lambda(t, x, y, unit, clip);
            (best, made) = best_lambda(&penalty, &w, x, y, near, clip);
        }
        lambda = best;
        let Some(f) = made.or_else(|| fit(&penalty, &w, x, y, lambda, clip)) else {
            break;
        };
        // Standardised residual components of the frames in use.
        let standardised = |k: usize| standardised(&f, x, y, k);
        let components: Vec<f64> = (0..n)
            .filter(|&k| w[k] > 0.0)
            .flat_map(|k| {
                let e = standardised(k);
                [e.x.abs(), e.y.abs()]
            })
            .collect();
        robust_sigma = (1.4826 * median(components)).max(floor);
        let sigma = glitch_sigma(
            glitch_scale(given_sigma_mm, robust_sigma.max(0.5 * unflagged.sigma_mm)),
            length_mm,
        );
        let mut flags: Vec<bool> = (0..n)
            .map(|k| standardised(k).norm() > radius * sigma)
            .collect();
        // Frames between flagged ones are left out with them
        // (`fill_gaps`): their neighbours left out, the spline is free to
        // bend to them, so their own small residuals say nothing.
        fill_gaps(&mut flags);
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
    //
    // A motion fast for its frame rate adds second differences of its own,
    // and the difference estimate then errs high (0.071 mm at σ = 0.05 on
    // a 4 fps sine swinging ±8 mm, whose 0.6-0.8 mm glitches were explained
    // at that scale as motion). So where it lies beyond three of its
    // standard errors above the passes' median and there are flags to
    // judge, it gives way to the median of the smoother's own estimates on
    // windows, each with its own λ, which follows such a motion and which
    // a step spoils only in its own window (`noise::window_sigmas`).
    // (The windows' estimates are kept for the reported noise while the
    // weights stay as they are.)
    let mut windows: Option<Vec<f64>> = None;
    let judged_scale = if outlier.contains(&true)
        && unflagged.sigma_mm > robust_sigma * (1.0 + 3.0 * unflagged.spread())
    {
        let local = windows.insert(window_sigmas(t, x, y, &w));
        let scale = if local.is_empty() {
            unflagged.sigma_mm
        } else {
            median(local.clone()).min(unflagged.sigma_mm)
        };
        robust_sigma.max(scale)
    } else {
        robust_sigma.max(unflagged.sigma_mm)
    };
    let sigma = glitch_sigma(glitch_scale(given_sigma_mm, judged_scale), length_mm);
    let judge = |flagged: &[bool]| -> Vec<bool> {
        let continues = continuing_sides(t, x, y, flagged, sigma);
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
        windows = None;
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
    // Where the axes' noise differs, the robust estimates pooled over both
    // axes err low (a median, or a trimmed mean, of components of two
    // sizes falls among the smaller): each is then taken per axis, and
    // the two pooled as the root mean square per coordinate, the
    // classical estimate's measure. (σ = (0.08, 0.02) mm, a root mean
    // square of 0.058, had read 0.037-0.047.)
    let (sigma_x, sigma_y) = axis_sigmas(&f, x, y, &w, floor);
    let axis_ratio = significant_ratio(sigma_x, sigma_y, w.iter().filter(|&&v| v > 0.0).count());
    let (robust_sigma, unflagged) = if axis_ratio == 1.0 {
        (robust_sigma, unflagged)
    } else {
        (
            (0.5 * (sigma_x * sigma_x + sigma_y * sigma_y)).sqrt(),
            difference_sigma_by_axis(t, x, y, &outlier, unflagged),
        )
    };
    // The classical estimate is the efficient one; the robust one guards
    // against a tail of near-outliers the flags let through.
    let global = if classical.is_finite() {
        classical.min(2.0 * robust_sigma)
    } else {
        robust_sigma
    };
    // The track's own noise is estimated beside a given σ too, which
    // stands: what the track says of it is reported (and judges the
    // glitches, see `glitch_scale`).
    let own_sigma_mm =
        checked_against_differences(t, x, y, &w, global, unflagged, windows).max(floor);
    Some(TipSmoothing {
        sigma_mm: given_sigma_mm.map_or(own_sigma_mm, |given| given.max(noise_floor)),
        own_sigma_mm,
        axis_ratio,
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
        assert_eq!(s.own_sigma_mm, s.sigma_mm);
        // A σ given at half the noise stands, but the glitch alone is
        // flagged (at 0.025 mm, 5.26 σ is 2.6 of the track's own σ, which
        // one frame in thirty exceeds), and the track's own σ is reported
        // beside it.
        let half = smooth_tips(&t, &x, &y, 20.0, Some(0.025)).unwrap();
        assert_eq!(half.sigma_mm, 0.025);
        assert_eq!(half.outlier, s.outlier);
        assert_eq!(half.own_sigma_mm, s.own_sigma_mm);
    }

    #[test]
    fn noise_that_differs_between_the_axes_reads_as_their_ratio() {
        let t: Vec<f64> = (0..200).map(|k| 0.5 * k as f64).collect();
        let track = |sigma_x: f64, sigma_y: f64, mut seed: u64| {
            let x: Vec<f64> = t
                .iter()
                .map(|t| 5.0 * (t / 9.0).sin() + sigma_x * noise(&mut seed))
                .collect();
            let y: Vec<f64> = t
                .iter()
                .map(|t| 20.0 - 0.6 * (t / 9.0).sin().powi(2) + sigma_y * noise(&mut seed))
                .collect();
            smooth_tips(&t, &x, &y, 20.0, None).unwrap().axis_ratio
        };
        // Truth 0.25 and 4 (four draws: 0.18-0.26 and 2.8-4.0; a median's
        // σ over 200 frames has a relative error of about 8 %).
        for seed in 1..=4 {
            let r = track(0.08, 0.02, seed);
            assert!((0.15..=0.35).contains(&r), "σ_y / σ_x {r}");
            let r = track(0.02, 0.08, seed);
            assert!((2.5..=5.5).contains(&r), "σ_y / σ_x {r}");
            // Alike: the ratio of two estimates of one σ is taken as 1.
            assert_eq!(track(0.05, 0.05, seed), 1.0);
        }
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
            finds_exactly(&t, &x, &y, &glitches);
        }
    }

    /// The frames the smoother flags on the track, where they are not
    /// exactly `glitches`.
    fn other_flags(t: &[f64], x: &[f64], y: &[f64], glitches: &[usize]) -> Option<Vec<usize>> {
        let s = smooth_tips(t, x, y, 20.0, None).unwrap();
        let flagged: Vec<usize> = (0..t.len()).filter(|&k| s.outlier[k]).collect();
        (flagged != glitches).then_some(flagged)
    }

    /// Checks that the smoother flags exactly `glitches` on the track and
    /// finds its 0.05 mm noise to 25 %.
    fn finds_exactly(t: &[f64], x: &[f64], y: &[f64], glitches: &[usize]) {
        let s = smooth_tips(t, x, y, 20.0, None).unwrap();
        let flagged: Vec<usize> = (0..t.len()).filter(|&k| s.outlier[k]).collect();
        assert_eq!(flagged, glitches);
        assert!(
            (s.sigma_mm - 0.05).abs() < 0.25 * 0.05,
            "{glitches:?}: σ̂ = {}",
            s.sigma_mm
        );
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
        finds_exactly(&t, &x, &y, glitches);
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
    fn runs_of_three_and_four_glitches_are_found_on_any_noise_draw() {
        // 2.5-3.1 mm glitches at frames 30-32, or 30-33, of noisy rises, 40
        // noise draws each. Of three, on 10 draws none had been found: the
        // first pass's spline followed the middle glitch and flagged the
        // frames beside the run, and the next pass interpolated the middle
        // one. Of four, the first pass flagged the run's edges (frames
        // 29, 30, 33, 34) and the next, the middle two an island among
        // frames left out, interpolated them (see `fill_gaps`).
        let mut missed = Vec::new();
        for glitches in [vec![30, 31, 32], vec![30, 31, 32, 33]] {
            for seed in 0..40u64 {
                let (t, mut x, mut y) = noisy_rise(2000 + seed);
                for (i, &k) in glitches.iter().enumerate() {
                    let size = [1.0, 1.1, 0.9, 1.05][i];
                    x[k] += 2.0 * size;
                    y[k] -= 2.0 * size;
                }
                if let Some(flagged) = other_flags(&t, &x, &y, &glitches) {
                    missed.push((glitches.len(), seed, flagged));
                }
            }
        }
        assert!(missed.is_empty(), "{missed:?}");
    }

    #[test]
    fn gaps_of_up_to_two_frames_between_flags_are_filled() {
        let flags = |set: &[usize]| -> Vec<bool> { (0..12).map(|k| set.contains(&k)).collect() };
        for (given, filled) in [
            (vec![2, 4], vec![2, 3, 4]),
            (vec![2, 5], vec![2, 3, 4, 5]),
            (vec![2, 6], vec![2, 6]),
            (vec![0, 3, 5, 9], vec![0, 1, 2, 3, 4, 5, 9]),
            (vec![11], vec![11]),
            (vec![], vec![]),
        ] {
            let mut f = flags(&given);
            fill_gaps(&mut f);
            assert_eq!(f, flags(&filled), "{given:?}");
        }
    }

    #[test]
    fn glitches_on_a_drive_fast_for_its_frame_rate_are_found() {
        // A sine swinging the tip ±8 mm every 10 s, filmed at 4 frames a
        // second, σ = 0.05 mm, with 1 mm glitches at four frames: the
        // drive's own second differences put the difference estimate at
        // 0.07 mm, and at that scale 14 of these 80 glitches had been
        // explained as motion (the judgement now takes the windows'
        // estimate there).
        let mut missed = Vec::new();
        for seed in 0..20u64 {
            let mut draw = 3000 + seed;
            let t: Vec<f64> = (0..161).map(|k| 0.25 * k as f64).collect();
            let swing = |t: f64| 0.8 * (2.0 * std::f64::consts::PI * t / 10.0).sin();
            let mut x: Vec<f64> = t.iter().map(|&t| 10.0 * swing(t)).collect();
            let mut y: Vec<f64> = t.iter().map(|&t| 20.0 - 4.0 * swing(t).powi(2)).collect();
            for k in 0..t.len() {
                x[k] += 0.05 * noise(&mut draw);
                y[k] += 0.05 * noise(&mut draw);
            }
            let glitches = [20 + seed as usize % 7, 57, 101, 140 - seed as usize % 5];
            for (i, &k) in glitches.iter().enumerate() {
                let direction = 0.7 * i as f64 + seed as f64;
                x[k] += direction.cos();
                y[k] += direction.sin();
            }
            if let Some(flagged) = other_flags(&t, &x, &y, &glitches) {
                missed.push((seed, flagged));
            }
        }
        assert!(missed.is_empty(), "{missed:?}");
    }

    #[test]
    fn glitches_of_a_few_pixels_are_found() {
        // Glitches of 0.8 mm (16 σ) at four frames of noisy rises, in
        // every direction. Each had been explained as motion by the
        // quadratic through the three frames on one side of it, whose noise
        // gain (√20) let glitches up to 1.2 mm pass: on 40 such tracks one
        // glitch of 160 was flagged; each side now fits its longest window
        // that a quadratic explains (`glitches::side_predicts`).
        for seed in 0..20u64 {
            let (t, mut x, mut y) = noisy_rise(1000 + seed);
            let glitches = [9 + seed as usize % 5, 33, 50 + seed as usize % 7, 71];
            for (i, &k) in glitches.iter().enumerate() {
                let direction = 0.7 * i as f64 + seed as f64;
                x[k] += 0.8 * direction.cos();
                y[k] += 0.8 * direction.sin();
            }
            finds_exactly(&t, &x, &y, &glitches);
        }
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
