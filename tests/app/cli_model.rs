//! `eapshape fit` and `eapshape predict`, run as processes.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::step_response;

fn eapshape(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_eapshape"))
        .args(args)
        .output()
        .unwrap()
}

/// A scratch folder with calibration tracks at 0.25, 0.5, 0.75 and 1 V and
/// the model fitted to them.
struct Lab {
    dir: PathBuf,
}

impl Lab {
    fn new(name: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("eapshape-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let t: Vec<f64> = (0..81).map(|k| k as f64 * 0.5).collect();
        for v in [0.25, 0.5, 0.75, 1.0] {
            std::fs::write(
                dir.join(format!("{v}.csv")),
                step_response(v, &t, 20.0).to_csv(),
            )
            .unwrap();
        }
        let lab = Self { dir };
        let out = eapshape(&[
            "fit",
            "--track",
            &lab.spec(0.25),
            "--track",
            &lab.spec(0.5),
            "--track",
            &lab.spec(0.75),
            "--track",
            &lab.spec(1.0),
        ]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        std::fs::write(lab.path("model.json"), &out.stdout).unwrap();
        lab
    }

    fn spec(&self, v: f64) -> String {
        format!("{v}:{}", self.dir.join(format!("{v}.csv")).display())
    }

    fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    fn model(&self) -> String {
        self.path("model.json").display().to_string()
    }
}

impl Drop for Lab {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).to_string()
}

#[test]
fn fit_writes_the_documented_model() {
    let lab = Lab::new("fit");
    let model: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(lab.path("model.json")).unwrap()).unwrap();
    assert_eq!(model["format"], "eapshape-quintic/1");
    assert_eq!(model["length_mm"], 20.0);
    assert_eq!(model["links"], 16);
    assert_eq!(model["window_s"], serde_json::json!([0.0, 40.0]));
    let steps = model["steps"].as_array().unwrap();
    assert_eq!(steps.len(), 4);
    for (s, v) in steps.iter().zip([0.25, 0.5, 0.75, 1.0]) {
        assert_eq!(s["voltage"], v);
        assert_eq!(s["a"].as_array().unwrap().len(), 6);
        assert_eq!(s["b"].as_array().unwrap().len(), 6);
        assert_eq!(s["samples"], 81);
        assert!(s["rms_x_mm"].as_f64().unwrap() < 0.05);
    }
}

#[test]
fn predict_prints_csv_and_json() {
    let lab = Lab::new("predict");
    let out = eapshape(&[
        "predict",
        "--model",
        &lab.model(),
        "--voltage",
        "0.6",
        "--duration",
        "40",
        "--rate",
        "2",
        "--format",
        "csv",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = String::from_utf8(out.stdout).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("t,x,y"));
    assert_eq!(lines.count(), 81);
    let track = eapshape::TipTrack::parse(&text).unwrap();
    assert!(track.xs()[80] > 3.0, "a 0.6 V step bends the actuator");

    let times = lab.path("times.txt");
    std::fs::write(&times, "t\n0\n10\n20.5\n").unwrap();
    let out = eapshape(&[
        "predict",
        "--model",
        &lab.model(),
        "--voltage",
        "0.6",
        "--voltage",
        "0.9",
        "--times",
        times.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let all = json.as_array().unwrap();
    assert_eq!(all.len(), 2);
    assert_eq!(all[0]["voltage"], 0.6);
    assert_eq!(all[0]["from_voltages"], serde_json::json!([0.5, 0.75]));
    assert_eq!(all[1]["from_voltages"], serde_json::json!([0.75, 1.0]));
    assert_eq!(all[0]["t"], serde_json::json!([0.0, 10.0, 20.5]));
    assert_eq!(all[0]["extrapolated"], false);
    for key in ["x", "y", "vx", "vy", "ax", "ay"] {
        assert_eq!(all[1][key].as_array().unwrap().len(), 3, "{key}");
    }
}

#[test]
fn shapes_of_a_prediction_are_those_of_solving_its_track() {
    let lab = Lab::new("shapes");
    let args = [
        "predict",
        "--model",
        &lab.model(),
        "--voltage",
        "0.6",
        "--duration",
        "40",
        "--rate",
        "2",
    ];
    let csv = eapshape(&[&args[..], &["--format", "csv"]].concat());
    assert!(csv.status.success());
    let predicted = lab.path("predicted.csv");
    std::fs::write(&predicted, &csv.stdout).unwrap();
    // Per-frame AngleOPT on both sides: the predicted track is noise-free
    // (the issue lets `predict --shapes` stay per frame).
    let shapes = eapshape(&[&args[..], &["--shapes", "--method", "angleopt"]].concat());
    assert!(shapes.status.success(), "{}", stderr(&shapes));
    let solved = eapshape(&["solve", predicted.to_str().unwrap(), "--method", "angleopt"]);
    assert!(solved.status.success());
    let a: serde_json::Value = serde_json::from_slice(&shapes.stdout).unwrap();
    let b: serde_json::Value = serde_json::from_slice(&solved.stdout).unwrap();
    // Identical shapes, statuses, residuals and finite-difference rates...
    for key in [
        "method",
        "links",
        "length_mm",
        "link_lengths_mm",
        "rms",
        "max_residual_mm",
        "status_counts",
    ] {
        assert_eq!(a[key], b[key], "{key}");
    }
    let (fa, fb) = (
        a["frames"].as_array().unwrap(),
        b["frames"].as_array().unwrap(),
    );
    assert_eq!(fa.len(), 81);
    assert_eq!(fa.len(), fb.len());
    for (k, (x, y)) in fa.iter().zip(fb).enumerate() {
        for key in [
            "t",
            "target",
            "tip",
            "residual",
            "status",
            "iterations",
            "angles",
            "joint_angles",
            "joints",
            "curvature",
            "angular_velocity",
            "angular_acceleration",
        ] {
            assert_eq!(x[key], y[key], "frame {k} {key}");
        }
        // ...while the tip rates are the polynomial's exact derivatives,
        // which the finite differences of `solve` approximate.
        if k > 0 && k < 80 {
            for i in 0..2 {
                let (exact, fd) = (
                    x["tip_velocity"][i].as_f64().unwrap(),
                    y["tip_velocity"][i].as_f64().unwrap(),
                );
                assert!((exact - fd).abs() < 5e-3, "frame {k}: {exact} vs {fd}");
            }
        }
    }
}

#[test]
fn extrapolation_needs_asking_and_is_flagged() {
    let lab = Lab::new("extrapolate");
    let base = [
        "predict",
        "--model",
        &lab.model(),
        "--duration",
        "40",
        "--rate",
        "2",
    ];
    let out = eapshape(&[&base[..], &["--voltage", "1.3"]].concat());
    assert_eq!(out.status.code(), Some(2));
    assert!(
        stderr(&out).contains("voltage: 1.3 V is outside the calibrated range 0..=1 V"),
        "{}",
        stderr(&out)
    );
    let out = eapshape(&[&base[..], &["--voltage", "1.3", "--allow-extrapolation"]].concat());
    assert!(out.status.success());
    assert!(stderr(&out).contains("warning: 1.3 V: extrapolated"));
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(json["extrapolated"], true);
    let out = eapshape(&[
        "predict",
        "--model",
        &lab.model(),
        "--voltage",
        "0.5",
        "--duration",
        "60",
        "--rate",
        "1",
    ]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("times: the model is calibrated for 0..=40 s"));
}

#[test]
fn bad_fit_and_predict_input_is_refused() {
    let lab = Lab::new("bad");
    let short = lab.path("short.csv");
    std::fs::write(&short, "t,x,y\n0,0,20\n1,0.1,20\n2,0.2,20\n").unwrap();
    let unsorted = lab.path("unsorted.csv");
    std::fs::write(&unsorted, "t,x,y\n0,0,20\n2,0.1,20\n1,0.2,20\n").unwrap();
    let negative_times = lab.path("negative.txt");
    std::fs::write(&negative_times, "t\n-1\n0\n").unwrap();
    let s = |p: &Path, v: &str| format!("{v}:{}", p.display());
    let cases: Vec<(Vec<String>, &str)> = vec![
        (
            vec!["fit".into(), "--track".into(), s(&short, "0.5")],
            "has 3 samples; a quintic needs at least 6",
        ),
        (
            vec!["fit".into(), "--track".into(), s(&unsorted, "0.5")],
            "line 4: times must be strictly increasing",
        ),
        (
            vec![
                "fit".into(),
                "--track".into(),
                lab.spec(0.5),
                "--track".into(),
                lab.spec(0.5),
            ],
            "0.5 V is given twice",
        ),
        (
            vec![
                "fit".into(),
                "--track".into(),
                lab.spec(0.5).replacen("0.5", "0", 1),
            ],
            "must be a positive finite voltage",
        ),
        (
            vec![
                "fit".into(),
                "--track".into(),
                lab.spec(0.5).replacen("0.5", "-1", 1),
            ],
            "must be a positive finite voltage",
        ),
        (
            vec![
                "fit".into(),
                "--track".into(),
                lab.spec(0.5).replacen("0.5", "abc", 1),
            ],
            "\"abc\" is not a voltage",
        ),
        (
            vec!["fit".into(), "--track".into(), "nofile".into()],
            "expected V:FILE",
        ),
        (
            vec![
                "fit".into(),
                "--track".into(),
                lab.spec(0.5),
                "--length".into(),
                "30".into(),
            ],
            "starts 20.000 mm from the clamp",
        ),
        (
            vec![
                "predict".into(),
                "--model".into(),
                lab.model(),
                "--voltage".into(),
                "0.5".into(),
                "--times".into(),
                negative_times.display().to_string(),
            ],
            "times[0]: -1 s is before the step",
        ),
        (
            vec![
                "predict".into(),
                "--model".into(),
                lab.model(),
                "--voltage".into(),
                "0.5".into(),
                "--duration".into(),
                "-5".into(),
                "--rate".into(),
                "2".into(),
            ],
            "duration_s: must be a finite, non-negative time",
        ),
        (
            vec![
                "predict".into(),
                "--model".into(),
                short.display().to_string(),
                "--voltage".into(),
                "0.5".into(),
                "--duration".into(),
                "5".into(),
                "--rate".into(),
                "2".into(),
            ],
            "invalid model JSON",
        ),
        (
            vec![
                "predict".into(),
                "--model".into(),
                lab.model(),
                "--voltage".into(),
                "0.5".into(),
            ],
            "give the samples as --duration S --rate HZ, or --times FILE",
        ),
    ];
    for (args, expected) in cases {
        let refs: Vec<&str> = args.iter().map(String::as_str).collect();
        let out = eapshape(&refs);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {}", stderr(&out));
        assert!(
            stderr(&out).contains(expected),
            "{args:?}: expected {expected:?} in {}",
            stderr(&out)
        );
        assert!(!stderr(&out).contains("panicked"));
    }
}
