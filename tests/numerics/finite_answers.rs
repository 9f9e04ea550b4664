//! Every number in every answer is a number: the solver entry points are
//! fuzzed (proptest) over the whole range of input that validation lets
//! through — chains from micrometre links to 10 m, tracks from a single
//! frame to the `track` method's lengths, time steps from 1 µs to hours,
//! tips at the base, on the reach circle, beyond it and ten lengths away —
//! and the JSON report of each method may hold no `null` (serde_json writes
//! NaN and ∞ as `null`) and no number beyond f64's finite range.
//!
//! Inputs outside the validated range are refused by name, which the last
//! test checks for each range.

use std::ops::ControlFlow;

use eapshape::report::ShapeReport;
use eapshape::solver::solve_track;
use eapshape::{Chain, Method, Point, SolveOptions, TipTrack};
use proptest::prelude::*;
use serde_json::Value;

/// The path of the first `null` in a JSON document, if any.
fn first_null(value: &Value, path: &str) -> Option<String> {
    match value {
        Value::Null => Some(path.to_string()),
        Value::Array(items) => items
            .iter()
            .enumerate()
            .find_map(|(i, v)| first_null(v, &format!("{path}[{i}]"))),
        Value::Object(map) => map
            .iter()
            .find_map(|(k, v)| first_null(v, &format!("{path}.{k}"))),
        Value::Number(n) => (!n.as_f64().is_some_and(f64::is_finite)).then(|| path.to_string()),
        _ => None,
    }
}

/// A value spread evenly in log scale over `[lo, hi]`.
fn log_uniform(lo: f64, hi: f64) -> impl Strategy<Value = f64> {
    (0.0..=1.0f64).prop_map(move |u| lo * (hi / lo).powf(u))
}

/// A tip, as a fraction of the length from the base and an angle: inside
/// reach, on the circle, just beyond and far beyond.
fn tip() -> impl Strategy<Value = (f64, f64)> {
    let radius = prop_oneof![
        4 => 0.0..=1.0f64,
        1 => Just(1.0),
        1 => 1.0..=1.01f64,
        1 => 1.01..=9.99f64,
    ];
    (radius, -std::f64::consts::PI..std::f64::consts::PI)
}

#[derive(Debug, Clone)]
struct Case {
    links: usize,
    length_mm: f64,
    t0_s: f64,
    steps_s: Vec<f64>,
    tips: Vec<(f64, f64)>,
}

fn case() -> impl Strategy<Value = Case> {
    (2usize..=24, 0.0..=1.0f64, -1e3..1e3f64, 1usize..=40).prop_flat_map(
        |(links, u, t0_s, frames)| {
            let shortest = 1e-3 * links as f64;
            let length_mm = shortest * (1e4 / shortest).powf(u);
            (
                prop::collection::vec(log_uniform(1e-6, 1e3), frames - 1),
                prop::collection::vec(tip(), frames),
            )
                .prop_map(move |(steps_s, tips)| Case {
                    links,
                    length_mm,
                    t0_s,
                    steps_s,
                    tips,
                })
        },
    )
}

impl Case {
    fn track(&self) -> TipTrack {
        let mut t = vec![self.t0_s];
        for dt in &self.steps_s {
            t.push(t[t.len() - 1] + dt);
        }
        let (x, y) = self
            .tips
            .iter()
            .map(|(r, phi)| {
                let p = Point::new(phi.sin(), phi.cos()) * (r * self.length_mm);
                (p.x, p.y)
            })
            .unzip();
        TipTrack::new(t, x, y).expect("the generated track is valid")
    }
}

fn check_every_method(case: &Case) -> Result<(), TestCaseError> {
    let chain = Chain::uniform(case.links, case.length_mm).unwrap();
    let track = case.track();
    let targets: Vec<Point> = (0..track.len()).map(|k| track.point(k)).collect();
    for method in Method::ALL {
        if method == Method::Analytic2 && case.links != 2 {
            continue;
        }
        let options = SolveOptions {
            method,
            ..SolveOptions::default()
        };
        let solution = solve_track(&chain, &track, &options, |_| ControlFlow::Continue(()))
            .map_err(|e| TestCaseError::fail(format!("{method}: refused: {e}")))?;
        prop_assert_eq!(solution.frames.len(), track.len());
        let report = ShapeReport::build(&chain, track.times(), &targets, &solution, None);
        let json = serde_json::to_value(&report).unwrap();
        if let Some(path) = first_null(&json, "report") {
            return Err(TestCaseError::fail(format!(
                "{method}: {path} is not a finite number"
            )));
        }
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn every_number_in_every_report_is_finite(case in case()) {
        check_every_method(&case)?;
    }
}

/// Found by the fuzzer or by clients: each stays a regression case.
#[test]
fn extreme_but_valid_inputs_give_finite_reports() {
    let cases = [
        // The shortest chain at its shortest links, 1 µs apart.
        Case {
            links: 2,
            length_mm: 2e-3,
            t0_s: 0.0,
            steps_s: vec![1e-6; 3],
            tips: vec![(1.0, 0.0), (0.5, 1.0), (2.0, -1.0), (0.0, 0.0)],
        },
        // The longest chain, tips far beyond reach, hours apart.
        Case {
            links: 24,
            length_mm: 1e4,
            t0_s: -1e3,
            steps_s: vec![3600.0; 15],
            tips: (0..16).map(|k| (9.9, k as f64 * 0.4 - 3.0)).collect(),
        },
        // The track method's length, every tip at the base.
        Case {
            links: 16,
            length_mm: 20.0,
            t0_s: 0.0,
            steps_s: vec![0.5; 19],
            tips: vec![(0.0, 0.0); 20],
        },
    ];
    for case in &cases {
        check_every_method(case).unwrap_or_else(|e| panic!("{case:?}: {e}"));
    }
}

#[test]
fn out_of_range_inputs_are_refused_by_name() {
    let field = |e: eapshape::InputError| match e {
        eapshape::InputError::Invalid { field, .. } => field,
        other => panic!("not a field error: {other}"),
    };
    assert_eq!(field(Chain::uniform(16, 1e308).unwrap_err()), "length_mm");
    assert_eq!(field(Chain::uniform(16, 1e-3).unwrap_err()), "length_mm");
    assert_eq!(
        field(Chain::from_lengths(vec![1.0, 1e-9]).unwrap_err()),
        "link_lengths_mm[1]"
    );
    assert_eq!(
        field(Chain::from_lengths(vec![6e3, 6e3]).unwrap_err()),
        "link_lengths_mm"
    );
    let track = |t: Vec<f64>, x: Vec<f64>| TipTrack::new(t, x.clone(), vec![0.0; x.len()]);
    assert_eq!(
        field(track(vec![0.0, 1e-300], vec![0.0, 0.0]).unwrap_err()),
        "t[1]"
    );
    assert_eq!(
        field(track(vec![0.0, 2e9], vec![0.0, 0.0]).unwrap_err()),
        "t[1]"
    );
    assert_eq!(
        field(track(vec![0.0, 1.0], vec![0.0, 1e300]).unwrap_err()),
        "x[1]"
    );
    // Within the absolute range but 50 lengths away: a unit mistake.
    let far = track(vec![0.0, 1.0], vec![0.0, 1000.0]).unwrap();
    let chain = Chain::uniform(16, 20.0).unwrap();
    let e = solve_track(&chain, &far, &SolveOptions::default(), |_| {
        ControlFlow::Continue(())
    })
    .unwrap_err();
    assert_eq!(field(e.clone()), "x[1]");
    assert!(e.to_string().contains("are the units mm"), "{e}");
}
