//! `eapshape serve`: the store, the worker pool, and the HTTP and gRPC
//! front ends on their own ports, started and stopped together.
//!
//! On SIGTERM (or Ctrl-C) the front ends stop accepting connections and
//! finish the requests in flight; running jobs get the grace period to
//! finish, then go back to the queue; queued jobs wait for the next start.

use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;
use tokio::sync::watch;

use crate::config::ServeConfig;
use crate::grpc::GrpcApi;
use crate::proto;
use crate::service::{Limits, Service};
use crate::storage::postgres::PostgresStore;
use crate::storage::sqlite::SqliteStore;
use crate::storage::Store;
use crate::telemetry::Telemetry;
use crate::workers::{Doorbell, LiveJobs, WorkerPool, WorkerSettings};

/// The longest the front ends may take to finish what is in flight after
/// a shutdown signal (less if the grace period is shorter).
const FRONT_END_DRAIN: Duration = Duration::from_secs(10);

/// Why the server could not run.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// The database could not be opened or migrated.
    #[error("database: {0}")]
    Store(#[from] crate::storage::StoreError),
    /// The database URL names a backend this build does not have.
    #[error("DATABASE_URL: {0}")]
    Url(String),
    /// A listen address could not be bound.
    #[error("binding {addr}: {source}")]
    Bind {
        /// The address.
        addr: std::net::SocketAddr,
        /// Why.
        source: std::io::Error,
    },
    /// A front end failed.
    #[error("{0}")]
    Serve(String),
}

/// Opens the store `url` names.
pub async fn open_store(url: &str) -> Result<Arc<dyn Store>, ServerError> {
    if url.starts_with("sqlite:") {
        Ok(Arc::new(SqliteStore::open(url).await?))
    } else if url.starts_with("postgres://") || url.starts_with("postgresql://") {
        Ok(Arc::new(PostgresStore::open(url).await?))
    } else {
        Err(ServerError::Url(format!(
            "unsupported database URL {:?}: use sqlite://FILE or postgres://USER@HOST:PORT/DATABASE",
            redact(url)
        )))
    }
}

/// Runs the server until SIGTERM or Ctrl-C.
pub async fn run(config: ServeConfig) -> Result<(), ServerError> {
    let store = open_store(&config.database_url).await?;
    let doorbell = Arc::new(Doorbell::default());
    let live = Arc::new(LiveJobs::default());
    let telemetry = Arc::new(Telemetry::default());
    let workers = config.worker_count();
    let pool = WorkerPool::start(
        workers,
        store.clone(),
        tokio::runtime::Handle::current(),
        doorbell.clone(),
        live.clone(),
        telemetry.clone(),
        WorkerSettings {
            lease: config.lease(),
            heartbeat: Duration::from_millis(100).min(config.lease() / 4),
            poll: Duration::from_millis(250).min(config.lease() / 2),
        },
    );
    let limits = Limits {
        queue_limit: config.queue_limit,
        max_frames_per_job: config.max_frames_per_job,
        max_sync_frames: config.max_sync_frames,
        sync_timeout: config.sync_timeout(),
        sync_solvers: 2 * workers.max(1),
    };
    let service = Arc::new(
        Service::new(store, limits, doorbell, live, telemetry).with_liveness(pool.liveness()),
    );

    let bind = |addr| async move {
        TcpListener::bind(addr)
            .await
            .map_err(|source| ServerError::Bind { addr, source })
    };
    let http_listener = bind(config.http_addr).await?;
    let grpc_listener = bind(config.grpc_addr).await?;
    let http_addr = http_listener
        .local_addr()
        .map_err(|e| ServerError::Serve(e.to_string()))?;
    let grpc_addr = grpc_listener
        .local_addr()
        .map_err(|e| ServerError::Serve(e.to_string()))?;

    let (health, health_service) = tonic_health::server::health_reporter();
    health
        .set_serving::<proto::shape_service_server::ShapeServiceServer<GrpcApi>>()
        .await;
    // Both reflection versions: grpcurl and recent clients speak v1, but
    // Python's grpcio-reflection, grpc_cli and many GUI clients only v1alpha.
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

    let (stop_tx, stop_rx) = watch::channel(false);
    let stopped = |mut rx: watch::Receiver<bool>| async move {
        let _ = rx.wait_for(|stop| *stop).await;
    };
    let http = axum::serve(
        http_listener,
        crate::http::router(service.clone(), config.max_body_bytes),
    )
    .with_graceful_shutdown(stopped(stop_rx.clone()));
    let grpc = tonic::transport::Server::builder()
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(GrpcApi::server(service.clone()))
        .serve_with_incoming_shutdown(
            tonic::transport::server::TcpIncoming::from(grpc_listener),
            stopped(stop_rx.clone()),
        );

    tracing::info!(%http_addr, %grpc_addr, workers, database = %redact(&config.database_url), "eapshape serving");
    // A line for scripts and tests that started us on port 0.
    println!("eapshape listening http={http_addr} grpc={grpc_addr}");

    let (draining, drainer) = (service.clone(), pool.drainer());
    let signals = tokio::spawn(async move {
        wait_for_signal().await;
        tracing::info!(
            "shutdown requested: no new requests or claims; running jobs get the grace period"
        );
        draining.stop_accepting();
        drainer.drain();
        let _ = stop_tx.send(true);
    });
    // After the signal, each front end gets `drain` to finish the requests
    // and streams in flight; a client holding a connection open past that
    // must not hold the shutdown (and the running jobs' grace) hostage.
    let drain = config.grace().min(FRONT_END_DRAIN);
    let bounded = |name: &'static str, rx: watch::Receiver<bool>| async move {
        stopped(rx).await;
        tokio::time::sleep(drain).await;
        tracing::warn!(
            front_end = name,
            "connections still open after the drain period; closing them"
        );
    };
    let (h, g) = tokio::join!(
        async {
            let r = tokio::select! {
                r = http => r.map_err(|e| ServerError::Serve(format!("HTTP: {e}"))),
                _ = bounded("HTTP", stop_rx.clone()) => Ok(()),
            };
            tracing::info!("HTTP front end stopped");
            r
        },
        async {
            let r = tokio::select! {
                r = grpc => r.map_err(|e| ServerError::Serve(format!("gRPC: {e}"))),
                _ = bounded("gRPC", stop_rx.clone()) => Ok(()),
            };
            tracing::info!("gRPC front end stopped");
            r
        }
    );
    signals.abort();
    service.stop_accepting();
    let grace = config.grace();
    tokio::task::spawn_blocking(move || pool.shutdown(grace))
        .await
        .map_err(|e| ServerError::Serve(e.to_string()))?;
    tracing::info!("stopped");
    h.and(g)
}

async fn wait_for_signal() {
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

/// A database URL without its password, for logs.
fn redact(url: &str) -> String {
    match (url.find("://"), url.rfind('@')) {
        (Some(s), Some(at)) if at > s => format!("{}://***@{}", &url[..s], &url[at + 1..]),
        _ => url.to_string(),
    }
}
