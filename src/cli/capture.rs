//! `paintdome capture`: a new session or a resumed one, under the dome's lock, with live
//! progress on standard error and Ctrl-C to pause or abort.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;

use anyhow::Result;
use tokio::runtime::Runtime;

use paintdome::capture::engine::{ControlCommand, RunState};
use paintdome::capture::storage::DiskStorage;
use paintdome::capture::{
    self, BackendSpec, CameraFailurePolicy, CaptureControl, CaptureEngine, CaptureError, Progress,
    RunOutcome, Session, session,
};
use paintdome::dome::ptp::spec::{FaultKind, InjectedFault, PtpBackendSpec};
use paintdome::model::Paint;
use paintdome::rig::Rig;

use super::parse_resolution;

#[derive(clap::Args)]
pub struct CaptureArgs {
    /// Resume the session in this directory (everything else comes from its manifest).
    #[arg(long, conflicts_with_all = ["rig", "paint", "out"])]
    resume: Option<PathBuf>,
    /// The rig file (TOML).
    #[arg(long, required_unless_present = "resume")]
    rig: Option<PathBuf>,
    /// The paint: for the sim backend a preset or paint file; the sample's paint name otherwise.
    #[arg(long, required_unless_present = "resume")]
    paint: Option<String>,
    /// A name for the physical sample.
    #[arg(long, default_value = "")]
    sample: String,
    /// The hardware backend: the simulated dome; simulated PTP cameras over the in-memory
    /// transport (`ptp-sim`) or over PTP/IP on 127.0.0.1 (`ptp-sim-ptpip`); networked PTP/IP
    /// cameras (`ptpip`, with `--ptpip-address`); PTP cameras on USB (`usb`).
    #[arg(long, default_value = "sim", value_parser = ["sim", "ptp-sim", "ptp-sim-ptpip", "ptpip", "usb"])]
    backend: String,
    /// A PTP/IP camera's address (`--backend ptpip`); repeat for each camera.
    #[arg(long = "ptpip-address")]
    ptpip_addresses: Vec<std::net::SocketAddr>,
    /// `--backend ptp-sim`: each simulated camera first answers this many operations with
    /// DeviceBusy, which the client retries.
    #[arg(long, default_value_t = 0)]
    ptp_busy: usize,
    /// The new session's directory (must not exist or be empty).
    #[arg(long, required_unless_present = "resume")]
    out: Option<PathBuf>,
    /// Frame size of the sim backend, WxH.
    #[arg(long, default_value = "256x192", value_parser = parse_resolution)]
    resolution: (u32, u32),
    /// Seed of the sim backend.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Rays per pixel along each axis (sim).
    #[arg(long, default_value_t = 3)]
    supersample: u32,
    /// When a camera keeps failing: stop the session, or skip it and record the gaps.
    #[arg(long, default_value = "stop", value_parser = ["stop", "skip"])]
    on_camera_failure: String,
    /// No progress bar (log lines only).
    #[arg(long)]
    quiet: bool,
}

/// `paintdome capture`.
pub fn capture(args: CaptureArgs) -> Result<ExitCode> {
    // The dome's lock before the session's, so that a dome in use leaves no new session.
    let (_dome_lock, session) = match &args.resume {
        Some(dir) => resumed_session(dir)?,
        None => new_session(&args)?,
    };
    let dir = session.dir.clone();
    let runtime = Runtime::new()?;
    let outcome = run_session(&runtime, session, args.quiet)?;
    Ok(report_outcome(&dir, outcome))
}

/// The session in `dir` to resume, and the lock of its dome.
fn resumed_session(dir: &Path) -> Result<(Option<capture::Lock>, Session)> {
    let manifest = session::read_manifest(dir)?;
    let lock = dome_lock(&manifest.backend, &manifest.rig, dir)?;
    Ok((lock, Session::open(dir)?))
}

/// A new session from the options, and the lock of its dome (taken first).
fn new_session(args: &CaptureArgs) -> Result<(Option<capture::Lock>, Session)> {
    let rig = Rig::load(args.rig.as_ref().expect("clap requires --rig"))?;
    let paint = args.paint.clone().expect("clap requires --paint");
    let backend = capture_backend(args)?;
    let simulated = match &backend {
        BackendSpec::Sim { .. } => true,
        BackendSpec::Ptp { ptp } => ptp.sim_config().is_some(),
    };
    if simulated {
        Paint::resolve(&paint)?;
    }
    let policy = if args.on_camera_failure == "skip" {
        CameraFailurePolicy::Skip
    } else {
        CameraFailurePolicy::Stop
    };
    let out = args.out.as_ref().expect("clap requires --out");
    let lock = dome_lock(&backend, &rig, out)?;
    let manifest = capture::new_manifest(rig, &paint, &args.sample, backend, policy);
    Ok((lock, Session::create(out, manifest)?))
}

/// Runs the session's capture on its dome, with the progress display and Ctrl-C handling.
fn run_session(runtime: &Runtime, session: Session, quiet: bool) -> Result<Result<RunOutcome, CaptureError>> {
    let dome = Arc::new(runtime.block_on(capture::dome_for(&session.manifest))?);
    let settings = capture::settings_for(&session.manifest);
    let control = CaptureControl::default();
    Ok(runtime.block_on(async {
        let mut engine = CaptureEngine::new(
            dome,
            Arc::new(DiskStorage::new()),
            session,
            settings,
            control.clone(),
        );
        let progress = engine.progress();
        let ui = tokio::spawn(show_progress(progress, quiet));
        let signals = tokio::spawn(handle_interrupts(control.clone()));
        let outcome = engine.run().await;
        signals.abort();
        let _ = ui.await;
        outcome
    }))
}

/// Prints how the capture into `dir` ended; the exit code says the same (3: aborted).
fn report_outcome(dir: &Path, outcome: Result<RunOutcome, CaptureError>) -> ExitCode {
    match outcome {
        Ok(RunOutcome::Complete) => {
            println!(
                "{}: complete; check it with `paintdome session verify {}`",
                dir.display(),
                dir.display()
            );
            ExitCode::SUCCESS
        }
        Ok(RunOutcome::Aborted) => {
            println!(
                "{}: aborted; resume with `paintdome capture --resume {}`",
                dir.display(),
                dir.display()
            );
            ExitCode::from(3)
        }
        Err(e) => {
            eprintln!("error: {e}");
            eprintln!("resume with `paintdome capture --resume {}`", dir.display());
            ExitCode::FAILURE
        }
    }
}

/// The lock of the rig's dome, for a backend that drives real cameras; held while
/// capturing into `dir`.
fn dome_lock(backend: &BackendSpec, rig: &Rig, dir: &Path) -> Result<Option<capture::Lock>> {
    if !capture::drives_hardware(backend) {
        return Ok(None);
    }
    let what = format!("paintdome capture into {}", dir.display());
    Ok(Some(capture::Lock::dome(&rig.name, &what)?))
}

/// The backend of a new session, from `paintdome capture`'s options.
fn capture_backend(args: &CaptureArgs) -> Result<BackendSpec> {
    let (seed, resolution, supersample) = (
        args.seed,
        [args.resolution.0, args.resolution.1],
        args.supersample,
    );
    let ptp = match args.backend.as_str() {
        "sim" => {
            return Ok(BackendSpec::Sim {
                seed,
                resolution,
                supersample,
            });
        }
        "ptp-sim" => PtpBackendSpec::SimLoopback {
            seed,
            resolution,
            supersample,
            faults: (args.ptp_busy > 0)
                .then_some(InjectedFault {
                    operation: None,
                    fault: FaultKind::Busy,
                    count: args.ptp_busy,
                })
                .into_iter()
                .collect(),
        },
        "ptp-sim-ptpip" => PtpBackendSpec::SimPtpIp {
            seed,
            resolution,
            supersample,
        },
        "ptpip" => {
            if args.ptpip_addresses.is_empty() {
                anyhow::bail!("--backend ptpip needs at least one --ptpip-address");
            }
            PtpBackendSpec::PtpIp {
                addresses: args.ptpip_addresses.clone(),
            }
        }
        "usb" => PtpBackendSpec::Usb,
        other => anyhow::bail!("no backend {other:?}"),
    };
    Ok(BackendSpec::Ptp { ptp })
}

/// Ctrl-C pauses after the current shot (Enter resumes); a second Ctrl-C aborts.
async fn handle_interrupts(control: CaptureControl) {
    let (enter_tx, mut enter_rx) = tokio::sync::mpsc::unbounded_channel();
    std::thread::spawn(move || {
        let mut line = String::new();
        while std::io::stdin().read_line(&mut line).is_ok_and(|n| n > 0) {
            if enter_tx.send(()).is_err() {
                break;
            }
            line.clear();
        }
    });
    loop {
        tokio::select! {
            r = tokio::signal::ctrl_c() => {
                if r.is_err() {
                    return;
                }
                if control.current() == ControlCommand::Run {
                    eprintln!("\npausing after the current shot: press Enter to resume, Ctrl-C again to abort");
                    control.pause();
                } else {
                    eprintln!("\naborting after the current shot; the session stays resumable");
                    control.abort();
                    return;
                }
            }
            Some(()) = enter_rx.recv() => {
                if control.current() == ControlCommand::Pause {
                    eprintln!("resuming");
                    control.resume();
                }
            }
        }
    }
}

/// Live progress fed from the engine's progress channel: a bar on a terminal, lines in a
/// log.
pub async fn show_progress(mut rx: tokio::sync::watch::Receiver<Progress>, quiet: bool) {
    let total = rx.borrow().frames_total as u64;
    let bar = paintdome::progress::Reporter::new(
        paintdome::progress::Style::for_stderr(quiet),
        "captured",
        total,
        "frames",
    );
    loop {
        let p = rx.borrow_and_update().clone();
        let unhealthy = p.cameras.iter().filter(|c| !c.healthy).count();
        bar.set_message(format!(
            "{:?} loop{} L{:03}  {:.1} frames/s  ETA {}  retries {}  unhealthy {}",
            p.state,
            p.exposure_loop,
            p.flash,
            p.frames_per_second,
            p.eta_seconds.map_or("?".into(), |s| format!("{:.0} s", s)),
            p.retries,
            unhealthy
        ));
        bar.set_position(p.frames_done as u64);
        if matches!(p.state, RunState::Complete | RunState::Aborted | RunState::Failed) {
            bar.finish();
            return;
        }
        if rx.changed().await.is_err() {
            bar.finish();
            return;
        }
    }
}
