//! The application for the service tests: started in-process on its own
//! runtime, or as a real `eapshape serve` process where a test kills it
//! (SIGKILL) or stops it (SIGTERM) and starts it again on the same
//! database; its own temporary SQLite file and ephemeral ports either way.
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{mpsc, Mutex, Once};
use std::time::{Duration, Instant};

use eapshape::config::ServeConfig;
use eapshape::server::App;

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

/// A running server: the real application, in-process on its own runtime
/// ([`Server::start`]), or as a real `eapshape serve` process
/// ([`Server::spawn`]) for the tests that SIGKILL or SIGTERM it.
pub struct Server {
    pub http: String,
    pub grpc: String,
    log: PathBuf,
    running: Running,
}

enum Running {
    InProcess {
        stop: Option<tokio::sync::oneshot::Sender<()>>,
        ended: mpsc::Receiver<()>,
        threads: String,
    },
    Process(Option<Child>),
    Gone,
}

/// Panics seen on server threads (in-process servers), by thread name.
static PANICS: Mutex<Vec<String>> = Mutex::new(Vec::new());
static SERVERS: AtomicUsize = AtomicUsize::new(0);

fn record_panics() {
    static HOOK: Once = Once::new();
    HOOK.call_once(|| {
        let default = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            let thread = std::thread::current().name().unwrap_or("").to_string();
            if thread.starts_with("srv") || thread.starts_with("eapshape-worker") {
                PANICS
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .push(format!("{thread} panicked: {info}"));
            }
            default(info)
        }));
    });
}

impl Server {
    /// Starts the application in-process on the scratch folder's SQLite file.
    pub fn start(scratch: &Scratch, extra: &[&str]) -> Self {
        Self::start_on(scratch, &scratch.database_url(), extra)
    }

    /// Starts the application in-process on `database_url`, on a runtime of
    /// its own (so a test's runtime cannot starve it), logging into the
    /// scratch folder. Unless the flags say otherwise the grace period is 0:
    /// dropping the server hands its running jobs back at once.
    pub fn start_on(scratch: &Scratch, database_url: &str, extra: &[&str]) -> Self {
        record_panics();
        let n = SERVERS.fetch_add(1, Ordering::SeqCst);
        let log = scratch.0.join(format!("server-{n}.log"));
        let mut flags = vec![
            "--database-url",
            database_url,
            "--http-addr",
            "127.0.0.1:0",
            "--grpc-addr",
            "127.0.0.1:0",
        ];
        if !extra.contains(&"--grace-s") {
            flags.extend(["--grace-s", "0"]);
        }
        flags.extend_from_slice(extra);
        let config =
            ServeConfig::from_flags(&flags).unwrap_or_else(|e| panic!("flags {flags:?}: {e}"));
        let file = std::fs::File::create(&log).unwrap();
        let dispatch = tracing::Dispatch::new(
            tracing_subscriber::fmt()
                .with_ansi(false)
                .with_env_filter(tracing_subscriber::EnvFilter::new("info"))
                .with_writer(Mutex::new(file))
                .finish(),
        );
        let threads = format!("srv{n}");
        let (addrs_tx, addrs_rx) = mpsc::channel();
        let (stop, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let (ended_tx, ended) = mpsc::channel();
        let name = threads.clone();
        std::thread::Builder::new()
            .name(threads.clone())
            .spawn(move || {
                let _log = tracing::dispatcher::set_default(&dispatch);
                let on_start = dispatch.clone();
                let runtime = tokio::runtime::Builder::new_multi_thread()
                    .worker_threads(2)
                    .thread_name(name)
                    .on_thread_start(move || {
                        // Lives as long as the thread: every runtime thread
                        // logs into this server's file.
                        std::mem::forget(tracing::dispatcher::set_default(&on_start));
                    })
                    .enable_all()
                    .build()
                    .unwrap();
                runtime.block_on(async move {
                    match App::build(config).await {
                        Ok(app) => {
                            let _ = addrs_tx.send(Ok((app.http_addr(), app.grpc_addr())));
                            if let Err(e) = app
                                .run(async {
                                    let _ = stop_rx.await;
                                })
                                .await
                            {
                                tracing::error!(error = %e, "server failed");
                            }
                        }
                        Err(e) => {
                            let _ = addrs_tx.send(Err(e.to_string()));
                        }
                    }
                });
                runtime.shutdown_timeout(Duration::from_secs(5));
                let _ = ended_tx.send(());
            })
            .unwrap();
        let (http, grpc) = addrs_rx
            .recv_timeout(Duration::from_secs(60))
            .expect("the application was built within 60 s")
            .unwrap_or_else(|e| panic!("server did not start: {e}"));
        Self {
            http: format!("http://{http}"),
            grpc: format!("http://{grpc}"),
            log,
            running: Running::InProcess {
                stop: Some(stop),
                ended,
                threads,
            },
        }
    }

    /// Starts a real `eapshape serve` process on the scratch folder's
    /// SQLite file.
    pub fn spawn(scratch: &Scratch, extra: &[&str]) -> Self {
        Self::spawn_on(scratch, &scratch.database_url(), extra)
    }

    /// Starts a real `eapshape serve` process on `database_url`, logging
    /// into the scratch folder.
    pub fn spawn_on(scratch: &Scratch, database_url: &str, extra: &[&str]) -> Self {
        let n = SERVERS.fetch_add(1, Ordering::SeqCst);
        let log = scratch.0.join(format!("server-{n}.log"));
        let stderr = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&log)
            .unwrap();
        let mut child = Command::new(env!("CARGO_BIN_EXE_eapshape"))
            .args(["serve", "--database-url", database_url])
            .args(
                [
                    ["--http-addr", "127.0.0.1:0"],
                    ["--grpc-addr", "127.0.0.1:0"],
                ]
                .into_iter()
                .filter(|[flag, _]| !extra.contains(flag))
                .flatten(),
            )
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
            log,
            running: Running::Process(Some(child)),
        }
    }

    /// The process id of a server process.
    pub fn pid(&self) -> u32 {
        match &self.running {
            Running::Process(Some(child)) => child.id(),
            _ => panic!("only a server process has a pid"),
        }
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.http)
    }

    /// SIGKILL: the process dies mid-work, as in a crash.
    pub fn kill(&mut self) {
        match &mut self.running {
            Running::Process(child) => {
                if let Some(mut c) = child.take() {
                    let _ = c.kill();
                    let _ = c.wait();
                }
            }
            _ => panic!("only a server process can be killed"),
        }
    }

    /// SIGTERM, then waits for the process to exit.
    pub fn terminate(&mut self) -> ExitStatus {
        let Running::Process(child) = &mut self.running else {
            panic!("only a server process takes signals")
        };
        let mut c = child.take().expect("running");
        Command::new("kill")
            .args(["-TERM", &c.id().to_string()])
            .status()
            .unwrap();
        c.wait().unwrap()
    }

    /// Marks the server as gone (after `terminate`), so it can be replaced.
    pub fn child_for_restart(&mut self) -> Option<Child> {
        match std::mem::replace(&mut self.running, Running::Gone) {
            Running::Process(child) => child,
            _ => None,
        }
    }

    /// The server's log, and (in-process) any panic on its threads.
    pub fn log(&self) -> String {
        let mut log = std::fs::read_to_string(&self.log).unwrap_or_default();
        if let Running::InProcess { threads, .. } = &self.running {
            for p in PANICS.lock().unwrap_or_else(|e| e.into_inner()).iter() {
                if p.starts_with(threads.as_str()) || p.starts_with("eapshape-worker") {
                    log.push_str(p);
                    log.push('\n');
                }
            }
        }
        log
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        match &mut self.running {
            Running::InProcess { stop, ended, .. } => {
                if let Some(stop) = stop.take() {
                    let _ = stop.send(());
                }
                // Bounded: a frame in a solve finishes before the job is
                // handed back, and a test must not hang on it.
                let _ = ended.recv_timeout(Duration::from_secs(30));
            }
            Running::Process(child) => {
                if let Some(mut c) = child.take() {
                    let _ = c.kill();
                    let _ = c.wait();
                }
            }
            Running::Gone => {}
        }
    }
}

/// An HTTP client for the tests.
pub fn client() -> reqwest::Client {
    reqwest::Client::builder()
        .timeout(Duration::from_secs(120))
        .build()
        .unwrap()
}

/// How long a test waits for a job before it calls it hung.
const HANG_LIMIT: Duration = Duration::from_secs(120);

/// Polls a job until it reaches a final status.
pub async fn wait_final(http: &reqwest::Client, server: &Server, id: &str) -> Value {
    wait_final_within(http, server, id, HANG_LIMIT).await
}

/// [`wait_final`] for a job that is long by design, with its own `limit`
/// before it counts as hung.
pub async fn wait_final_within(
    http: &reqwest::Client,
    server: &Server,
    id: &str,
    limit: Duration,
) -> Value {
    wait_until_within(http, server, id, limit, |job| {
        ["succeeded", "failed", "cancelled"].contains(&job["status"].as_str().unwrap_or(""))
    })
    .await
}

/// Polls a job until `pred` holds for it.
pub async fn wait_until(
    http: &reqwest::Client,
    server: &Server,
    id: &str,
    pred: impl Fn(&Value) -> bool,
) -> Value {
    wait_until_within(http, server, id, HANG_LIMIT, pred).await
}

async fn wait_until_within(
    http: &reqwest::Client,
    server: &Server,
    id: &str,
    limit: Duration,
    pred: impl Fn(&Value) -> bool,
) -> Value {
    let deadline = Instant::now() + limit;
    loop {
        let job = get_json(http, server, &format!("/v1/jobs/{id}")).await;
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

/// `GET path`, its body as text.
pub async fn get_text(http: &reqwest::Client, server: &Server, path: &str) -> String {
    http.get(server.url(path))
        .send()
        .await
        .unwrap()
        .text()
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

/// Runs `eapshape keys ARGS --database-url URL`; its stdout.
pub fn keys(url: &str, args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_eapshape"))
        .arg("keys")
        .args(args)
        .args(["--database-url", url])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "keys {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// A new key of `tenant`: the last line `keys create` prints.
pub fn new_key(url: &str, tenant: &str) -> String {
    let out = keys(url, &["create", "--tenant", tenant]);
    out.lines().last().unwrap().to_string()
}
