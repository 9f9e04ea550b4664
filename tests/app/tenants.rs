//! API keys and tenants against a real server process, keys made with the
//! real CLI: a second tenant cannot see or touch the first one's
//! actuators, models, jobs and results over any HTTP route or gRPC method;
//! requests without a valid key are refused (the operational routes stay
//! open); idempotency keys are per tenant; a tenant's share of the queue
//! and its request rate are limited; a server listening beyond loopback
//! with no key refuses to start unless told to run open.

use std::process::Command;
use std::time::{Duration, Instant};

use crate::common;
use crate::support;

use eapshape::proto::shape_service_client::ShapeServiceClient;
use eapshape::proto::{self, job_spec::Input};
use serde_json::{json, Value};
use support::{client, keys, long_track, new_key, Scratch, Server};
use tonic::metadata::MetadataValue;
use tonic::Code;

/// An HTTP request as one tenant.
struct As<'a> {
    http: &'a reqwest::Client,
    server: &'a Server,
    key: Option<&'a str>,
}

impl As<'_> {
    fn request(&self, method: reqwest::Method, path: &str) -> reqwest::RequestBuilder {
        let r = self.http.request(method, self.server.url(path));
        match self.key {
            Some(k) => r.bearer_auth(k),
            None => r,
        }
    }

    async fn get(&self, path: &str) -> (u16, Value) {
        answer(self.request(reqwest::Method::GET, path)).await
    }

    async fn post(&self, path: &str, body: &Value) -> (u16, Value) {
        answer(self.request(reqwest::Method::POST, path).json(body)).await
    }

    async fn delete(&self, path: &str) -> (u16, Value) {
        answer(self.request(reqwest::Method::DELETE, path)).await
    }
}

async fn answer(r: reqwest::RequestBuilder) -> (u16, Value) {
    let r = r.send().await.unwrap();
    let status = r.status().as_u16();
    (status, r.json().await.unwrap_or(Value::Null))
}

fn calibrations() -> Value {
    let t: Vec<f64> = (0..81).map(|k| k as f64 * 0.5).collect();
    let calibrations: Vec<Value> = [0.5, 1.0]
        .iter()
        .map(|v| {
            let track = common::step_response(*v, &t, 20.0);
            json!({"voltage": v, "track": {"t": track.times(), "x": track.xs(), "y": track.ys()}})
        })
        .collect();
    json!({"calibrations": calibrations, "start_at_neutral": true})
}

/// A gRPC request as the tenant of `key` (none: no key).
fn authed<T>(message: T, key: Option<&str>) -> tonic::Request<T> {
    let mut r = tonic::Request::new(message);
    if let Some(k) = key {
        let value = MetadataValue::try_from(format!("Bearer {k}")).unwrap();
        r.metadata_mut().insert("authorization", value);
    }
    r
}

#[tokio::test]
async fn a_tenant_sees_and_touches_only_its_own() {
    let scratch = Scratch::new("tenants");
    let url = scratch.database_url();
    let key_a = new_key(&url, "lab-a");
    let key_b = new_key(&url, "lab-b");
    assert!(key_a.starts_with("eap_") && key_a != key_b);
    let listing = keys(&url, &["list"]);
    assert!(
        listing.contains("lab-a") && listing.contains("lab-b"),
        "{listing}"
    );
    assert!(!listing.contains(&key_a), "keys list shows no secret");
    let stored = std::fs::read(scratch.0.join("eapshape.db")).unwrap();
    let secret = key_a.rsplit('_').next().unwrap();
    assert!(
        !stored.windows(secret.len()).any(|w| w == secret.as_bytes()),
        "the database holds no key"
    );

    let server = Server::spawn(&scratch, &["--workers", "1"]);
    let http = client();
    let a = As {
        http: &http,
        server: &server,
        key: Some(&key_a),
    };
    let b = As {
        http: &http,
        server: &server,
        key: Some(&key_b),
    };
    let nobody = As {
        http: &http,
        server: &server,
        key: None,
    };
    let forger = As {
        http: &http,
        server: &server,
        key: Some("eap_0_0"),
    };

    // Without a valid key: 401 with a challenge; the operational routes
    // stay open.
    for who in [&nobody, &forger] {
        let r = who
            .request(reqwest::Method::GET, "/v1/jobs")
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 401);
        assert_eq!(r.headers()["www-authenticate"], "Bearer realm=\"eapshape\"");
        let body: Value = r.json().await.unwrap();
        assert_eq!(body["error"]["code"], "unauthenticated", "{body}");
    }
    let r = http
        .get(server.url("/v1/jobs"))
        .header("authorization", format!("Basic {key_a}"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);
    for path in ["/healthz", "/readyz", "/metrics", "/openapi.json"] {
        assert_eq!(nobody.get(path).await.0, 200, "{path} stays open");
    }

    // A's resources: an actuator with a model, a finished job, a queued one.
    let (status, actuator) = a
        .post(
            "/v1/actuators",
            &json!({"name": "PPy", "length_mm": 20, "width_mm": 3, "thickness_mm": 0.17}),
        )
        .await;
    assert_eq!(status, 201, "{actuator}");
    let aid = actuator["id"].as_str().unwrap().to_string();
    assert_eq!(
        a.post(
            &format!("/v1/actuators/{aid}/calibrations"),
            &calibrations()
        )
        .await
        .0,
        201
    );
    let (status, job) = a.post("/v1/jobs", &json!({"track": long_track(40)})).await;
    assert_eq!(status, 202, "{job}");
    let jid = job["id"].as_str().unwrap().to_string();
    let deadline = Instant::now() + Duration::from_secs(60);
    while a.get(&format!("/v1/jobs/{jid}")).await.1["status"] != "succeeded" {
        assert!(Instant::now() < deadline, "A's job did not finish");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(a.get(&format!("/v1/jobs/{jid}/result")).await.0, 200);

    // B meets none of it, on every route that names a resource.
    let schedule =
        json!({"actuator_id": aid, "schedule": {"voltage": 0.7, "duration_s": 5, "rate_hz": 2}});
    for (what, (status, body)) in [
        ("GET actuator", b.get(&format!("/v1/actuators/{aid}")).await),
        (
            "GET model",
            b.get(&format!("/v1/actuators/{aid}/model")).await,
        ),
        (
            "POST calibrations",
            b.post(
                &format!("/v1/actuators/{aid}/calibrations"),
                &calibrations(),
            )
            .await,
        ),
        ("GET job", b.get(&format!("/v1/jobs/{jid}")).await),
        ("GET result", b.get(&format!("/v1/jobs/{jid}/result")).await),
        ("DELETE job", b.delete(&format!("/v1/jobs/{jid}")).await),
        (
            "POST job with A's actuator",
            b.post("/v1/jobs", &schedule).await,
        ),
        (
            "POST solve with A's actuator",
            b.post("/v1/solve", &schedule).await,
        ),
    ] {
        assert_eq!(status, 404, "{what}: {body}");
        assert_eq!(body["error"]["code"], "not_found", "{what}: {body}");
    }
    let (_, listed) = b.get("/v1/actuators").await;
    assert_eq!(listed["actuators"], json!([]), "{listed}");
    let (_, listed) = b.get("/v1/jobs").await;
    assert_eq!(listed["jobs"], json!([]), "{listed}");
    // ... while A still has all of it.
    assert_eq!(a.get(&format!("/v1/actuators/{aid}/model")).await.0, 200);
    assert_eq!(
        a.get("/v1/jobs").await.1["jobs"].as_array().unwrap().len(),
        1
    );
    let (status, _) = a.post("/v1/jobs", &schedule).await;
    assert_eq!(status, 202);

    // Idempotency keys are per tenant: the same key makes one job each.
    let keyed = |who: &As, body: &Value| {
        who.request(reqwest::Method::POST, "/v1/jobs")
            .header("idempotency-key", "run-1")
            .json(body)
    };
    let (sa, ja) = answer(keyed(&a, &json!({"track": long_track(10)}))).await;
    let (sb, jb) = answer(keyed(&b, &json!({"track": long_track(12)}))).await;
    assert_eq!((sa, sb), (202, 202), "{ja} {jb}");
    assert_ne!(ja["id"], jb["id"]);
    let (_, again) = answer(keyed(&a, &json!({"track": long_track(10)}))).await;
    assert_eq!(again["id"], ja["id"], "A's retry is A's job");

    // gRPC, method by method.
    let mut grpc = ShapeServiceClient::connect(server.grpc.clone())
        .await
        .unwrap();
    let kb = Some(key_b.as_str());
    let not_found = |r: Result<(), tonic::Status>, what: &str| {
        let e = r.unwrap_err();
        assert_eq!(e.code(), Code::NotFound, "{what}: {e:?}");
    };
    let with_actuator = proto::JobSpec {
        actuator_id: aid.clone(),
        input: Some(Input::Schedule(proto::VoltageSchedule {
            steps: vec![proto::VoltageStep {
                t_s: 0.0,
                voltage: 0.7,
            }],
            duration_s: Some(5.0),
            rate_hz: Some(2.0),
            ..Default::default()
        })),
        ..Default::default()
    };
    let g = &mut grpc;
    not_found(
        g.get_actuator(authed(proto::GetActuatorRequest { id: aid.clone() }, kb))
            .await
            .map(drop),
        "GetActuator",
    );
    not_found(
        g.get_model(authed(
            proto::GetModelRequest {
                actuator_id: aid.clone(),
            },
            kb,
        ))
        .await
        .map(drop),
        "GetModel",
    );
    not_found(
        g.calibrate(authed(
            proto::CalibrateRequest {
                actuator_id: aid.clone(),
                ..Default::default()
            },
            kb,
        ))
        .await
        .map(drop),
        "Calibrate",
    );
    not_found(
        g.get_job(authed(proto::GetJobRequest { id: jid.clone() }, kb))
            .await
            .map(drop),
        "GetJob",
    );
    not_found(
        g.cancel_job(authed(proto::CancelJobRequest { id: jid.clone() }, kb))
            .await
            .map(drop),
        "CancelJob",
    );
    not_found(
        g.get_result(authed(
            proto::GetResultRequest {
                id: jid.clone(),
                ..Default::default()
            },
            kb,
        ))
        .await
        .map(drop),
        "GetResult",
    );
    not_found(
        g.watch_job(authed(proto::WatchJobRequest { id: jid.clone() }, kb))
            .await
            .map(drop),
        "WatchJob",
    );
    not_found(
        g.stream_shapes(authed(proto::StreamShapesRequest { id: jid.clone() }, kb))
            .await
            .map(drop),
        "StreamShapes",
    );
    not_found(
        g.submit_job(authed(
            proto::SubmitJobRequest {
                spec: Some(with_actuator.clone()),
                ..Default::default()
            },
            kb,
        ))
        .await
        .map(drop),
        "SubmitJob",
    );
    not_found(
        g.solve(authed(
            proto::SolveRequest {
                spec: Some(with_actuator),
            },
            kb,
        ))
        .await
        .map(drop),
        "Solve",
    );
    let listed = g
        .list_actuators(authed(proto::ListActuatorsRequest::default(), kb))
        .await
        .unwrap()
        .into_inner();
    assert!(listed.actuators.is_empty());
    let listed = g
        .list_jobs(authed(proto::ListJobsRequest::default(), kb))
        .await
        .unwrap()
        .into_inner();
    assert!(listed.jobs.iter().all(|j| j.id != jid), "{listed:?}");
    let mine = g
        .get_job(authed(
            proto::GetJobRequest { id: jid.clone() },
            Some(&key_a),
        ))
        .await
        .unwrap();
    assert_eq!(mine.into_inner().status, "succeeded");
    let e = g
        .get_job(authed(proto::GetJobRequest { id: jid.clone() }, None))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unauthenticated, "{e:?}");

    // Metrics say nothing of tenants.
    let metrics = http
        .get(server.url("/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(
        !metrics.contains("lab-a") && !metrics.contains("lab-b"),
        "{metrics}"
    );

    // A revoked key is refused from the next request on.
    let id_b = keys(&url, &["list"])
        .lines()
        .find(|l| l.contains("lab-b"))
        .unwrap()
        .split('\t')
        .next()
        .unwrap()
        .to_string();
    assert!(keys(&url, &["revoke", &id_b]).contains("revoked"));
    assert_eq!(b.get("/v1/jobs").await.0, 401);
    assert_eq!(a.get("/v1/jobs").await.0, 200);
}

#[tokio::test]
async fn a_tenants_share_of_the_queue_and_its_rate_are_limited() {
    let scratch = Scratch::new("tenant-limits");
    let url = scratch.database_url();
    let (key_a, key_b) = (new_key(&url, "a"), new_key(&url, "b"));
    // No workers: the jobs stay queued.
    let server = Server::spawn(
        &scratch,
        &[
            "--workers",
            "0",
            "--tenant-queue-limit",
            "2",
            "--tenant-rate",
            "3",
        ],
    );
    let http = client();
    let a = As {
        http: &http,
        server: &server,
        key: Some(&key_a),
    };
    let b = As {
        http: &http,
        server: &server,
        key: Some(&key_b),
    };
    let job = json!({"track": long_track(5)});
    assert_eq!(a.post("/v1/jobs", &job).await.0, 202);
    assert_eq!(a.post("/v1/jobs", &job).await.0, 202);
    let r = a
        .request(reqwest::Method::POST, "/v1/jobs")
        .json(&job)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 429);
    assert!(r.headers().contains_key("retry-after"));
    let body: Value = r.json().await.unwrap();
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("of this tenant"),
        "{body}"
    );
    assert_eq!(
        b.post("/v1/jobs", &job).await.0,
        202,
        "B's share is its own"
    );

    // A burst of two seconds' worth passes (3/s: 6), then 429 with a wait.
    tokio::time::sleep(Duration::from_millis(2100)).await;
    let mut statuses = Vec::new();
    for _ in 0..8 {
        let r = b
            .request(reqwest::Method::GET, "/v1/jobs")
            .send()
            .await
            .unwrap();
        if r.status() == 429 {
            assert_eq!(r.headers()["retry-after"], "1");
        }
        statuses.push(r.status().as_u16());
    }
    assert!(statuses.iter().take(5).all(|s| *s == 200), "{statuses:?}");
    assert_eq!(*statuses.last().unwrap(), 429, "{statuses:?}");
    assert_eq!(a.get("/v1/jobs").await.0, 200, "A's rate is its own");
    tokio::time::sleep(Duration::from_millis(1100)).await;
    assert_eq!(b.get("/v1/jobs").await.0, 200, "B may go on after the wait");
}

#[tokio::test]
async fn listening_beyond_loopback_needs_a_key_or_consent() {
    let scratch = Scratch::new("exposed");
    let url = scratch.database_url();
    let serve = |extra: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_eapshape"))
            .args([
                "serve",
                "--database-url",
                &url,
                "--http-addr",
                "0.0.0.0:0",
                "--grpc-addr",
                "127.0.0.1:0",
            ])
            .args(extra)
            .output()
            .unwrap()
    };
    let refused = serve(&[]);
    assert!(!refused.status.success());
    let message = String::from_utf8_lossy(&refused.stderr);
    assert!(
        message.contains("no API key") && message.contains("--allow-unauthenticated"),
        "{message}"
    );
    // Consent, or a key, and it starts.
    drop(Server::spawn_on(
        &scratch,
        &url,
        &["--http-addr", "0.0.0.0:0", "--allow-unauthenticated"],
    ));
    new_key(&url, "lab");
    let server = Server::spawn_on(&scratch, &url, &["--http-addr", "0.0.0.0:0"]);
    let r = client().get(server.url("/v1/jobs")).send().await.unwrap();
    assert_eq!(r.status(), 401, "with keys, every request needs one");
}
