//! The `track` method against truth made independently of every
//! estimator: elastica solved by shooting (`common::Elastica`) and analytic
//! arcs, over whole tracks, clean and with 0.05 mm Gaussian tip noise.
//!
//! Targets (issue "Real tip tracks are noisy"): backbone RMS ≤ 0.01 mm on
//! clean tracks and ≤ 0.03 mm on noisy ones; angular velocity RMS error ≤
//! 25 % of the true signal's RMS on the noisy ones; the noise level
//! recovered; glitches flagged as outliers; every constraint held on every
//! frame. Run with `--nocapture` for the table the README quotes.

use crate::common;

use std::f64::consts::{FRAC_PI_2, PI};
use std::ops::ControlFlow;

use common::{backbone_rms, Arc, Backbone, Elastica, Noise, Tabulated};
use eapshape::solver::constraints::{FrameConstraints, LinearConstraints};
use eapshape::solver::{solve_track, FrameStatus, Method, SolveOptions};
use eapshape::{Chain, Point, ShapeReport, TipTrack};

const L: f64 = 20.0;
const SIGMA: f64 = 0.05;

/// A motion known at any time: the truth's backbone at `t`.
type Motion = Box<dyn Fn(f64) -> Box<dyn Backbone>>;
/// A track's true backbones, frame by frame.
type Truth = Vec<Box<dyn Backbone>>;

struct Case {
    name: &'static str,
    /// Backbone RMS bounds (clean, noisy) in mm: the targets (0.01,
    /// 0.03) where the method meets them; where it does not yet, the
    /// measured level plus a margin, so the shortfall is visible here and
    /// cannot grow unnoticed (see the README's table).
    bounds: (f64, f64),
    times: Vec<f64>,
    motion: Motion,
    /// Frames whose measured tip jumps (a tracking glitch), by how much.
    glitches: Vec<(usize, Point)>,
    /// Whether the angular velocity at the frames is in the tips at all.
    /// Not where the motion changes between two frames (a step's 0.02 s
    /// response, filmed every 0.5 s): the true rate at a frame just after
    /// a switch is a spike no other frame saw, and no estimator's ω can be
    /// held to 25 % of it (the error is printed, not bounded).
    rates_observable: bool,
}

fn elastica(kappa0: impl Fn(f64) -> f64 + 'static, force: Point, distributed: Point) -> Tabulated {
    Elastica {
        length: L,
        steps: 1000,
        kappa0: Box::new(kappa0),
        force,
        distributed,
    }
    .solve()
}

/// A load-free actuator whose rest curvature at arc length s and time t is
/// `kappa0(s, t)`.
fn actuated(kappa0: impl Fn(f64, f64) -> f64 + Copy + 'static) -> Motion {
    Box::new(move |t| {
        Box::new(elastica(
            move |s| kappa0(s, t),
            Point::zeros(),
            Point::zeros(),
        ))
    })
}

/// A track of `tips` at `times`.
fn track_of_tips(times: Vec<f64>, tips: &[Point]) -> TipTrack {
    TipTrack::new(
        times,
        tips.iter().map(|p| p.x).collect(),
        tips.iter().map(|p| p.y).collect(),
    )
    .unwrap()
}

/// A 16-link solve of `track` that runs to its end.
fn solve(track: &TipTrack, options: &SolveOptions) -> eapshape::solver::TrackSolution {
    let chain = Chain::uniform(16, L).unwrap();
    solve_track(&chain, track, options, |_| ControlFlow::Continue(())).unwrap()
}

fn grid(rate_hz: f64, duration_s: f64) -> Vec<f64> {
    let n = (duration_s * rate_hz).round() as usize;
    (0..=n).map(|k| k as f64 / rate_hz).collect()
}

fn rise(t: f64, tau: f64) -> f64 {
    1.0 - (-t / tau).exp()
}

/// Rest curvature bending both ways every 10 s with a linear profile that
/// changes sign over 40 s.
fn profile_flips(s: f64, t: f64) -> f64 {
    let u = 2.0 * s / L - 1.0;
    0.04 * (2.0 * PI * t / 10.0).sin() * (1.0 + 0.4 * (2.0 * PI * t / 40.0).sin() * u)
}

/// A square-wave voltage switched every 10 s (on at 9.9 s, off at 19.9 s,
/// on at 29.9 s), the actuator responding with time constant
/// `response_s`, its rest curvature tapering along it.
fn voltage_steps(response_s: f64) -> Motion {
    actuated(move |s, t| {
        let on: f64 = [(9.9, 1.0), (19.9, -1.0), (29.9, 1.0)]
            .iter()
            .filter(|(at, _)| t >= *at)
            .map(|(at, sign)| sign * (1.0 - (-(t - at) / response_s).exp()))
            .sum();
        -0.045 * on * (1.0 - 0.3 * s / L)
    })
}

fn cases() -> Vec<Case> {
    let mut dropped = grid(4.0, 32.0);
    for k in [70, 51, 17] {
        dropped.remove(k);
    }
    let case = |name, bounds, times, motion| Case {
        name,
        bounds,
        times,
        motion,
        glitches: vec![],
        rates_observable: true,
    };
    let sine = |s: f64, t: f64| 0.035 * (2.0 * PI * t / 16.0).sin() * (1.0 - 0.3 * s / L);
    vec![
        case(
            "uniform (arcs)",
            (0.01, 0.03),
            grid(2.0, 30.0),
            Box::new(|t| {
                Box::new(Arc {
                    kappa: -0.05 * rise(t, 6.0),
                })
            }),
        ),
        case(
            "taper",
            (0.01, 0.03),
            grid(2.0, 40.0),
            actuated(|s, t| -0.045 * rise(t, 8.0) * (1.0 - 0.5 * s / L)),
        ),
        case(
            "tip load",
            (0.015, 0.03),
            grid(2.0, 30.0),
            Box::new(|t| {
                let f = 0.0075 * rise(t, 5.0);
                Box::new(elastica(|_| 0.0, Point::new(f, 0.0), Point::zeros()))
            }),
        ),
        case(
            "gravity",
            (0.02, 0.06),
            grid(2.0, 30.0),
            Box::new(|t| {
                let a = rise(t, 6.0);
                Box::new(elastica(
                    move |_| -0.03 * a,
                    Point::zeros(),
                    Point::new(1.5e-4, 0.0),
                ))
            }),
        ),
        case(
            "sine through neutral",
            (0.01, 0.03),
            grid(4.0, 32.0),
            actuated(sine),
        ),
        // Bending both ways every 10 s while the profile turns from
        // tapering towards the tip to growing towards it and back (±0.4 of
        // the mean over 40 s): `profile_flips`.
        case(
            "both ways, profile flips",
            (0.01, 0.04),
            grid(4.0, 40.0),
            actuated(profile_flips),
        ),
        case(
            "drifting profile",
            (0.01, 0.055),
            grid(2.0, 40.0),
            actuated(|s, t| -0.045 * rise(t, 6.0) * (1.0 - 0.6 * t / 40.0 * s / L)),
        ),
        case(
            "ramping tip load",
            (0.01, 0.045),
            grid(2.0, 40.0),
            Box::new(|t| {
                let a = rise(t, 4.0);
                let f = 0.001 * t / 40.0;
                Box::new(elastica(
                    move |_| -0.03 * a,
                    Point::new(-f, 0.0),
                    Point::zeros(),
                ))
            }),
        ),
        Case {
            glitches: vec![(40, Point::new(2.0, -1.0)), (95, Point::new(-1.5, 2.0))],
            ..case(
                "glitches + dropped frames",
                (0.01, 0.03),
                dropped,
                actuated(sine),
            )
        },
        // A square-wave voltage, switched every 10 s, filmed at 2 frames a
        // second: each jump (a 0.02 s response) is over between two frames.
        // Before the tip smoother checked its noise level against second
        // differences and asked a glitch to disagree with each side on its
        // own: noise_mm 0.0000 (its one λ interpolated the jumps), so the
        // noisy track counted as noise-free; 14 frames beside the jumps of
        // the noisy track and 36 of the clean one were glitches shaped by
        // the model; backbone 0.460 mm noisy, 0.648 mm clean (tips 3.6 mm
        // off).
        Case {
            rates_observable: false,
            ..case(
                "voltage steps, 2 frames/s",
                (0.01, 0.03),
                grid(2.0, 39.5),
                voltage_steps(0.02),
            )
        },
        // The same drive with a 0.1 s response: the frames 0.1 s after each
        // switch are caught 63 % of the way, which no side of them predicts.
        // They are motion, not glitches: their tips lie on the path the
        // shapes trace between their neighbours'.
        Case {
            rates_observable: false,
            ..case(
                "voltage steps, 0.1 s response",
                (0.01, 0.03),
                grid(2.0, 39.5),
                voltage_steps(0.1),
            )
        },
        // Tracking glitches where the tip smoother's GCV had preferred to
        // interpolate the whole track, noise and glitches alone, or masked
        // one between two: the first frame, three in a row, the last.
        Case {
            glitches: vec![
                (0, Point::new(2.0, -2.0)),
                (60, Point::new(-2.0, 1.5)),
                (61, Point::new(-2.2, 1.6)),
                (62, Point::new(-1.8, 1.4)),
                (128, Point::new(1.5, 2.0)),
            ],
            ..case(
                "glitches at the ends, three in a row",
                (0.01, 0.03),
                grid(4.0, 32.0),
                actuated(sine),
            )
        },
        // Tracking glitches on 12 of 81 frames: taken with the glitches,
        // the difference estimate of the noise had set the scale the
        // smoother's flags are judged at far above σ, and every glitch its
        // passes had found was given back (0.599 mm, noise_mm 0.119).
        Case {
            glitches: [4, 9, 11, 20, 27, 33, 41, 42, 50, 58, 66, 73]
                .iter()
                .enumerate()
                .map(|(i, &k)| {
                    let size = 2.0 + 0.08 * i as f64;
                    let sign = if i % 2 == 0 { 1.0 } else { -1.0 };
                    (k, Point::new(sign * size, -sign * 0.8 * size))
                })
                .collect(),
            ..case(
                "glitches on 15 % of frames",
                (0.01, 0.03),
                grid(2.0, 40.0),
                actuated(|s, t| -0.045 * rise(t, 8.0) * (1.0 - 0.5 * s / L)),
            )
        },
        // Glitches of a few pixels (0.7-1.0 mm, 14-20 σ): the quadratic
        // through the three frames on one side of each had explained it
        // as motion (its noise gain let 1.2 mm pass), and all six were
        // bent into the shapes.
        Case {
            glitches: [8, 21, 34, 47, 58, 70]
                .iter()
                .enumerate()
                .map(|(i, &k)| {
                    let size = 0.7 + 0.06 * i as f64;
                    let direction = 1.1 + 2.3 * i as f64;
                    (k, size * Point::new(direction.cos(), direction.sin()))
                })
                .collect(),
            ..case(
                "glitches of 0.7-1.0 mm",
                (0.01, 0.03),
                grid(2.0, 40.0),
                actuated(|s, t| -0.045 * rise(t, 8.0) * (1.0 - 0.5 * s / L)),
            )
        },
        case(
            "30 fps, 600 frames",
            (0.01, 0.03),
            (0..600).map(|k| k as f64 / 30.0).collect(),
            actuated(|s, t| -0.04 * rise(t, 5.0) * (1.0 - 0.4 * s / L)),
        ),
    ]
}

/// The 16-link chain's own version of a true backbone: each link along the
/// chord it spans.
fn chord_angles(chain: &Chain, b: &dyn Backbone) -> Vec<f64> {
    let mut prev = Point::zeros();
    let mut angle = FRAC_PI_2;
    chain
        .cumulative_mm()
        .iter()
        .map(|s| {
            let p = b.at(*s);
            let d = p - prev;
            prev = p;
            // Continuous from π/2 at the clamp: each chord within half a
            // turn of the one before, so a shape curled past half a turn
            // either way keeps its angles.
            let turn = d.y.atan2(d.x) - angle;
            angle += turn - 2.0 * PI * ((turn + PI) / (2.0 * PI)).floor();
            angle
        })
        .collect()
}

struct Outcome {
    backbone_rms: f64,
    omega_error: f64,
    noise_mm: f64,
    outliers: Vec<usize>,
    max_clean_residual: f64,
}

fn run(
    case: &Case,
    truth: &[Box<dyn Backbone>],
    noisy: bool,
    options: &SolveOptions,
) -> (Outcome, ShapeReport) {
    let chain = Chain::uniform(16, L).unwrap();
    let mut noise = Noise::new(17);
    let (mut x, mut y) = (Vec::new(), Vec::new());
    for (k, b) in truth.iter().enumerate() {
        let mut tip = b.at(L);
        if noisy {
            tip += Point::new(noise.normal(SIGMA), noise.normal(SIGMA));
            if let Some((_, jump)) = case.glitches.iter().find(|(g, _)| *g == k) {
                tip += jump;
            }
        }
        x.push(tip.x);
        y.push(tip.y);
    }
    let track = TipTrack::new(case.times.clone(), x, y).unwrap();
    let solution = solve_track(&chain, &track, options, |_| ControlFlow::Continue(())).unwrap();
    assert_eq!(solution.method, Method::Track, "{}", case.name);
    let targets: Vec<Point> = (0..track.len()).map(|k| track.point(k)).collect();
    let report = ShapeReport::build(&chain, track.times(), &targets, &solution, None);

    // True angular velocity of the chain's chords, by central differences
    // of the truth in time (δ = 1 ms).
    let delta = 1e-3;
    let (mut err, mut sig) = (0.0, 0.0);
    for (k, f) in report.frames.iter().enumerate() {
        let t = case.times[k];
        let ahead = chord_angles(&chain, (case.motion)(t + delta).as_ref());
        let behind = chord_angles(&chain, (case.motion)(t - delta).as_ref());
        for i in 0..chain.links() {
            let w = (ahead[i] - behind[i]) / (2.0 * delta);
            err += (f.angular_velocity[i] - w).powi(2);
            sig += w * w;
        }
    }
    let outcome = Outcome {
        backbone_rms: track_backbone_rms(&solution, truth),
        omega_error: (err / sig).sqrt(),
        noise_mm: report.noise_mm.unwrap(),
        outliers: solution
            .frames
            .iter()
            .enumerate()
            .filter(|(_, f)| f.status == FrameStatus::Outlier)
            .map(|(k, _)| k)
            .collect(),
        max_clean_residual: worst_residual(&solution),
    };
    (outcome, report)
}

/// `tests/data/<name>/track_noisy.csv`: a noise draw of the unseen-track
/// sweep (`bench/unseen_tracks.py`) kept where it once showed a fault.
fn stored_noisy_track(name: &str) -> TipTrack {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name)
        .join("track_noisy.csv");
    TipTrack::parse(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// A noise draw's own noise level: the tips' root mean square distance
/// per coordinate from the truth's, what an honest `noise_mm` is near.
fn drawn_noise_mm(track: &TipTrack, truth: &[Box<dyn Backbone>]) -> f64 {
    let squares: f64 = truth
        .iter()
        .enumerate()
        .map(|(k, b)| (track.point(k) - b.at(L)).norm_squared())
        .sum();
    (squares / (2.0 * truth.len() as f64)).sqrt()
}

/// Per-frame AngleOPT's backbone RMS on `track`: the level the track
/// method must beat on a noisy track, and equal on a clean one.
fn per_frame_rms(track: &TipTrack, truth: &[Box<dyn Backbone>]) -> f64 {
    per_frame_rms_under(track, truth, &SolveOptions::default())
}

/// [`per_frame_rms`] under `options`' constraints.
fn per_frame_rms_under(
    track: &TipTrack,
    truth: &[Box<dyn Backbone>],
    options: &SolveOptions,
) -> f64 {
    let options = SolveOptions {
        method: Method::AngleOpt,
        ..options.clone()
    };
    track_backbone_rms(&solve(track, &options), truth)
}

/// The fitted profile term `b_j` (the fit's `j`-th Legendre term) of the
/// frame of `track` at `t_s`.
fn profile_term(
    track: &TipTrack,
    solution: &eapshape::solver::TrackSolution,
    j: usize,
    t_s: f64,
) -> f64 {
    let k = track
        .times()
        .iter()
        .position(|&s| (s - t_s).abs() < 1e-9)
        .unwrap();
    solution.frames[k].fit.as_ref().unwrap().parameters[j]
}

/// Per-frame AngleOPT's backbone RMS on the clean track of `truth`, under
/// `options`' constraints: what `track` must equal on clean tracks ("as
/// exact as today").
fn per_frame_clean_rms(times: &[f64], truth: &[Box<dyn Backbone>], options: &SolveOptions) -> f64 {
    let tips: Vec<Point> = truth.iter().map(|b| b.at(L)).collect();
    per_frame_rms_under(&track_of_tips(times.to_vec(), &tips), truth, options)
}

/// The largest tip residual of `solution`'s frames, mm.
fn worst_residual(solution: &eapshape::solver::TrackSolution) -> f64 {
    solution
        .frames
        .iter()
        .map(|f| f.residual_mm)
        .fold(0.0, f64::max)
}

/// How many frames of `solution` have `status`.
fn frames_with(solution: &eapshape::solver::TrackSolution, status: FrameStatus) -> usize {
    solution
        .frames
        .iter()
        .filter(|f| f.status == status)
        .count()
}

/// Backbone RMS over all frames of `solution` and 41 arc lengths each.
fn track_backbone_rms(
    solution: &eapshape::solver::TrackSolution,
    truth: &[Box<dyn Backbone>],
) -> f64 {
    let chain = Chain::uniform(16, L).unwrap();
    let sq: f64 = solution
        .frames
        .iter()
        .zip(truth)
        .map(|(f, b)| backbone_rms(&chain, &f.angles, b.as_ref(), 41).powi(2))
        .sum();
    (sq / truth.len() as f64).sqrt()
}

#[test]
fn track_method_recovers_every_case_against_independent_truth() {
    let options = SolveOptions::default();
    assert_eq!(options.method, Method::Track, "track is the default");
    eprintln!(
        "case | backbone RMS clean, noisy (mm) | ω RMS error noisy (% of signal) | noise_mm \
         | per-frame AngleOPT clean (mm)"
    );
    let mut failures = Vec::new();
    for case in cases() {
        let truth: Vec<Box<dyn Backbone>> = case.times.iter().map(|&t| (case.motion)(t)).collect();
        let (clean, _) = run(&case, &truth, false, &options);
        let (noisy, report) = run(&case, &truth, true, &options);
        let per_frame = per_frame_clean_rms(&case.times, &truth, &SolveOptions::default());
        eprintln!(
            "{:<26} | {:.4} {:.4} | {:>5.1} % | {:.4} | {:.4}",
            case.name,
            clean.backbone_rms,
            noisy.backbone_rms,
            100.0 * noisy.omega_error,
            noisy.noise_mm,
            per_frame
        );
        let mut check = |ok: bool, what: String| {
            if !ok {
                failures.push(format!("{}: {what}", case.name));
            }
        };
        let (clean_bound, noisy_bound) = case.bounds;
        check(
            clean.backbone_rms <= clean_bound,
            format!(
                "clean backbone {:.4} mm > {clean_bound}",
                clean.backbone_rms
            ),
        );
        // As exact as per-frame AngleOPT on clean tracks (the 16-link
        // discretisations of the two families differ by a few µm).
        check(
            clean.backbone_rms <= 1.05 * per_frame + 1e-4,
            format!(
                "clean backbone {:.4} mm, per-frame AngleOPT {per_frame:.4}",
                clean.backbone_rms
            ),
        );
        check(
            clean.max_clean_residual <= 1e-6,
            format!(
                "clean tip residual {:.2e} mm > 1e-6",
                clean.max_clean_residual
            ),
        );
        check(
            noisy.backbone_rms <= noisy_bound,
            format!(
                "noisy backbone {:.4} mm > {noisy_bound}",
                noisy.backbone_rms
            ),
        );
        check(
            !case.rates_observable || noisy.omega_error <= 0.25,
            format!("ω error {:.1} % > 25 %", 100.0 * noisy.omega_error),
        );
        check(
            (noisy.noise_mm - SIGMA).abs() <= 0.25 * SIGMA,
            format!("noise_mm {:.4} far from {SIGMA}", noisy.noise_mm),
        );
        let glitched: Vec<usize> = case.glitches.iter().map(|(k, _)| *k).collect();
        check(
            noisy.outliers == glitched,
            format!("outliers {:?}, glitches {glitched:?}", noisy.outliers),
        );
        check(
            clean.outliers.is_empty(),
            format!("clean outliers {:?}", clean.outliers),
        );
        // The uncertainty is reported for every joint and grows from the
        // clamp (on the last frame the tip was measured on).
        let last = (0..report.frames.len())
            .rev()
            .find(|k| !glitched.contains(k))
            .unwrap();
        let f = &report.frames[last];
        let sd = f.joints_sd_mm.as_ref().unwrap();
        check(
            sd.len() == 17 && sd[0] == [0.0, 0.0],
            "joints_sd_mm shape".into(),
        );
        check(
            sd[16][0] > 0.0 && sd[16][0] < 0.1,
            format!("tip sd {:?}", sd[16]),
        );
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

/// A σ given at half the tracks' noise (a camera figure taken from a
/// sharper setup, say). It stands as the noise the fit weighs the tips by,
/// but a glitch is a tip the track's own scatter does not explain: judged
/// at the given σ, ordinary frames had been flagged, and each flag had let
/// the spline, freed of that frame, bend to the next. In the unseen-track
/// sweep, 71 of 81 frames on a track with glitches on 15 % of its frames
/// (0.79 mm from the truth) and the frames just after a square wave's
/// steps, shaped half-way between the levels (0.06-0.40 mm). Every case
/// keeps its glitches and stays within a fifth of its answer with σ
/// estimated (the fit still weighs the tips by the σ given), and
/// `tips_noise_mm` reads the track's own noise, not the given σ.
#[test]
fn a_noise_level_given_too_small_does_not_make_ordinary_frames_glitches() {
    let mut options = SolveOptions::default();
    options.track.noise_mm = Some(0.5 * SIGMA);
    let mut failures = Vec::new();
    for case in cases() {
        let truth: Vec<Box<dyn Backbone>> = case.times.iter().map(|&t| (case.motion)(t)).collect();
        let (estimated, _) = run(&case, &truth, true, &SolveOptions::default());
        let (noisy, report) = run(&case, &truth, true, &options);
        let fit = report.track_fit.as_ref().unwrap();
        let tips_noise_mm = fit.tips_noise_mm.unwrap();
        eprintln!(
            "{:<26} | σ given {:.3}: backbone {:.4} mm (σ estimated {:.4}), {} outliers, \
             tips_noise_mm {tips_noise_mm:.4}",
            case.name,
            0.5 * SIGMA,
            noisy.backbone_rms,
            estimated.backbone_rms,
            noisy.outliers.len(),
        );
        let glitched: Vec<usize> = case.glitches.iter().map(|(k, _)| *k).collect();
        let mut check = |ok: bool, what: String| {
            if !ok {
                failures.push(format!("{}: {what}", case.name));
            }
        };
        check(
            noisy.backbone_rms <= 1.2 * estimated.backbone_rms,
            format!(
                "backbone {:.4} mm, σ estimated {:.4}",
                noisy.backbone_rms, estimated.backbone_rms
            ),
        );
        check(
            noisy.outliers == glitched,
            format!("outliers {:?}, glitches {glitched:?}", noisy.outliers),
        );
        check(
            fit.noise_mm == 0.5 * SIGMA,
            format!("noise_mm {}", fit.noise_mm),
        );
        check(
            (tips_noise_mm - SIGMA).abs() <= 0.25 * SIGMA,
            format!("tips_noise_mm {tips_noise_mm:.4} far from {SIGMA}"),
        );
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

/// Noise that differs between the axes (anisotropic pixels, motion blur
/// along the bend): 0.08 mm in x and 0.02 in y on the tapered rise, and
/// the reverse. Weighed alike, the noisy x had counted as much as the
/// sharp y: 0.026-0.040 mm from the truth over the unseen-track sweep's
/// four draws of the first. The tip smoother reads σ_y / σ_x from its
/// residuals, the fit weighs the axes by it, and the report splits the
/// noise between them (`noise_xy_mm`), its level the root mean square
/// per coordinate (the pooled robust estimates, a median or a trimmed
/// mean of components of two sizes, had read it at 0.041 mm of 0.058).
#[test]
fn noise_that_differs_between_the_axes_is_weighed_by_axis() {
    let times = grid(2.0, 40.0);
    let motion = actuated(|s, t| -0.045 * rise(t, 8.0) * (1.0 - 0.5 * s / L));
    let truth: Vec<Box<dyn Backbone>> = times.iter().map(|&t| motion(t)).collect();
    // (Weighed alike, 0.0423 and 0.0356 mm on this draw. Noise along y, the
    // actuator's length, moves the tip off the shapes' path more than
    // along it, and the second gains less: 0.0343.)
    for (sigma_x, sigma_y, bound) in [(0.08, 0.02, 0.03), (0.02, 0.08, 0.04)] {
        let mut noise = Noise::new(11);
        let tips: Vec<Point> = truth
            .iter()
            .map(|b| b.at(L) + Point::new(noise.normal(sigma_x), noise.normal(sigma_y)))
            .collect();
        let track = track_of_tips(times.clone(), &tips);
        let solution = solve(&track, &SolveOptions::default());
        let rms = track_backbone_rms(&solution, &truth);
        let fit = solution.fit.as_ref().unwrap();
        let [x, y] = fit.noise_xy_mm.unwrap();
        eprintln!(
            "σ {sigma_x}/{sigma_y}: backbone {rms:.4} mm, noise_xy_mm [{x:.4}, {y:.4}], \
             noise_mm {:.4}",
            fit.noise_mm
        );
        assert!(rms <= bound, "σ {sigma_x}/{sigma_y}: backbone {rms:.4} mm");
        let ratio = (y / x) / (sigma_y / sigma_x);
        assert!(
            (0.7..=1.4).contains(&ratio),
            "σ {sigma_x}/{sigma_y}: noise_xy_mm [{x}, {y}]"
        );
        assert!((((x * x + y * y) / 2.0).sqrt() - fit.noise_mm).abs() < 1e-12);
        // Within 25 % of the noise's root mean square per coordinate, as
        // the truth table holds `noise_mm` to its σ.
        let sigma_rms = (0.5 * (sigma_x * sigma_x + sigma_y * sigma_y)).sqrt();
        assert!(
            (fit.noise_mm - sigma_rms).abs() <= 0.25 * sigma_rms,
            "σ {sigma_x}/{sigma_y}: noise_mm {}",
            fit.noise_mm
        );
    }
    // Alike where the axes' noise is: one σ, split evenly.
    let track = track_of_tips(times.clone(), &noisy_tips(&truth, SIGMA));
    let fit = solve(&track, &SolveOptions::default()).fit.unwrap();
    assert_eq!(fit.noise_xy_mm, Some([fit.noise_mm, fit.noise_mm]));
}

/// Noise in a burst: 0.3 mm for 5 s (motion blur, a flicker of the
/// light) in a 0.05 mm track, the tapered rise at 2 frames a second.
/// Weighed as the rest, the burst's noise was bent into the shapes; its
/// frames are now weighed by their local noise, read off the fit's
/// residuals across the tip path.
#[test]
fn a_burst_of_noise_is_weighed_by_its_own_level() {
    let times = grid(2.0, 40.0);
    let motion = actuated(|s, t| -0.045 * rise(t, 8.0) * (1.0 - 0.5 * s / L));
    let truth: Vec<Box<dyn Backbone>> = times.iter().map(|&t| motion(t)).collect();
    let in_burst = |t: f64| (15.0..20.0).contains(&t);
    let mut noise = Noise::new(23);
    let tips: Vec<Point> = times
        .iter()
        .zip(&truth)
        .map(|(&t, b)| {
            let sigma = if in_burst(t) { 0.3 } else { SIGMA };
            b.at(L) + Point::new(noise.normal(sigma), noise.normal(sigma))
        })
        .collect();
    let track = track_of_tips(times.clone(), &tips);
    let solution = solve(&track, &SolveOptions::default());
    let rms = track_backbone_rms(&solution, &truth);
    let fit = solution.fit.as_ref().unwrap();
    let per_frame = per_frame_rms(&track, &truth);
    eprintln!(
        "burst: backbone {rms:.4} mm (per-frame AngleOPT {per_frame:.4}), {} burst frames, \
         {} outliers, noise_mm {:.4}",
        fit.burst_frames, fit.outliers, fit.noise_mm
    );
    assert!(fit.burst_frames >= 4, "{} burst frames", fit.burst_frames);
    assert!(rms <= 0.03, "backbone {rms:.4} mm");
    // The burst's shapes are the less certain for it: their tips' sd
    // beyond every one's away from it.
    let tip_sd = |k: usize| solution.frames[k].fit.as_ref().unwrap().joints_sd_mm[16].norm();
    let (inside, outside): (Vec<usize>, Vec<usize>) =
        (0..times.len()).partition(|&k| in_burst(times[k]));
    let calm = outside
        .iter()
        .filter(|&&k| (times[k] - 17.5).abs() > 6.0)
        .map(|&k| tip_sd(k))
        .fold(0.0, f64::max);
    let burst = inside
        .iter()
        .map(|&k| tip_sd(k))
        .fold(f64::INFINITY, f64::min);
    assert!(
        burst > calm,
        "tip sd in the burst {burst:.4}, away from it {calm:.4}"
    );
}

/// Tips a tracker reports in whole pixels: the tapered actuator's track
/// rounded to a grid of `pixel_mm` whose origin is not the clamp's, and
/// nothing else. Where the tip rests or moves slowly the rounded tip holds
/// still for frames on end, so neither the tip smoother's residuals nor the
/// second differences see the rounding's error (uniform over a pixel,
/// `pixel / √12` per coordinate): before the rounding floor both tracks
/// read as noise-free (noise_mm 0.0000), each pixel step became an outlier
/// (26 and 23 of 81 frames) and the shapes were 0.166 and 0.112 mm from
/// the truth. The rounding is not independent noise: where the tip rests
/// its error is one offset for frames on end, which no fit can take out,
/// so the bound is the measured level (0.039 and 0.023 mm) plus a margin,
/// not the 0.03 mm of Gaussian noise.
#[test]
fn tips_rounded_to_whole_pixels_count_the_rounding_as_noise() {
    let times = grid(2.0, 40.0);
    let motion = actuated(|s, t| -0.045 * rise(t, 8.0) * (1.0 - 0.5 * s / L));
    let truth: Vec<Box<dyn Backbone>> = times.iter().map(|&t| motion(t)).collect();
    let origin = Point::new(-3.137, 0.071);
    for pixel_mm in [0.2, 0.3] {
        let rounded = |v: f64, o: f64| ((v - o) / pixel_mm).round() * pixel_mm + o;
        let tips: Vec<Point> = truth
            .iter()
            .map(|b| {
                let p = b.at(L);
                Point::new(rounded(p.x, origin.x), rounded(p.y, origin.y))
            })
            .collect();
        let solution = solve(
            &track_of_tips(times.clone(), &tips),
            &SolveOptions::default(),
        );
        assert_eq!(solution.method, Method::Track);
        let fit = solution.fit.as_ref().unwrap();
        let noise_mm = fit.noise_mm;
        let rounding = pixel_mm / 12f64.sqrt();
        let rms = track_backbone_rms(&solution, &truth);
        let outliers = frames_with(&solution, FrameStatus::Outlier);
        eprintln!(
            "{pixel_mm} mm pixels: backbone {rms:.4} mm, noise_mm {noise_mm:.4} \
             (rounding {rounding:.4}), {outliers} outliers, {} iterations",
            fit.iterations
        );
        assert!(
            (0.99 * rounding..=1.25 * rounding).contains(&noise_mm),
            "{pixel_mm} mm: noise_mm {noise_mm} against the rounding's {rounding}"
        );
        assert_eq!(outliers, 0, "{pixel_mm} mm: a pixel step is not a glitch");
        assert!(rms <= 0.05, "{pixel_mm} mm: backbone {rms:.4} mm");
        // The evidence's fixed point settles: with the noise held at the
        // rounding's floor, its extrapolations had cycled on the 0.2 mm
        // track through both runs of 50 rounds (104 iterations, 10 on the
        // 0.3 mm one), until an overshoot bounded the next jump.
        assert!(
            fit.iterations <= 30,
            "{pixel_mm} mm: {} iterations",
            fit.iterations
        );
    }
}

/// A drive too fast for the frame rate: a sine of period 4 s filmed at 2
/// frames a second, 8 frames a period. The tip smoother, which sees noise
/// only as what a smooth curve in time leaves, interpolated it noise and
/// all (noise_mm 1.4e-5 at σ = 0.05 mm), the track counted as noise-free
/// and each shape was conditioned on its noisy tip: 0.085 mm from the
/// truth, per-frame AngleOPT's level, 17 noisy tips beyond reach
/// `unreachable`. The shape fit's misfit is white, so it is noise. A sine
/// of period 2.5 s (five phases, each filmed 13 times) had the same fault
/// on this noise draw where the misfit was less white (its von Neumann
/// ratio 0.48 in amplitude order): 0.129 mm, 14 frames `unreachable`. Clean,
/// the same drive must still be met exactly, and so must a clean track
/// whose shapes the family does not hold (a tip load swinging both ways
/// at the same rate): that misfit is model error, smooth in the amplitude.
#[test]
fn motion_too_fast_for_the_frame_rate_does_not_hide_the_noise() {
    let times = grid(2.0, 32.0);
    let fast = |s: f64, t: f64| 0.035 * (2.0 * PI * t / 4.0).sin() * (1.0 - 0.3 * s / L);
    let sine = actuated(fast);
    let faster =
        actuated(|s: f64, t: f64| 0.035 * (2.0 * PI * t / 2.5).sin() * (1.0 - 0.3 * s / L));
    let load: Motion = Box::new(|t| {
        let f = 0.006 * (2.0 * PI * t / 4.0).sin();
        Box::new(elastica(|_| 0.0, Point::new(f, 0.0), Point::zeros()))
    });
    for (name, motion, sigma) in [
        ("fast sine, noisy", &sine, SIGMA),
        ("fast sine, clean", &sine, 0.0),
        ("fast sine, period 2.5 s, noisy", &faster, SIGMA),
        ("fast tip load, clean", &load, 0.0),
    ] {
        let truth: Vec<Box<dyn Backbone>> = times.iter().map(|&t| motion(t)).collect();
        recovered_with_its_noise(name, &times, &truth, sigma);
    }
}

/// `truth`'s tips with Gaussian noise `sigma` (mm per coordinate; one
/// seeded draw, the same for every caller).
fn noisy_tips(truth: &[Box<dyn Backbone>], sigma: f64) -> Vec<Point> {
    let mut noise = Noise::new(5);
    truth
        .iter()
        .map(|b| b.at(L) + Point::new(noise.normal(sigma), noise.normal(sigma)))
        .collect()
}

/// Solves the track of `truth`'s tips at `times` with Gaussian noise
/// `sigma` (seeded), and checks it as the truth tests do: noisy, the noise
/// found within 25 %, the backbone within 0.03 mm and no frame
/// `unreachable` (a noisy tip beyond reach is noise), and the same
/// backbone bound and no frame `unreachable` with `sigma` given as the
/// noise (`track_options.noise_mm`), as a lab that knows its camera's
/// noise gives it; clean, the track taken as noise-free, every tip met to
/// 1e-6 mm and the backbone as close as per-frame AngleOPT's (or 0.01
/// mm).
fn recovered_with_its_noise(name: &str, times: &[f64], truth: &[Box<dyn Backbone>], sigma: f64) {
    recovered_with_its_noise_under(name, times, truth, sigma, &SolveOptions::default());
}

/// [`recovered_with_its_noise`] under `options` (per-frame AngleOPT's
/// comparison too).
fn recovered_with_its_noise_under(
    name: &str,
    times: &[f64],
    truth: &[Box<dyn Backbone>],
    sigma: f64,
    options: &SolveOptions,
) {
    let track = track_of_tips(times.to_vec(), &noisy_tips(truth, sigma));
    let solution = solve(&track, options);
    assert_eq!(solution.method, Method::Track, "{name}");
    if sigma > 0.0 {
        let mut given = options.clone();
        given.track.noise_mm = Some(sigma);
        let solution = solve(&track, &given);
        let rms = track_backbone_rms(&solution, truth);
        let unreachable = frames_with(&solution, FrameStatus::Unreachable);
        eprintln!("{name}, σ given: backbone {rms:.4} mm, {unreachable} unreachable");
        assert!(rms <= 0.03, "{name}, σ given: backbone {rms:.4} mm");
        assert_eq!(unreachable, 0, "{name}, σ given");
    }
    let noise_mm = solution.fit.as_ref().unwrap().noise_mm;
    let rms = track_backbone_rms(&solution, truth);
    let worst_residual = worst_residual(&solution);
    let unreachable = frames_with(&solution, FrameStatus::Unreachable);
    eprintln!(
        "{name}: backbone {rms:.4} mm, noise_mm {noise_mm:.4}, worst residual \
         {worst_residual:.2e} mm, {unreachable} unreachable"
    );
    if sigma > 0.0 {
        assert!(
            (noise_mm - sigma).abs() <= 0.25 * sigma,
            "{name}: noise_mm {noise_mm}"
        );
        assert!(rms <= 0.03, "{name}: backbone {rms:.4} mm");
        assert_eq!(unreachable, 0, "{name}: a noisy tip beyond reach is noise");
    } else {
        assert!(noise_mm <= 1e-5 * L, "{name}: noise_mm {noise_mm}");
        assert!(
            worst_residual <= 1e-6,
            "{name}: tips met to {worst_residual}"
        );
        let per_frame = per_frame_clean_rms(times, truth, options);
        assert!(
            rms <= per_frame.max(0.01) + 1e-4,
            "{name}: backbone {rms:.4} mm, per-frame AngleOPT {per_frame:.4}"
        );
    }
}

/// A drive that jumps to a new random level at every frame (a
/// pseudo-random test signal whose response is faster than the 0.5 s
/// between frames). Its motion is white in time, so the tip smoother took
/// it all for noise (noise_mm 1.7 mm) and the evidence, never below that
/// σ, kept one shape for every frame: 1.56 mm from the truth in the
/// unseen-track sweep, where per-frame AngleOPT is at 0.003 mm clean and
/// 0.14 noisy. Motion moves the tips along the shapes' tip path, noise
/// scatters them every way: the evidence run from each frame's own tip
/// finds the track's mode.
#[test]
fn a_drive_that_jumps_every_frame_is_motion_not_noise() {
    // 61 frames, and 1,201 (whose priors are chosen on the whole track: on
    // a decimated copy, frames 1.5 s apart, the amplitude weight smoothed
    // the jumps away, 0.121 mm in the sweep).
    for (frames, name) in [(61, "61 frames"), (1201, "1,201 frames")] {
        let times: Vec<f64> = (0..frames).map(|k| 0.5 * k as f64).collect();
        let mut draw = Noise::new(9);
        let truth: Vec<Box<dyn Backbone>> = times
            .iter()
            .map(|_| -> Box<dyn Backbone> {
                let level = draw.uniform();
                Box::new(elastica(
                    move |s| -0.06 * level * (1.0 - 0.3 * s / L),
                    Point::zeros(),
                    Point::zeros(),
                ))
            })
            .collect();
        for (sigma, noise) in [(SIGMA, "noisy"), (0.0, "clean")] {
            let case = format!("random level every frame, {name}, {noise}");
            recovered_with_its_noise(&case, &times, &truth, sigma);
        }
        // Twice the noise given, as a lab's rough figure may be: the tip
        // smoother, which cannot follow this motion, flags frames at the
        // given σ (176 of the 1,201 on this draw), and none is a glitch.
        let mut options = SolveOptions::default();
        options.track.noise_mm = Some(2.0 * SIGMA);
        let track = track_of_tips(times.clone(), &noisy_tips(&truth, SIGMA));
        let solution = solve(&track, &options);
        let rms = track_backbone_rms(&solution, &truth);
        let outliers = frames_with(&solution, FrameStatus::Outlier);
        eprintln!("random level every frame, {name}, twice the noise given: backbone {rms:.4} mm, {outliers} outliers");
        assert!(
            rms <= 0.03,
            "{name}, twice the noise given: backbone {rms:.4} mm"
        );
        assert_eq!(outliers, 0, "{name}, twice the noise given");
    }
}

#[test]
fn every_constraint_holds_on_every_frame_including_user_rows() {
    // A user row that binds: the tip link may turn at most 0.45 rad from
    // neutral clockwise (θ_16 ≥ π/2 − 0.45), on a track that bends further.
    let chain = Chain::uniform(16, L).unwrap();
    let mut options = SolveOptions::default();
    let mut row = vec![0.0; 16];
    row[15] = -1.0;
    options.angleopt.constraints.linear = Some(LinearConstraints {
        a: vec![row],
        b: vec![-(FRAC_PI_2 - 0.45)],
    });
    let times = grid(4.0, 32.0);
    let mut noise = Noise::new(5);
    let (mut x, mut y) = (Vec::new(), Vec::new());
    for &t in &times {
        let a = (2.0 * PI * t / 16.0).sin();
        let tip = elastica(
            move |s| 0.04 * a * (1.0 - 0.3 * s / L),
            Point::zeros(),
            Point::zeros(),
        )
        .at(L);
        x.push(tip.x + noise.normal(SIGMA));
        y.push(tip.y + noise.normal(SIGMA));
    }
    let track = TipTrack::new(times.clone(), x, y).unwrap();
    let solution = solve_track(&chain, &track, &options, |_| ControlFlow::Continue(())).unwrap();
    let rows = eapshape::solver::constraints::user_rows(&options.angleopt.constraints);
    let summary = solution.fit.as_ref().unwrap();
    assert!(
        summary.projected > 0,
        "the user row should bind on some frames"
    );
    let mut signs = [0, 0];
    for (k, f) in solution.frames.iter().enumerate() {
        let sign = if f.angles[15] < FRAC_PI_2 { -1.0 } else { 1.0 };
        signs[(sign > 0.0) as usize] += 1;
        let previous = (k > 0).then(|| {
            (
                solution.frames[k - 1].angles.as_slice(),
                times[k] - times[k - 1],
            )
        });
        let set = FrameConstraints::for_frame(
            &chain,
            &options.angleopt.constraints,
            sign,
            previous,
            rows.as_ref(),
        );
        let v = set.violation(&f.angles);
        assert!(v <= 1e-7, "frame {k}: violation {v}");
    }
    assert!(signs[0] > 10 && signs[1] > 10, "bends both ways: {signs:?}");
}

#[test]
fn tips_beyond_reach_on_a_noise_free_track_are_unreachable() {
    // A noise-free arc track whose first seconds overshoot the actuator's
    // length smoothly (as a quintic fitted to a step response can): those
    // frames cannot be met, the rest are met exactly.
    let times = grid(2.0, 20.0);
    let tips: Vec<Point> = times
        .iter()
        .map(|&t| {
            let p = Arc {
                kappa: -0.04 * rise(t, 5.0),
            }
            .at(L);
            p + p.normalize() * 0.03 * (-t / 0.6).exp()
        })
        .collect();
    let track = track_of_tips(times, &tips);
    let solution = solve(&track, &SolveOptions::default());
    assert_eq!(solution.method, Method::Track);
    for (k, f) in solution.frames.iter().enumerate() {
        let beyond = tips[k].norm() > L;
        if beyond {
            assert_eq!(f.status, FrameStatus::Unreachable, "frame {k}");
        } else if k > 4 {
            assert_eq!(f.status, FrameStatus::Ok, "frame {k}");
            assert!(f.residual_mm <= 1e-6, "frame {k}: {}", f.residual_mm);
        }
    }
    assert!(solution.frames[0].status == FrameStatus::Unreachable);
}

#[test]
fn short_tracks_fall_back_to_angleopt_and_say_so() {
    let times: Vec<f64> = (0..5).map(|k| k as f64).collect();
    let tips: Vec<Point> = times
        .iter()
        .map(|t| Arc { kappa: -0.01 * t }.at(L))
        .collect();
    let track = track_of_tips(times, &tips);
    let solution = solve(&track, &SolveOptions::default());
    assert_eq!(solution.method, Method::AngleOpt);
    assert!(solution.fit.is_none());
    assert!(solution.frames.iter().all(|f| f.status == FrameStatus::Ok));
}

#[test]
fn a_given_noise_level_is_used_and_reported() {
    let chain = Chain::uniform(16, L).unwrap();
    let times = grid(2.0, 20.0);
    let mut noise = Noise::new(3);
    let tips: Vec<Point> = times
        .iter()
        .map(|t| {
            Arc {
                kappa: -0.05 * rise(*t, 5.0),
            }
            .at(L)
                + Point::new(noise.normal(SIGMA), noise.normal(SIGMA))
        })
        .collect();
    let track = track_of_tips(times, &tips);
    let mut options = SolveOptions::default();
    options.track.noise_mm = Some(0.08);
    let solution = solve(&track, &options);
    let fit = solution.fit.unwrap();
    assert_eq!(fit.noise_mm, 0.08);
    assert_eq!(
        fit.noise_source,
        eapshape::solver::track::NoiseSource::Given
    );
    // Beside it, what the track's own tips say.
    let tips_noise_mm = fit.tips_noise_mm.unwrap();
    assert!(
        (tips_noise_mm - SIGMA).abs() <= 0.25 * SIGMA,
        "tips_noise_mm {tips_noise_mm}"
    );
    // Cancelling between passes stops the fit and returns no frames.
    let mut calls = 0;
    let stopped = solve_track(&chain, &track, &SolveOptions::default(), |_| {
        calls += 1;
        if calls > 1 {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    })
    .unwrap();
    assert!(stopped.frames.is_empty());
}

#[test]
fn a_noise_level_still_settling_is_not_extrapolated_into_a_constant_profile() {
    // `tests/data/bothways_flip/track_noisy.csv`: `profile_flips` at 4
    // frames a second with 0.05 mm Gaussian noise, from the unseen-track
    // sweep of 2026-12-21 (numpy's generator, seed 1). On this realisation
    // the evidence's first steps of σ grew (+0.05, +0.17 in log σ), the
    // extrapolation read them as a march and multiplied σ by 24 for a
    // round, and the misfit read as noise took the profile's drift weight
    // to its limit: a constant profile, backbone 0.106 mm. With σ left to
    // the fixed point the profile follows its sign change.
    let track = stored_noisy_track("bothways_flip");
    let motion = actuated(profile_flips);
    let truth: Vec<Box<dyn Backbone>> = track.times().iter().map(|&t| motion(t)).collect();
    let solution = solve(&track, &SolveOptions::default());
    let fit = solution.fit.as_ref().unwrap();
    let rms = track_backbone_rms(&solution, &truth);
    eprintln!(
        "bothways_flip: backbone {rms:.4} mm, drift weight {:.3e}",
        fit.profile_smoothing
    );
    assert!(rms <= 0.03, "backbone {rms:.4} mm");
    // The fitted linear profile has the truth's sign where the bend is at
    // its largest and the profile far from zero (b₁ = 0.4 sin(2πt / 40):
    // +0.37 at t = 7.5 s, −0.37 at t = 27.5 s).
    for (t, sign) in [(7.5, 1.0), (27.5, -1.0)] {
        let k = track
            .times()
            .iter()
            .position(|&s| (s - t).abs() < 1e-9)
            .unwrap();
        let b1 = solution.frames[k].fit.as_ref().unwrap().parameters[1];
        assert!(b1 * sign > 0.1, "t = {t} s: profile {b1}");
    }
}

#[test]
fn a_profile_that_grows_is_followed_when_a_transient_would_hold_it() {
    // `tests/data/quadratic_grows/track_noisy.csv`: a rest curvature that
    // rises with a 5 s time constant while its profile grows, linearly in
    // time over 40 s, from uniform to a distributed load's, `3 (1 − s/L)²`
    // (b = (−1.5, 0.5) in the fit's Legendre terms), filmed at 2 frames a
    // second with 0.05 mm Gaussian noise: the unseen-track sweep's
    // `quadratic_grows` on its second noise draw (numpy, seed 2). There the
    // evidence's fixed point, one Gauss-Newton step a round, met a
    // transient: one step after the quadratic term's weight went to its
    // limit, the shapes' misfit read as σ = 0.36 mm, the profile's drift
    // weight went to its own limit at that level and stayed, and the fit
    // ended with one profile for the whole track at σ = 0.077 mm against
    // the tips' 0.045 mm noise: 0.169 mm from the truth, worse than
    // per-frame AngleOPT (0.107). Run again with the shapes at the MAP of
    // every round's weights, the profile follows its growth.
    let track = stored_noisy_track("quadratic_grows");
    let motion = actuated(|s, t| {
        let grown = t / 40.0;
        -0.04 * rise(t, 5.0) * ((1.0 - grown) + grown * 3.0 * (1.0 - s / L).powi(2))
    });
    let truth: Vec<Box<dyn Backbone>> = track.times().iter().map(|&t| motion(t)).collect();
    let solution = solve(&track, &SolveOptions::default());
    let fit = solution.fit.as_ref().unwrap();
    let rms = track_backbone_rms(&solution, &truth);
    let per_frame = per_frame_rms(&track, &truth);
    eprintln!(
        "quadratic_grows: backbone {rms:.4} mm (per-frame AngleOPT {per_frame:.4}), noise_mm \
         {:.4}, fit σ {:.4} mm, drift weight {:.3e}",
        fit.noise_mm, fit.fit_sigma_mm, fit.profile_smoothing
    );
    assert!(rms < 0.75 * per_frame, "backbone {rms:.4} mm");
    assert!(rms <= 0.08, "backbone {rms:.4} mm");
    // The fit's σ is the noise's, not the misfit of a profile held still.
    assert!(
        fit.fit_sigma_mm <= 1.25 * fit.noise_mm,
        "fit σ {} mm, noise {} mm",
        fit.fit_sigma_mm,
        fit.noise_mm
    );
    // The linear profile term follows the truth's, b₁ = −1.5 t / 40 (at
    // 5 s −0.19, at 35 s −1.31): it falls by most of that.
    let b1 = |t: f64| profile_term(&track, &solution, 1, t);
    assert!(b1(35.0) - b1(5.0) < -0.6, "b₁ {} → {}", b1(5.0), b1(35.0));
}

#[test]
fn noise_the_smoother_undersmoothed_is_read_off_the_fit() {
    // `tests/data/rise_undersmoothed/track_noisy.csv`: a tapered rise with
    // a 0.4 s time constant, filmed at 2 frames a second for 30 s, with
    // 0.05 mm Gaussian noise: the unseen-track sweep's `rise_0.4s_at_2fps`
    // on its fourth noise draw (numpy, seed 4). The tip smoother's GCV
    // followed the noise there (36 effective parameters of the 58 frames
    // it kept) and its estimate, on the 22 degrees of freedom left, was
    // 0.031 mm; the fit's misfit is white and says 0.050.
    let track = stored_noisy_track("rise_undersmoothed");
    let motion = actuated(|s, t| -0.045 * rise(t, 0.4) * (1.0 - 0.3 * s / L));
    let truth: Vec<Box<dyn Backbone>> = track.times().iter().map(|&t| motion(t)).collect();
    let drawn = drawn_noise_mm(&track, &truth);
    let solution = solve(&track, &SolveOptions::default());
    let fit = solution.fit.as_ref().unwrap();
    let rms = track_backbone_rms(&solution, &truth);
    eprintln!(
        "rise_undersmoothed: noise_mm {:.4} (drawn {drawn:.4}), backbone {rms:.4} mm",
        fit.noise_mm
    );
    assert!(
        (fit.noise_mm - drawn).abs() <= 0.15 * drawn,
        "noise_mm {} against the draw's {drawn}",
        fit.noise_mm
    );
    assert!(rms <= 0.03, "backbone {rms:.4} mm");
}

#[test]
fn a_drifting_profile_is_found_where_the_smoother_missed_the_noise() {
    // `tests/data/fast_sine_drifting/track_noisy.csv`: a sine of period 4 s
    // filmed at 2 frames a second for 40 s, its curvature's slope along
    // the length drifting over 40 s, `0.04 sin(2πt/4) (1 + 0.4 sin(2πt/40)
    // (2s/L − 1))`, with 0.05 mm Gaussian noise: the unseen-track sweep's
    // `fast_sine_drifting_profile` on its third noise draw (numpy, seed 3);
    // `fast_sine_drifting_seed6`, the same on its sixth (seed 6).
    // The motion is too fast for the tip smoother, which interpolates it
    // and reads the track as noise-free; the evidence's fixed point,
    // started at the noise-free level, held the profile at σ = 0.083 mm
    // (seed 3) and 0.072 mm (seed 6). On seed 3 the held profile's misfit
    // was not white in the amplitude (von Neumann ratio 0.42), so the
    // noise went unseen and every shape was conditioned on its noisy tip:
    // 0.085 mm from the truth, per-frame AngleOPT's level. Started again
    // at the fit's σ, the fixed point finds the drifting profile, 26 nats
    // higher. On seed 6 the ratio was 0.52, over the fixed 0.5 that had
    // counted as white, and the fit kept the held profile at σ 0.072 mm,
    // read as the noise: 0.108 mm from the truth. On its 81 frames a
    // misfit now counts as white from 0.72 (`white_misfit_floor`, white
    // noise's 0.1 % quantile 0.71); there the second run finds the drift
    // too.
    let motion = actuated(|s, t| {
        let slope = 0.4 * (2.0 * PI * t / 40.0).sin();
        0.04 * (2.0 * PI * t / 4.0).sin() * (1.0 + slope * (2.0 * s / L - 1.0))
    });
    for (name, seed) in [("fast_sine_drifting", 3), ("fast_sine_drifting_seed6", 6)] {
        let track = stored_noisy_track(name);
        let truth: Vec<Box<dyn Backbone>> = track.times().iter().map(|&t| motion(t)).collect();
        let drawn = drawn_noise_mm(&track, &truth);
        let solution = solve(&track, &SolveOptions::default());
        let fit = solution.fit.as_ref().unwrap();
        let rms = track_backbone_rms(&solution, &truth);
        let per_frame = per_frame_rms(&track, &truth);
        // The linear profile term b₁ at two frames where the sine peaks:
        // the truth's is +0.395 at 9 s and −0.395 at 31 s.
        let b1 = |t: f64| profile_term(&track, &solution, 1, t);
        eprintln!(
            "{name} (seed {seed}): backbone {rms:.4} mm (per-frame AngleOPT {per_frame:.4}), \
             noise_mm {:.4} (drawn {drawn:.4}), b₁ {:.3} at 9 s, {:.3} at 31 s",
            fit.noise_mm,
            b1(9.0),
            b1(31.0)
        );
        assert!(rms < 0.6 * per_frame, "{name}: backbone {rms:.4} mm");
        assert!(rms <= 0.045, "{name}: backbone {rms:.4} mm");
        assert!(
            (fit.noise_mm - drawn).abs() <= 0.2 * drawn,
            "{name}: noise_mm {} against the draw's {drawn}",
            fit.noise_mm
        );
        assert!(
            b1(9.0) - b1(31.0) > 0.4,
            "{name}: b₁ {} → {}",
            b1(9.0),
            b1(31.0)
        );
    }
}

/// Actuators curling past half a turn over 30 s at 2 fps, load-free: one
/// clockwise to 4.5 rad, tapered, one counter-clockwise to 4 rad, uniform;
/// each with its frames' times and true backbones.
fn curling_past_half_a_turn() -> Vec<(&'static str, Vec<f64>, Truth)> {
    let tapered: fn(f64, f64) -> f64 =
        |s, t| -4.5 / (0.85 * L) * rise(t, 6.0) * (1.0 - 0.3 * s / L);
    let uniform: fn(f64, f64) -> f64 = |_, t| 4.0 / L * rise(t, 6.0);
    let times = grid(2.0, 30.0);
    [
        ("curling clockwise to 4.5 rad, tapered", tapered),
        ("curling counter-clockwise to 4 rad", uniform),
    ]
    .into_iter()
    .map(|(name, kappa0)| {
        let motion = actuated(kappa0);
        let truth = times.iter().map(|&t| motion(t)).collect();
        (name, times.clone(), truth)
    })
    .collect()
}

/// An actuator curling past half a turn as the voltage rises: clockwise to
/// 4.5 rad at the tip (tapered actuation) and counter-clockwise to 4 rad
/// (uniform). With the tip-deflection bound at a full turn, the track
/// method is held as the truth tests hold it (`recovered_with_its_noise`),
/// clean and noisy. (Curled further, the 16 links' chords alone are 0.033
/// mm from a 6 rad arc, over the noisy target:
/// `angleopt::arcs_curled_past_half_a_turn_are_shaped_as_arcs`.) At the
/// default bound of half a turn every output frame holds it and the two
/// directions' shapes mirror each other. Counter-clockwise, `atan2` had read
/// the chord past −x a full turn off and sent the fit's start to the other
/// side: 4.9-10.4 mm from the truth, and with the default bound angles of
/// hundreds of radians, status `ok`, that broke the monotone deflection.
#[test]
fn an_actuator_curling_past_half_a_turn_is_followed() {
    let mut full_turn = SolveOptions::default();
    full_turn.angleopt.constraints.max_tip_deflection_rad = 2.0 * PI;
    for (name, times, truth) in curling_past_half_a_turn() {
        for sigma in [SIGMA, 0.0] {
            let name = format!("{name}, σ = {sigma}");
            recovered_with_its_noise_under(&name, &times, &truth, sigma, &full_turn);
        }
        // At the default bound: each frame and its mirror image.
        let tips = noisy_tips(&truth, SIGMA);
        let mirrored: Vec<Point> = tips.iter().map(|p| Point::new(-p.x, p.y)).collect();
        let solution = solve(
            &track_of_tips(times.clone(), &tips),
            &SolveOptions::default(),
        );
        let mirror = solve(
            &track_of_tips(times.clone(), &mirrored),
            &SolveOptions::default(),
        );
        for (k, (f, g)) in solution.frames.iter().zip(&mirror.frames).enumerate() {
            for (angles, what) in [(&f.angles, "frame"), (&g.angles, "mirrored frame")] {
                let what = format!("{name}, {what} {k}");
                common::assert_physical(angles, &what);
                let tip = angles.last().unwrap() - FRAC_PI_2;
                assert!(tip.abs() <= PI + 1e-9, "{what}: tip deflection {tip}");
            }
            let mirrored: Vec<f64> = g.angles.iter().map(|b| PI - b).collect();
            let apart = common::max_apart(&f.angles, &mirrored);
            assert!(
                apart <= 1e-6,
                "{name}, frame {k}: {apart:.2e} rad from its mirror image"
            );
        }
    }
}

/// A frame curled past the tip-deflection bound says so. The actuators of
/// [`curling_past_half_a_turn`], solved at the default bound π by both
/// methods, clean and noisy: every frame whose true 16-link shape (the
/// elastica's chords) bends its last link more than 0.1 rad past π is
/// `at_max_deflection`, held at the bound, and counted so in the report;
/// none bent 0.1 rad short of it is. With the bound raised to 2π no frame
/// is: each is shaped by its tip alone. Before, every one of them was `ok`.
#[test]
fn frames_curled_past_the_tip_deflection_bound_say_so() {
    let chain = Chain::uniform(16, L).unwrap();
    for (name, times, truth) in curling_past_half_a_turn() {
        let true_tip: Vec<f64> = truth
            .iter()
            .map(|b| (chord_angles(&chain, b.as_ref()).last().unwrap() - FRAC_PI_2).abs())
            .collect();
        let past = true_tip.iter().filter(|&&d| d > PI + 0.1).count();
        assert!(past >= 30, "{name}: {past} frames past the bound");
        for sigma in [0.0, SIGMA] {
            let tips = noisy_tips(&truth, sigma);
            let track = track_of_tips(times.clone(), &tips);
            for method in [Method::Track, Method::AngleOpt] {
                let options = SolveOptions {
                    method,
                    ..SolveOptions::default()
                };
                let solution = solve(&track, &options);
                assert_eq!(solution.method, method);
                for (k, f) in solution.frames.iter().enumerate() {
                    let what = format!("{name}, σ = {sigma}, {method:?}, frame {k}");
                    let d = true_tip[k];
                    if d > PI + 0.1 {
                        assert_eq!(f.status, FrameStatus::AtMaxDeflection, "{what}: {d:.3} rad");
                        let held = (f.angles.last().unwrap() - FRAC_PI_2).abs();
                        assert!((held - PI).abs() <= 1e-8, "{what}: held at {held}");
                    } else if d < PI - 0.1 {
                        assert_ne!(f.status, FrameStatus::AtMaxDeflection, "{what}: {d:.3} rad");
                    }
                }
                let report = ShapeReport::build(&chain, track.times(), &tips, &solution, None);
                assert_eq!(
                    report.status_counts.at_max_deflection,
                    frames_with(&solution, FrameStatus::AtMaxDeflection),
                );
                assert!(report.status_counts.at_max_deflection >= past, "{name}");
                let mut full_turn = options.clone();
                full_turn.angleopt.constraints.max_tip_deflection_rad = 2.0 * PI;
                let raised = solve(&track, &full_turn);
                assert_eq!(
                    frames_with(&raised, FrameStatus::AtMaxDeflection),
                    0,
                    "{name}, σ = {sigma}, {method:?}, bound 2π"
                );
            }
        }
    }
}
