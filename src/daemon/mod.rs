//! The daemon: an HTTP API (axum) over capture sessions, calibration runs and the
//! processing pipeline, with live progress, metrics and a dashboard.
//!
//! - [`config`]: `paintdome.toml`, validated like a rig file.
//! - [`jobs`]: sessions and calibration runs, one hardware job at a time, the pipeline.
//! - [`recalibration`]: geometric recalibration through the dome: LED frames, then the solve.
//! - [`api`]: the HTTP routes (documented in README.md, "HTTP API"), SSE, metrics.

pub mod api;
pub mod config;
pub mod jobs;
pub mod recalibration;

pub use api::router;
pub use config::{DaemonConfig, LoadedConfig};
pub use jobs::Daemon;

/// Serves the API until `shutdown` resolves; then pauses running sessions cleanly (they
/// stay resumable) and returns.
pub async fn serve(
    daemon: Daemon,
    listener: tokio::net::TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let app = router(daemon.clone());
    axum::serve(listener, app)
        .with_graceful_shutdown(shutdown)
        .await?;
    daemon.shutdown().await;
    Ok(())
}
