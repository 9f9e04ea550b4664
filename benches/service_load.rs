//! Load benchmark of `POST /v1/solve` with the shipped 81-frame track:
//! `cargo bench --bench service_load`.
//!
//! Builds the real application in this process ([`eapshape::server::App`]:
//! SQLite in a temporary file, ephemeral ports), then drives it over loopback with
//! 1, 16 and 64 concurrent keep-alive clients for a fixed time each and
//! reports requests/s and p50/p99 latency, for JSON answers and for
//! protobuf answers (`Accept: application/x-protobuf`). In the same run it
//! measures the raw throughput of the same work without HTTP — parse the
//! same JSON body, solve, build the report, encode it (JSON, or protobuf) —
//! on as many threads as the server solves with, and prints the service's
//! throughput as a ratio of it. The load generator shares the machine's
//! cores with the server, so the ratio is a lower bound of what a remote
//! client would see.
#![allow(missing_docs)]

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use eapshape::config::ServeConfig;
use eapshape::server::App;
use eapshape::service::solve_resolved;
use eapshape::service::spec::{resolve, JobSpec};

const WINDOW: Duration = Duration::from_secs(4);

fn body() -> String {
    let csv = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/example_taper040/track.csv"
    ))
    .unwrap();
    let t = eapshape::TipTrack::parse(&csv).unwrap();
    serde_json::json!({"track": {"t": t.times(), "x": t.xs(), "y": t.ys()}}).to_string()
}

/// Requests/s of the raw work on `threads` threads.
fn raw(body: &str, threads: usize, protobuf: bool) -> f64 {
    let stop = Arc::new(AtomicBool::new(false));
    let started = Instant::now();
    let handles: Vec<_> = (0..threads)
        .map(|_| {
            let (stop, body) = (stop.clone(), body.to_string());
            std::thread::spawn(move || {
                let mut n = 0u64;
                while !stop.load(Ordering::Relaxed) {
                    let spec: JobSpec = serde_json::from_str(&body).unwrap();
                    let job = resolve(&spec, None, None).unwrap();
                    let report = solve_resolved(&job).unwrap();
                    if protobuf {
                        std::hint::black_box(prost::Message::encode_to_vec(
                            &eapshape::proto::ShapeReport::from(&report),
                        ));
                    } else {
                        std::hint::black_box(serde_json::to_vec(&report).unwrap());
                    }
                    n += 1;
                }
                n
            })
        })
        .collect();
    std::thread::sleep(WINDOW);
    stop.store(true, Ordering::Relaxed);
    let total: u64 = handles.into_iter().map(|h| h.join().unwrap()).sum();
    total as f64 / started.elapsed().as_secs_f64()
}

async fn load(
    url: &str,
    body: &str,
    clients: usize,
    accept: &'static str,
) -> (f64, Duration, Duration) {
    let http = reqwest::Client::builder()
        .pool_max_idle_per_host(clients)
        .build()
        .unwrap();
    let deadline = Instant::now() + WINDOW;
    let started = Instant::now();
    let tasks: Vec<_> = (0..clients)
        .map(|_| {
            let (http, url, body) = (http.clone(), url.to_string(), body.to_string());
            tokio::spawn(async move {
                let mut latencies = Vec::new();
                while Instant::now() < deadline {
                    let t0 = Instant::now();
                    let r = http
                        .post(&url)
                        .header("content-type", "application/json")
                        .header("accept", accept)
                        .body(body.clone())
                        .send()
                        .await
                        .unwrap();
                    assert!(r.status().is_success());
                    std::hint::black_box(r.bytes().await.unwrap());
                    latencies.push(t0.elapsed());
                }
                latencies
            })
        })
        .collect();
    let mut all = Vec::new();
    for t in tasks {
        all.extend(t.await.unwrap());
    }
    let elapsed = started.elapsed().as_secs_f64();
    all.sort();
    let pct = |p: f64| all[((all.len() as f64 * p) as usize).min(all.len() - 1)];
    (all.len() as f64 / elapsed, pct(0.50), pct(0.99))
}

fn main() {
    // `cargo test --benches` runs bench targets with `--bench`-less args;
    // only measure under `cargo bench`.
    if !std::env::args().any(|a| a == "--bench") {
        return;
    }
    let threads = std::thread::available_parallelism().map_or(2, |n| n.get());
    let body = body();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    let dir = std::env::temp_dir().join(format!("eapshape-load-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let url = format!("sqlite://{}", dir.join("load.db").display());
    let config = ServeConfig::from_flags([
        "--database-url",
        &url,
        "--http-addr",
        "127.0.0.1:0",
        "--grpc-addr",
        "127.0.0.1:0",
        "--sync-timeout-s",
        "60",
    ])
    .unwrap();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let (addr, server) = runtime.block_on(async {
        let app = App::build(config).await.unwrap();
        let addr = app.http_addr();
        let server = tokio::spawn(app.run(async {
            let _ = stopped.await;
        }));
        (addr, server)
    });
    let solve_url = format!("http://{addr}/v1/solve");
    for (format, accept, protobuf) in [
        ("JSON", "application/json", false),
        ("protobuf", "application/x-protobuf", true),
    ] {
        let raw_rps = raw(&body, threads, protobuf);
        println!("{format}: raw (parse, solve, report, encode) on {threads} threads: {raw_rps:.0} solves/s");
        for clients in [1, 16, 64] {
            let (rps, p50, p99) = runtime.block_on(load(&solve_url, &body, clients, accept));
            println!(
                "{format}: POST /v1/solve, {clients:>2} clients: {rps:>6.0} req/s ({:>3.0} % of raw), p50 {:.2} ms, p99 {:.2} ms",
                100.0 * rps / raw_rps,
                p50.as_secs_f64() * 1e3,
                p99.as_secs_f64() * 1e3
            );
        }
    }
    let _ = stop.send(());
    runtime.block_on(server).unwrap().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
}
