//! Pictures and the viewer against a real server: every SVG kind is valid
//! XML with the series it must draw (one polyline per drawn shape, one per
//! link, the right number of points) and axes labelled with units; 404 for
//! unknown kinds and jobs, 409 while a job runs; a 100,000-frame job draws
//! small; the CLI draws the same pictures from files; and the viewer, in
//! headless Chromium, draws the job's own frames and moves with its slider.

use crate::common;
use crate::support;

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use serde_json::{json, Value};
use support::{
    client, long_track, post_json, slow_job, submit_json, wait_final, wait_until, Scratch, Server,
};

/// An SVG document, parsed (so malformed XML fails here).
struct Svg {
    text: String,
}

impl Svg {
    fn parse(text: String) -> Self {
        roxmltree::Document::parse(&text).unwrap_or_else(|e| panic!("not XML: {e}\n{text}"));
        Self { text }
    }

    fn doc(&self) -> roxmltree::Document<'_> {
        roxmltree::Document::parse(&self.text).unwrap()
    }

    /// The point count of every polyline.
    fn polylines(&self) -> Vec<usize> {
        self.doc()
            .descendants()
            .filter(|n| n.has_tag_name("polyline"))
            .map(|n| {
                n.attribute("points")
                    .unwrap_or("")
                    .split_whitespace()
                    .count()
            })
            .collect()
    }

    fn count(&self, tag: &str) -> usize {
        self.doc()
            .descendants()
            .filter(|n| n.has_tag_name(tag))
            .count()
    }

    /// Every text drawn.
    fn texts(&self) -> Vec<String> {
        self.doc()
            .descendants()
            .filter(|n| n.has_tag_name("text"))
            .map(|n| n.text().unwrap_or("").trim().to_string())
            .collect()
    }

    fn has_text(&self, needle: &str) -> bool {
        self.texts().iter().any(|t| t.contains(needle))
    }
}

async fn picture(http: &reqwest::Client, server: &Server, path: &str) -> Svg {
    let r = http.get(server.url(path)).send().await.unwrap();
    assert_eq!(r.status(), 200, "{path}: {}", r.text().await.unwrap());
    assert_eq!(r.headers()["content-type"], "image/svg+xml");
    Svg::parse(r.text().await.unwrap())
}

async fn status_of(http: &reqwest::Client, server: &Server, path: &str) -> (u16, Value) {
    let r = http.get(server.url(path)).send().await.unwrap();
    (r.status().as_u16(), r.json().await.unwrap_or(Value::Null))
}

/// A noisy track of `frames` frames (σ = 0.02 mm) with one tracking
/// glitch, for the `track` method to fit, mark and bound.
fn glitchy_track(frames: usize) -> Value {
    let mut track = long_track(frames);
    let mut rng = common::Noise::new(5);
    for axis in ["x", "y"] {
        for v in track[axis].as_array_mut().unwrap() {
            *v = json!(v.as_f64().unwrap() + rng.normal(0.02));
        }
    }
    let k = frames / 2;
    track["x"][k] = json!(track["x"][k].as_f64().unwrap() + 2.5);
    track
}

#[tokio::test]
async fn every_picture_is_valid_svg_with_its_series_and_axes() {
    let scratch = Scratch::new("pictures");
    let server = Server::start(&scratch, &["--workers", "2"]);
    let http = client();
    let frames = 120;
    let links = 16;
    let id = submit_json(
        &http,
        &server,
        &json!({"track": glitchy_track(frames), "links": links, "method": "track"}),
    )
    .await;
    let job = wait_final(&http, &server, &id).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    let result: Value = support::get_json(&http, &server, &format!("/v1/jobs/{id}/result")).await;
    let outliers = result["status_counts"]["outlier"].as_u64().unwrap();
    assert!(
        outliers >= 1,
        "the glitch is an outlier: {}",
        result["status_counts"]
    );

    // shapes: every 5th frame of 120 (24 shapes) plus the last, each a
    // polyline of links + 1 joints; the model tip path has a point per
    // frame; the ±2σ band, the outlier mark, one scale on both axes.
    let shapes = picture(&http, &server, &format!("/v1/jobs/{id}/plots/shapes.svg")).await;
    let chains = shapes
        .polylines()
        .iter()
        .filter(|&&n| n == links + 1)
        .count();
    let drawn = frames.div_ceil((frames - 1).div_ceil(24));
    assert_eq!(chains, drawn + 1, "{:?}", shapes.polylines());
    assert!(shapes.has_text(&format!("shapes at {} of {frames} frames drawn", drawn + 1)));
    assert!(shapes.polylines().contains(&frames), "the model tip path");
    for label in [
        "x, mm",
        "y, mm",
        "t, s",
        "measured tip",
        "model tip",
        "±2σ",
        "outlier",
    ] {
        assert!(shapes.has_text(label), "{label} in {:?}", shapes.texts());
    }
    // A disc per joint of the final shape (the band), a dot per measured tip.
    assert!(shapes.count("polygon") > links, "a disc per joint");
    assert!(shapes.count("circle") >= frames);

    // tip: two panels, measured dots and a model line of a point per frame.
    let tip = picture(&http, &server, &format!("/v1/jobs/{id}/plots/tip.svg")).await;
    assert_eq!(tip.polylines().iter().filter(|&&n| n == frames).count(), 2);
    let rms_x = format!("RMS x = {:.4} mm", result["rms"]["x"].as_f64().unwrap());
    for label in ["x, mm", "y, mm", "t, s", rms_x.as_str(), "measured"] {
        assert!(tip.has_text(label), "{label} in {:?}", tip.texts());
    }

    // angles: one line per link.
    let angles = picture(&http, &server, &format!("/v1/jobs/{id}/plots/angles.svg")).await;
    assert_eq!(
        angles.polylines().iter().filter(|&&n| n == frames).count(),
        links
    );
    assert!(angles.has_text("q, rad") && angles.has_text("q_1, at the clamp"));

    // rates: per link, velocity and acceleration by both methods.
    let rates = picture(&http, &server, &format!("/v1/jobs/{id}/plots/rates.svg")).await;
    assert_eq!(
        rates.polylines().iter().filter(|&&n| n == frames).count(),
        4 * links
    );
    for label in [
        "ω, rad/s",
        "α, rad/s²",
        "finite differences",
        "Jacobian method",
    ] {
        assert!(rates.has_text(label), "{label} in {:?}", rates.texts());
    }

    // Unknown kinds and jobs are 404; a running job's pictures are 409.
    for path in [
        format!("/v1/jobs/{id}/plots/nothing.svg"),
        format!("/v1/jobs/{id}/plots/shapes.png"),
        format!("/v1/jobs/{id}/plots/model.svg"),
        "/v1/jobs/00000000-0000-0000-0000-000000000000/plots/shapes.svg".to_string(),
    ] {
        let (status, e) = status_of(&http, &server, &path).await;
        assert_eq!(status, 404, "{path}: {e}");
    }
    let running = submit_json(&http, &server, &slow_job(3000)).await;
    wait_until(&http, &server, &running, |j| j["status"] == "running").await;
    let (status, e) = status_of(
        &http,
        &server,
        &format!("/v1/jobs/{running}/plots/shapes.svg"),
    )
    .await;
    assert_eq!(status, 409, "{e}");
    http.delete(server.url(&format!("/v1/jobs/{running}")))
        .send()
        .await
        .unwrap();

    // model: a calibrated actuator's quintic per voltage and axis, over the
    // calibration tracks (a dot per sample); 404 before calibration.
    let spec = json!({"name": "PPy #7", "length_mm": 20, "width_mm": 3, "thickness_mm": 0.17});
    let actuator: Value = post_json(&http, &server, "/v1/actuators", &spec)
        .await
        .json()
        .await
        .unwrap();
    let aid = actuator["id"].as_str().unwrap();
    let (status, _) = status_of(
        &http,
        &server,
        &format!("/v1/actuators/{aid}/plots/model.svg"),
    )
    .await;
    assert_eq!(status, 404);
    let times: Vec<f64> = (0..=40).map(|k| k as f64 * 0.25).collect();
    let calibrations: Vec<Value> = [0.25, 0.5, 1.0]
        .iter()
        .map(|&v| {
            let t = common::step_response(v, &times, 20.0);
            json!({"voltage": v, "track": {"t": t.times(), "x": t.xs(), "y": t.ys()}})
        })
        .collect();
    let r = post_json(
        &http,
        &server,
        &format!("/v1/actuators/{aid}/calibrations"),
        &json!({"calibrations": calibrations}),
    )
    .await;
    assert_eq!(r.status(), 201, "{}", r.text().await.unwrap());
    let model = picture(
        &http,
        &server,
        &format!("/v1/actuators/{aid}/plots/model.svg"),
    )
    .await;
    assert_eq!(
        model.polylines().iter().filter(|&&n| n == 201).count(),
        3 * 2
    );
    assert!(
        model.count("circle") >= 3 * times.len() * 2,
        "the calibration dots"
    );
    for label in [
        "0.25 V",
        "1 V",
        "t from the step, s",
        "x, mm",
        "y, mm",
        "calibration tracks (dots)",
    ] {
        assert!(model.has_text(label), "{label} in {:?}", model.texts());
    }
}

/// The sample keeps a picture of a long job small: a 100,000-frame job's
/// pictures, measured (size, time) against a 1,000-frame one's.
#[tokio::test]
async fn a_picture_of_a_hundred_thousand_frames_stays_small() {
    let scratch = Scratch::new("pictures-long");
    let server = Server::start(&scratch, &["--max-frames", "200000"]);
    let http = client();
    let mut sizes = Vec::new();
    for frames in [1_000, 100_000] {
        let id = submit_json(
            &http,
            &server,
            &json!({"track": long_track(frames), "links": 2, "method": "analytic2"}),
        )
        .await;
        assert_eq!(wait_final(&http, &server, &id).await["status"], "succeeded");
        for kind in ["shapes", "tip", "angles", "rates"] {
            let started = Instant::now();
            let svg = picture(&http, &server, &format!("/v1/jobs/{id}/plots/{kind}.svg")).await;
            let ms = started.elapsed().as_secs_f64() * 1e3;
            println!(
                "{frames} frames, {kind}.svg: {} kB in {ms:.0} ms",
                svg.text.len() / 1000
            );
            assert!(
                svg.polylines().iter().all(|&n| n <= 1500 + 1),
                "{kind}: a series of at most 1500 points"
            );
            sizes.push((frames, kind, svg.text.len()));
        }
    }
    for kind in ["shapes", "tip", "angles", "rates"] {
        let size = |f| sizes.iter().find(|s| s.0 == f && s.1 == kind).unwrap().2;
        assert!(size(100_000) < 600_000, "{kind}: {} bytes", size(100_000));
        // A hundred times the frames, at most twice the picture.
        assert!(size(100_000) < 2 * size(1_000), "{kind}: {sizes:?}");
    }
}

#[test]
fn the_cli_draws_a_solved_report() {
    let scratch = Scratch::new("pictures-cli");
    let exe = env!("CARGO_BIN_EXE_eapshape");
    let csv = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/example_taper040/track.csv");
    let report = scratch.0.join("report.json");
    let out = Command::new(exe)
        .args(["solve"])
        .arg(&csv)
        .args(["--method", "angleopt"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    std::fs::write(&report, &out.stdout).unwrap();
    let parsed: Value = serde_json::from_slice(&out.stdout).unwrap();
    let frames = parsed["frames"].as_array().unwrap().len();
    let links = parsed["links"].as_u64().unwrap() as usize;
    for kind in ["shapes", "tip", "angles", "rates"] {
        let svg_path = scratch.0.join(format!("{kind}.svg"));
        let out = Command::new(exe)
            .arg("plot")
            .arg(&report)
            .args(["--kind", kind, "-o"])
            .arg(&svg_path)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{kind}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let svg = Svg::parse(std::fs::read_to_string(&svg_path).unwrap());
        let series = svg.polylines().iter().filter(|&&n| n == frames).count();
        let expected = match kind {
            "shapes" => 1,
            "tip" => 2,
            "angles" => links,
            _ => 4 * links,
        };
        assert_eq!(series, expected, "{kind}: {:?}", svg.polylines());
    }
    let out = Command::new(exe)
        .arg("plot")
        .arg(&report)
        .args(["--kind", "histogram"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("shapes, tip, angles, rates, model"));
}

/// Debian's Chromium at `/usr/bin/chromium`, installed with apt on the
/// first run where it is missing and the tests run as root (as the Python
/// clients are installed from PyPI), so that `cargo test` alone suffices.
fn chromium() -> &'static Path {
    static INSTALLED: std::sync::OnceLock<()> = std::sync::OnceLock::new();
    let path = Path::new("/usr/bin/chromium");
    INSTALLED.get_or_init(|| {
        if path.exists() {
            return;
        }
        let root = Command::new("id")
            .arg("-u")
            .output()
            .is_ok_and(|o| String::from_utf8_lossy(&o.stdout).trim() == "0");
        assert!(
            root,
            "the viewer test needs Debian's chromium: apt-get install chromium (as root)"
        );
        for args in [
            &["update", "-q"][..],
            &["install", "-y", "-q", "--no-install-recommends", "chromium"][..],
        ] {
            let out = Command::new("apt-get")
                .args(args)
                .env("DEBIAN_FRONTEND", "noninteractive")
                .output()
                .expect("apt-get runs");
            assert!(
                out.status.success(),
                "apt-get {args:?}: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
    });
    assert!(path.exists(), "apt-get installed no /usr/bin/chromium");
    path
}

/// The viewer in headless Chromium (see [`chromium`]):
/// `tests/python/viewer_check.py` drives it with Playwright and says what
/// the page drew; screenshots are left in `target/viewer/`.
#[tokio::test]
async fn the_viewer_animates_the_jobs_own_frames_in_a_browser() {
    let browser = tokio::task::spawn_blocking(chromium).await.unwrap();
    let scratch = Scratch::new("viewer");
    let server = Server::start(&scratch, &[]);
    let http = client();
    let frames = 90;
    let id = submit_json(
        &http,
        &server,
        &json!({"track": long_track(frames), "method": "angleopt"}),
    )
    .await;
    assert_eq!(wait_final(&http, &server, &id).await["status"], "succeeded");
    let shots = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/viewer");
    std::fs::create_dir_all(&shots).unwrap();
    let csv = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/example_taper040/track.csv");
    let base = server.http.clone();
    let out = tokio::task::spawn_blocking(move || {
        Command::new(crate::python_clients::python())
            .arg("tests/python/viewer_check.py")
            .args([&base, &id])
            .arg(browser)
            .arg(&shots)
            .arg(&csv)
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .output()
            .unwrap()
    })
    .await
    .unwrap();
    assert!(
        out.status.success(),
        "viewer check failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let seen: Value = serde_json::from_slice(
        out.stdout
            .split(|&b| b == b'\n')
            .rfind(|l| !l.is_empty())
            .unwrap(),
    )
    .unwrap();
    println!("viewer: {seen}");
    assert_eq!(seen["measured_points"], frames, "a tip position per frame");
    assert_eq!(seen["shape_points"], 17, "a position per joint of 16 links");
    assert_eq!(seen["shape_is_frame_0"], true);
    assert_eq!(seen["measured_is_targets"], true);
    assert_eq!(seen["slider_frame"], frames - 1);
    assert_eq!(seen["slider_shape_is_last"], true);
    assert!(seen["played_to"].as_u64().unwrap() > 0);
    assert_eq!(
        seen["plots_loaded"],
        json!(["shapes", "tip", "angles", "rates"])
    );
    assert_eq!(seen["listed"], true);
    assert_eq!(seen["uploaded_succeeded"], true);
    assert_eq!(seen["page_errors"], json!([]));
}
