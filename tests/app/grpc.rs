//! The gRPC API against a real server process: the generated tonic client
//! over a real socket, health and reflection, streaming, and error codes.

use crate::common;
use crate::support;

use eapshape::proto::shape_service_client::ShapeServiceClient;
use eapshape::proto::{self, job_spec::Input};
use support::{client, example_csv, Scratch, Server};
use tokio_stream::StreamExt;
use tonic::transport::Channel;
use tonic::Code;

async fn connect(server: &Server) -> ShapeServiceClient<Channel> {
    ShapeServiceClient::connect(server.grpc.clone())
        .await
        .unwrap()
        .max_decoding_message_size(256 << 20)
}

fn example_track() -> proto::TipTrack {
    let t = eapshape::TipTrack::parse(&example_csv()).unwrap();
    proto::TipTrack {
        t: t.times().to_vec(),
        x: t.xs().to_vec(),
        y: t.ys().to_vec(),
    }
}

/// Submits a job that takes a while: per-frame AngleOPT on its general SQP
/// path on every frame.
async fn submit_slow(grpc: &mut ShapeServiceClient<Channel>, frames: usize) -> proto::Job {
    let spec = proto::JobSpec {
        input: Some(Input::Track(support::long_proto_track(frames))),
        method: "angleopt".into(),
        options_json: r#"{"angleopt": {"fast_path": false}}"#.into(),
        ..Default::default()
    };
    grpc.submit_job(proto::SubmitJobRequest {
        spec: Some(spec),
        idempotency_key: String::new(),
    })
    .await
    .unwrap()
    .into_inner()
}

/// The whole stored result of job `id`, which must be ready.
async fn whole_result(grpc: &mut ShapeServiceClient<Channel>, id: &str) -> proto::ShapeReport {
    grpc.get_result(proto::GetResultRequest {
        id: id.to_string(),
        ..Default::default()
    })
    .await
    .unwrap()
    .into_inner()
}

fn spec(track: proto::TipTrack) -> Option<proto::JobSpec> {
    Some(proto::JobSpec {
        input: Some(Input::Track(track)),
        ..Default::default()
    })
}

#[tokio::test]
async fn grpc_and_http_give_the_same_shapes() {
    let scratch = Scratch::new("grpc-solve");
    let server = Server::start(&scratch, &[]);
    let mut grpc = connect(&server).await;
    let report = grpc
        .solve(proto::SolveRequest {
            spec: spec(example_track()),
        })
        .await
        .unwrap()
        .into_inner();
    let http: eapshape::ShapeReport = client()
        .post(server.url("/v1/solve"))
        .header("content-type", "text/csv")
        .body(example_csv())
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(report, proto::ShapeReport::from(&http));
    assert_eq!(report.frames.len(), 81);
    assert_eq!(report.method, "track");

    // The track method's options travel in options_json, as in the JSON API.
    let given = grpc
        .solve(proto::SolveRequest {
            spec: Some(proto::JobSpec {
                input: Some(Input::Track(example_track())),
                options_json: r#"{"track_options": {"noise_mm": 0.07}}"#.into(),
                ..Default::default()
            }),
        })
        .await
        .unwrap()
        .into_inner();
    let fit = given.track_fit.unwrap();
    assert_eq!((fit.noise_mm, fit.noise_estimated), (0.07, false));
    // What the (noise-free) example's own tips say, beside it.
    let own = fit.tips_noise_mm.unwrap();
    assert!(own < 1e-4, "tips_noise_mm {own}");
    assert_eq!(given.noise_mm, Some(0.07));
    assert_eq!(given.frames[80].joints_sd_mm.len(), 17);
}

#[tokio::test]
async fn jobs_can_be_submitted_watched_streamed_and_fetched() {
    let scratch = Scratch::new("grpc-jobs");
    let server = Server::start(&scratch, &["--workers", "1"]);
    let mut grpc = connect(&server).await;
    let job = grpc
        .submit_job(proto::SubmitJobRequest {
            spec: spec(example_track()),
            idempotency_key: "k1".into(),
        })
        .await
        .unwrap()
        .into_inner();
    // WatchJob: progress until the end.
    let mut watch = grpc
        .watch_job(proto::WatchJobRequest { id: job.id.clone() })
        .await
        .unwrap()
        .into_inner();
    let mut seen = Vec::new();
    while let Some(update) = watch.next().await {
        seen.push(update.unwrap());
    }
    let last = seen.last().unwrap();
    assert_eq!(last.status, "succeeded");
    assert_eq!(last.progress.unwrap().done, 81);
    // The same key again: the same job.
    let again = grpc
        .submit_job(proto::SubmitJobRequest {
            spec: spec(example_track()),
            idempotency_key: "k1".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(again.id, job.id);
    // A finished job streams all its frames, with rates.
    let frames: Vec<proto::Frame> = grpc
        .stream_shapes(proto::StreamShapesRequest { id: job.id.clone() })
        .await
        .unwrap()
        .into_inner()
        .map(|f| f.unwrap())
        .collect()
        .await;
    let result = whole_result(&mut grpc, &job.id).await;
    assert_eq!(frames, result.frames);
    let listed = grpc
        .list_jobs(proto::ListJobsRequest {
            status: "succeeded".into(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(listed.jobs.len(), 1);
}

#[tokio::test]
async fn a_running_job_streams_its_frames_as_they_are_solved() {
    let scratch = Scratch::new("grpc-live");
    let server = Server::start(&scratch, &["--workers", "1"]);
    let mut grpc = connect(&server).await;
    let job = submit_slow(&mut grpc, 400).await;
    let mut stream = grpc
        .stream_shapes(proto::StreamShapesRequest { id: job.id.clone() })
        .await
        .unwrap()
        .into_inner();
    let mut frames = Vec::new();
    let mut live_frames = 0;
    while let Some(f) = stream.next().await {
        let f = f.unwrap();
        assert_eq!(
            f.index as usize,
            frames.len(),
            "frames arrive in order, once each"
        );
        if f.angular_velocity.is_empty() {
            live_frames += 1;
            assert_eq!(f.angles.len(), 16);
            assert_eq!(f.joints.len(), 17);
        }
        frames.push(f);
    }
    assert_eq!(frames.len(), 400);
    assert!(live_frames > 0, "no frame was streamed while the job ran");
    // Live frames carry the same shapes as the final result.
    let result = whole_result(&mut grpc, &job.id).await;
    for (a, b) in frames.iter().zip(&result.frames) {
        assert_eq!(a.angles, b.angles);
        assert_eq!(a.joints, b.joints);
    }
}

#[tokio::test]
async fn actuators_calibrations_and_errors_map_to_grpc_codes() {
    let scratch = Scratch::new("grpc-model");
    let server = Server::start(&scratch, &["--max-sync-frames", "100"]);
    let mut grpc = connect(&server).await;
    let actuator = grpc
        .create_actuator(proto::CreateActuatorRequest {
            name: "PPy #3".into(),
            length_mm: 20.0,
            width_mm: 3.0,
            thickness_mm: 0.17,
            links: Some(16),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    let got = grpc
        .get_actuator(proto::GetActuatorRequest {
            id: actuator.id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(got, actuator);
    let t: Vec<f64> = (0..81).map(|k| k as f64 * 0.5).collect();
    let calibrations = [0.25, 0.5, 1.0]
        .iter()
        .map(|v| {
            let track = common::step_response(*v, &t, 20.0);
            proto::Calibration {
                voltage: *v,
                track: Some(proto::TipTrack {
                    t: track.times().to_vec(),
                    x: track.xs().to_vec(),
                    y: track.ys().to_vec(),
                }),
            }
        })
        .collect();
    let schedule = proto::JobSpec {
        input: Some(Input::Schedule(proto::VoltageSchedule {
            steps: vec![proto::VoltageStep {
                t_s: 0.0,
                voltage: 0.6,
            }],
            duration_s: Some(20.0),
            rate_hz: Some(2.0),
            ..Default::default()
        })),
        actuator_id: actuator.id.clone(),
        ..Default::default()
    };
    let e = grpc
        .solve(proto::SolveRequest {
            spec: Some(schedule.clone()),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition, "{e}");
    let model = grpc
        .calibrate(proto::CalibrateRequest {
            actuator_id: actuator.id.clone(),
            calibrations,
            start_at_neutral: true,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(model.version, 1);
    assert_eq!(model.steps.len(), 3);
    assert_eq!(
        grpc.get_model(proto::GetModelRequest {
            actuator_id: actuator.id.clone()
        })
        .await
        .unwrap()
        .into_inner(),
        model
    );
    let predicted = grpc
        .solve(proto::SolveRequest {
            spec: Some(schedule),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(predicted.frames.len(), 41);

    let code =
        |r: Result<tonic::Response<proto::ShapeReport>, tonic::Status>| r.unwrap_err().code();
    let bad_track = proto::TipTrack {
        t: vec![0.0, 1.0],
        x: vec![0.0],
        y: vec![20.0, 20.0],
    };
    assert_eq!(
        code(
            grpc.solve(proto::SolveRequest {
                spec: spec(bad_track)
            })
            .await
        ),
        Code::InvalidArgument
    );
    let e = grpc
        .solve(proto::SolveRequest {
            spec: Some(proto::JobSpec {
                method: "magic".into(),
                ..spec(example_track()).unwrap()
            }),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("method: unknown method"), "{e}");
    let long = support::long_proto_track(101);
    assert_eq!(
        code(grpc.solve(proto::SolveRequest { spec: spec(long) }).await),
        Code::ResourceExhausted
    );
    assert_eq!(
        grpc.get_job(proto::GetJobRequest { id: "nope".into() })
            .await
            .unwrap_err()
            .code(),
        Code::NotFound
    );
    assert_eq!(
        grpc.get_model(proto::GetModelRequest {
            actuator_id: "nope".into()
        })
        .await
        .unwrap_err()
        .code(),
        Code::NotFound
    );
    let e = grpc
        .solve(proto::SolveRequest {
            spec: Some(proto::JobSpec {
                options_json: "{not json".into(),
                ..spec(example_track()).unwrap()
            }),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().starts_with("options_json:"), "{e}");
    // An error inside options_json names its whole path.
    let e = grpc
        .solve(proto::SolveRequest {
            spec: Some(proto::JobSpec {
                options_json: r#"{"angleopt": {"tip_tolerance_mm": "big"}}"#.into(),
                ..spec(example_track()).unwrap()
            }),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(
        e.message()
            .starts_with("options_json.angleopt.tip_tolerance_mm:"),
        "{e}"
    );
    // Messages speak to gRPC clients too, and an empty id is named.
    let e = grpc
        .solve(proto::SolveRequest {
            spec: spec(support::long_proto_track(101)),
        })
        .await
        .unwrap_err();
    assert!(e.message().contains("gRPC SubmitJob"), "{e}");
    let e = grpc
        .get_job(proto::GetJobRequest { id: String::new() })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert_eq!(e.message(), "id: the job id is empty");
}

#[tokio::test]
async fn a_result_not_ready_is_a_failed_precondition() {
    let scratch = Scratch::new("grpc-pending");
    let server = Server::start(&scratch, &["--workers", "1"]);
    let mut grpc = connect(&server).await;
    let job = submit_slow(&mut grpc, 3000).await;
    let e = grpc
        .get_result(proto::GetResultRequest {
            id: job.id.clone(),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition, "{e}");
    let cancelled = grpc
        .cancel_job(proto::CancelJobRequest { id: job.id.clone() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(cancelled.status, "cancelled");
    assert_eq!(
        grpc.cancel_job(proto::CancelJobRequest { id: job.id })
            .await
            .unwrap_err()
            .code(),
        Code::FailedPrecondition
    );
}

#[tokio::test]
async fn health_and_reflection_answer() {
    use tonic_health::pb::health_check_response::ServingStatus;
    use tonic_health::pb::health_client::HealthClient;
    use tonic_health::pb::HealthCheckRequest;

    let scratch = Scratch::new("grpc-health");
    let server = Server::start(&scratch, &[]);
    let channel = Channel::from_shared(server.grpc.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = HealthClient::new(channel.clone());
    for service in ["", "eapshape.v1.ShapeService"] {
        let r = health
            .check(HealthCheckRequest {
                service: service.into(),
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(r.status, ServingStatus::Serving as i32, "{service:?}");
    }
    // Both reflection versions list the services: v1 (grpcurl) and v1alpha
    // (Python's grpcio-reflection, grpc_cli).
    macro_rules! listed_services {
        ($pb:ident) => {{
            use tonic_reflection::pb::$pb::server_reflection_client::ServerReflectionClient;
            use tonic_reflection::pb::$pb::server_reflection_request::MessageRequest;
            use tonic_reflection::pb::$pb::server_reflection_response::MessageResponse;
            use tonic_reflection::pb::$pb::ServerReflectionRequest;
            let request = ServerReflectionRequest {
                host: String::new(),
                message_request: Some(MessageRequest::ListServices(String::new())),
            };
            let mut responses = ServerReflectionClient::new(channel.clone())
                .server_reflection_info(tokio_stream::iter(vec![request]))
                .await
                .unwrap()
                .into_inner();
            let response = responses.next().await.unwrap().unwrap();
            let Some(MessageResponse::ListServicesResponse(list)) = response.message_response
            else {
                panic!("unexpected reflection answer: {response:?}");
            };
            list.service
                .into_iter()
                .map(|s| s.name)
                .collect::<Vec<String>>()
        }};
    }
    for names in [listed_services!(v1), listed_services!(v1alpha)] {
        for expected in ["eapshape.v1.ShapeService", "grpc.health.v1.Health"] {
            assert!(names.iter().any(|n| n == expected), "{names:?}");
        }
    }
}

#[tokio::test]
async fn shutdown_ends_open_watches_instead_of_waiting_on_them() {
    let scratch = Scratch::new("grpc-shutdown");
    let mut server = Server::spawn(&scratch, &["--workers", "1", "--grace-s", "60"]);
    let mut grpc = connect(&server).await;
    let running = submit_slow(&mut grpc, 300).await;
    let queued = submit_slow(&mut grpc, 300).await;
    // Watch the queued job: it will not run before the restart.
    let mut watch = grpc
        .watch_job(proto::WatchJobRequest {
            id: queued.id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(watch.next().await.unwrap().unwrap().status, "queued");
    // Wait for the exit on a blocking thread: the client's connection is
    // driven by this test's runtime and must keep running meanwhile.
    let (mut server, status) = tokio::task::spawn_blocking(move || {
        let status = server.terminate();
        (server, status)
    })
    .await
    .unwrap();
    assert!(status.success(), "exit {status:?}");
    let mut ended = None;
    while let Some(item) = watch.next().await {
        if let Err(e) = item {
            ended = Some(e.code());
            break;
        }
    }
    assert!(matches!(ended, None | Some(Code::Unavailable)), "{ended:?}");
    // The running job finished within the grace period; the queued one
    // stayed queued (an API-only replica shows it), then runs on restart.
    drop(server.child_for_restart());
    let api_only = Server::start(&scratch, &["--workers", "0"]);
    let mut grpc = connect(&api_only).await;
    let waiting = grpc
        .get_job(proto::GetJobRequest {
            id: queued.id.clone(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(waiting.status, "queued");
    drop(api_only);
    let server = Server::start(&scratch, &["--workers", "1"]);
    let mut grpc = connect(&server).await;
    let first = grpc
        .get_job(proto::GetJobRequest { id: running.id })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(first.status, "succeeded");
    let mut watch = grpc
        .watch_job(proto::WatchJobRequest { id: queued.id })
        .await
        .unwrap()
        .into_inner();
    let mut last = None;
    while let Some(j) = watch.next().await {
        last = Some(j.unwrap());
    }
    assert_eq!(last.unwrap().status, "succeeded");
}

/// An arc curling clockwise to 4.5 rad (20 mm, 2 fps, noise-free): its
/// tips, and each frame's true last-chord deflection on 16 links.
fn curling_arc() -> (proto::TipTrack, Vec<f64>) {
    let (mut track, mut deflection) = (proto::TipTrack::default(), Vec::new());
    for k in 0..=60 {
        let t = k as f64 / 2.0;
        let kappa = -4.5 / 20.0 * (1.0 - (-t / 6.0).exp());
        let (s, c) = (std::f64::consts::FRAC_PI_2 + kappa * 20.0).sin_cos();
        let (x, y) = if k == 0 {
            (0.0, 20.0)
        } else {
            ((s - 1.0) / kappa, -c / kappa)
        };
        track.t.push(t);
        track.x.push(x);
        track.y.push(y);
        // The last link's chord turns as the arc does halfway along it.
        deflection.push(-kappa * 20.0 * (15.5 / 16.0));
    }
    (track, deflection)
}

/// A frame held at the tip-deflection bound says so the same way through
/// gRPC and HTTP, and through storage: status `at_max_deflection` on
/// exactly the frames curled past the bound (π by default), counted in
/// `status_counts`; none with the bound raised to 2π.
#[tokio::test]
async fn frames_held_at_the_deflection_bound_say_so_on_both_front_ends() {
    let scratch = Scratch::new("grpc-bound");
    let server = Server::start(&scratch, &[]);
    let mut grpc = connect(&server).await;
    let (track, deflection) = curling_arc();
    let job = grpc
        .submit_job(proto::SubmitJobRequest {
            spec: spec(track.clone()),
            idempotency_key: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    let http = client();
    let done = support::wait_final(&http, &server, &job.id).await;
    assert_eq!(done["status"], "succeeded");
    let result = whole_result(&mut grpc, &job.id).await;
    let json = support::get_json(&http, &server, &format!("/v1/jobs/{}/result", job.id)).await;
    assert_eq!(result.frames.len(), 61);
    let mut held = 0;
    for (k, (f, j)) in result
        .frames
        .iter()
        .zip(json["frames"].as_array().unwrap())
        .enumerate()
    {
        let at_bound = f.status == proto::FrameStatus::AtMaxDeflection as i32;
        assert_eq!(j["status"] == "at_max_deflection", at_bound, "frame {k}");
        let d = deflection[k];
        if d > std::f64::consts::PI + 0.05 {
            assert!(at_bound, "frame {k}, curled {d:.3} rad: {}", j["status"]);
        } else if d < std::f64::consts::PI - 0.05 {
            assert_eq!(j["status"], "ok", "frame {k}, curled {d:.3} rad");
        }
        held += usize::from(at_bound);
    }
    assert!(held >= 40, "{held} frames at the bound");
    let counts = result.status_counts.unwrap();
    assert_eq!(counts.at_max_deflection, held as u64);
    assert_eq!(json["status_counts"]["at_max_deflection"], held);
    // The shapes picture marks them, with their own legend entry.
    let picture = support::get_text(
        &http,
        &server,
        &format!("/v1/jobs/{}/plots/shapes.svg", job.id),
    )
    .await;
    assert!(picture.contains("at the tip-deflection bound"));

    // Raised to a full turn, every frame is shaped by its tip alone.
    let raised = grpc
        .solve(proto::SolveRequest {
            spec: Some(proto::JobSpec {
                input: Some(Input::Track(track)),
                options_json: r#"{"angleopt": {"max_tip_deflection_rad": 6.283185307179586}}"#
                    .into(),
                ..Default::default()
            }),
        })
        .await
        .unwrap()
        .into_inner();
    let counts = raised.status_counts.unwrap();
    assert_eq!((counts.ok, counts.at_max_deflection), (61, 0));
}
