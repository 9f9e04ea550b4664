//! Soak benchmark: minutes of mixed traffic from many clients against a
//! real server process, watching that nothing degrades.
//!
//! `cargo bench --bench soak -- [MINUTES] [CLIENTS]` (default 10 and 64)
//! runs the release binary (`eapshape serve`, its own process, so its
//! memory is its own) on SQLite in a temporary file, then on a fresh
//! database of the PostgreSQL server at `EAPSHAPE_TEST_POSTGRES` (default
//! the local trust-auth one), and drives each with CLIENTS concurrent
//! clients over loopback, each looping over a mix of what labs do:
//!
//! - `POST /v1/solve` of the shipped 81-frame track (40 %);
//! - `POST /v1/jobs` of a 300-frame track, then its status until it ends,
//!   then its result as JSON (20 %);
//! - `GET /v1/jobs?limit=20` (15 %);
//! - a finished job's frames as NDJSON (`?from=100&to=200`) (10 %);
//! - gRPC `StreamShapes` of a finished job, every frame (15 %).
//!
//! It prints throughput, p50/p99 latency per kind, every unexpected answer
//! (there should be none), and the server's resident memory sampled every
//! 10 s (it should level off, not grow).
#![allow(missing_docs)]

use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use eapshape::proto::shape_service_client::ShapeServiceClient;
use eapshape::proto::StreamShapesRequest;
use serde_json::{json, Value};
use tokio_stream::StreamExt;

const KINDS: [&str; 5] = ["solve", "job", "list", "ndjson", "stream"];

fn example() -> Value {
    let csv = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/example_taper040/track.csv"
    ))
    .unwrap();
    let t = eapshape::TipTrack::parse(&csv).unwrap();
    json!({"track": {"t": t.times(), "x": t.xs(), "y": t.ys()}})
}

/// A 300-frame bend at 30 fps.
fn job_body() -> Value {
    let (mut t, mut x, mut y) = (Vec::new(), Vec::new(), Vec::new());
    for k in 0..300 {
        let time = k as f64 / 30.0;
        let kappa = -0.04 * (1.0 - (-time / 3.0).exp());
        let (s, c) = (std::f64::consts::FRAC_PI_2 + kappa * 20.0).sin_cos();
        t.push(time);
        if kappa.abs() < 1e-12 {
            x.push(0.0);
            y.push(20.0);
        } else {
            x.push((s - 1.0) / kappa);
            y.push(-c / kappa);
        }
    }
    json!({"track": {"t": t, "x": x, "y": y}})
}

struct Server {
    child: Child,
    http: String,
    grpc: String,
}

impl Server {
    fn start(database_url: &str) -> Self {
        let mut child = Command::new(env!("CARGO_BIN_EXE_eapshape"))
            .args(["serve", "--database-url", database_url])
            .args(["--http-addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0"])
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap();
        let mut line = String::new();
        std::io::BufRead::read_line(
            &mut std::io::BufReader::new(child.stdout.take().unwrap()),
            &mut line,
        )
        .unwrap();
        let field = |key: &str| {
            line.split_whitespace()
                .find_map(|w| w.strip_prefix(key))
                .unwrap_or_else(|| panic!("no {key} in {line:?}"))
                .to_string()
        };
        Self {
            http: format!("http://{}", field("http=")),
            grpc: format!("http://{}", field("grpc=")),
            child,
        }
    }

    fn rss_mb(&self) -> f64 {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.child.id())).unwrap();
        status
            .lines()
            .find_map(|l| l.strip_prefix("VmRSS:"))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
            .unwrap_or(0.0)
            / 1024.0
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[derive(Default)]
struct Tally {
    latencies_ms: [Mutex<Vec<f64>>; 5],
    errors: Mutex<Vec<String>>,
    done: AtomicU64,
}

impl Tally {
    fn record(&self, kind: usize, started: Instant) {
        let ms = started.elapsed().as_secs_f64() * 1e3;
        self.latencies_ms[kind].lock().unwrap().push(ms);
        self.done.fetch_add(1, Ordering::Relaxed);
    }

    fn error(&self, what: String) {
        let mut errors = self.errors.lock().unwrap();
        if errors.len() < 20 {
            eprintln!("unexpected: {what}");
        }
        errors.push(what);
    }
}

async fn client(
    n: usize,
    server: Arc<(String, String)>,
    until: Instant,
    tally: Arc<Tally>,
    finished: Arc<Mutex<Vec<String>>>,
) {
    let http = reqwest::Client::builder()
        .timeout(Duration::from_secs(60))
        .build()
        .unwrap();
    let mut grpc = ShapeServiceClient::connect(server.1.clone())
        .await
        .unwrap()
        .max_decoding_message_size(64 << 20);
    let (solve, job) = (example(), job_body());
    let url = |path: &str| format!("{}{path}", server.0);
    let mut turn = n;
    while Instant::now() < until {
        turn += 1;
        // Every residue of 20 in turn: 8 solves, 4 jobs, 3 listings, 2
        // NDJSON reads and 3 streams in 20 operations (reads need a
        // finished job; until there is one, they submit).
        let last = finished.lock().unwrap().last().cloned();
        let kind: u8 = match (turn * 7 % 20, &last) {
            (0..=7, _) => 0,
            (8..=11, _) | (15.., None) => 1,
            (12..=14, _) => 2,
            (15..=16, Some(_)) => 3,
            _ => 4,
        };
        let started = Instant::now();
        match (kind, last) {
            (0, _) => match read_ok(http.post(url("/v1/solve")).json(&solve).send().await).await {
                Ok(_) => tally.record(0, started),
                Err(e) => tally.error(format!("solve: {e}")),
            },
            (1, _) | (3.., None) => {
                let id = match http.post(url("/v1/jobs")).json(&job).send().await {
                    Ok(r) if r.status() == 202 => {
                        let v: Value = r.json().await.unwrap();
                        v["id"].as_str().unwrap().to_string()
                    }
                    Ok(r) => {
                        tally.error(format!("submit: {}", r.status()));
                        continue;
                    }
                    Err(e) => {
                        tally.error(format!("submit: {e}"));
                        continue;
                    }
                };
                loop {
                    let status = match http.get(url(&format!("/v1/jobs/{id}"))).send().await {
                        Ok(r) => r.json::<Value>().await.unwrap()["status"].clone(),
                        Err(e) => {
                            tally.error(format!("status: {e}"));
                            break;
                        }
                    };
                    if status == "succeeded" {
                        let r = http.get(url(&format!("/v1/jobs/{id}/result"))).send().await;
                        match read_ok(r).await {
                            Ok(_) => {
                                tally.record(1, started);
                                finished.lock().unwrap().push(id.clone());
                            }
                            Err(e) => tally.error(format!("result: {e}")),
                        }
                        break;
                    }
                    if status != "queued" && status != "running" {
                        tally.error(format!("job {id} ended {status}"));
                        break;
                    }
                    tokio::time::sleep(Duration::from_millis(20)).await;
                }
            }
            (2, _) => match read_ok(http.get(url("/v1/jobs?limit=20")).send().await).await {
                Ok(_) => tally.record(2, started),
                Err(e) => tally.error(format!("list: {e}")),
            },
            (3, Some(id)) => {
                let r = http
                    .get(url(&format!("/v1/jobs/{id}/result?from=100&to=200")))
                    .header("accept", "application/x-ndjson")
                    .send()
                    .await;
                match read_ok(r).await {
                    Ok(body) => match body.iter().filter(|b| **b == b'\n').count() {
                        101 => tally.record(3, started),
                        n => tally.error(format!("ndjson: {n} lines")),
                    },
                    Err(e) => tally.error(format!("ndjson: {e}")),
                }
            }
            (_, Some(id)) => match grpc.stream_shapes(StreamShapesRequest { id }).await {
                Ok(stream) => {
                    let mut stream = stream.into_inner();
                    let mut frames = 0;
                    let mut failed = None;
                    while let Some(item) = stream.next().await {
                        match item {
                            Ok(_) => frames += 1,
                            Err(e) => failed = Some(e),
                        }
                    }
                    match failed {
                        None if frames == 300 => tally.record(4, started),
                        None => tally.error(format!("stream: {frames} frames")),
                        Some(e) => tally.error(format!("stream: {e}")),
                    }
                }
                Err(e) => tally.error(format!("stream: {e}")),
            },
        }
    }
}

/// A 200 answer read to its end, or what went wrong.
async fn read_ok(r: reqwest::Result<reqwest::Response>) -> Result<Vec<u8>, String> {
    let r = r.map_err(|e| e.to_string())?;
    let status = r.status();
    let body = r.bytes().await.map_err(|e| e.to_string())?;
    if status == 200 {
        Ok(body.to_vec())
    } else {
        let text = String::from_utf8_lossy(&body[..body.len().min(200)]).into_owned();
        Err(format!("{status}: {text}"))
    }
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

async fn soak(backend: &str, database_url: &str, minutes: f64, clients: usize) {
    let server = Server::start(database_url);
    let addresses = Arc::new((server.http.clone(), server.grpc.clone()));
    let tally = Arc::new(Tally::default());
    let finished = Arc::new(Mutex::new(Vec::new()));
    let started = Instant::now();
    let until = started + Duration::from_secs_f64(minutes * 60.0);
    let tasks: Vec<_> = (0..clients)
        .map(|n| {
            tokio::spawn(client(
                n,
                addresses.clone(),
                until,
                tally.clone(),
                finished.clone(),
            ))
        })
        .collect();
    let mut rss = vec![(0.0, server.rss_mb())];
    while Instant::now() < until {
        tokio::time::sleep(Duration::from_secs(10)).await;
        rss.push((started.elapsed().as_secs_f64(), server.rss_mb()));
    }
    for t in tasks {
        let _ = t.await;
    }
    let seconds = started.elapsed().as_secs_f64();
    let errors = tally.errors.lock().unwrap().len();
    println!(
        "\n{backend}: {clients} clients, {:.1} min, {} operations ({:.0}/s), {errors} unexpected answers",
        seconds / 60.0,
        tally.done.load(Ordering::Relaxed),
        tally.done.load(Ordering::Relaxed) as f64 / seconds
    );
    println!("| operation | count | per s | p50 ms | p99 ms |");
    println!("| --- | --- | --- | --- | --- |");
    for (k, kind) in KINDS.iter().enumerate() {
        let mut l = tally.latencies_ms[k].lock().unwrap().clone();
        l.sort_by(f64::total_cmp);
        println!(
            "| {kind} | {} | {:.1} | {:.1} | {:.1} |",
            l.len(),
            l.len() as f64 / seconds,
            percentile(&l, 0.5),
            percentile(&l, 0.99)
        );
    }
    let at = |frac: f64| rss[((rss.len() - 1) as f64 * frac).round() as usize];
    let max = rss.iter().map(|r| r.1).fold(0.0, f64::max);
    println!(
        "server RSS MB at start {:.0}, 25 % {:.0}, 50 % {:.0}, 75 % {:.0}, end {:.0}; max {max:.0}",
        at(0.0).1,
        at(0.25).1,
        at(0.5).1,
        at(0.75).1,
        at(1.0).1
    );
}

fn main() {
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with("--"))
        .collect();
    let minutes: f64 = args.first().and_then(|a| a.parse().ok()).unwrap_or(10.0);
    let clients: usize = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(64);
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    runtime.block_on(async {
        let dir = std::env::temp_dir().join(format!("eapshape-soak-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let sqlite = format!("sqlite://{}", dir.join("soak.db").display());
        soak("SQLite", &sqlite, minutes, clients).await;
        let _ = std::fs::remove_dir_all(&dir);

        let admin = std::env::var("EAPSHAPE_TEST_POSTGRES")
            .unwrap_or_else(|_| "postgres://postgres@127.0.0.1:5432/test".to_string());
        sqlx::any::install_default_drivers();
        let name = format!("eapshape_soak_{}", std::process::id());
        let pool = sqlx::AnyPool::connect(&admin).await.unwrap();
        sqlx::raw_sql(sqlx::AssertSqlSafe(format!("CREATE DATABASE {name}")))
            .execute(&pool)
            .await
            .unwrap();
        let base = admin.rsplit_once('/').map_or(admin.as_str(), |(b, _)| b);
        soak("PostgreSQL", &format!("{base}/{name}"), minutes, clients).await;
        let _ = sqlx::raw_sql(sqlx::AssertSqlSafe(format!(
            "DROP DATABASE IF EXISTS {name} WITH (FORCE)"
        )))
        .execute(&pool)
        .await;
    });
}
