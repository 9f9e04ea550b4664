//! Database outages against a real server process: PostgreSQL stopped and
//! started again under a run of jobs, and a SQLite file whose disk fills
//! up. While the database is away, probes answer at once, requests that
//! need it fail fast with 503 + `Retry-After` (gRPC `UNAVAILABLE`), and
//! nothing accepted is lost; once it is back, every job ends exactly once.
//!
//! The PostgreSQL here is a private server (`initdb` + `pg_ctl` in a
//! scratch folder, on a spare port), not the machine's shared one: the
//! other tests of this binary run beside this one on the shared server,
//! and stopping it would fail them, not test them.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use crate::support;

use eapshape::proto::shape_service_client::ShapeServiceClient;
use eapshape::proto::{self, job_spec::Input};
use serde_json::Value;
use support::{client, get_json, get_text, slow_job, submit_json, wait_final, wait_until};
use support::{Scratch, Server};
use tonic::Code;

/// A PostgreSQL server of the test's own, in a scratch folder.
struct PrivatePostgres {
    bin: PathBuf,
    dir: PathBuf,
    port: u16,
}

impl PrivatePostgres {
    /// `initdb` and start on a free port.
    fn start(scratch: &Scratch) -> Self {
        let bin = std::fs::read_dir("/usr/lib/postgresql")
            .expect("PostgreSQL's server binaries under /usr/lib/postgresql")
            .filter_map(|e| e.ok().map(|e| e.path().join("bin")))
            .find(|b| b.join("pg_ctl").exists())
            .expect("pg_ctl under /usr/lib/postgresql/*/bin");
        let dir = scratch.0.join("pg");
        std::fs::create_dir_all(&dir).unwrap();
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let pg = Self { bin, dir, port };
        if is_root() {
            // PostgreSQL refuses to run as root.
            let ok = Command::new("chown")
                .args(["-R", "postgres:postgres"])
                .arg(&pg.dir)
                .status()
                .unwrap()
                .success();
            assert!(ok, "chown of {} to postgres", pg.dir.display());
        }
        pg.run(
            "initdb",
            &[
                "-D",
                &pg.data(),
                "-U",
                "postgres",
                "-A",
                "trust",
                "--no-sync",
            ],
        );
        pg.up();
        pg
    }

    fn data(&self) -> String {
        self.dir.join("data").display().to_string()
    }

    fn url(&self) -> String {
        format!("postgres://postgres@127.0.0.1:{}/postgres", self.port)
    }

    /// Runs one of the server's programs (as user postgres when root).
    fn run(&self, program: &str, args: &[&str]) {
        let path = self.bin.join(program);
        let mut command = if is_root() {
            let mut c = Command::new("runuser");
            c.args(["-u", "postgres", "--"]).arg(&path);
            c
        } else {
            Command::new(&path)
        };
        let out = command.args(args).output().unwrap();
        assert!(
            out.status.success(),
            "{program} {args:?}: {}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }

    /// Starts the server and waits until it accepts connections.
    fn up(&self) {
        let options = format!(
            "-p {} -k {} -c listen_addresses=127.0.0.1 -c fsync=off",
            self.port,
            self.dir.display()
        );
        let log = self.dir.join("server.log").display().to_string();
        self.run(
            "pg_ctl",
            &[
                "-D",
                &self.data(),
                "-o",
                &options,
                "-l",
                &log,
                "-w",
                "start",
            ],
        );
    }

    /// Stops the server the way an operator (or a crash of its host's
    /// network) would take it away: its sessions are ended at once.
    fn down(&self) {
        self.run("pg_ctl", &["-D", &self.data(), "-m", "fast", "-w", "stop"]);
    }
}

impl Drop for PrivatePostgres {
    fn drop(&mut self) {
        let _ = Command::new(self.bin.join("pg_ctl"))
            .args(["-D", &self.data(), "-m", "immediate", "stop"])
            .output();
        if is_root() {
            let _ = Command::new("runuser")
                .args(["-u", "postgres", "--"])
                .arg(self.bin.join("pg_ctl"))
                .args(["-D", &self.data(), "-m", "immediate", "stop"])
                .output();
        }
    }
}

fn is_root() -> bool {
    Command::new("id")
        .arg("-u")
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim() == "0")
        .unwrap_or(false)
}

/// A request that needs the database, timed: (status, Retry-After, body,
/// seconds).
async fn timed(request: reqwest::RequestBuilder) -> (u16, Option<String>, Value, f64) {
    let started = Instant::now();
    let r = request.send().await.unwrap();
    let seconds = started.elapsed().as_secs_f64();
    let status = r.status().as_u16();
    let retry = r
        .headers()
        .get("retry-after")
        .map(|v| v.to_str().unwrap().to_string());
    let body = r.json::<Value>().await.unwrap_or(Value::Null);
    (status, retry, body, seconds)
}

/// Asserts the answers of a server whose database is away: every probe
/// and every request answers promptly, with 503 where the database is
/// needed. The time bounds have slack over the design's (readiness 0.8 s,
/// a statement's wait for a connection 1.5 s) for a loaded machine; what
/// they catch is a hang.
async fn assert_unavailable(http: &reqwest::Client, server: &Server, job: &str, submit: &Value) {
    let (status, _, body, seconds) = timed(http.get(server.url("/readyz"))).await;
    assert_eq!(status, 503, "readyz during the outage: {body}");
    assert_eq!(body["reason"], "database unavailable", "{body}");
    assert!(seconds < 1.5, "readyz took {seconds:.2} s");
    eprintln!("outage: /readyz 503 in {seconds:.3} s");

    let (status, _, _, seconds) = timed(http.get(server.url("/healthz"))).await;
    assert_eq!(status, 200, "liveness does not depend on the database");
    assert!(seconds < 1.0, "healthz took {seconds:.2} s");

    for (what, request) in [
        (
            "POST /v1/jobs",
            http.post(server.url("/v1/jobs")).json(submit),
        ),
        (
            "GET /v1/jobs/{id}",
            http.get(server.url(&format!("/v1/jobs/{job}"))),
        ),
        ("GET /v1/actuators", http.get(server.url("/v1/actuators"))),
    ] {
        let (status, retry, body, seconds) = timed(request).await;
        assert_eq!(status, 503, "{what}: {body}");
        assert_eq!(retry.as_deref(), Some("2"), "{what}: Retry-After");
        assert_eq!(body["error"]["code"], "unavailable", "{what}: {body}");
        let message = body["error"]["message"].as_str().unwrap();
        assert!(message.contains("database is unavailable"), "{message}");
        assert!(
            !message.contains("127.0.0.1") && !message.contains("sqlite"),
            "no driver detail reaches the client: {message}"
        );
        assert!(body["error"]["request_id"].is_string(), "{body}");
        assert!(seconds < 3.0, "{what} took {seconds:.2} s");
        eprintln!("outage: {what} 503 in {seconds:.3} s");
    }

    let metrics = get_text(http, server, "/metrics").await;
    assert!(metrics.contains("eapshape_database_up 0"), "{metrics}");
    assert!(
        !metrics.contains("eapshape_jobs{"),
        "no stale counts: {metrics}"
    );

    let mut grpc = ShapeServiceClient::connect(server.grpc.clone())
        .await
        .unwrap();
    let started = Instant::now();
    let e = grpc
        .get_job(proto::GetJobRequest { id: job.into() })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unavailable, "{e:?}");
    assert!(e.message().contains("database is unavailable"), "{e:?}");
    let started_submit = Instant::now();
    let e = grpc
        .submit_job(proto::SubmitJobRequest {
            spec: Some(proto::JobSpec {
                input: Some(Input::Track(support::long_proto_track(20))),
                ..Default::default()
            }),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unavailable, "{e:?}");
    let seconds = started.elapsed().as_secs_f64();
    assert!(seconds < 6.0, "two gRPC calls took {seconds:.2} s");
    eprintln!(
        "outage: gRPC GetJob + SubmitJob UNAVAILABLE in {seconds:.3} s (SubmitJob {:.3} s)",
        started_submit.elapsed().as_secs_f64()
    );
}

/// How many times the server's log says job `id` succeeded: waits for the
/// first such line (the worker logs it just after the job's status
/// changed, which is what the test saw), then counts.
async fn successes(server: &Server, id: &str) -> usize {
    let count = || {
        server
            .log()
            .lines()
            .filter(|l| l.contains("job succeeded") && l.contains(id))
            .count()
    };
    let started = Instant::now();
    while count() == 0 && started.elapsed() < Duration::from_secs(10) {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    count()
}

/// Polls `/readyz` until it says ready.
async fn wait_ready(http: &reqwest::Client, server: &Server, within: Duration) -> f64 {
    let started = Instant::now();
    loop {
        let r = http.get(server.url("/readyz")).send().await.unwrap();
        if r.status() == 200 {
            return started.elapsed().as_secs_f64();
        }
        assert!(
            started.elapsed() < within,
            "not ready again within {within:?}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test]
async fn postgres_outage_fails_fast_and_every_job_ends_once() {
    let scratch = Scratch::new("pg-outage");
    let pg = PrivatePostgres::start(&scratch);
    // Two workers and a lease shorter than the outage: when the database
    // comes back, the leases of the jobs in hand have run out, so the
    // other worker may claim a job whose solver is still waiting to store
    // it — the race that "ends once" is about.
    let server = Server::spawn_on(&scratch, &pg.url(), &["--workers", "2", "--lease-s", "2"]);
    let http = client();

    let mut ids = Vec::new();
    for _ in 0..6 {
        ids.push(submit_json(&http, &server, &slow_job(200)).await);
    }
    wait_until(&http, &server, &ids[0], |j| j["status"] == "running").await;
    let mut statuses = Vec::new();
    for id in &ids {
        statuses.push(get_json(&http, &server, &format!("/v1/jobs/{id}")).await["status"].clone());
    }
    assert!(
        statuses.contains(&"running".into()) && statuses.contains(&"queued".into()),
        "the outage comes with jobs running and jobs waiting: {statuses:?}"
    );

    pg.down();
    let outage = Instant::now();
    let submit = slow_job(20);
    assert_unavailable(&http, &server, &ids[0], &submit).await;
    // Past the lease, so running jobs lose theirs while the database is
    // away.
    let left = Duration::from_secs(4).saturating_sub(outage.elapsed());
    tokio::time::sleep(left).await;
    // The rejected submission, sent again with an idempotency key the way
    // a client retries, still fails while the database is away.
    let retry = || {
        http.post(server.url("/v1/jobs"))
            .header("idempotency-key", "outage-retry")
            .json(&submit)
    };
    assert_eq!(timed(retry()).await.0, 503);
    pg.up();
    let outage = outage.elapsed().as_secs_f64();
    let seconds = wait_ready(&http, &server, Duration::from_secs(30)).await;
    eprintln!(
        "outage of {outage:.1} s; ready again {seconds:.2} s after PostgreSQL accepted connections"
    );

    // The retry is accepted now, and a second send of it is the same job.
    let (status, _, first, _) = timed(retry()).await;
    assert_eq!(status, 202, "{first}");
    let (status, _, again, _) = timed(retry()).await;
    assert!(status == 200 || status == 202, "{again}");
    assert_eq!(first["id"], again["id"]);
    ids.push(first["id"].as_str().unwrap().to_string());

    for id in &ids {
        let job = wait_final(&http, &server, id).await;
        assert_eq!(job["status"], "succeeded", "{id}: {job}");
        let result = get_json(&http, &server, &format!("/v1/jobs/{id}/result")).await;
        let frames = job["progress"]["total"].as_u64().unwrap() as usize;
        assert_eq!(result["frames"].as_array().unwrap().len(), frames, "{id}");
        assert_eq!(
            successes(&server, id).await,
            1,
            "{id} succeeded once:\n{}",
            server.log()
        );
    }
    let metrics = get_text(&http, &server, "/metrics").await;
    assert!(metrics.contains("eapshape_database_up 1"), "{metrics}");
    assert!(
        metrics.contains(&format!(
            "eapshape_jobs{{status=\"succeeded\"}} {}",
            ids.len()
        )),
        "{metrics}"
    );
    let log = server.log();
    assert!(log.contains("the database answers again"), "{log}");
    assert!(!log.contains("panicked"), "{log}");
}

/// A small filesystem of its own for the SQLite file, so the test can fill
/// it: a tmpfs mounted on a scratch folder (root only), unmounted at the
/// end.
struct SmallDisk {
    mount: PathBuf,
}

impl SmallDisk {
    fn mount(scratch: &Scratch, size: &str) -> Self {
        let mount = scratch.0.join("disk");
        std::fs::create_dir_all(&mount).unwrap();
        let out = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(&mount)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "mount tmpfs: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        Self { mount }
    }

    /// Writes a file until the disk is full.
    fn fill(&self) -> PathBuf {
        use std::io::Write;
        let path = self.mount.join("filler");
        let mut f = std::fs::File::create(&path).unwrap();
        let block = vec![0u8; 64 << 10];
        while f.write_all(&block).is_ok() {}
        // The last partial block, byte by byte would be slow; smaller
        // writes until even one byte does not fit.
        for size in [4096usize, 512, 1] {
            while f.write_all(&block[..size]).is_ok() {}
        }
        let _ = f.sync_all();
        path
    }

    fn path(&self) -> &Path {
        &self.mount
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.mount).output();
    }
}

#[tokio::test]
async fn sqlite_on_a_full_disk_answers_503_and_recovers() {
    if !is_root() {
        eprintln!("skipped: mounting a small filesystem to fill needs root");
        return;
    }
    let scratch = Scratch::new("sqlite-full");
    let disk = SmallDisk::mount(&scratch, "16m");
    let url = format!("sqlite://{}", disk.path().join("eapshape.db").display());
    let mut server = Server::spawn_on(&scratch, &url, &["--workers", "1"]);
    let http = client();

    let done = submit_json(&http, &server, &slow_job(20)).await;
    wait_final(&http, &server, &done).await;
    let running = submit_json(&http, &server, &slow_job(300)).await;
    wait_until(&http, &server, &running, |j| j["status"] == "running").await;

    let filler = disk.fill();
    // Reads go on: the finished job and its result are there.
    let job = get_json(&http, &server, &format!("/v1/jobs/{done}")).await;
    assert_eq!(job["status"], "succeeded");
    // A write does not fit: 503 with Retry-After, promptly.
    let submit = slow_job(200);
    let (status, retry, body, seconds) =
        timed(http.post(server.url("/v1/jobs")).json(&submit)).await;
    assert_eq!(status, 503, "{body}");
    assert_eq!(retry.as_deref(), Some("2"));
    assert_eq!(body["error"]["code"], "unavailable", "{body}");
    assert!(seconds < 3.0, "took {seconds:.2} s");
    eprintln!("full disk: POST /v1/jobs 503 in {seconds:.3} s");
    let mut grpc = ShapeServiceClient::connect(server.grpc.clone())
        .await
        .unwrap();
    let e = grpc
        .submit_job(proto::SubmitJobRequest {
            spec: Some(proto::JobSpec {
                input: Some(Input::Track(support::long_proto_track(200))),
                ..Default::default()
            }),
            ..Default::default()
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::Unavailable, "{e:?}");

    // The running job finishes solving while the disk is full: its result
    // waits in the worker until there is room.
    let waited = Instant::now();
    while !server.log().contains("storing the result failed") {
        assert!(
            waited.elapsed() < Duration::from_secs(120),
            "the running job never tried to store its result:\n{}",
            server.log()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let job = get_json(&http, &server, &format!("/v1/jobs/{running}")).await;
    assert_eq!(
        job["status"], "running",
        "not failed for a full disk: {job}"
    );

    std::fs::remove_file(filler).unwrap();
    let job = wait_final(&http, &server, &running).await;
    assert_eq!(job["status"], "succeeded", "{job}");
    assert_eq!(successes(&server, &running).await, 1, "{}", server.log());
    let result = get_json(&http, &server, &format!("/v1/jobs/{running}/result")).await;
    assert_eq!(result["frames"].as_array().unwrap().len(), 300);
    wait_ready(&http, &server, Duration::from_secs(10)).await;
    let again = submit_json(&http, &server, &submit).await;
    assert_eq!(
        wait_final(&http, &server, &again).await["status"],
        "succeeded"
    );
    assert!(!server.log().contains("panicked"), "{}", server.log());
    // Stop the server before the filesystem goes.
    server.kill();
}
