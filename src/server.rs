//! The application: the store, the worker pool, and the HTTP and gRPC
//! front ends on their own ports, built together ([`App::build`]) and run
//! until a shutdown future resolves ([`App::run`]).
//!
//! Building is apart from running so that tests and benchmarks start the
//! real application in-process on port 0, and so that `eapshape serve` is
//! only [`run`]: build, print the addresses, run until SIGTERM or Ctrl-C.
//!
//! On shutdown the front ends stop accepting connections and finish the
//! requests in flight; running jobs get the grace period to finish, then
//! go back to the queue; queued jobs wait for the next start.

use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;

use crate::config::ServeConfig;
use crate::grpc::GrpcApi;
use crate::http::serve::ConnectionLimits;
use crate::proto;
use crate::service::{Limits, Service};
use crate::storage::{redact, Store, StoreError};
use crate::telemetry::Telemetry;
use crate::workers::{Doorbell, LiveJobs, PoolParts, WorkerPool, WorkerSettings};

/// The longest the front ends may take to finish what is in flight after
/// a shutdown signal (less if the grace period is shorter). A supervisor's
/// stop timeout must exceed this plus the grace period.
pub const FRONT_END_DRAIN: Duration = Duration::from_secs(10);

/// Concurrent HTTP/2 (and gRPC) streams per connection.
const MAX_STREAMS_PER_CONNECTION: u32 = 128;

/// Why the server could not run.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// The database could not be opened or migrated.
    #[error("database: {0}")]
    Store(#[from] StoreError),
    /// A listen address could not be bound.
    #[error("binding {addr}: {source}")]
    Bind {
        /// The address asked for.
        addr: SocketAddr,
        /// What the OS said.
        source: std::io::Error,
    },
    /// Listening beyond loopback with no API key, unasked.
    #[error(
        "listening on {0} with no API key: anyone who reaches it could use the service. \
         Create a key first (eapshape keys create --tenant NAME), or pass \
         --allow-unauthenticated (EAPSHAPE_ALLOW_UNAUTHENTICATED=true) to run open"
    )]
    Unprotected(SocketAddr),
    /// A front end failed.
    #[error("{0}")]
    Serve(String),
}

/// The application, built and bound, not yet serving.
pub struct App {
    config: ServeConfig,
    service: Arc<Service>,
    pool: WorkerPool,
    http: TcpListener,
    grpc: TcpListener,
    http_addr: SocketAddr,
    grpc_addr: SocketAddr,
}

impl App {
    /// Opens (and migrates) the database, starts the worker pool and binds
    /// both ports. Must be called on a multi-threaded Tokio runtime: the
    /// workers reach the store through its handle.
    pub async fn build(config: ServeConfig) -> Result<Self, ServerError> {
        let store = Store::open(&config.database_url).await?;
        let exposed = [config.http_addr, config.grpc_addr]
            .into_iter()
            .find(|a| !a.ip().is_loopback());
        if let Some(addr) = exposed {
            if !config.allow_unauthenticated && !store.has_keys().await? {
                return Err(ServerError::Unprotected(addr));
            }
        }
        let doorbell = Arc::new(Doorbell::default());
        let live = Arc::new(LiveJobs::default());
        let telemetry = Arc::new(Telemetry::default());
        let workers = config.worker_count();
        let pool = WorkerPool::start(
            workers,
            PoolParts {
                queue_events: store.queue_events().await,
                store: store.clone(),
                runtime: tokio::runtime::Handle::current(),
                doorbell: doorbell.clone(),
                live: live.clone(),
                telemetry: telemetry.clone(),
            },
            WorkerSettings::for_lease(config.lease()),
        );
        let limits = Limits {
            queue_limit: config.queue_limit,
            tenant_queue_limit: config.tenant_queue_limit,
            tenant_rate_per_s: config.tenant_rate_per_s,
            max_frames_per_job: config.max_frames_per_job,
            max_sync_frames: config.max_sync_frames,
            sync_timeout: config.sync_timeout(),
            sync_solvers: 2 * workers.max(1),
        };
        let service = Arc::new(
            Service::new(store, limits, doorbell, live, telemetry).with_liveness(pool.liveness()),
        );
        let bind = |addr| async move {
            let listener = TcpListener::bind(addr)
                .await
                .map_err(|source| ServerError::Bind { addr, source })?;
            let bound = listener
                .local_addr()
                .map_err(|source| ServerError::Bind { addr, source })?;
            Ok::<_, ServerError>((listener, bound))
        };
        let (http, http_addr) = bind(config.http_addr).await?;
        let (grpc, grpc_addr) = bind(config.grpc_addr).await?;
        Ok(Self {
            config,
            service,
            pool,
            http,
            grpc,
            http_addr,
            grpc_addr,
        })
    }

    /// The bound HTTP address (the real port when asked for port 0).
    pub fn http_addr(&self) -> SocketAddr {
        self.http_addr
    }

    /// The bound gRPC address.
    pub fn grpc_addr(&self) -> SocketAddr {
        self.grpc_addr
    }

    /// Serves until `shutdown` resolves, then drains: front ends finish
    /// what is in flight (bounded), running jobs get the grace period.
    pub async fn run(
        self,
        shutdown: impl Future<Output = ()> + Send + 'static,
    ) -> Result<(), ServerError> {
        let (http_addr, grpc_addr) = (self.http_addr, self.grpc_addr);
        let Self {
            config,
            service,
            pool,
            http,
            grpc,
            ..
        } = self;
        // One signal for everything: the service's own stop, which also
        // ends open watches and streams.
        let stopped = || {
            let service = service.clone();
            async move { service.stopped().await }
        };
        let limits = ConnectionLimits {
            header_timeout: config.header_timeout(),
            body_timeout: config.body_timeout(),
            max_connections: config.max_connections,
            max_streams: MAX_STREAMS_PER_CONNECTION,
        };
        let http = crate::http::serve::serve(
            http,
            crate::http::router(service.clone(), config.max_body_bytes),
            limits,
            stopped(),
        );
        let grpc = grpc_services(service.clone(), limits)
            .await?
            .serve_with_incoming_shutdown(
                tonic::transport::server::TcpIncoming::from(grpc),
                stopped(),
            );
        tracing::info!(%http_addr, %grpc_addr, workers = config.worker_count(),
            database = %redact(&config.database_url), "eapshape serving");

        let (stopping, drainer) = (service.clone(), pool.drainer());
        let trigger = tokio::spawn(async move {
            shutdown.await;
            tracing::info!(
                "shutdown requested: no new requests or claims; running jobs get the grace period"
            );
            stopping.stop_accepting();
            drainer.drain();
        });
        // After the signal, each front end gets `drain` to finish the
        // requests and streams in flight; a client holding a connection open
        // past that must not hold the shutdown (and the jobs' grace) hostage.
        let drain = config.grace().min(FRONT_END_DRAIN);
        let bounded = |name: &'static str| {
            let stopped = stopped();
            async move {
                stopped.await;
                tokio::time::sleep(drain).await;
                tracing::warn!(
                    front_end = name,
                    "connections still open after the drain period; closing them"
                );
            }
        };
        let (h, g) = tokio::join!(
            async {
                tokio::select! {
                    () = http => {}
                    () = bounded("HTTP") => {}
                };
                tracing::info!("HTTP front end stopped");
                Ok::<(), ServerError>(())
            },
            async {
                let r = tokio::select! {
                    r = grpc => r.map_err(|e| ServerError::Serve(format!("gRPC: {e}"))),
                    () = bounded("gRPC") => Ok(()),
                };
                tracing::info!("gRPC front end stopped");
                r
            }
        );
        trigger.abort();
        service.stop_accepting();
        let grace = config.grace();
        tokio::task::spawn_blocking(move || pool.shutdown(grace))
            .await
            .map_err(|e| ServerError::Serve(e.to_string()))?;
        service.close().await;
        tracing::info!("stopped");
        h.and(g)
    }
}

/// The gRPC server's services: the API, health (SERVING for the API) and
/// reflection in both versions — grpcurl and recent clients speak v1, but
/// Python's grpcio-reflection, grpc_cli and many GUI clients only v1alpha.
async fn grpc_services(
    service: Arc<Service>,
    limits: ConnectionLimits,
) -> Result<tonic::transport::server::Router, ServerError> {
    let (health, health_service) = tonic_health::server::health_reporter();
    health
        .set_serving::<proto::shape_service_server::ShapeServiceServer<GrpcApi>>()
        .await;
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection_v1 = reflection()
        .build_v1()
        .map_err(|e| ServerError::Serve(e.to_string()))?;
    let reflection_v1alpha = reflection()
        .build_v1alpha()
        .map_err(|e| ServerError::Serve(e.to_string()))?;
    // HTTP/2's own bounds: streams and in-flight requests per connection,
    // and pings that close a connection whose peer stopped answering.
    Ok(tonic::transport::Server::builder()
        .max_concurrent_streams(Some(limits.max_streams))
        .concurrency_limit_per_connection(limits.max_streams as usize)
        .http2_keepalive_interval(Some(limits.header_timeout))
        .http2_keepalive_timeout(Some(limits.header_timeout))
        .tcp_keepalive(Some(Duration::from_secs(60)))
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(GrpcApi::server(service)))
}

/// `eapshape serve`: builds the application, prints its addresses (a line
/// for scripts and tests that started it on port 0), and runs it until
/// SIGTERM or Ctrl-C.
pub async fn run(config: ServeConfig) -> Result<(), ServerError> {
    let app = App::build(config).await?;
    println!(
        "eapshape listening http={} grpc={}",
        app.http_addr(),
        app.grpc_addr()
    );
    app.run(signal()).await
}

/// SIGTERM or Ctrl-C.
pub async fn signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        let mut term = signal(SignalKind::terminate()).expect("installing a SIGTERM handler");
        tokio::select! {
            _ = term.recv() => {}
            _ = tokio::signal::ctrl_c() => {}
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}
