//! Results read in ranges and streamed, against a real server: every way
//! of reading a stored result (the streamed JSON document, `?from=&to=`
//! ranges, NDJSON, protobuf, gRPC `GetResult` ranges) gives exactly the
//! frames of the same track solved directly and reported whole in memory
//! (`POST /v1/solve`, which stores nothing); and a million-frame job is
//! read in pieces while the server's memory stays flat.

use std::time::{Duration, Instant};

use crate::support;

use eapshape::proto::shape_service_client::ShapeServiceClient;
use eapshape::proto::{self, FrameStatus};
use prost::Message;
use serde_json::{json, Value};
use support::{
    client, long_track, post_json, submit_json, wait_final, wait_final_within, Scratch, Server,
};
use tonic::Code;

async fn get(
    http: &reqwest::Client,
    server: &Server,
    path: &str,
    accept: &str,
) -> reqwest::Response {
    http.get(server.url(path))
        .header("accept", accept)
        .send()
        .await
        .unwrap()
}

async fn error_field(http: &reqwest::Client, server: &Server, path: &str) -> (u16, Value) {
    let r = get(http, server, path, "application/json").await;
    let status = r.status().as_u16();
    (status, r.json::<Value>().await.unwrap()["error"].clone())
}

#[tokio::test]
async fn every_way_of_reading_a_result_gives_the_whole_reports_frames() {
    let scratch = Scratch::new("results");
    let server = Server::start(&scratch, &["--max-sync-frames", "3000"]);
    let http = client();
    // Three stored chunks (1,024 frames each), the last one short; the
    // default method, `track`, so every per-frame field is there (the fit's
    // parameters and joint SDs too).
    let frames = 2_600;
    let body = json!({"track": long_track(frames)});

    // The truth: the same track solved directly and reported whole.
    let r = post_json(&http, &server, "/v1/solve", &body).await;
    assert_eq!(r.status(), 200);
    let direct = r.bytes().await.unwrap();
    let whole: Value = serde_json::from_slice(&direct).unwrap();
    let whole_frames = whole["frames"].as_array().unwrap();
    assert_eq!(whole_frames.len(), frames);
    assert_eq!(whole["method"], "track");

    let id = submit_json(&http, &server, &body).await;
    assert_eq!(wait_final(&http, &server, &id).await["status"], "succeeded");
    let path = format!("/v1/jobs/{id}/result");

    // The streamed document is the whole report, byte for byte.
    let r = get(&http, &server, &path, "application/json").await;
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "application/json");
    let streamed = r.bytes().await.unwrap();
    assert!(
        streamed == direct,
        "streamed JSON differs from the report built whole"
    );

    // Ranges: inside a chunk, across chunk boundaries (where the rates need
    // frames of the neighbouring chunk), at both ends, cut at the end.
    let summary = |v: &Value| {
        let mut v = v.clone();
        v.as_object_mut().unwrap().remove("frames");
        v
    };
    for (query, expect) in [
        ("?from=0&to=3", 0..3),
        ("?from=500&to=510", 500..510),
        ("?from=1020&to=1030", 1020..1030),
        ("?from=1023&to=2049", 1023..2049),
        ("?from=2597", 2597..2600),
        ("?to=2", 0..2),
        ("?from=2590&to=999999", 2590..2600),
    ] {
        let r = get(
            &http,
            &server,
            &format!("{path}{query}"),
            "application/json",
        )
        .await;
        assert_eq!(r.status(), 200, "{query}");
        let part: Value = r.json().await.unwrap();
        assert_eq!(
            summary(&part),
            summary(&whole),
            "{query}: the whole track's summary"
        );
        assert_eq!(
            part["frames"].as_array().unwrap().as_slice(),
            &whole_frames[expect.clone()],
            "{query}"
        );
    }

    // NDJSON: a summary line, then a line per frame with its index.
    let r = get(
        &http,
        &server,
        &format!("{path}?from=1000&to=1100"),
        "application/x-ndjson",
    )
    .await;
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "application/x-ndjson");
    let text = r.text().await.unwrap();
    let mut lines = text
        .lines()
        .map(|l| serde_json::from_str::<Value>(l).unwrap());
    let head = lines.next().unwrap();
    assert_eq!(
        (
            head["frames_total"].as_u64(),
            head["from"].as_u64(),
            head["to"].as_u64()
        ),
        (Some(2600), Some(1000), Some(1100))
    );
    assert_eq!(head["rms"], whole["rms"]);
    assert_eq!(head["track_fit"], whole["track_fit"]);
    let mut count = 0;
    for (k, mut line) in lines.enumerate() {
        let index = line.as_object_mut().unwrap().remove("index").unwrap();
        assert_eq!(index, 1000 + k);
        assert_eq!(line, whole_frames[1000 + k], "frame {index}");
        count += 1;
    }
    assert_eq!(count, 100);

    // Protobuf: a range's frames keep their indices in the whole track.
    let r = get(
        &http,
        &server,
        &format!("{path}?from=1020&to=1030"),
        "application/x-protobuf",
    )
    .await;
    assert_eq!(r.status(), 200);
    let report = proto::ShapeReport::decode(r.bytes().await.unwrap()).unwrap();
    assert_eq!(report.frames.len(), 10);
    for f in &report.frames {
        let k = f.index as usize;
        let truth = &whole_frames[k];
        assert_eq!(
            f.tip.as_ref().unwrap().x,
            truth["tip"][0].as_f64().unwrap(),
            "frame {k}"
        );
        assert_eq!(
            f.angular_velocity,
            serde_json::from_value::<Vec<f64>>(truth["angular_velocity"].clone()).unwrap()
        );
    }
    assert_eq!(report.frames[0].index, 1020);

    // gRPC GetResult, likewise.
    let mut grpc = ShapeServiceClient::connect(server.grpc.clone())
        .await
        .unwrap()
        .max_decoding_message_size(64 << 20);
    let report = grpc
        .get_result(proto::GetResultRequest {
            id: id.clone(),
            from_frame: Some(2590),
            to_frame: None,
        })
        .await
        .unwrap()
        .into_inner();
    let indices: Vec<u64> = report.frames.iter().map(|f| f.index).collect();
    assert_eq!(indices, (2590..2600).collect::<Vec<u64>>());
    assert_eq!(report.rms.unwrap().x, whole["rms"]["x"].as_f64().unwrap());
    let empty = grpc
        .get_result(proto::GetResultRequest {
            id: id.clone(),
            from_frame: Some(10),
            to_frame: Some(10),
        })
        .await
        .unwrap()
        .into_inner();
    assert!(empty.frames.is_empty());

    // Ranges read like slices: past the end or backwards, no frames (a
    // pager stops at its first empty page); what is not a frame number
    // names its parameter.
    for query in [
        "?from=2600",
        "?from=9999&to=10000",
        "?from=5&to=5",
        "?from=9&to=2",
    ] {
        let r = get(
            &http,
            &server,
            &format!("{path}{query}"),
            "application/json",
        )
        .await;
        assert_eq!(r.status(), 200, "{query}");
        let part: Value = r.json().await.unwrap();
        assert!(part["frames"].as_array().unwrap().is_empty(), "{query}");
        assert_eq!(summary(&part), summary(&whole), "{query}");
    }
    let text = get(
        &http,
        &server,
        &format!("{path}?from=2600"),
        "application/x-ndjson",
    )
    .await
    .text()
    .await
    .unwrap();
    assert_eq!(text.lines().count(), 1, "the summary line alone");
    for (query, field, words) in [
        ("?to=abc", "to", "invalid digit"),
        ("?from=-1", "from", "invalid digit"),
        ("?frames=3", "frames", "unknown field"),
    ] {
        let (status, error) = error_field(&http, &server, &format!("{path}{query}")).await;
        assert_eq!(status, 400, "{query}: {error}");
        assert_eq!(error["field"], field, "{query}: {error}");
        assert!(
            error["message"].as_str().unwrap().contains(words),
            "{query}: {error}"
        );
    }
    // An Accept the route cannot answer in.
    let r = get(&http, &server, &path, "text/html").await;
    assert_eq!(r.status(), 406);
}

/// Peak and current resident memory of a process, MB (`/proc`).
fn memory_mb(pid: u32) -> (f64, f64) {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let field = |name: &str| {
        status
            .lines()
            .find_map(|l| l.strip_prefix(name))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
            .unwrap_or_else(|| panic!("{name} in /proc/{pid}/status"))
            / 1024.0
    };
    (field("VmHWM:"), field("VmRSS:"))
}

/// Starts a new peak-memory reading for a process (`clear_refs` 5).
fn reset_peak(pid: u32) {
    std::fs::write(format!("/proc/{pid}/clear_refs"), "5").unwrap();
}

#[tokio::test]
async fn a_million_frame_job_is_read_in_pieces_with_flat_memory() {
    let scratch = Scratch::new("million");
    let mut server = Server::spawn(
        &scratch,
        &["--workers", "1", "--max-body-bytes", "134217728"],
    );
    let http = client();
    // A steady bend, sampled every 10 ms: a CSV of a million rows, solved
    // on a two-link chain in closed form, a few operations a frame (the
    // storage and the reading are under test here, not a solver; in a debug
    // build on a loaded machine a 16-link solve of a million frames takes
    // minutes). `bench/big_result.py` measures 16 links, release.
    let frames = 1_000_000;
    let mut csv = String::from("t,x,y\n");
    for k in 0..frames {
        let kappa = -0.04 * (k as f64 / frames as f64 * 6.0).sin();
        let (s, c) = (std::f64::consts::FRAC_PI_2 + kappa * 20.0).sin_cos();
        let (x, y) = if kappa.abs() < 1e-9 {
            (0.0, 20.0)
        } else {
            ((s - 1.0) / kappa, -c / kappa)
        };
        csv.push_str(&format!("{:.2},{x:.5},{y:.5}\n", k as f64 * 0.01));
    }
    let started = Instant::now();
    let r = http
        .post(server.url("/v1/jobs?method=analytic2&links=2"))
        .header("content-type", "text/csv")
        .body(csv)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202, "{}", r.text().await.unwrap());
    let id = r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    // A hang guard, not a speed target: in a debug build on this 2-core
    // machine the job has taken from about a minute to, by its progress,
    // some 220 s (54 % done when the common 120 s limit ran out in one
    // CI run).
    let job = wait_final_within(&http, &server, &id, Duration::from_secs(900)).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    eprintln!(
        "1M frames: submitted and solved in {:.1} s",
        started.elapsed().as_secs_f64()
    );

    let pid = server.pid();
    reset_peak(pid);
    let (_, before) = memory_mb(pid);
    let path = format!("/v1/jobs/{id}/result");
    let started = Instant::now();
    // Pieces from the start, the middle (across a chunk boundary) and the
    // end, JSON and protobuf.
    for (from, to) in [(0, 5_000), (499_000, 504_000), (995_000, 1_000_000)] {
        let r = get(
            &http,
            &server,
            &format!("{path}?from={from}&to={to}"),
            "application/json",
        )
        .await;
        assert_eq!(r.status(), 200);
        let part: Value = r.json().await.unwrap();
        let got = part["frames"].as_array().unwrap();
        assert_eq!(got.len(), to - from);
        let t = got[0]["t"].as_f64().unwrap();
        assert!(
            (t - from as f64 * 0.01).abs() < 1e-9,
            "frame {from} is at t = {t}"
        );
        let counts = part["status_counts"].as_object().unwrap();
        let counted: u64 = counts.values().map(|n| n.as_u64().unwrap()).sum();
        assert_eq!(
            counted as usize, frames,
            "the whole track's summary: {counts:?}"
        );
    }
    let r = get(
        &http,
        &server,
        &format!("{path}?from=250000&to=260000"),
        "application/x-protobuf",
    )
    .await;
    assert_eq!(r.status(), 200);
    let report = proto::ShapeReport::decode(r.bytes().await.unwrap()).unwrap();
    assert_eq!(report.frames.len(), 10_000);
    assert_eq!(report.frames[0].index, 250_000);
    for (k, f) in report.frames.iter().enumerate() {
        let t = (250_000 + k) as f64 * 0.01;
        assert!((f.t - t).abs() < 1e-9, "frame {} at t = {}", f.index, f.t);
        assert_ne!(f.status, FrameStatus::Unspecified as i32);
    }
    // A long range streamed as NDJSON, read as it comes, never held whole.
    let mut r = get(
        &http,
        &server,
        &format!("{path}?from=100000&to=200000"),
        "application/x-ndjson",
    )
    .await;
    assert_eq!(r.status(), 200);
    let (mut lines, mut bytes) = (0usize, 0usize);
    while let Some(chunk) = r.chunk().await.unwrap() {
        lines += chunk.iter().filter(|b| **b == b'\n').count();
        bytes += chunk.len();
    }
    assert_eq!(lines, 100_001, "a summary line and 100,000 frames");
    let (peak, after) = memory_mb(pid);
    eprintln!(
        "1M frames: read 3 × 5,000 (JSON) + 10,000 (protobuf) + 100,000 frames ({:.0} MB NDJSON) in {:.1} s; \
         server RSS {before:.0} MB before, peak {peak:.0} MB, {after:.0} MB after",
        bytes as f64 / 1e6,
        started.elapsed().as_secs_f64()
    );
    // The 100,000-frame range alone is 350 MB of JSON; the whole result
    // would be 3.5 GB, and its stored form decoded at once about 500 MB.
    assert!(
        peak - before < 200.0,
        "reading pieces grew the server from {before:.0} MB to a peak of {peak:.0} MB"
    );

    // Built-whole answers are limited and say how to read a long result.
    let r = get(&http, &server, &path, "application/x-protobuf").await;
    assert_eq!(r.status(), 413);
    let message = r.json::<Value>().await.unwrap()["error"]["message"]
        .as_str()
        .unwrap()
        .to_string();
    assert!(
        message.contains("at most 20000") && message.contains("?from=&to="),
        "{message}"
    );
    let mut grpc = ShapeServiceClient::connect(server.grpc.clone())
        .await
        .unwrap();
    let e = grpc
        .get_result(proto::GetResultRequest {
            id: id.clone(),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert!(e.message().contains("StreamShapes"), "{e:?}");
    server.kill();
}

#[tokio::test]
async fn a_result_stored_whole_by_an_earlier_release_reads_the_same() {
    use eapshape::storage::codec;
    use sqlx::Row;

    let scratch = Scratch::new("results-whole");
    let server = Server::start(&scratch, &[]);
    let http = client();
    let id = submit_json(&http, &server, &json!({"track": long_track(1_500)})).await;
    wait_final(&http, &server, &id).await;
    let path = format!("/v1/jobs/{id}/result");
    let chunked = get(&http, &server, &path, "application/json")
        .await
        .bytes()
        .await
        .unwrap();

    // Rewrite the stored result the way releases before the chunks kept
    // it: one StoredSolution with every frame, no chunks.
    sqlx::any::install_default_drivers();
    let pool = sqlx::AnyPool::connect(&scratch.database_url())
        .await
        .unwrap();
    let header: Vec<u8> = sqlx::query("SELECT body FROM results WHERE job_id = $1")
        .bind(&id)
        .fetch_one(&pool)
        .await
        .unwrap()
        .get("body");
    let bodies: Vec<Vec<u8>> =
        sqlx::query("SELECT body FROM result_chunks WHERE job_id = $1 ORDER BY first_frame")
            .bind(&id)
            .fetch_all(&pool)
            .await
            .unwrap()
            .iter()
            .map(|r| r.get("body"))
            .collect();
    assert_eq!(bodies.len(), 2, "1,500 frames are two chunks");
    let codec::Opened::Chunked { header, .. } = codec::open(codec::FORMAT, &header).unwrap() else {
        panic!("a new result is chunked")
    };
    let solved = codec::decode_window(&header, &bodies, 0..1_500).unwrap();
    sqlx::query("DELETE FROM result_chunks WHERE job_id = $1")
        .bind(&id)
        .execute(&pool)
        .await
        .unwrap();
    sqlx::query("UPDATE results SET format = $1, body = $2 WHERE job_id = $3")
        .bind(codec::WHOLE_FORMAT)
        .bind(codec::encode_whole(&solved))
        .bind(&id)
        .execute(&pool)
        .await
        .unwrap();
    pool.close().await;

    let whole = get(&http, &server, &path, "application/json")
        .await
        .bytes()
        .await
        .unwrap();
    assert!(
        whole == chunked,
        "the same document from a result stored whole"
    );
    let all: Value = serde_json::from_slice(&whole).unwrap();
    let part: Value = get(
        &http,
        &server,
        &format!("{path}?from=1020&to=1030"),
        "application/json",
    )
    .await
    .json()
    .await
    .unwrap();
    assert_eq!(
        part["frames"].as_array().unwrap().as_slice(),
        &all["frames"].as_array().unwrap()[1020..1030]
    );
    let text = get(
        &http,
        &server,
        &format!("{path}?from=1490"),
        "application/x-ndjson",
    )
    .await
    .text()
    .await
    .unwrap();
    assert_eq!(text.lines().count(), 11);
}
