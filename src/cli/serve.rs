//! `paintdome serve`: the daemon on its configured address until Ctrl-C or SIGTERM.

use std::path::Path;
use std::process::ExitCode;

use anyhow::{Context, Result};

use paintdome::daemon::{Daemon, DaemonConfig, LoadedConfig};

/// `paintdome serve`.
pub fn serve(config: &Path) -> Result<ExitCode> {
    let loaded = DaemonConfig::load(config)?;
    if let Some(file) = &loaded.token_generated {
        println!("generated the daemon's token in {} (mode 0600)", file.display());
    }
    if !loaded.listen.ip().is_loopback() {
        tracing::warn!(listen = %loaded.listen, "serving a non-loopback address: put TLS in front (docs/daemon.md)");
        eprintln!(
            "warning: serving {} beyond this host; the token travels in clear text without TLS in front",
            loaded.listen
        );
    }
    let runtime = tokio::runtime::Runtime::new()?;
    runtime.block_on(run_daemon(loaded))?;
    // A processing stage still running past the shutdown limit is not waited for.
    runtime.shutdown_timeout(std::time::Duration::from_secs(1));
    Ok(ExitCode::SUCCESS)
}

/// Binds the address, announces the daemon and its resumable sessions, and serves until
/// a shutdown signal.
async fn run_daemon(loaded: LoadedConfig) -> Result<()> {
    let listener = tokio::net::TcpListener::bind(loaded.listen)
        .await
        .with_context(|| format!("binding {}", loaded.listen))?;
    let addr = listener.local_addr()?;
    let daemon = Daemon::new(loaded)?;
    let resumable: Vec<String> = daemon
        .sessions()
        .into_iter()
        .filter(|s| s.resumable)
        .map(|s| s.id)
        .collect();
    println!(
        "paintdome daemon on http://{addr}/ (rig {})",
        daemon.config().rig.name
    );
    for id in &resumable {
        println!("  resumable session {id}: POST /api/sessions/{id}/resume");
    }
    paintdome::daemon::serve(daemon, listener, shutdown_signal()).await?;
    Ok(())
}

/// Completes at Ctrl-C or SIGTERM.
async fn shutdown_signal() {
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        .expect("installing a SIGTERM handler");
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = term.recv() => {}
    }
    eprintln!("shutting down: running sessions pause after their current shot");
}
