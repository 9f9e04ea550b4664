//! A real `eapshape serve` process for the service tests: its own
//! temporary SQLite file, ephemeral HTTP and gRPC ports, and the means to
//! kill it (SIGKILL) or stop it (SIGTERM) and start it again on the same
//! database.
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use serde_json::Value;

/// A scratch folder removed at the end of the test.
pub struct Scratch(pub PathBuf);

impl Scratch {
    pub fn new(name: &str) -> Self {
        let dir = std::env::temp_dir().join(format!(
            "eapshape-{name}-{}-{}",
            std::process::id(),
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .unwrap()
                .as_nanos()
        ));
        std::fs::create_dir_all(&dir).unwrap();
        Self(dir)
    }

    pub fn database_url(&self) -> String {
        format!("sqlite://{}", self.0.join("eapshape.db").display())
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A running server.
pub struct Server {
    child: Option<Child>,
    pub http: String,
    pub grpc: String,
    log: PathBuf,
}

impl Server {
    /// Starts the server on the scratch folder's SQLite file.
    pub fn start(scratch: &Scratch, extra: &[&str]) -> Self {
        Self::start_on(scratch, &scratch.database_url(), extra)
    }

    /// Starts the server on `database_url`, logging into the scratch folder.
    pub fn start_on(scratch: &Scratch, database_url: &str, extra: &[&str]) -> Self {
        let log = scratch.0.join(format!(
            "server-{}.log",
            Instant::now().elapsed().as_nanos()
        ));
        let stderr = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log)
            .unwrap();
        let mut child = Command::new(env!("CARGO_BIN_EXE_eapshape"))
            .args(["serve", "--database-url", database_url])
            .args(["--http-addr", "127.0.0.1:0", "--grpc-addr", "127.0.0.1:0"])
            .args(extra)
            .env("RUST_LOG", "info")
            .stdout(Stdio::piped())
            .stderr(stderr)
            .spawn()
            .unwrap();
        let stdout = child.stdout.take().unwrap();
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if line.starts_with("eapshape listening") {
                    let _ = tx.send(line);
                }
            }
        });
        let line = rx
            .recv_timeout(Duration::from_secs(60))
            .unwrap_or_else(|_| {
                panic!(
                    "server did not start: {}",
                    std::fs::read_to_string(&log).unwrap_or_default()
                )
            });
        let field = |key: &str| {
            line.split_whitespace()
                .find_map(|w| w.strip_prefix(key))
                .unwrap()
                .to_string()
        };
        Self {
            http: format!("http://{}", field("http=")),
            grpc: format!("http://{}", field("grpc=")),
            child: Some(child),
            log,
        }
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.http)
    }

    /// SIGKILL: the process dies mid-work, as in a crash.
    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// SIGTERM, then waits for the process to exit.
    pub fn terminate(&mut self) -> ExitStatus {
        let mut c = self.child.take().expect("running");
        Command::new("kill")
            .args(["-TERM", &c.id().to_string()])
            .status()
            .unwrap();
        c.wait().unwrap()
    }

    /// Marks the server as gone (after `terminate`), so it can be replaced.
    pub fn child_for_restart(&mut self) -> Option<Child> {
        self.child.take()
    }

    pub fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        self.kill();
    }
}

/// An HTTP client for the tests.
pub fn client() -> reqwest::Client {
    reqwest::Client::builder()
        .timeout(Duration::from_secs(120))
        .build()
        .unwrap()
}

/// Polls a job until it reaches a final status.
pub async fn wait_final(http: &reqwest::Client, server: &Server, id: &str) -> Value {
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let job: Value = http
            .get(server.url(&format!("/v1/jobs/{id}")))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        let status = job["status"].as_str().unwrap().to_string();
        if ["succeeded", "failed", "cancelled"].contains(&status.as_str()) {
            return job;
        }
        assert!(Instant::now() < deadline, "job {id} still {status}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Polls a job until `pred` holds for it.
pub async fn wait_until(
    http: &reqwest::Client,
    server: &Server,
    id: &str,
    pred: impl Fn(&Value) -> bool,
) -> Value {
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let job: Value = http
            .get(server.url(&format!("/v1/jobs/{id}")))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        if pred(&job) {
            return job;
        }
        assert!(
            Instant::now() < deadline,
            "job {id}: condition not reached: {job}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// A track of `frames` frames of a bend that grows and relaxes, at 30 fps.
pub fn long_track(frames: usize) -> Value {
    let (mut t, mut x, mut y) = (Vec::new(), Vec::new(), Vec::new());
    for k in 0..frames {
        let time = k as f64 / 30.0;
        let kappa = -0.04 * (1.0 - (-time / 3.0).exp()) * (0.7 + 0.3 * (time / 5.0).cos());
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
    serde_json::json!({"t": t, "x": x, "y": y})
}

/// A job body that takes a while: per-frame AngleOPT on its general SQP
/// path on every frame.
pub fn slow_job(frames: usize) -> Value {
    serde_json::json!({"track": long_track(frames), "method": "angleopt", "angleopt": {"fast_path": false}})
}

/// The example track shipped in `tests/data/`, as CSV text.
pub fn example_csv() -> String {
    std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/example_taper040/track.csv"),
    )
    .unwrap()
}

/// Submits the example track as a CSV job; its id.
pub async fn submit_example_csv(http: &reqwest::Client, server: &Server) -> String {
    let r = http
        .post(server.url("/v1/jobs"))
        .header("content-type", "text/csv")
        .body(example_csv())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), reqwest::StatusCode::ACCEPTED);
    job_id(r).await
}

/// Submits a JSON job body; its id.
pub async fn submit_json(http: &reqwest::Client, server: &Server, body: &Value) -> String {
    let r = http
        .post(server.url("/v1/jobs"))
        .json(body)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), reqwest::StatusCode::ACCEPTED);
    job_id(r).await
}

async fn job_id(r: reqwest::Response) -> String {
    r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string()
}

/// `long_track(frames)` as a protobuf track.
pub fn long_proto_track(frames: usize) -> eapshape::proto::TipTrack {
    let long = long_track(frames);
    let column = |k: &str| serde_json::from_value(long[k].clone()).unwrap();
    eapshape::proto::TipTrack {
        t: column("t"),
        x: column("x"),
        y: column("y"),
    }
}

/// `GET path`, its JSON body.
pub async fn get_json(http: &reqwest::Client, server: &Server, path: &str) -> Value {
    http.get(server.url(path))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap()
}

/// `POST path` with a JSON body.
pub async fn post_json(
    http: &reqwest::Client,
    server: &Server,
    path: &str,
    body: &Value,
) -> reqwest::Response {
    http.post(server.url(path)).json(body).send().await.unwrap()
}

/// A fresh database on the machine's PostgreSQL server, for one test.
pub struct PostgresDatabase {
    admin: String,
    name: String,
    /// Its URL.
    pub url: String,
}

impl PostgresDatabase {
    /// The server's admin URL: `EAPSHAPE_TEST_POSTGRES`, by default the
    /// local trust-auth server's `test` database.
    pub fn admin_url() -> String {
        std::env::var("EAPSHAPE_TEST_POSTGRES")
            .unwrap_or_else(|_| "postgres://postgres@127.0.0.1:5432/test".to_string())
    }

    /// Creates `eapshape_<tag>_<unique>`.
    pub async fn create(tag: &str) -> Self {
        let admin = Self::admin_url();
        let unique = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_nanos();
        let name = format!("eapshape_{tag}_{}_{unique}", std::process::id());
        let pool = sqlx::PgPool::connect(&admin)
            .await
            .unwrap_or_else(|e| panic!("PostgreSQL at {admin} (set EAPSHAPE_TEST_POSTGRES): {e}"));
        sqlx::raw_sql(sqlx::AssertSqlSafe(format!("CREATE DATABASE {name}")))
            .execute(&pool)
            .await
            .unwrap();
        pool.close().await;
        let base = admin
            .rsplit_once('/')
            .map_or(admin.as_str(), |(b, _)| b)
            .to_string();
        Self {
            url: format!("{base}/{name}"),
            admin,
            name,
        }
    }

    /// Drops the database (its connections are closed by force).
    pub async fn drop(self) {
        if let Ok(pool) = sqlx::PgPool::connect(&self.admin).await {
            let _ = sqlx::raw_sql(sqlx::AssertSqlSafe(format!(
                "DROP DATABASE IF EXISTS {} WITH (FORCE)",
                self.name
            )))
            .execute(&pool)
            .await;
            pool.close().await;
        }
    }
}

/// `POST path` with a raw body and, if given, its content type.
pub async fn post_body(
    http: &reqwest::Client,
    server: &Server,
    path: &str,
    content_type: Option<&str>,
    body: impl Into<reqwest::Body>,
) -> reqwest::Response {
    let mut request = http.post(server.url(path));
    if let Some(ct) = content_type {
        request = request.header("content-type", ct);
    }
    request.body(body).send().await.unwrap()
}
