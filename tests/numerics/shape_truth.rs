//! Whole-shape accuracy against shapes known independently of the solvers:
//! analytic arcs, elastica solved by shooting in this file's helpers, and
//! the PyElastica simulation shipped in `tests/data/`.
//!
//! Each case prints the backbone RMS error of every method (run with
//! `--nocapture` to see the table) and bounds it. The target for AngleOPT
//! is 1 % of L on every case, clean and with 0.05 mm tip noise.

use crate::common;

use common::{backbone_rms, example, track_of, Arc, Backbone, Elastica};
use eapshape::solver::{solve_track, Method, SolveOptions};
use eapshape::{Chain, TipTrack};
use std::ops::ControlFlow;

const L: f64 = 20.0;
const NOISE_MM: f64 = 0.05;

/// Backbone RMS (mm) over all frames and 41 arc lengths.
fn whole_track_error(
    method: Method,
    tip_tolerance: f64,
    track: &TipTrack,
    truth: &[&dyn Backbone],
) -> f64 {
    whole_track_error_with(method, tip_tolerance, None, 1e-2, track, truth)
}

fn whole_track_error_with(
    method: Method,
    tip_tolerance: f64,
    mu: Option<f64>,
    eps: f64,
    track: &TipTrack,
    truth: &[&dyn Backbone],
) -> f64 {
    let links = if method == Method::Analytic2 { 2 } else { 16 };
    let chain = Chain::uniform(links, L).unwrap();
    let mut options = SolveOptions {
        method,
        ..SolveOptions::default()
    };
    options.angleopt.tip_tolerance_mm = tip_tolerance;
    options.angleopt.temporal_weight = mu;
    options.angleopt.tip_weight = eps;
    let frames = solve_track(&chain, track, &options, |_| ControlFlow::Continue(()))
        .unwrap()
        .frames;
    let sq: f64 = frames
        .iter()
        .zip(truth)
        .map(|(f, t)| backbone_rms(&chain, &f.angles, *t, 41).powi(2))
        .sum();
    (sq / frames.len() as f64).sqrt()
}

struct Case {
    name: &'static str,
    times: Vec<f64>,
    shapes: Vec<Box<dyn Backbone>>,
}

impl Case {
    fn truth(&self) -> Vec<&dyn Backbone> {
        self.shapes.iter().map(|b| b.as_ref()).collect()
    }
}

fn ramp(frames: usize) -> Vec<f64> {
    (0..frames).map(|k| k as f64 * 0.5).collect()
}

fn arcs() -> Case {
    // Up to a tip deflection of about 50 % of L, the paper's range.
    let times = ramp(41);
    let shapes = times
        .iter()
        .map(|t| {
            Box::new(Arc {
                kappa: -0.055 * (1.0 - (-t / 6.0_f64).exp()),
            }) as Box<dyn Backbone>
        })
        .collect();
    Case {
        name: "constant-curvature arcs",
        times,
        shapes,
    }
}

fn tip_loaded() -> Case {
    // A cantilever pushed sideways at its tip: curvature largest at the
    // clamp, zero at the tip; large deflection (tip x ≈ 0.45 L).
    let times = ramp(31);
    let shapes = times
        .iter()
        .map(|t| {
            let f = 0.0075 * (1.0 - (-t / 5.0_f64).exp());
            Box::new(
                Elastica {
                    length: L,
                    steps: 4000,
                    kappa0: Box::new(|_| 0.0),
                    force: eapshape::Point::new(f, 0.0),
                    distributed: eapshape::Point::zeros(),
                }
                .solve(),
            ) as Box<dyn Backbone>
        })
        .collect();
    Case {
        name: "tip-loaded elastica",
        times,
        shapes,
    }
}

fn actuated_and_loaded() -> Case {
    // Non-uniform actuation (rest curvature rising towards the tip, the
    // opposite taper of the shipped example) working against a tip force
    // that pushes back and down: curvature neither constant nor linear.
    let times = ramp(31);
    let shapes = times
        .iter()
        .map(|t| {
            let a = 1.0 - (-t / 6.0_f64).exp();
            Box::new(
                Elastica {
                    length: L,
                    steps: 4000,
                    kappa0: Box::new(move |s| {
                        -0.06 * a * (0.5 + 0.5 * s / L + 0.3 * (s / L).powi(2))
                    }),
                    force: eapshape::Point::new(-0.002 * a, -0.001 * a),
                    distributed: eapshape::Point::zeros(),
                }
                .solve(),
            ) as Box<dyn Backbone>
        })
        .collect();
    Case {
        name: "actuated + loaded elastica",
        times,
        shapes,
    }
}

/// Prints one case's table and returns AngleOPT's (clean, noisy, noisy with
/// the tip tolerance) errors.
fn report(case: &Case) -> (f64, f64, f64) {
    let truth = case.truth();
    let clean = track_of(&case.times, &truth, L, None);
    let noisy = track_of(&case.times, &truth, L, Some((NOISE_MM, 7)));
    eprintln!(
        "{}: backbone RMS error, mm (clean | 0.05 mm noise)",
        case.name
    );
    for method in [
        Method::AngleOpt,
        Method::ConstantCurvature,
        Method::JacobianDls,
        Method::Jacobian,
    ] {
        eprintln!(
            "  {:<20} {:>9.5} | {:>9.5}",
            method.name(),
            whole_track_error(method, 0.0, &clean, &truth),
            whole_track_error(method, 0.0, &noisy, &truth)
        );
    }
    let a = (
        whole_track_error(Method::AngleOpt, 0.0, &clean, &truth),
        whole_track_error(Method::AngleOpt, 0.0, &noisy, &truth),
        whole_track_error(Method::AngleOpt, NOISE_MM, &noisy, &truth),
    );
    eprintln!("  angleopt, tip tolerance 0.05 mm, noisy: {:.5}", a.2);
    a
}

/// `noise_aware_ratio`: the noise-aware setting's error on the noisy track
/// must be at most this times the exact match's.
fn check(case: Case, noise_aware_ratio: f64) {
    let (clean, noisy, tolerant) = report(&case);
    let bound = 0.01 * L;
    assert!(clean <= bound, "{}: clean {clean} mm > {bound}", case.name);
    assert!(noisy <= bound, "{}: noisy {noisy} mm > {bound}", case.name);
    assert!(
        tolerant <= bound,
        "{}: tolerant {tolerant} mm > {bound}",
        case.name
    );
    assert!(
        tolerant <= noise_aware_ratio * noisy,
        "{}: tolerance {tolerant} vs exact {noisy} (allowed ratio {noise_aware_ratio})",
        case.name
    );
}

#[test]
fn arcs_are_recovered_whole() {
    let case = arcs();
    let truth = case.truth();
    let clean = track_of(&case.times, &truth, L, None);
    // The arc lies in AngleOPT's zero-cost family: only the chain's
    // discretisation (chords of a circle) separates it from the truth.
    let e = whole_track_error(Method::AngleOpt, 0.0, &clean, &truth);
    assert!(e < 0.01, "arc error {e}");
    check(case, 0.9);
}

#[test]
fn tip_loaded_elastica_is_recovered_whole() {
    check(tip_loaded(), 0.6);
}

#[test]
fn actuated_and_loaded_elastica_is_recovered_whole() {
    // A fast-moving shape whose curvature is far from linear: the temporal
    // prior of the noise-aware setting lags a little (measured +12 %).
    check(actuated_and_loaded(), 1.2);
}

#[test]
fn simulated_example_is_recovered_whole() {
    let ex = example();
    let truth: Vec<&dyn Backbone> = ex.truth.iter().map(|t| t as &dyn Backbone).collect();
    let times = ex.track.times().to_vec();
    let clean = whole_track_error(Method::AngleOpt, 0.0, &ex.track, &truth);
    let noisy = whole_track_error(Method::AngleOpt, 0.0, &ex.noisy, &truth);
    let tolerant = whole_track_error(Method::AngleOpt, NOISE_MM, &ex.noisy, &truth);
    eprintln!("example_taper040 (PyElastica): angleopt clean {clean:.5}, noisy {noisy:.5}, noisy+tolerance {tolerant:.5} mm");
    for method in [
        Method::ConstantCurvature,
        Method::JacobianDls,
        Method::Jacobian,
    ] {
        eprintln!(
            "  {:<20} clean {:.5} noisy {:.5}",
            method.name(),
            whole_track_error(method, 0.0, &ex.track, &truth),
            whole_track_error(method, 0.0, &ex.noisy, &truth)
        );
    }
    assert_eq!(times.len(), ex.truth.len());
    // The taper's curvature is linear in s: in AngleOPT's zero-cost family,
    // so only the 16-link discretisation and the data's 5-digit rounding
    // remain (the data's README: "a few micrometres").
    assert!(clean < 0.01, "clean {clean}");
    assert!(noisy <= 0.01 * L, "noisy {noisy}");
    assert!(tolerant <= 0.01 * L, "tolerant {tolerant}");
    assert!(
        tolerant <= 0.75 * noisy,
        "tolerance {tolerant} vs exact {noisy}"
    );
}
