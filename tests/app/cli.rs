//! The `eapshape solve` command, run as a process: its outputs and every
//! bad-input case (a clear message naming what and where, exit code 2,
//! never a panic).

use std::io::Write;
use std::process::{Command, Output, Stdio};

use crate::common;

fn eapshape(args: &[&str], stdin: Option<&str>) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_eapshape"))
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    if let Some(text) = stdin {
        // A command that refuses its options exits before reading stdin;
        // the broken pipe is then expected, not an error of the test.
        let _ = child.stdin.take().unwrap().write_all(text.as_bytes());
    }
    drop(child.stdin.take());
    child.wait_with_output().unwrap()
}

fn example_track() -> String {
    common::data_dir().join("track.csv").display().to_string()
}

/// Runs with a track given on stdin and returns (exit code, stderr).
fn fails_with(track: &str, extra: &[&str]) -> (i32, String) {
    let mut args = vec!["solve", "-"];
    args.extend_from_slice(extra);
    let out = eapshape(&args, Some(track));
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!stderr.contains("panicked"), "panic: {stderr}");
    (out.status.code().unwrap(), stderr)
}

#[test]
fn solves_the_example_to_the_documented_json() {
    let out = eapshape(&["solve", &example_track(), "--method", "angleopt"], None);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["method"], "angleopt");
    assert_eq!(report["links"], 16);
    assert_eq!(report["length_mm"], 20.0);
    assert!(report["rms"]["x"].as_f64().unwrap() < 1e-6);
    assert!(report["rms"]["y"].as_f64().unwrap() < 1e-6);
    let frames = report["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 81);
    for f in frames {
        assert_eq!(f["status"], "ok");
        assert_eq!(f["angles"].as_array().unwrap().len(), 16);
        assert_eq!(f["joint_angles"].as_array().unwrap().len(), 16);
        assert_eq!(f["joints"].as_array().unwrap().len(), 17);
        assert_eq!(f["curvature"].as_array().unwrap().len(), 15);
        assert_eq!(f["angular_velocity"].as_array().unwrap().len(), 16);
        assert_eq!(f["angular_acceleration"].as_array().unwrap().len(), 16);
        assert_eq!(f["target"].as_array().unwrap().len(), 2);
        assert_eq!(f["tip"].as_array().unwrap().len(), 2);
        assert!(f["residual"].as_f64().unwrap() <= 1e-6);
    }
    // The last joint is the tip.
    let last = frames.last().unwrap();
    assert_eq!(last["joints"][16], last["tip"]);
}

#[test]
fn csv_output_json_input_and_stdin_agree() {
    let csv = std::fs::read_to_string(example_track()).unwrap();
    let track = eapshape::TipTrack::parse(&csv).unwrap();
    let json =
        serde_json::json!({"t": track.times(), "x": track.xs(), "y": track.ys()}).to_string();
    let a = eapshape(&["solve", "-", "--format", "csv"], Some(&csv));
    let b = eapshape(&["solve", "-", "--format", "csv"], Some(&json));
    assert!(a.status.success() && b.status.success());
    assert_eq!(a.stdout, b.stdout);
    let text = String::from_utf8(a.stdout).unwrap();
    let mut lines = text.lines();
    let header = lines.next().unwrap();
    assert!(header
        .starts_with("t,target_x,target_y,tip_x,tip_y,residual_mm,status,iterations,theta_1,"));
    assert!(header.ends_with(",theta_16"));
    assert_eq!(lines.count(), 81);
}

#[test]
fn every_method_runs_by_name() {
    for (method, links) in [
        ("angleopt", "16"),
        ("jacobian", "16"),
        ("jacobian-dls", "16"),
        ("constant-curvature", "16"),
        ("analytic2", "2"),
    ] {
        let out = eapshape(
            &[
                "solve",
                &example_track(),
                "--method",
                method,
                "--links",
                links,
            ],
            None,
        );
        assert!(
            out.status.success(),
            "{method}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(report["method"], method);
    }
}

#[test]
fn bad_tracks_name_the_line_or_field() {
    let cases: &[(&str, &str)] = &[
        ("", "the file is empty"),
        (
            "t,x\n0,1\n",
            "line 1: the header has no column y (it has: \"t\", \"x\")",
        ),
        (
            "t,x,y,X\n0,1,2,3\n",
            "line 1: columns 2 (\"x\") and 4 (\"X\") both name x",
        ),
        (
            "t,x,y\n0,0,20\n0.5,0.4\n",
            "line 3: expected 3 cells, as the header has, got 2",
        ),
        (
            "t,x,y\n0,0,20\n0.5,0.4,19.9,7\n",
            "line 3: expected 3 cells, as the header has, got 4",
        ),
        (
            "t,x,y\n0,0,20\n0.5,abc,19.9\n",
            "line 3: column 2 (\"x\"): not a number: \"abc\"",
        ),
        (
            "t,x,y\n0,0,20\n0.5,NaN,19.9\n",
            "line 3: column 2 (\"x\"): must be finite",
        ),
        (
            "t,x,y\n0,0,20\n0.5,0.4,inf\n",
            "line 3: column 3 (\"y\"): must be finite",
        ),
        ("t,x,y\n", "no data rows after the header"),
        (
            "t,x,y\n0,0,20\n1,0.4,19.9\n0.5,0.5,19.8\n",
            "line 4: times must be strictly increasing",
        ),
        (
            "t,x,y\n0,0,20\n0,0.4,19.9\n",
            "line 3: times must be strictly increasing",
        ),
        (
            r#"{"t":[],"x":[],"y":[]}"#,
            "t: a track needs at least one frame",
        ),
        (
            r#"{"t":[0,1],"x":[0],"y":[20,19]}"#,
            "x: has 1 values but t has 2",
        ),
        (
            r#"{"t":[1,0],"x":[0,0],"y":[20,19]}"#,
            "t[1]: times must be strictly increasing",
        ),
        (r#"{"t":[0],"x":[0]}"#, "missing field `y`"),
    ];
    for (track, expected) in cases {
        let (code, stderr) = fails_with(track, &[]);
        assert_eq!(code, 2, "{track:?}: {stderr}");
        assert!(
            stderr.contains(expected),
            "{track:?}: expected {expected:?} in {stderr:?}"
        );
    }
}

#[test]
fn bad_options_name_the_option() {
    let track = "t,x,y\n0,0,20\n0.5,0.4,19.99\n";
    let dir = std::env::temp_dir().join(format!("eapshape-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let wrong_shape = dir.join("wrong.json");
    std::fs::write(&wrong_shape, r#"{"a": [[1, 0, 0]], "b": [0]}"#).unwrap();
    let infeasible = dir.join("infeasible.json");
    std::fs::write(&infeasible, r#"{"a": [[1, 0], [-1, 0]], "b": [0, -1]}"#).unwrap();
    let not_json = dir.join("broken.json");
    std::fs::write(&not_json, "{a: ").unwrap();
    let wrong = wrong_shape.to_str().unwrap();
    let inf = infeasible.to_str().unwrap();
    let broken = not_json.to_str().unwrap();
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec!["--links", "1"],
            "links: must be between 2 and 256, got 1",
        ),
        (
            vec!["--links", "257"],
            "links: must be between 2 and 256, got 257",
        ),
        (
            vec!["--length", "-3"],
            "length_mm: must be between 0.016 and 10000 mm for 16 links",
        ),
        (
            vec!["--length", "0"],
            "length_mm: must be between 0.016 and 10000 mm for 16 links",
        ),
        (
            vec!["--link-lengths", "1,-2,3"],
            "link_lengths_mm[1]: must be a positive finite length",
        ),
        (
            vec!["--method", "magic"],
            "method: unknown method \"magic\"",
        ),
        (
            vec!["--method", "analytic2"],
            "analytic2 is the closed-form two-link solution and needs links = 2, got 16",
        ),
        (
            vec!["--constraints", wrong],
            "linear.a[0]: needs one coefficient per link (16), got 3",
        ),
        (
            vec!["--links", "2", "--constraints", inf],
            "constraints: the constraint set is infeasible",
        ),
        (vec!["--constraints", broken], "constraints:"),
        (
            vec!["--tip-tolerance", "-1"],
            "tip_tolerance_mm: must be finite and ≥ 0",
        ),
        (vec!["--bend", "sideways"], "bend: unknown bend direction"),
        (
            vec!["--q0", "0"],
            "adaptive.q0_rad_per_s: must be a positive finite speed",
        ),
        (
            vec!["--lower-bounds", "1,2"],
            "lower_bounds_rad: needs one value per link (16), got 2",
        ),
    ];
    for (extra, expected) in cases {
        let (code, stderr) = fails_with(track, &extra);
        assert_eq!(code, 2, "{extra:?}: {stderr}");
        assert!(
            stderr.contains(expected),
            "{extra:?}: expected {expected:?} in {stderr:?}"
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_missing_file_is_an_io_error() {
    let out = eapshape(&["solve", "/nonexistent/track.csv"], None);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/track.csv"));
}
