//! The parametric voltage model: coefficient recovery, interpolation across
//! voltages against an independent actuator model, extrapolation rules and
//! bad input.

use crate::common;

use common::{step_response, Noise};
use eapshape::model::quintic::{basis_condition, Quintic};
use eapshape::model::{
    Calibration, FitOptions, Sampling, VoltageModel, VoltageSchedule, VoltageStep,
};
use eapshape::TipTrack;

const L: f64 = 20.0;

fn times(frames: usize, dt: f64) -> Vec<f64> {
    (0..frames).map(|k| k as f64 * dt).collect()
}

/// A plausible 40 s response: x rising to ~6.5 mm, y falling to ~18.5 mm.
fn known() -> (Quintic, Quintic) {
    (
        Quintic([0.0, 0.9, -0.058, 1.9e-3, -3.0e-5, 1.8e-7]),
        Quintic([20.0, -0.01, -0.012, 4.0e-4, -6.5e-6, 4.0e-8]),
    )
}

fn track_from(x: &Quintic, y: &Quintic, t: &[f64], noise: Option<(f64, u64)>) -> TipTrack {
    let mut rng = noise.map(|(_, s)| Noise::new(s));
    let sigma = noise.map_or(0.0, |(s, _)| s);
    let mut n = || rng.as_mut().map_or(0.0, |r| r.normal(sigma));
    let xs = t.iter().map(|s| x.value(*s) + n()).collect();
    let ys = t.iter().map(|s| y.value(*s) + n()).collect();
    TipTrack::new(t.to_vec(), xs, ys).unwrap()
}

fn model_of(tracks: Vec<(f64, TipTrack)>, start_at_neutral: bool) -> VoltageModel {
    let cal: Vec<Calibration> = tracks
        .into_iter()
        .map(|(voltage, track)| Calibration { voltage, track })
        .collect();
    VoltageModel::fit(
        &cal,
        &FitOptions {
            start_at_neutral,
            ..FitOptions::default()
        },
    )
    .unwrap()
}

#[test]
fn known_coefficients_are_recovered_over_forty_seconds() {
    let t = times(81, 0.5);
    let (x, y) = known();
    // Conditioning: the scaled basis is what makes 40 s of t^5 fittable.
    let scaled = basis_condition(&t, true);
    let raw = basis_condition(&t, false);
    eprintln!("condition number over 0..40 s: scaled basis {scaled:.1}, raw powers of t {raw:.2e}");
    assert!(scaled < 1e2 && raw > 1e8);

    for neutral in [false, true] {
        let model = model_of(vec![(0.5, track_from(&x, &y, &t, None))], neutral);
        let fit = &model.steps[0];
        for k in 0..6 {
            let (ea, eb) = ((fit.a.0[k] - x.0[k]).abs(), (fit.b.0[k] - y.0[k]).abs());
            assert!(
                ea <= 1e-7 * x.0[k].abs().max(1e-12) + 1e-12,
                "A_{k}: {} vs {}",
                fit.a.0[k],
                x.0[k]
            );
            assert!(
                eb <= 1e-7 * y.0[k].abs().max(1e-12) + 1e-12,
                "B_{k}: {} vs {}",
                fit.b.0[k],
                y.0[k]
            );
        }
        assert!(fit.rms_x_mm < 1e-9 && fit.rms_y_mm < 1e-9);
        assert_eq!(fit.samples, 81);
        assert_eq!(fit.window_s, [0.0, 40.0]);
    }

    // With 0.05 mm of tracking noise the fitted track stays within a
    // fraction of the noise of the true one, and the fit's RMS is the noise.
    let sigma = 0.05;
    let model = model_of(
        vec![(0.5, track_from(&x, &y, &t, Some((sigma, 42))))],
        false,
    );
    let fit = &model.steps[0];
    let worst = t
        .iter()
        .map(|s| {
            (fit.a.value(*s) - x.value(*s))
                .abs()
                .max((fit.b.value(*s) - y.value(*s)).abs())
        })
        .fold(0.0, f64::max);
    let rms_dev = (t
        .iter()
        .map(|s| (fit.a.value(*s) - x.value(*s)).powi(2) + (fit.b.value(*s) - y.value(*s)).powi(2))
        .sum::<f64>()
        / t.len() as f64)
        .sqrt();
    eprintln!(
        "noisy fit: RMS x {:.4} y {:.4} mm; from the true track: RMS {rms_dev:.4}, worst {worst:.4} mm",
        fit.rms_x_mm, fit.rms_y_mm
    );
    // Least squares with 6 parameters on 81 samples: about σ √(6/81) ≈ 0.014 mm.
    assert!(rms_dev < 0.025, "{rms_dev}");
    assert!(worst < 2.0 * sigma, "{worst}");
    assert!((fit.rms_x_mm / sigma - 1.0).abs() < 0.3 && (fit.rms_y_mm / sigma - 1.0).abs() < 0.3);
    // Its derivatives follow the truth too (the predicted tip velocity).
    let p = model
        .predict(0.5, &Sampling::Times(vec![10.0, 20.0]), false)
        .unwrap();
    for (k, s) in [10.0, 20.0].iter().enumerate() {
        assert!((p.vx[k] - x.derivative(*s)).abs() < 0.01);
        assert!((p.vy[k] - y.derivative(*s)).abs() < 0.01);
    }
}

#[test]
fn calibrated_voltages_reproduce_their_fits_and_neighbours_predict_a_held_out_one() {
    let t = times(81, 0.5);
    let volts = [0.25, 0.5, 0.75, 1.0];
    let truth: Vec<TipTrack> = volts.iter().map(|v| step_response(*v, &t, L)).collect();
    let full = model_of(
        volts.iter().copied().zip(truth.iter().cloned()).collect(),
        false,
    );
    // Exact voltages use their own fit, untouched.
    for (i, v) in volts.iter().enumerate() {
        let r = full.response(*v, false).unwrap();
        assert_eq!(r.x, full.steps[i].a);
        assert_eq!(r.y, full.steps[i].b);
        assert_eq!(r.from_voltages, vec![*v]);
        assert!(!r.extrapolated);
        eprintln!(
            "{v} V: fit RMS x {:.4} y {:.4} mm",
            full.steps[i].rms_x_mm, full.steps[i].rms_y_mm
        );
    }
    // Hold each inner voltage out, predict it from its neighbours, and
    // compare with the independent actuator model.
    for held in [1, 2] {
        let kept: Vec<(f64, TipTrack)> = (0..4)
            .filter(|&i| i != held)
            .map(|i| (volts[i], truth[i].clone()))
            .collect();
        let model = model_of(kept, false);
        let p = model
            .predict(volts[held], &Sampling::Times(t.clone()), false)
            .unwrap();
        assert_eq!(p.from_voltages, vec![volts[held - 1], volts[held + 1]]);
        let err = (0..t.len())
            .map(|k| {
                ((p.x[k] - truth[held].xs()[k]).powi(2) + (p.y[k] - truth[held].ys()[k]).powi(2))
                    .sqrt()
            })
            .fold(0.0, f64::max);
        eprintln!(
            "{} V held out, predicted from its neighbours: worst tip error {err:.3} mm",
            volts[held]
        );
        assert!(err < 0.5, "{err}");
    }
    // Below the lowest calibration the rest response (0 V) is the other
    // neighbour: half of 0.25 V is half its displacement.
    let half = full
        .predict(0.125, &Sampling::Times(vec![40.0]), false)
        .unwrap();
    let quarter = full
        .predict(0.25, &Sampling::Times(vec![40.0]), false)
        .unwrap();
    assert_eq!(half.from_voltages, vec![0.0, 0.25]);
    assert!((half.x[0] - 0.5 * quarter.x[0]).abs() < 1e-12);
    assert!((half.y[0] - (L + 0.5 * (quarter.y[0] - L))).abs() < 1e-12);
}

#[test]
fn extrapolation_is_refused_unless_asked_for_and_then_flagged() {
    let t = times(81, 0.5);
    let model = model_of(
        [0.25, 0.5]
            .iter()
            .map(|v| (*v, step_response(*v, &t, L)))
            .collect(),
        false,
    );
    let inside = Sampling::Rate {
        duration_s: 40.0,
        rate_hz: 2.0,
    };
    let late = Sampling::Times(vec![10.0, 45.0]);
    let e = model.predict(0.7, &inside, false).unwrap_err().to_string();
    assert!(
        e.starts_with("voltage: 0.7 V is outside the calibrated range 0..=0.5 V"),
        "{e}"
    );
    let e = model.predict(-0.1, &inside, false).unwrap_err().to_string();
    assert!(e.starts_with("voltage:"), "{e}");
    let e = model.predict(0.4, &late, false).unwrap_err().to_string();
    assert!(
        e.starts_with("times: the model is calibrated for 0..=40 s"),
        "{e}"
    );

    let ok = model.predict(0.4, &inside, false).unwrap();
    assert!(!ok.extrapolated);
    assert_eq!(ok.t.len(), 81);
    let v = model.predict(0.7, &inside, true).unwrap();
    assert!(v.extrapolated);
    assert_eq!(v.from_voltages, vec![0.25, 0.5]);
    // Linear in V beyond the last segment.
    let (a, b) = (
        model.predict(0.25, &inside, false).unwrap(),
        model.predict(0.5, &inside, false).unwrap(),
    );
    assert!((v.x[80] - (b.x[80] + 0.8 * (b.x[80] - a.x[80]))).abs() < 1e-9);
    assert!(model.predict(0.4, &late, true).unwrap().extrapolated);
}

#[test]
fn schedules_the_step_model_cannot_represent_are_refused() {
    let one = VoltageSchedule {
        steps: vec![VoltageStep {
            t_s: 0.0,
            voltage: 0.5,
        }],
    };
    assert_eq!(one.step_voltage().unwrap(), 0.5);
    let two = VoltageSchedule {
        steps: vec![
            VoltageStep {
                t_s: 0.0,
                voltage: 0.5,
            },
            VoltageStep {
                t_s: 12.0,
                voltage: 0.8,
            },
        ],
    };
    let e = two.step_voltage().unwrap_err().to_string();
    assert!(
        e.contains("change of voltage mid-way (to 0.8 V at 12 s)"),
        "{e}"
    );
    let late = VoltageSchedule {
        steps: vec![VoltageStep {
            t_s: 3.0,
            voltage: 0.5,
        }],
    };
    assert!(late
        .step_voltage()
        .unwrap_err()
        .to_string()
        .starts_with("steps[0].t_s"));
    assert!(VoltageSchedule { steps: vec![] }.step_voltage().is_err());
    let e = Sampling::Times(vec![0.0, -1.0])
        .times()
        .unwrap_err()
        .to_string();
    assert!(e.starts_with("times[1]: -1 s is before the step"), "{e}");
    let e = Sampling::Times(vec![1.0, 0.5])
        .times()
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with("times[1]: times must be strictly increasing"),
        "{e}"
    );
    let e = Sampling::Rate {
        duration_s: -1.0,
        rate_hz: 2.0,
    }
    .times()
    .unwrap_err()
    .to_string();
    assert!(e.starts_with("duration_s:"), "{e}");
    let e = Sampling::Rate {
        duration_s: 10.0,
        rate_hz: 0.0,
    }
    .times()
    .unwrap_err()
    .to_string();
    assert!(e.starts_with("rate_hz:"), "{e}");
}

#[test]
fn bad_calibrations_are_refused_with_the_track_named() {
    let t = times(81, 0.5);
    let good = step_response(0.5, &t, L);
    let fit = |cal: Vec<(f64, TipTrack)>| {
        let cal: Vec<Calibration> = cal
            .into_iter()
            .map(|(voltage, track)| Calibration { voltage, track })
            .collect();
        VoltageModel::fit(&cal, &FitOptions::default())
            .unwrap_err()
            .to_string()
    };
    let short = TipTrack::new(
        t[..5].to_vec(),
        good.xs()[..5].to_vec(),
        good.ys()[..5].to_vec(),
    )
    .unwrap();
    let e = fit(vec![(0.5, short)]);
    assert!(
        e.starts_with("tracks[0] (0.5 V): has 5 samples; a quintic needs at least 6"),
        "{e}"
    );
    let e = fit(vec![(0.5, good.clone()), (0.5, good.clone())]);
    assert!(
        e.starts_with("tracks[1].voltage: 0.5 V is given twice"),
        "{e}"
    );
    for v in [0.0, -0.5, f64::NAN, f64::INFINITY] {
        let e = fit(vec![(v, good.clone())]);
        assert!(
            e.starts_with("tracks[0].voltage: must be a positive finite voltage"),
            "{v}: {e}"
        );
    }
    // A 30 mm actuator's track mixed into a 20 mm model.
    let long = step_response(0.5, &t, 30.0);
    let e = fit(vec![(0.25, step_response(0.25, &t, L)), (0.5, long)]);
    assert!(
        e.starts_with("tracks[1] (0.5 V): starts 30.000 mm from the clamp"),
        "{e}"
    );
    // A tip farther away than the actuator is long.
    let mut ys = good.ys().to_vec();
    ys[40] = 23.0;
    let far = TipTrack::new(t.clone(), good.xs().to_vec(), ys).unwrap();
    let e = fit(vec![(0.5, far)]);
    assert!(e.contains("frame 40: the tip is"), "{e}");
    // Windows that do not overlap.
    let early = step_response(0.25, &times(20, 0.5), L);
    let later_t: Vec<f64> = (0..20).map(|k| 20.0 + k as f64 * 0.5).collect();
    let mut later = step_response(0.5, &later_t, L);
    later = TipTrack::new(later_t, later.xs().to_vec(), {
        let mut y = later.ys().to_vec();
        y[0] = L;
        y
    })
    .unwrap();
    let e = fit(vec![(0.25, early), (0.5, later)]);
    assert!(e.contains("share no time window"), "{e}");
}

#[test]
fn a_model_document_round_trips_and_bad_ones_are_refused() {
    let t = times(81, 0.5);
    let model = model_of(vec![(0.5, step_response(0.5, &t, L))], true);
    let text = serde_json::to_string(&model).unwrap();
    assert_eq!(VoltageModel::from_json(&text).unwrap(), model);
    let bad = text.replace("eapshape-quintic/1", "other/9");
    assert!(VoltageModel::from_json(&bad)
        .unwrap_err()
        .to_string()
        .starts_with("format:"));
    assert!(VoltageModel::from_json("{")
        .unwrap_err()
        .to_string()
        .contains("invalid model JSON"));
    // Pinned to the neutral tip at t = 0.
    let fit = &model.steps[0];
    assert!(fit.a.value(0.0).abs() < 1e-12 && (fit.b.value(0.0) - L).abs() < 1e-12);
}
