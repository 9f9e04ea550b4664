//! `eapshape serve`: the microservice.

use super::CliError;
use crate::config::ServeConfig;

/// Runs the server on a multi-threaded runtime (its threads serve requests;
/// solves run on the worker pool's own threads).
pub(super) fn run(config: ServeConfig) -> Result<(), CliError> {
    init_tracing();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| CliError::Server(format!("starting the async runtime: {e}")))?;
    runtime.block_on(crate::server::run(config)).map_err(|e| {
        tracing::error!(error = %e, "server failed");
        CliError::Server(e.to_string())
    })
}

/// Logs to stderr, filtered by `RUST_LOG` (default `info`).
fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_writer(std::io::stderr)
        .try_init();
}
