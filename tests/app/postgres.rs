//! The service on PostgreSQL: two replicas sharing one database share the
//! work, and when one is killed mid-job the other finishes it.

use crate::common;
use crate::support;

use std::time::{Duration, Instant};

use serde_json::{json, Value};
use support::{
    client, get_json, get_text, post_json, slow_job, submit_json, wait_final, wait_until,
    PostgresDatabase, Scratch, Server,
};

#[tokio::test]
async fn two_replicas_share_the_queue_and_survive_each_other() {
    let db = PostgresDatabase::create("replicas").await;
    let scratch = Scratch::new("pg-replicas");
    let flags = ["--workers", "1", "--lease-s", "1"];
    // A is a real process: it is killed mid-job below.
    let mut a = Server::spawn_on(&scratch, &db.url, &flags);
    let b = Server::start_on(&scratch, &db.url, &flags);
    let http = client();

    // Jobs submitted to A are claimed by the workers of both replicas.
    let mut ids = Vec::new();
    for _ in 0..6 {
        ids.push(submit_json(&http, &a, &slow_job(150)).await);
    }
    for id in &ids {
        let job = wait_final(&http, &b, id).await;
        assert_eq!(job["status"], "succeeded", "{id}");
    }
    let solved_by = |s: &Server| s.log().matches("job succeeded").count();
    // A job is final in the store a moment before its worker logs it, and the
    // spawned replica's log reaches its file later still: wait for the lines.
    let deadline = Instant::now() + Duration::from_secs(10);
    while solved_by(&a) + solved_by(&b) < 6 && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(solved_by(&a) + solved_by(&b), 6, "every job completed once");
    assert!(
        solved_by(&a) > 0 && solved_by(&b) > 0,
        "A solved {}, B solved {}",
        solved_by(&a),
        solved_by(&b)
    );
    // Either replica serves any result.
    let from_a = get_json(&http, &a, &format!("/v1/jobs/{}/result", ids[0])).await;
    let from_b = get_json(&http, &b, &format!("/v1/jobs/{}/result", ids[0])).await;
    assert_eq!(from_a, from_b);

    // A dies holding a job; B takes it over once A's lease runs out.
    let long = submit_json(&http, &a, &slow_job(1_200)).await;
    let filler = submit_json(&http, &a, &slow_job(1_200)).await;
    wait_until(&http, &b, &long, |j| j["status"] == "running").await;
    wait_until(&http, &b, &filler, |j| j["status"] == "running").await;
    a.kill();
    for id in [&long, &filler] {
        assert_eq!(
            wait_final(&http, &b, id).await["status"],
            "succeeded",
            "{id}"
        );
    }
    let metrics = get_text(&http, &b, "/metrics").await;
    assert!(
        metrics.contains("eapshape_jobs{status=\"succeeded\"} 8"),
        "{metrics}"
    );
    drop(b);
    db.drop().await;
}

#[tokio::test]
async fn calibrate_and_predict_on_postgres() {
    let db = PostgresDatabase::create("service").await;
    let scratch = Scratch::new("pg-service");
    let server = Server::start_on(&scratch, &db.url, &[]);
    let http = client();
    let r = post_json(
        &http,
        &server,
        "/v1/actuators",
        &json!({"name": "PPy", "length_mm": 20, "width_mm": 3, "thickness_mm": 0.17}),
    )
    .await;
    let aid = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let t: Vec<f64> = (0..81).map(|k| k as f64 * 0.5).collect();
    let calibrations: Vec<Value> = [0.25, 0.5, 1.0]
        .iter()
        .map(|v| {
            let track = common::step_response(*v, &t, 20.0);
            json!({"voltage": v, "track": {"t": track.times(), "x": track.xs(), "y": track.ys()}})
        })
        .collect();
    let body = json!({"calibrations": calibrations, "start_at_neutral": true});
    for version in [1, 2] {
        let r = post_json(
            &http,
            &server,
            &format!("/v1/actuators/{aid}/calibrations"),
            &body,
        )
        .await;
        assert_eq!(r.json::<Value>().await.unwrap()["version"], version);
    }
    let id = submit_json(
        &http,
        &server,
        &json!({"actuator_id": aid, "schedule": {"voltage": 0.7, "duration_s": 20, "rate_hz": 2}}),
    )
    .await;
    assert_eq!(wait_final(&http, &server, &id).await["status"], "succeeded");
    let report = get_json(&http, &server, &format!("/v1/jobs/{id}/result")).await;
    assert_eq!(report["frames"].as_array().unwrap().len(), 41);
    drop(server);
    db.drop().await;
}
