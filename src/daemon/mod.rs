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

/// How long open connections (event streams, downloads) get to finish once a shutdown
/// begins, before they are closed.
pub const HTTP_DRAIN: std::time::Duration = std::time::Duration::from_secs(2);

/// Serves the API until `shutdown` resolves. Then, at once, refuses new jobs, pauses
/// running sessions after their shot (they stay resumable) and ends event streams; gives
/// open connections [`HTTP_DRAIN`], and running jobs `limits.shutdown_seconds`, and returns.
pub async fn serve(
    daemon: Daemon,
    listener: tokio::net::TcpListener,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let app = router(daemon.clone());
    let d = daemon.clone();
    let server = axum::serve(listener, app).with_graceful_shutdown(async move {
        shutdown.await;
        d.begin_shutdown();
    });
    let mut stopping = daemon.shutdown_signal();
    tokio::select! {
        served = std::future::IntoFuture::into_future(server) => served?,
        _ = async {
            let _ = stopping.wait_for(|s| *s).await;
            tokio::time::sleep(HTTP_DRAIN).await;
        } => tracing::warn!("closing connections still open after {HTTP_DRAIN:?}"),
    }
    daemon.shutdown().await;
    Ok(())
}
