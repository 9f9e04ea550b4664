//! The HTTP API against the real application over a real socket (started
//! in-process, or as a process where a test signals it), with a temporary
//! SQLite file.

use crate::common;
use crate::support;

use std::time::Duration;

use eapshape::proto;
use prost::Message;
use reqwest::StatusCode;
use serde_json::{json, Value};
use support::{
    client, example_csv, get_json, get_text, post_body, post_json, slow_job, submit_example_csv,
    submit_json, wait_final, wait_until, Scratch, Server,
};

fn track_json(csv: &str) -> Value {
    let t = eapshape::TipTrack::parse(csv).unwrap();
    json!({"t": t.times(), "x": t.xs(), "y": t.ys()})
}

async fn error_of(response: reqwest::Response) -> (StatusCode, Value) {
    let status = response.status();
    let body: Value = response.json().await.unwrap();
    (status, body["error"].clone())
}

#[tokio::test]
async fn jobs_run_from_json_and_csv_to_the_same_result_as_the_cli() {
    let scratch = Scratch::new("lifecycle");
    let server = Server::start(&scratch, &[]);
    let http = client();

    // JSON body.
    let r = http
        .post(server.url("/v1/jobs"))
        .json(&json!({"track": track_json(&example_csv()), "links": 16, "length_mm": 20, "method": "angleopt"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::ACCEPTED);
    let location = r.headers()["location"].to_str().unwrap().to_string();
    let body: Value = r.json().await.unwrap();
    assert_eq!(
        location,
        format!("/v1/jobs/{}", body["id"].as_str().unwrap())
    );
    assert!(["queued", "running", "succeeded"].contains(&body["status"].as_str().unwrap()));
    let job = wait_final(&http, &server, body["id"].as_str().unwrap()).await;
    assert_eq!(job["status"], "succeeded");
    assert_eq!(job["progress"], json!({"done": 81, "total": 81}));
    let from_json: Value = get_json(&http, &server, &format!("{location}/result")).await;

    // CSV body, parameters in the query.
    let r = post_body(
        &http,
        &server,
        "/v1/jobs?links=16&length_mm=20&method=angleopt",
        Some("text/csv"),
        example_csv(),
    )
    .await;
    assert_eq!(r.status(), StatusCode::ACCEPTED);
    let id = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    assert_eq!(wait_final(&http, &server, &id).await["status"], "succeeded");
    let from_csv: Value = get_json(&http, &server, &format!("/v1/jobs/{id}/result")).await;
    assert_eq!(from_json, from_csv);

    // The stored result, rebuilt from the database, is the CLI's report.
    let path = common::data_dir().join("track.csv");
    let cli = |extra: &[&str]| -> Value {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_eapshape"))
            .arg("solve")
            .arg(&path)
            .args(extra)
            .output()
            .unwrap();
        serde_json::from_slice(&out.stdout).unwrap()
    };
    assert_eq!(from_json, cli(&["--method", "angleopt"]));

    // A CSV job on another geometry.
    let r = post_body(
        &http,
        &server,
        "/v1/jobs?links=8",
        Some("text/csv; charset=utf-8"),
        example_csv(),
    )
    .await;
    let id = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    wait_final(&http, &server, &id).await;
    let eight: Value = get_json(&http, &server, &format!("/v1/jobs/{id}/result")).await;
    assert_eq!(eight["links"], 8);

    // Listing with a status filter and paging.
    let page: Value = get_json(&http, &server, "/v1/jobs?status=succeeded&limit=2").await;
    assert_eq!(page["jobs"].as_array().unwrap().len(), 2);
    let next = page["next"].as_str().unwrap();
    let rest: Value = get_json(
        &http,
        &server,
        &format!("/v1/jobs?status=succeeded&limit=2&after={next}"),
    )
    .await;
    assert_eq!(rest["jobs"].as_array().unwrap().len(), 1);
    assert!(rest["next"].is_null());

    // The default method (`track`) likewise: its fitted parameters, joint
    // SDs and summary survive storage and equal the CLI's.
    let r = post_json(
        &http,
        &server,
        "/v1/jobs",
        &json!({"track": track_json(&example_csv())}),
    )
    .await;
    let id = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    assert_eq!(wait_final(&http, &server, &id).await["status"], "succeeded");
    let tracked: Value = get_json(&http, &server, &format!("/v1/jobs/{id}/result")).await;
    assert_eq!(tracked["method"], "track");
    assert!(tracked["track_fit"]["noise_mm"].is_number());
    assert_eq!(
        tracked["frames"][80]["joints_sd_mm"]
            .as_array()
            .unwrap()
            .len(),
        17
    );
    assert_eq!(tracked, cli(&[]));

    // A given noise level, in the JSON body and in a CSV body's query.
    let r = post_json(
        &http,
        &server,
        "/v1/solve",
        &json!({"track": track_json(&example_csv()), "track_options": {"noise_mm": 0.07}}),
    )
    .await;
    let given: Value = r.json().await.unwrap();
    assert_eq!(given["track_fit"]["noise_mm"], 0.07);
    assert_eq!(given["track_fit"]["noise_source"], "given");
    // What the (noise-free) example's own tips say is reported beside it.
    let own = given["track_fit"]["tips_noise_mm"].as_f64().unwrap();
    assert!(own < 1e-4, "tips_noise_mm {own}");
    let r = post_body(
        &http,
        &server,
        "/v1/solve?noise_mm=0.07",
        Some("text/csv"),
        example_csv(),
    )
    .await;
    let from_csv: Value = r.json().await.unwrap();
    assert_eq!(from_csv, given);
    let bad = json!({"track": track_json(&example_csv()), "track_options": {"noise_mm": -1}});
    let (status, e) = error_of(post_json(&http, &server, "/v1/solve", &bad).await).await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    assert_eq!(e["field"], "track_options.noise_mm");
}

#[tokio::test]
async fn json_and_protobuf_results_carry_identical_numbers() {
    let scratch = Scratch::new("protobuf");
    let server = Server::start(&scratch, &[]);
    let http = client();
    let id = submit_example_csv(&http, &server).await;
    wait_final(&http, &server, &id).await;
    let url = server.url(&format!("/v1/jobs/{id}/result"));
    let json: eapshape::ShapeReport = http.get(&url).send().await.unwrap().json().await.unwrap();
    let r = http
        .get(&url)
        .header("accept", "application/x-protobuf")
        .send()
        .await
        .unwrap();
    assert_eq!(r.headers()["content-type"], "application/x-protobuf");
    let pb = proto::ShapeReport::decode(r.bytes().await.unwrap()).unwrap();
    assert_eq!(pb, proto::ShapeReport::from(&json));
    assert_eq!(pb.frames.len(), 81);
    assert_eq!(pb.frames[80].angles, json.frames[80].shape.angles);
    assert_eq!(pb.rms.unwrap().x, json.rms.x);
}

#[tokio::test]
async fn synchronous_solves_answer_directly_up_to_the_limit() {
    let scratch = Scratch::new("solve");
    let server = Server::start(&scratch, &["--max-sync-frames", "100"]);
    let http = client();
    let r = http
        .post(server.url("/v1/solve"))
        .json(&json!({"track": track_json(&example_csv()), "method": "angleopt"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    let report: Value = r.json().await.unwrap();
    assert_eq!(report["frames"].as_array().unwrap().len(), 81);
    let r = http
        .post(server.url("/v1/solve"))
        .json(&json!({"track": support::long_track(101)}))
        .send()
        .await
        .unwrap();
    let (status, e) = error_of(r).await;
    assert_eq!(status, StatusCode::PAYLOAD_TOO_LARGE);
    assert!(
        e["message"]
            .as_str()
            .unwrap()
            .contains("submit it as a job instead (HTTP POST /v1/jobs, or gRPC SubmitJob)"),
        "{e}"
    );
}

#[tokio::test]
async fn a_synchronous_solve_past_its_time_limit_is_told_to_become_a_job() {
    let scratch = Scratch::new("solve-timeout");
    let server = Server::start(&scratch, &["--sync-timeout-s", "0.2"]);
    let http = client();
    // 200 links on the general SQP path: seconds a frame.
    let started = std::time::Instant::now();
    let r = post_json(
        &http,
        &server,
        "/v1/solve",
        &json!({"track": support::long_track(50), "links": 200, "method": "angleopt",
                "angleopt": {"fast_path": false}}),
    )
    .await;
    let (status, e) = error_of(r).await;
    assert_eq!(status, StatusCode::PAYLOAD_TOO_LARGE, "{e}");
    assert!(
        e["message"]
            .as_str()
            .unwrap()
            .contains("longer than the synchronous limit of 0.2 s; submit it as a job"),
        "{e}"
    );
    assert!(started.elapsed() < Duration::from_secs(5));
    // The server still answers, and a small solve still fits.
    let r = post_json(
        &http,
        &server,
        "/v1/solve",
        &json!({"track": {"t": [0, 0.5], "x": [0, 0.4], "y": [20, 19.99]}, "method": "angleopt"}),
    )
    .await;
    assert_eq!(r.status(), StatusCode::OK);
}

fn step_calibrations() -> Value {
    let t: Vec<f64> = (0..81).map(|k| k as f64 * 0.5).collect();
    let cal: Vec<Value> = [0.25, 0.5, 0.75, 1.0]
        .iter()
        .map(|v| {
            let track = common::step_response(*v, &t, 20.0);
            json!({"voltage": v, "track": {"t": track.times(), "x": track.xs(), "y": track.ys()}})
        })
        .collect();
    json!({ "calibrations": cal, "start_at_neutral": true })
}

#[tokio::test]
async fn calibrate_an_actuator_then_predict_its_shapes() {
    let scratch = Scratch::new("calibrate");
    let server = Server::start(&scratch, &[]);
    let http = client();
    let r = post_json(&http, &server, "/v1/actuators", &json!({"name": "PPy tri-layer #7", "length_mm": 20, "width_mm": 3, "thickness_mm": 0.17, "links": 16, "method": "angleopt"})).await;
    assert_eq!(r.status(), StatusCode::CREATED);
    let actuator: Value = r.json().await.unwrap();
    let aid = actuator["id"].as_str().unwrap().to_string();
    let got: Value = get_json(&http, &server, &format!("/v1/actuators/{aid}")).await;
    assert_eq!(got, actuator);
    let list: Value = get_json(&http, &server, "/v1/actuators").await;
    assert_eq!(list["actuators"][0]["id"], aid.as_str());

    // A schedule before any calibration: 409.
    let schedule =
        json!({"actuator_id": aid, "schedule": {"voltage": 0.6, "duration_s": 40, "rate_hz": 2}});
    let (status, e) = error_of(post_json(&http, &server, "/v1/jobs", &schedule).await).await;
    assert_eq!(status, StatusCode::CONFLICT, "{e}");
    let (status, _) = error_of(
        http.get(server.url(&format!("/v1/actuators/{aid}/model")))
            .send()
            .await
            .unwrap(),
    )
    .await;
    assert_eq!(status, StatusCode::NOT_FOUND);

    let r = post_json(
        &http,
        &server,
        &format!("/v1/actuators/{aid}/calibrations"),
        &step_calibrations(),
    )
    .await;
    assert_eq!(r.status(), StatusCode::CREATED);
    let stored: Value = r.json().await.unwrap();
    assert_eq!(stored["version"], 1);
    assert_eq!(stored["model"]["steps"].as_array().unwrap().len(), 4);
    let model: Value = get_json(&http, &server, &format!("/v1/actuators/{aid}/model")).await;
    assert_eq!(model["model"], stored["model"]);

    // A refit replaces the model; the history is kept.
    let r = post_json(
        &http,
        &server,
        &format!("/v1/actuators/{aid}/calibrations"),
        &step_calibrations(),
    )
    .await;
    assert_eq!(r.json::<Value>().await.unwrap()["version"], 2);

    // Predict: a schedule job, solved into shapes with analytic tip rates.
    let r = post_json(&http, &server, "/v1/jobs", &schedule).await;
    assert_eq!(r.status(), StatusCode::ACCEPTED);
    let id = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let job = wait_final(&http, &server, &id).await;
    assert_eq!(job["status"], "succeeded");
    assert_eq!(job["kind"], "schedule");
    let report: Value = get_json(&http, &server, &format!("/v1/jobs/{id}/result")).await;
    assert_eq!(report["frames"].as_array().unwrap().len(), 81);
    eprintln!("predicted 0.6 V: {}", report["status_counts"]);
    assert_eq!(report["status_counts"]["ok"], 81);
    // The same prediction through the library: the same tips.
    let m = eapshape::model::VoltageModel::from_json(&model["model"].to_string()).unwrap();
    let p = m
        .predict(
            0.6,
            &eapshape::model::Sampling::Rate {
                duration_s: 40.0,
                rate_hz: 2.0,
            },
            false,
        )
        .unwrap();
    assert_eq!(report["frames"][40]["target"], json!([p.x[40], p.y[40]]));
    assert_eq!(
        report["frames"][40]["tip_velocity"],
        json!([p.vx[40], p.vy[40]])
    );

    // A change of voltage mid-way cannot be predicted by the step model.
    let midway = json!({"actuator_id": aid, "schedule": {"steps": [{"t_s": 0, "voltage": 0.5}, {"t_s": 10, "voltage": 0.8}], "duration_s": 40, "rate_hz": 2}});
    let (status, e) = error_of(post_json(&http, &server, "/v1/jobs", &midway).await).await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    assert!(
        e["message"]
            .as_str()
            .unwrap()
            .contains("change of voltage mid-way"),
        "{e}"
    );
    // Extrapolation only when asked.
    let high =
        json!({"actuator_id": aid, "schedule": {"voltage": 1.4, "duration_s": 40, "rate_hz": 2}});
    let (status, e) = error_of(post_json(&http, &server, "/v1/solve", &high).await).await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    assert_eq!(e["field"], "schedule.voltage");
    let allowed = json!({"actuator_id": aid, "schedule": {"voltage": 1.4, "duration_s": 40, "rate_hz": 2, "allow_extrapolation": true}});
    assert_eq!(
        post_json(&http, &server, "/v1/solve", &allowed)
            .await
            .status(),
        StatusCode::OK
    );
}

#[tokio::test]
async fn a_retried_post_with_its_idempotency_key_returns_the_same_job() {
    let scratch = Scratch::new("idempotent");
    let server = Server::start(&scratch, &[]);
    let http = client();
    let post = |key: &'static str, links: u32| {
        http.post(server.url("/v1/jobs"))
            .header("idempotency-key", key)
            .json(&json!({"track": track_json(&example_csv()), "links": links}))
            .send()
    };
    let a: Value = post("lab-run-42", 16).await.unwrap().json().await.unwrap();
    let b: Value = post("lab-run-42", 16).await.unwrap().json().await.unwrap();
    assert_eq!(a["id"], b["id"]);
    let (status, e) = error_of(post("lab-run-42", 8).await.unwrap()).await;
    assert_eq!(status, StatusCode::CONFLICT);
    assert!(e["message"].as_str().unwrap().contains("different request"));
    let all: Value = get_json(&http, &server, "/v1/jobs").await;
    assert_eq!(all["jobs"].as_array().unwrap().len(), 1);
}

#[tokio::test]
async fn a_cancelled_job_stops_between_frames() {
    let scratch = Scratch::new("cancel");
    let server = Server::start(&scratch, &["--workers", "1"]);
    let http = client();
    let id = submit_json(&http, &server, &slow_job(20_000)).await;
    wait_until(&http, &server, &id, |j| {
        j["progress"]["done"].as_u64().unwrap() > 0
    })
    .await;
    let r = http
        .delete(server.url(&format!("/v1/jobs/{id}")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    assert_eq!(r.json::<Value>().await.unwrap()["status"], "cancelled");
    tokio::time::sleep(Duration::from_millis(500)).await;
    let job: Value = get_json(&http, &server, &format!("/v1/jobs/{id}")).await;
    assert_eq!(job["status"], "cancelled");
    assert!(job["progress"]["done"].as_u64().unwrap() < 20_000);
    let (status, e) = error_of(
        http.get(server.url(&format!("/v1/jobs/{id}/result")))
            .send()
            .await
            .unwrap(),
    )
    .await;
    assert_eq!(status, StatusCode::CONFLICT);
    assert!(e["message"].as_str().unwrap().contains("cancelled"));
    // Cancelling again: it is over already.
    assert_eq!(
        http.delete(server.url(&format!("/v1/jobs/{id}")))
            .send()
            .await
            .unwrap()
            .status(),
        StatusCode::CONFLICT
    );
    // The worker is free again.
    let quick = submit_example_csv(&http, &server).await;
    assert_eq!(
        wait_final(&http, &server, &quick).await["status"],
        "succeeded"
    );
    assert!(server.log().contains("job cancelled"));
}

#[tokio::test]
async fn a_full_queue_answers_429_with_retry_after() {
    let scratch = Scratch::new("queue");
    let server = Server::start(&scratch, &["--workers", "1", "--queue-limit", "2"]);
    let http = client();
    let submit = || {
        http.post(server.url("/v1/jobs"))
            .json(&slow_job(20_000))
            .send()
    };
    let first: Value = submit().await.unwrap().json().await.unwrap();
    let first_id = first["id"].as_str().unwrap();
    wait_until(&http, &server, first_id, |j| j["status"] == "running").await;
    // Its result is not ready: 409, saying how far it is.
    let (status, e) = error_of(
        http.get(server.url(&format!("/v1/jobs/{first_id}/result")))
            .send()
            .await
            .unwrap(),
    )
    .await;
    assert_eq!(status, StatusCode::CONFLICT);
    assert!(
        e["message"].as_str().unwrap().contains("is running ("),
        "{e}"
    );
    assert_eq!(submit().await.unwrap().status(), StatusCode::ACCEPTED);
    assert_eq!(submit().await.unwrap().status(), StatusCode::ACCEPTED);
    let r = submit().await.unwrap();
    assert_eq!(r.status(), StatusCode::TOO_MANY_REQUESTS);
    assert!(r.headers().contains_key("retry-after"));
    let (_, e) = error_of(r).await;
    assert_eq!(e["code"], "resource_exhausted");
}

#[tokio::test]
async fn a_killed_server_resumes_every_job_exactly_once_on_restart() {
    let scratch = Scratch::new("restart");
    let mut server = Server::spawn(&scratch, &["--workers", "1", "--lease-s", "1"]);
    let http = client();
    let slow_id = submit_json(&http, &server, &slow_job(1_500)).await;
    let mut quick = Vec::new();
    for _ in 0..3 {
        quick.push(submit_example_csv(&http, &server).await);
    }
    wait_until(&http, &server, &slow_id, |j| {
        j["status"] == "running" && j["progress"]["done"].as_u64().unwrap() > 0
    })
    .await;
    server.kill();

    let server = Server::start(&scratch, &["--workers", "1", "--lease-s", "1"]);
    for id in std::iter::once(&slow_id).chain(&quick) {
        let job = wait_final(&http, &server, id).await;
        assert_eq!(job["status"], "succeeded", "{id}");
        assert_eq!(job["progress"]["done"], job["progress"]["total"]);
        let r = http
            .get(server.url(&format!("/v1/jobs/{id}/result")))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::OK);
    }
    let metrics = get_text(&http, &server, "/metrics").await;
    assert!(
        metrics.contains("eapshape_jobs{status=\"succeeded\"} 4"),
        "{metrics}"
    );
    assert!(metrics.contains("eapshape_jobs{status=\"running\"} 0"));
    // The interrupted job ran again under a new lease, once to completion.
    let log = server.log();
    assert!(log.contains(&format!("id={slow_id} attempt=2")), "{log}");
}

#[tokio::test]
async fn sigterm_lets_the_running_job_finish_and_keeps_the_queue() {
    let scratch = Scratch::new("sigterm");
    let mut server = Server::spawn(&scratch, &["--workers", "1", "--grace-s", "60"]);
    let http = client();
    let running_id = submit_json(&http, &server, &slow_job(600)).await;
    let waiting_id = submit_json(&http, &server, &slow_job(600)).await;
    wait_until(&http, &server, &running_id, |j| j["status"] == "running").await;
    let status = server.terminate();
    assert!(status.success(), "exit {status:?}");

    // An API-only replica (no workers) shows what the database holds: the
    // queued job was not claimed after SIGTERM.
    let api_only = Server::start(&scratch, &["--workers", "0"]);
    let waiting = get_json(&http, &api_only, &format!("/v1/jobs/{waiting_id}")).await;
    assert_eq!(
        waiting["status"], "queued",
        "a job was claimed after SIGTERM"
    );
    drop(api_only);
    let server = Server::start(&scratch, &["--workers", "1"]);
    let first: Value = get_json(&http, &server, &format!("/v1/jobs/{running_id}")).await;
    assert_eq!(
        first["status"], "succeeded",
        "the running job finished within the grace period"
    );
    let second = wait_final(&http, &server, &waiting_id).await;
    assert_eq!(
        second["status"], "succeeded",
        "the queued job ran after the restart"
    );
}

#[tokio::test]
async fn operations_endpoints_and_the_openapi_document_match_the_routes() {
    let scratch = Scratch::new("ops");
    let server = Server::start(&scratch, &[]);
    let http = client();
    assert_eq!(get_json(&http, &server, "/healthz").await["status"], "ok");
    assert_eq!(get_json(&http, &server, "/readyz").await["status"], "ready");
    let doc: Value = get_json(&http, &server, "/openapi.json").await;
    assert_eq!(doc["openapi"], "3.1.0");
    let paths = doc["paths"].as_object().unwrap();
    let mut documented: Vec<(String, Vec<String>)> = paths
        .iter()
        .map(|(p, ops)| {
            (
                p.clone(),
                ops.as_object().unwrap().keys().cloned().collect(),
            )
        })
        .collect();
    documented.sort();
    let mut routed: Vec<(String, Vec<String>)> = eapshape::http::ROUTES
        .iter()
        .map(|(p, m)| {
            (p.to_string(), {
                let mut m: Vec<String> = m.iter().map(|s| s.to_string()).collect();
                m.sort();
                m
            })
        })
        .collect();
    routed.sort();
    assert_eq!(documented, routed);
    // Every documented route is served (never the "no route" fallback).
    for (path, methods) in &documented {
        let concrete = path.replace("{id}", "00000000-0000-0000-0000-000000000000");
        for m in methods {
            let method = reqwest::Method::from_bytes(m.to_uppercase().as_bytes()).unwrap();
            let r = http
                .request(method, server.url(&concrete))
                .header("content-type", "application/json")
                .body("{}")
                .send()
                .await
                .unwrap();
            if r.status() == StatusCode::NOT_FOUND {
                let (_, e) = error_of(r).await;
                assert_ne!(e["code"], "no_route", "{m} {path}");
            }
        }
    }
    let (status, e) = error_of(http.get(server.url("/v1/nothing")).send().await.unwrap()).await;
    assert_eq!(status, StatusCode::NOT_FOUND);
    assert_eq!(e["code"], "no_route");
    let metrics = get_text(&http, &server, "/metrics").await;
    for needle in [
        "eapshape_queue_depth 0",
        "eapshape_job_solve_seconds_bucket",
        "eapshape_requests_total{route=\"/healthz\",method=\"GET\",status=\"200\"} 2",
    ] {
        assert!(metrics.contains(needle), "{needle} missing in {metrics}");
    }
}

#[tokio::test]
async fn bad_requests_get_4xx_that_say_what_and_where() {
    let scratch = Scratch::new("bad");
    let server = Server::start(
        &scratch,
        &["--max-frames", "500", "--max-body-bytes", "200000"],
    );
    let http = client();
    let good = track_json(&example_csv());
    let json_cases: Vec<(Value, StatusCode, &str, &str)> = vec![
        (
            json!({"track": good, "method": "magic"}),
            StatusCode::BAD_REQUEST,
            "method",
            "unknown method \"magic\"",
        ),
        (
            json!({"track": good, "links": 1}),
            StatusCode::BAD_REQUEST,
            "links",
            "must be between 2 and 256",
        ),
        (
            json!({"track": good, "length_mm": -20}),
            StatusCode::BAD_REQUEST,
            "length_mm",
            "must be between 0.016 and 10000 mm",
        ),
        (
            json!({"track": {"t": [0, 1, 0.5], "x": [0, 0, 0], "y": [20, 20, 20]}}),
            StatusCode::BAD_REQUEST,
            "track.t[2]",
            "strictly increasing",
        ),
        (
            json!({"track": {"t": [0, 1], "x": [0], "y": [20, 20]}}),
            StatusCode::BAD_REQUEST,
            "track.x",
            "has 1 values",
        ),
        (
            json!({"track": support::long_track(501)}),
            StatusCode::PAYLOAD_TOO_LARGE,
            "",
            "limit of 500 frames",
        ),
        (
            json!({"track": good, "actuator_id": "nope"}),
            StatusCode::NOT_FOUND,
            "",
            "actuator nope not found",
        ),
        (
            json!({}),
            StatusCode::BAD_REQUEST,
            "track",
            "needs a track or a schedule",
        ),
        (
            json!({"track": good, "colour": "red"}),
            StatusCode::BAD_REQUEST,
            "",
            "unknown field `colour`",
        ),
    ];
    for (body, status, field, message) in json_cases {
        let (got, e) = error_of(post_json(&http, &server, "/v1/jobs", &body).await).await;
        assert_eq!(got, status, "{body}: {e}");
        assert!(e["message"].as_str().unwrap().contains(message), "{e}");
        if !field.is_empty() {
            assert_eq!(e["field"], field, "{e}");
        }
    }
    let csv_cases: Vec<(&str, &str, i64)> = vec![
        (
            "t,x,y\n0,0,20\n0.5,abc,19.9\n",
            "column 2 (\"x\"): not a number: \"abc\"",
            3,
        ),
        ("t,x,y\n0,0,20\n0.5,NaN,19.9\n", "must be finite", 3),
        (
            "t,x,y\n0,0,20\n1,0,20\n0.5,0,20\n",
            "times must be strictly increasing",
            4,
        ),
        ("t,x\n0,0\n", "the header has no column y", 1),
    ];
    for (csv, message, line) in csv_cases {
        let r = post_body(&http, &server, "/v1/solve", Some("text/csv"), csv).await;
        let (status, e) = error_of(r).await;
        assert_eq!(status, StatusCode::BAD_REQUEST, "{csv}");
        assert!(e["message"].as_str().unwrap().contains(message), "{e}");
        assert_eq!(e["line"], line, "{e}");
    }
    let (status, e) = error_of(
        post_body(
            &http,
            &server,
            "/v1/jobs?links=abc",
            Some("text/csv"),
            example_csv(),
        )
        .await,
    )
    .await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    assert_eq!(e["field"], "links", "{e}");
    assert!(
        e["message"].as_str().unwrap().contains("invalid digit"),
        "{e}"
    );
    let (status, _) =
        error_of(post_body(&http, &server, "/v1/jobs", Some("text/plain"), "hello").await).await;
    assert_eq!(status, StatusCode::UNSUPPORTED_MEDIA_TYPE);
    let (status, _) = error_of(post_body(&http, &server, "/v1/jobs", None, "{}").await).await;
    assert_eq!(status, StatusCode::UNSUPPORTED_MEDIA_TYPE);
    let (status, e) = error_of(
        post_body(
            &http,
            &server,
            "/v1/jobs",
            Some("application/json"),
            "{\"track\": [1,",
        )
        .await,
    )
    .await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    assert!(
        e["message"].as_str().unwrap().contains("invalid JSON body"),
        "{e}"
    );
    let huge = format!("t,x,y\n{}", "0.5,0.4,19.9\n".repeat(20_000));
    let (status, e) =
        error_of(post_body(&http, &server, "/v1/jobs", Some("text/csv"), huge).await).await;
    assert_eq!(status, StatusCode::PAYLOAD_TOO_LARGE);
    assert!(
        e["message"].as_str().unwrap().contains("200000 bytes"),
        "{e}"
    );
    for path in [
        "/v1/jobs/nope",
        "/v1/jobs/nope/result",
        "/v1/actuators/nope",
        "/v1/actuators/nope/model",
    ] {
        let (status, e) = error_of(http.get(server.url(path)).send().await.unwrap()).await;
        assert_eq!(status, StatusCode::NOT_FOUND, "{path}");
        assert_eq!(e["code"], "not_found");
    }
    let (status, e) = error_of(
        http.get(server.url("/v1/jobs?status=done"))
            .send()
            .await
            .unwrap(),
    )
    .await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    assert_eq!(e["field"], "status");
    let (status, e) = error_of(
        post_json(
            &http,
            &server,
            "/v1/actuators",
            &json!({"name": "x", "length_mm": 20, "width_mm": 0, "thickness_mm": 0.17}),
        )
        .await,
    )
    .await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    assert_eq!(e["field"], "width_mm");
    // Nothing above was a server error, and the server is still ready.
    assert!(!server.log().contains("panicked"));
    assert_eq!(
        http.get(server.url("/readyz"))
            .send()
            .await
            .unwrap()
            .status(),
        StatusCode::OK
    );
}

fn gzip(bytes: &[u8]) -> Vec<u8> {
    use std::io::Write;
    let mut encoder = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
    encoder.write_all(bytes).unwrap();
    encoder.finish().unwrap()
}

/// The example track rewritten the way trackers and spreadsheets write it.
fn lab_variants() -> Vec<(&'static str, String, [&'static str; 3], Vec<&'static str>)> {
    let track = eapshape::TipTrack::parse(&example_csv()).unwrap();
    let rows = |f: &dyn Fn(usize) -> String| -> String {
        (0..track.len()).map(f).collect::<Vec<_>>().join("")
    };
    let (t, x, y) = (track.times(), track.xs(), track.ys());
    vec![
        (
            "extra column",
            format!(
                "t,x,y,confidence\n{}",
                rows(&|k| format!("{},{},{},0.9\n", t[k], x[k], y[k]))
            ),
            ["t", "x", "y"],
            vec!["confidence"],
        ),
        (
            "leading column, other order, upper case, CRLF",
            format!(
                "Frame,X,Y,T\r\n{}",
                rows(&|k| format!("{k},{},{},{}\r\n", x[k], y[k], t[k]))
            ),
            ["T", "X", "Y"],
            vec!["Frame"],
        ),
        (
            "quoted, trailing commas, BOM",
            format!(
                "\u{feff}\"t\",\"x\",\"y\",\n{}",
                rows(&|k| format!("\"{}\",\"{}\",\"{}\",\n", t[k], x[k], y[k]))
            ),
            ["t", "x", "y"],
            vec![],
        ),
    ]
}

#[tokio::test]
async fn lab_files_and_client_mistakes_get_precise_answers() {
    let scratch = Scratch::new("lab-files");
    let server = Server::start(&scratch, &["--max-body-bytes", "200000"]);
    let http = client();
    let reference: Value = error_free(
        post_body(
            &http,
            &server,
            "/v1/solve?method=angleopt",
            Some("text/csv"),
            example_csv(),
        )
        .await,
    )
    .await;

    // Lab CSV variants, plain and gzip-compressed: the same shapes, and the
    // answer says which columns were read.
    for (name, csv, [t, x, y], ignored) in lab_variants() {
        for compressed in [false, true] {
            let mut request = http
                .post(server.url("/v1/solve?method=angleopt"))
                .header("content-type", "text/csv");
            request = if compressed {
                request
                    .header("content-encoding", "gzip")
                    .body(gzip(csv.as_bytes()))
            } else {
                request.body(csv.clone())
            };
            let r = request.send().await.unwrap();
            assert_eq!(r.status(), StatusCode::OK, "{name}");
            let columns: Value =
                serde_json::from_str(r.headers()["track-columns"].to_str().unwrap()).unwrap();
            assert_eq!(
                columns,
                json!({"t": t, "x": x, "y": y, "ignored": ignored}),
                "{name}"
            );
            let report: Value = r.json().await.unwrap();
            assert_eq!(report["frames"], reference["frames"], "{name}");
        }
    }
    let (name, csv, _, ignored) = &lab_variants()[0];
    let r = post_body(&http, &server, "/v1/jobs", Some("text/csv"), csv.clone()).await;
    assert_eq!(r.status(), StatusCode::ACCEPTED, "{name}");
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["track_columns"]["ignored"], json!(ignored));

    // Encodings: a plain body labelled gzip, an unknown coding, a bomb.
    let labelled = |encoding: &'static str, bytes: Vec<u8>| {
        http.post(server.url("/v1/solve"))
            .header("content-type", "text/csv")
            .header("content-encoding", encoding)
            .body(bytes)
            .send()
    };
    let (status, e) = error_of(labelled("gzip", example_csv().into_bytes()).await.unwrap()).await;
    assert_eq!(status, StatusCode::BAD_REQUEST);
    assert_eq!(e["field"], "Content-Encoding", "{e}");
    let (status, e) = error_of(labelled("br", example_csv().into_bytes()).await.unwrap()).await;
    assert_eq!(status, StatusCode::UNSUPPORTED_MEDIA_TYPE);
    assert!(e["message"].as_str().unwrap().contains("\"br\""), "{e}");
    let bomb = gzip(&vec![b' '; 5_000_000]);
    assert!(bomb.len() < 200_000);
    let (status, e) = error_of(labelled("gzip", bomb).await.unwrap()).await;
    assert_eq!(status, StatusCode::PAYLOAD_TOO_LARGE);
    assert!(
        e["message"].as_str().unwrap().contains("(decompressed)")
            && e["message"].as_str().unwrap().contains("200000 bytes"),
        "{e}"
    );

    // Errors name the parameter or the JSON path.
    let good = track_json(&example_csv());
    for (path, body, field) in [
        ("/v1/solve?links=abc", json!({"track": good}), "links"),
        ("/v1/solve?colour=red", json!({"track": good}), "colour"),
        (
            "/v1/solve?links=8",
            json!({"track": good, "links": 16}),
            "links",
        ),
        (
            "/v1/solve",
            json!({"track": {"t": [0, 1], "x": [0, "a"], "y": [20, 20]}}),
            "track.x[1]",
        ),
        (
            "/v1/solve",
            json!({"track": good, "angleopt": {"tip_tolerance_mm": "big"}}),
            "angleopt.tip_tolerance_mm",
        ),
        (
            "/v1/solve",
            json!({"track": good, "angleopt": {"tip_tolerance_mm": -1}}),
            "angleopt.tip_tolerance_mm",
        ),
        (
            "/v1/solve?length_mm=1e308",
            json!({"track": good}),
            "length_mm",
        ),
        (
            "/v1/solve",
            json!({"track": {"t": [0, 1], "x": [0, 1e300], "y": [20, 1e300]}}),
            "track.x[1]",
        ),
        (
            "/v1/solve",
            json!({"track": {"t": [0, 1e-300], "x": [0, 1], "y": [20, 19]}}),
            "track.t[1]",
        ),
        (
            "/v1/actuators",
            json!({"name": "x".repeat(10_000), "length_mm": 20, "width_mm": 3, "thickness_mm": 0.17}),
            "name",
        ),
        (
            "/v1/actuators",
            json!({"name": "a\u{0}b", "length_mm": 20, "width_mm": 3, "thickness_mm": 0.17}),
            "name",
        ),
    ] {
        let (status, e) = error_of(post_json(&http, &server, path, &body).await).await;
        assert_eq!(status, StatusCode::BAD_REQUEST, "{path} {e}");
        assert_eq!(e["field"], field, "{path} {e}");
    }
    // A query parameter beside a JSON body that agrees with it, or fills it in.
    let r = post_json(
        &http,
        &server,
        "/v1/solve?method=angleopt&links=16",
        &json!({"track": good, "links": 16}),
    )
    .await;
    assert_eq!(r.status(), StatusCode::OK);
    assert_eq!(
        r.json::<Value>().await.unwrap()["frames"],
        reference["frames"]
    );

    // Methods and formats: 405 with a body and Allow, 406 for an Accept
    // the route cannot answer in.
    let r = http.delete(server.url("/v1/solve")).send().await.unwrap();
    assert_eq!(r.status(), StatusCode::METHOD_NOT_ALLOWED);
    assert_eq!(r.headers()["allow"], "POST");
    let (_, e) = error_of(r).await;
    assert_eq!(e["code"], "method_not_allowed");
    for (path, accept, status) in [
        ("/v1/jobs", "text/html", StatusCode::NOT_ACCEPTABLE),
        (
            "/v1/jobs",
            "application/x-protobuf",
            StatusCode::NOT_ACCEPTABLE,
        ),
        (
            "/v1/jobs",
            "application/json;q=0, text/html",
            StatusCode::NOT_ACCEPTABLE,
        ),
        ("/v1/jobs", "text/html, */*;q=0.1", StatusCode::OK),
        ("/v1/jobs", "application/*", StatusCode::OK),
        ("/metrics", "text/plain", StatusCode::OK),
        ("/metrics", "application/json", StatusCode::NOT_ACCEPTABLE),
    ] {
        let r = http
            .get(server.url(path))
            .header("accept", accept)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), status, "{path} Accept: {accept}");
    }
    // A blank id is an id like any other: it names no job. (Schemathesis
    // holds us to that: the document says an id is a string.)
    for blank in ["%20", "%C2%A0"] {
        let path = format!("/v1/jobs/{blank}");
        let (status, e) = error_of(http.get(server.url(&path)).send().await.unwrap()).await;
        assert_eq!(status, StatusCode::NOT_FOUND, "{path}");
        assert_eq!(e["code"], "not_found", "{path}");
    }
    assert!(!server.log().contains("panicked"));
}

async fn error_free(response: reqwest::Response) -> Value {
    let status = response.status();
    let text = response.text().await.unwrap();
    assert_eq!(status, StatusCode::OK, "{text}");
    serde_json::from_str(&text).unwrap()
}

/// An internal failure (here a stored result made unreadable behind the
/// server's back) answers a generic message and a request id over both
/// protocols; the detail is in the log under that id and nowhere in the
/// answer. Made-up methods are counted as `other`, not as new series.
#[tokio::test]
async fn internal_errors_answer_an_id_and_keep_their_detail_in_the_log() {
    let scratch = Scratch::new("internal");
    let server = Server::start(&scratch, &[]);
    let http = client();
    let id = submit_example_csv(&http, &server).await;
    assert_eq!(wait_final(&http, &server, &id).await["status"], "succeeded");
    let db = sqlx::SqlitePool::connect(&scratch.database_url())
        .await
        .unwrap();
    sqlx::query("UPDATE results SET body = x'' WHERE job_id = $1")
        .bind(&id)
        .execute(&db)
        .await
        .unwrap();
    db.close().await;

    let r = http
        .get(server.url(&format!("/v1/jobs/{id}/result")))
        .send()
        .await
        .unwrap();
    let header = r.headers()["x-request-id"].to_str().unwrap().to_string();
    let (status, e) = error_of(r).await;
    assert_eq!(status, StatusCode::INTERNAL_SERVER_ERROR);
    assert_eq!(e["code"], "internal");
    assert_eq!(e["request_id"], header.as_str());
    let message = e["message"].as_str().unwrap();
    assert!(
        !message.contains("corrupt") && !message.contains("stored"),
        "{message}"
    );
    let log = server.log();
    let logged = log
        .lines()
        .find(|l| l.contains(&header) && l.contains("internal error"))
        .unwrap_or_else(|| panic!("no log line for request {header}:\n{log}"));
    assert!(logged.contains("corrupt stored value"), "{logged}");

    let mut grpc =
        eapshape::proto::shape_service_client::ShapeServiceClient::connect(server.grpc.clone())
            .await
            .unwrap();
    let status = grpc
        .get_result(proto::GetResultRequest {
            id: id.clone(),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(status.code(), tonic::Code::Internal);
    let grpc_id = status
        .message()
        .split("(request ")
        .nth(1)
        .and_then(|rest| rest.strip_suffix(')'))
        .unwrap_or_else(|| panic!("no request id in {:?}", status.message()));
    assert!(
        !status.message().contains("corrupt"),
        "{}",
        status.message()
    );
    assert!(server
        .log()
        .lines()
        .any(|l| l.contains(grpc_id) && l.contains("corrupt stored value")));

    // Every answer carries its id; made-up methods share one label.
    let r = http
        .request(
            reqwest::Method::from_bytes(b"BREW").unwrap(),
            server.url("/v1/jobs"),
        )
        .send()
        .await
        .unwrap();
    assert!(r.headers().contains_key("x-request-id"));
    let metrics = get_text(&http, &server, "/metrics").await;
    assert!(!metrics.contains("BREW"), "{metrics}");
    assert!(
        metrics.contains("route=\"/v1/jobs\",method=\"other\""),
        "{metrics}"
    );
}

/// Reads until the server closes the connection (or `limit` passes); what
/// it sent, and whether it closed.
async fn read_until_closed(stream: &mut tokio::net::TcpStream, limit: Duration) -> (String, bool) {
    use tokio::io::AsyncReadExt;
    let mut got = Vec::new();
    let deadline = tokio::time::Instant::now() + limit;
    loop {
        let mut buf = [0u8; 4096];
        match tokio::time::timeout_at(deadline, stream.read(&mut buf)).await {
            Ok(Ok(0)) | Ok(Err(_)) => return (String::from_utf8_lossy(&got).into_owned(), true),
            Ok(Ok(n)) => got.extend_from_slice(&buf[..n]),
            Err(_) => return (String::from_utf8_lossy(&got).into_owned(), false),
        }
    }
}

/// A slow or idle client costs a bounded time: a client that never finishes
/// its headers, an idle keep-alive connection and a body that stops coming
/// are all closed (or answered) within the timeout, and with every
/// connection slot held by such clients a normal request is served as soon
/// as the timeout frees one.
#[tokio::test]
async fn slow_and_idle_clients_are_closed_within_the_timeouts() {
    use tokio::io::AsyncWriteExt;
    let scratch = Scratch::new("slowloris");
    let flags = [
        "--header-timeout-s",
        "1",
        "--body-timeout-s",
        "1",
        "--max-connections",
        "3",
    ];
    let server = Server::start(&scratch, &flags);
    let addr = server.http.trim_start_matches("http://").to_string();
    // Far above the 1 s timeouts, so only a missing bound fails.
    let bound = Duration::from_secs(15);

    // Headers that never end.
    let mut headers = tokio::net::TcpStream::connect(&addr).await.unwrap();
    headers
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
        .await
        .unwrap();
    // A keep-alive connection left idle after one request.
    let mut idle = tokio::net::TcpStream::connect(&addr).await.unwrap();
    idle.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .await
        .unwrap();
    // A body announced as 1000 bytes of which 6 come.
    let mut body = tokio::net::TcpStream::connect(&addr).await.unwrap();
    body.write_all(
        b"POST /v1/solve HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 1000\r\n\r\n{\"trac",
    )
    .await
    .unwrap();

    // Every slot is held: a normal request waits for the first to close.
    let http = client();
    let started = std::time::Instant::now();
    let r = http.get(server.url("/healthz")).send().await.unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    assert!(started.elapsed() < bound, "{:?}", started.elapsed());

    let (sent, closed) = read_until_closed(&mut headers, bound).await;
    assert!(closed, "unfinished headers kept open: {sent:?}");
    let (sent, closed) = read_until_closed(&mut idle, bound).await;
    assert!(closed, "an idle keep-alive connection kept open");
    assert!(sent.starts_with("HTTP/1.1 200"), "{sent}");
    let (sent, closed) = read_until_closed(&mut body, bound).await;
    assert!(closed, "a stalled body kept open: {sent:?}");
    assert!(sent.starts_with("HTTP/1.1 400"), "{sent}");
    assert!(sent.contains("body"), "{sent}");
    // And the server serves on.
    assert_eq!(
        http.get(server.url("/healthz"))
            .send()
            .await
            .unwrap()
            .status(),
        StatusCode::OK
    );
}
