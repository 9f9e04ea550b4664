//! Configuration of `eapshape serve`, by flags or environment variables.

use std::net::SocketAddr;
use std::time::Duration;

use clap::Args;

/// How the server runs. Every option also reads an environment variable.
#[derive(Debug, Clone, Args)]
pub struct ServeConfig {
    /// HTTP listen address (port 0: any free port).
    #[arg(long, env = "EAPSHAPE_HTTP_ADDR", default_value = "127.0.0.1:8080")]
    pub http_addr: SocketAddr,
    /// gRPC listen address (port 0: any free port).
    #[arg(long, env = "EAPSHAPE_GRPC_ADDR", default_value = "127.0.0.1:50051")]
    pub grpc_addr: SocketAddr,
    /// The database: `sqlite://FILE` (created with its schema on first
    /// start) or `postgres://USER@HOST:PORT/DATABASE` (several replicas may
    /// share one).
    #[arg(long, env = "DATABASE_URL", default_value = "sqlite://eapshape.db")]
    pub database_url: String,
    /// Solver threads of the job pool (default: the machine's cores; 0 makes
    /// an API-only replica that queues jobs for others to solve).
    #[arg(long, env = "EAPSHAPE_WORKERS")]
    pub workers: Option<usize>,
    /// Queued jobs at most; beyond, submissions get 429 / RESOURCE_EXHAUSTED.
    #[arg(long, env = "EAPSHAPE_QUEUE_LIMIT", default_value_t = 10_000)]
    pub queue_limit: u64,
    /// Queued jobs of one tenant at most (keys and tenants: see the
    /// README); beyond, that tenant's submissions get 429.
    #[arg(long, env = "EAPSHAPE_TENANT_QUEUE_LIMIT", default_value_t = 1_000)]
    pub tenant_queue_limit: u64,
    /// Requests per second one keyed tenant may send to each replica, with
    /// bursts of two seconds' worth (0: no limit); beyond, 429 with
    /// Retry-After. The open tenant of a server without keys is not limited.
    #[arg(
        long = "tenant-rate",
        env = "EAPSHAPE_TENANT_RATE",
        default_value_t = 50.0
    )]
    pub tenant_rate_per_s: f64,
    /// Start even when listening beyond loopback with no API key created:
    /// anyone who reaches the ports can then use the service.
    #[arg(long, env = "EAPSHAPE_ALLOW_UNAUTHENTICATED")]
    pub allow_unauthenticated: bool,
    /// Largest request body, bytes (beyond: 413).
    #[arg(long, env = "EAPSHAPE_MAX_BODY_BYTES", default_value_t = 64 << 20)]
    pub max_body_bytes: usize,
    /// Frames a job may have.
    #[arg(
        long = "max-frames",
        env = "EAPSHAPE_MAX_FRAMES",
        default_value_t = 1_000_000
    )]
    pub max_frames_per_job: usize,
    /// Frames `POST /v1/solve` takes (larger: 413, submit a job).
    #[arg(long, env = "EAPSHAPE_MAX_SYNC_FRAMES", default_value_t = 2_000)]
    pub max_sync_frames: usize,
    /// Seconds `POST /v1/solve` may compute before answering 413 (submit a
    /// job): frames bound a request's size, this its cost.
    #[arg(long, env = "EAPSHAPE_SYNC_TIMEOUT_S", default_value_t = 10.0)]
    pub sync_timeout_s: f64,
    /// Seconds a client has to send a request's headers (HTTP/1; also how
    /// long an idle keep-alive connection stays open): past it the
    /// connection is closed, so a slow or idle client costs a bounded time.
    #[arg(long, env = "EAPSHAPE_HEADER_TIMEOUT_S", default_value_t = 30.0)]
    pub header_timeout_s: f64,
    /// Seconds a request body may go without sending a byte (HTTP) before
    /// the request is refused.
    #[arg(long, env = "EAPSHAPE_BODY_TIMEOUT_S", default_value_t = 30.0)]
    pub body_timeout_s: f64,
    /// Open connections at most, per front end; beyond, new connections
    /// wait in the OS's accept queue until one closes.
    #[arg(long, env = "EAPSHAPE_MAX_CONNECTIONS", default_value_t = 1024)]
    pub max_connections: usize,
    /// Seconds running jobs get to finish on SIGTERM before they are handed
    /// back to the queue.
    #[arg(long, env = "EAPSHAPE_GRACE_S", default_value_t = 30.0)]
    pub grace_s: f64,
    /// Seconds a worker's claim on a job holds without renewal; after a
    /// crash, its jobs run again this long after.
    #[arg(long, env = "EAPSHAPE_LEASE_S", default_value_t = 15.0)]
    pub lease_s: f64,
}

/// `eapshape serve`'s flags on their own, for [`ServeConfig::from_flags`].
#[derive(Debug, clap::Parser)]
struct ServeFlags {
    #[command(flatten)]
    config: ServeConfig,
}

impl ServeConfig {
    /// The configuration `eapshape serve FLAGS…` would run with (its
    /// environment variables included), for tests and benchmarks that build
    /// the application in-process.
    pub fn from_flags<I, T>(flags: I) -> Result<Self, clap::Error>
    where
        I: IntoIterator<Item = T>,
        T: Into<std::ffi::OsString> + Clone,
    {
        use clap::Parser;
        let args = std::iter::once(std::ffi::OsString::from("serve"))
            .chain(flags.into_iter().map(Into::into));
        Ok(ServeFlags::try_parse_from(args)?.config)
    }

    /// Every environment variable `eapshape serve` reads: what deployment
    /// manifests may set (their test holds them to this list).
    pub fn env_names() -> Vec<String> {
        use clap::CommandFactory;
        ServeFlags::command()
            .get_arguments()
            .filter_map(|a| a.get_env())
            .map(|e| e.to_string_lossy().into_owned())
            .collect()
    }

    /// The worker count in force.
    pub fn worker_count(&self) -> usize {
        self.workers
            .unwrap_or_else(|| std::thread::available_parallelism().map_or(2, |n| n.get()))
    }

    /// The lease as a duration.
    pub fn lease(&self) -> Duration {
        seconds(self.lease_s, 0.05)
    }

    /// The grace period as a duration.
    pub fn grace(&self) -> Duration {
        seconds(self.grace_s, 0.0)
    }

    /// The header read (and keep-alive idle) timeout.
    pub fn header_timeout(&self) -> Duration {
        seconds(self.header_timeout_s, 0.05)
    }

    /// The body idle timeout.
    pub fn body_timeout(&self) -> Duration {
        seconds(self.body_timeout_s, 0.05)
    }

    /// The time limit of a synchronous solve as a duration.
    pub fn sync_timeout(&self) -> Duration {
        seconds(self.sync_timeout_s, 0.001)
    }
}

/// Seconds from a flag as a duration, at least `min` and at most a day
/// (infinity means the day, NaN the minimum), so no flag value can panic.
fn seconds(value: f64, min: f64) -> Duration {
    const DAY_S: f64 = 86_400.0;
    Duration::from_secs_f64(if value.is_nan() {
        min
    } else {
        value.clamp(min, DAY_S)
    })
}
