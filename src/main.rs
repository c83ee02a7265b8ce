//! The `paintdome` command line. Argument parsing only: the work is in the library.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

use paintdome::capture::engine::{ControlCommand, RunState};
use paintdome::capture::storage::DiskStorage;
use paintdome::capture::{
    self, BackendSpec, CameraFailurePolicy, CaptureControl, CaptureEngine, Progress, RunOutcome, Session,
    session,
};
use paintdome::dome::sim::{SimConfig, SimScene};
use paintdome::geometry::Pose;
use paintdome::model::Paint;
use paintdome::plan::CameraId;
use paintdome::rig::target::LedTarget;
use paintdome::rig::{self, Rig};

/// Control, acquisition and processing for a flash-dome car-paint measurement.
#[derive(Parser)]
#[command(name = "paintdome", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run a capture session (the full plan) on a backend, or resume one.
    Capture(CaptureArgs),
    /// Capture sessions on disk.
    #[command(subcommand)]
    Session(SessionCommand),
    /// Run the daemon: HTTP API, dashboard, sessions, calibration runs.
    Serve {
        /// The daemon's configuration file.
        #[arg(long, default_value = "paintdome.toml")]
        config: PathBuf,
    },
    /// A complete measurement of a preset paint on the simulated mini rig, through every
    /// stage that exists; prints what it produced.
    Demo {
        /// The paint preset.
        #[arg(long, default_value = "green-blue-flip-flop")]
        paint: String,
        /// Output directory (a new session directory is created inside).
        #[arg(long, default_value = "out/demo")]
        out: PathBuf,
        /// Frame size, WxH.
        #[arg(long, default_value = "128x96", value_parser = parse_resolution)]
        resolution: (u32, u32),
    },
    /// Fit the homogeneous BRDF (paper §5.1) to a session's white-balanced HDR images;
    /// writes the paint (and its χ table beside it) and `SESSION/fit/`.
    Fit {
        /// The session directory (with `HDR/` from the radiometry stage).
        session: PathBuf,
        /// K, the number of Cook–Torrance lobes; the last is the clear-coat gloss.
        #[arg(long, default_value_t = 4)]
        lobes: usize,
        /// Where to write the fitted paint.
        #[arg(long)]
        out: PathBuf,
        /// The geometric calibration; default `SESSION/calibration/geometric.toml`.
        #[arg(long)]
        calibration: Option<PathBuf>,
        /// Seeds the multi-start.
        #[arg(long, default_value_t = 1)]
        seed: u64,
    },
    /// Measure throughput.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// Rig description files: show, check, generate.
    #[command(subcommand)]
    Rig(RigCommand),
    /// The simulated dome: render shots, write its ground truth.
    #[command(subcommand)]
    Sim(SimCommand),
}

/// Options shared by the simulator commands.
#[derive(clap::Args)]
struct SimArgs {
    /// The rig file (TOML).
    #[arg(long)]
    rig: PathBuf,
    /// A paint preset (green-blue-flip-flop, silver-metallic, specular-blue) or a paint file.
    #[arg(long)]
    paint: String,
    /// Seeds the truth, the flakes and the noise.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Frame size, WxH.
    #[arg(long, default_value = "256x192", value_parser = parse_resolution)]
    resolution: (u32, u32),
    /// Rays per pixel along each axis.
    #[arg(long, default_value_t = 3)]
    supersample: u32,
}

#[derive(Subcommand)]
enum SimCommand {
    /// Render the frames of one shot (every camera, one flash) as images.
    Shot {
        #[command(flatten)]
        sim: SimArgs,
        /// Exposure loop, 0 = darkest.
        #[arg(long = "loop")]
        exposure_loop: u8,
        /// The flash that fires (0-based camera index).
        #[arg(long)]
        light: u16,
        /// Output directory; frames are written as loopK/LNNN/CNNN.png.
        #[arg(long)]
        out: PathBuf,
    },
    /// Render every camera's frame of the LED calibration board, in darkness.
    Led {
        #[command(flatten)]
        sim: SimArgs,
        /// The target file.
        #[arg(long, default_value = "calibration/led-target-11x11.toml")]
        target: PathBuf,
        /// Board rotation about its normal, degrees; the board lies on the sample plane.
        #[arg(long, default_value_t = 0.0)]
        rotate_deg: f64,
        /// ISO of the exposure.
        #[arg(long, default_value_t = 50)]
        iso: u16,
        /// Output directory; frames are written as led/CNNN.png.
        #[arg(long)]
        out: PathBuf,
    },
    /// Write the simulator's ground truth (TOML).
    Truth {
        #[command(flatten)]
        sim: SimArgs,
        /// Output file; standard output if omitted.
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

fn capture(args: CaptureArgs) -> Result<ExitCode> {
    let session = match &args.resume {
        Some(dir) => Session::open(dir)?,
        None => {
            let rig = Rig::load(args.rig.as_ref().expect("clap requires --rig"))?;
            let paint = args.paint.clone().expect("clap requires --paint");
            Paint::resolve(&paint)?;
            let backend = BackendSpec::Sim {
                seed: args.seed,
                resolution: [args.resolution.0, args.resolution.1],
                supersample: args.supersample,
            };
            let policy = if args.on_camera_failure == "skip" {
                CameraFailurePolicy::Skip
            } else {
                CameraFailurePolicy::Stop
            };
            let manifest = capture::new_manifest(rig, &paint, &args.sample, backend, policy);
            Session::create(args.out.as_ref().expect("clap requires --out"), manifest)?
        }
    };
    let dir = session.dir.clone();
    let dome = std::sync::Arc::new(capture::sim_dome_for(&session.manifest)?);
    let settings = capture::settings_for(&session.manifest);
    let control = CaptureControl::default();
    let runtime = tokio::runtime::Runtime::new()?;
    let outcome = runtime.block_on(async {
        let mut engine = CaptureEngine::new(
            dome,
            std::sync::Arc::new(DiskStorage::new()),
            session,
            settings,
            control.clone(),
        );
        let progress = engine.progress();
        let ui = tokio::spawn(show_progress(progress, args.quiet));
        let signals = tokio::spawn(handle_interrupts(control.clone()));
        let outcome = engine.run().await;
        signals.abort();
        let _ = ui.await;
        outcome
    });
    match outcome {
        Ok(RunOutcome::Complete) => {
            println!(
                "{}: complete; check it with `paintdome session verify {}`",
                dir.display(),
                dir.display()
            );
            Ok(ExitCode::SUCCESS)
        }
        Ok(RunOutcome::Aborted) => {
            println!(
                "{}: aborted; resume with `paintdome capture --resume {}`",
                dir.display(),
                dir.display()
            );
            Ok(ExitCode::from(3))
        }
        Err(e) => {
            eprintln!("error: {e}");
            eprintln!("resume with `paintdome capture --resume {}`", dir.display());
            Ok(ExitCode::FAILURE)
        }
    }
}

fn demo(paint: &str, out: &std::path::Path, resolution: (u32, u32)) -> Result<ExitCode> {
    let start = std::time::Instant::now();
    let rig = rig::bonn::mini_dome();
    Paint::resolve(paint)?;
    // Geometric calibration: the LED board at three placements (in the sample plane, then
    // tilted 20° about x and about y), seen by every camera at 640×480, detected and
    // numbered; then the joint solve, compared with the simulator's true cameras.
    let target = LedTarget::from_toml(
        paintdome::daemon::jobs::LED_TARGET_TOML,
        std::path::Path::new("led-target-11x11.toml"),
    )?;
    let calib_res = (640, 480);
    let scene = SimScene::new(
        rig.clone(),
        &Paint::resolve(paint)?,
        SimConfig {
            resolution: calib_res,
            ..SimConfig::default()
        },
    );
    let led_dir = out.join("calibration-led");
    std::fs::create_dir_all(&led_dir)?;
    let tilt = |axis: nalgebra::Unit<nalgebra::Vector3<f64>>, deg: f64, z: f64| Pose {
        rotation: nalgebra::Rotation3::from_axis_angle(&axis, deg.to_radians()),
        center: nalgebra::Point3::new(0.0, 0.0, z),
    };
    let placements = [
        tilt(nalgebra::Vector3::z_axis(), 0.0, 0.0),
        tilt(nalgebra::Vector3::x_axis(), 20.0, 0.01),
        tilt(nalgebra::Vector3::y_axis(), -20.0, 0.01),
    ];
    let mut observations = Vec::new();
    let mut found = Vec::new();
    for cam in &rig.cameras {
        let mut views = Vec::new();
        let mut n = 0;
        for (k, board) in placements.iter().enumerate() {
            let frame = scene.led_frame(cam.id, &target, board, 50)?;
            frame.save(led_dir.join(format!("P{k}-{}.png", CameraId(cam.id))))?;
            if let Ok(d) = paintdome::calibration::detect::detect_leds(&frame, &target, &Default::default()) {
                n += d.found_count();
                views.push(paintdome::calibration::geometric::BoardView::from_detections(
                    k, &d,
                ));
            }
        }
        found.push(n);
        observations.push(paintdome::calibration::geometric::CameraObservations {
            camera: cam.id,
            resolution: calib_res,
            views,
        });
    }
    println!(
        "1. LED calibration frames: {} cameras × 3 placements, LEDs found per camera {:?} (of 363)",
        rig.cameras.len(),
        found
    );
    let options = paintdome::calibration::geometric::CalibrationOptions {
        per_camera_intrinsics: true,
        ..Default::default()
    };
    match paintdome::calibration::geometric::calibrate(&observations, &target, &rig, &options) {
        Ok(cal) => {
            let worst = cal
                .cameras
                .iter()
                .map(|c| {
                    let truth = &scene.truth.cameras[usize::from(c.camera)];
                    (c.pose.center - nalgebra::Point3::from(truth.position_m)).norm()
                })
                .fold(0.0, f64::max);
            let file = paintdome::calibration::file::CalibrationFile::from_calibration(
                &cal,
                &rig.name,
                &target.name,
            );
            let path = out.join("calibration.toml");
            file.save(&path)?;
            println!(
                "   geometric calibration: RMS reprojection {:.4} px over {} LEDs; worst camera centre {:.2} mm from the truth; written to {}",
                cal.rms_px,
                cal.point_count,
                worst * 1e3,
                path.display()
            );
        }
        Err(e) => println!("   geometric calibration failed: {e}"),
    }
    // The measurement.
    let id = format!(
        "session-{}",
        session::now_rfc3339().replace([':', '-'], "").to_lowercase()
    );
    let dir = out.join(id);
    let backend = BackendSpec::Sim {
        seed: 1,
        resolution: [resolution.0, resolution.1],
        supersample: 2,
    };
    let manifest = capture::new_manifest(rig, paint, "demo", backend, CameraFailurePolicy::Stop);
    let session = Session::create(&dir, manifest)?;
    let dome = std::sync::Arc::new(capture::sim_dome_for(&session.manifest)?);
    let settings = capture::settings_for(&session.manifest);
    let runtime = tokio::runtime::Runtime::new()?;
    let outcome = runtime.block_on(async {
        let mut engine = CaptureEngine::new(
            dome,
            std::sync::Arc::new(DiskStorage::new()),
            session,
            settings,
            CaptureControl::default(),
        );
        let ui = tokio::spawn(show_progress(engine.progress(), false));
        let r = engine.run().await;
        let _ = ui.await;
        r
    })?;
    println!("2. capture: {outcome:?}, session {}", dir.display());
    let report = session::verify(&dir)?;
    println!(
        "3. verify: {} frames intact, {} missing, {} corrupt",
        report.frames_ok,
        report.missing.len(),
        report.corrupt.len()
    );
    println!("   not yet built: HDR merge, fit, BTF compression, preview render");
    println!("artifacts:");
    println!("  {}", dir.join("session.toml").display());
    println!("  {}", dir.join("journal.log").display());
    println!("  {}/frames/loopK/LNNN/CNNN.png", dir.display());
    println!("  {}/PK-CNNN.png (LED calibration frames)", led_dir.display());
    println!("  {}", out.join("calibration.toml").display());
    println!("demo finished in {:.1} s", start.elapsed().as_secs_f64());
    Ok(if report.is_clean() {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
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

/// A live progress bar fed from the engine's progress channel.
async fn show_progress(mut rx: tokio::sync::watch::Receiver<Progress>, quiet: bool) {
    let total = rx.borrow().frames_total as u64;
    let bar = if quiet {
        indicatif::ProgressBar::hidden()
    } else {
        indicatif::ProgressBar::new(total)
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} frames  {msg}")
            .expect("valid template"),
    );
    loop {
        let p = rx.borrow_and_update().clone();
        bar.set_position(p.frames_done as u64);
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

fn dir_bytes(dir: &std::path::Path) -> u64 {
    let mut total = 0;
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            match e.metadata() {
                Ok(m) if m.is_dir() => stack.push(e.path()),
                Ok(m) => total += m.len(),
                Err(_) => {}
            }
        }
    }
    total
}

fn parse_resolution(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s
        .split_once('x')
        .ok_or_else(|| format!("{s:?}: expected WxH, e.g. 256x192"))?;
    let w: u32 = w.parse().map_err(|_| format!("{s:?}: bad width"))?;
    let h: u32 = h.parse().map_err(|_| format!("{s:?}: bad height"))?;
    if w == 0 || h == 0 || w > 8192 || h > 8192 {
        return Err(format!("{s:?}: width and height must be 1..8192"));
    }
    Ok((w, h))
}

impl SimArgs {
    fn scene(&self) -> Result<SimScene> {
        let rig = Rig::load(&self.rig)?;
        let paint = Paint::resolve(&self.paint)?;
        let config = SimConfig {
            seed: self.seed,
            resolution: self.resolution,
            supersample: self.supersample,
            ..SimConfig::default()
        };
        Ok(SimScene::new(rig, &paint, config))
    }
}

#[derive(clap::Args)]
struct CaptureArgs {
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
    /// The hardware backend.
    #[arg(long, default_value = "sim", value_parser = ["sim"])]
    backend: String,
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

#[derive(Subcommand)]
enum SessionCommand {
    /// Re-read every frame against the journal; report missing, corrupt and extra files.
    Verify {
        /// The session directory.
        dir: PathBuf,
    },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// A full capture session: the engine's per-frame overhead against an instant fake
    /// backend (`--backend fake`), or the wall time on the simulated dome.
    Capture {
        /// The rig file (TOML).
        #[arg(long)]
        rig: PathBuf,
        /// `fake`: precomputed frames, no backend cost; `sim`: the simulated dome.
        #[arg(long, default_value = "fake", value_parser = ["fake", "sim"])]
        backend: String,
        /// Paint of the sim backend.
        #[arg(long, default_value = "silver-metallic")]
        paint: String,
        /// Frame size, WxH.
        #[arg(long, default_value = "64x64", value_parser = parse_resolution)]
        resolution: (u32, u32),
        /// Rays per pixel along each axis (sim).
        #[arg(long, default_value_t = 3)]
        supersample: u32,
        /// Session directory (must not exist); a temporary one if omitted.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Extraction + fit time on a Bonn-rig session with ideal radiometry (HDR written from
    /// the simulator's radiance for the pairs the sample sets use); exports the sample sets
    /// for `benches/fit_scipy.py`.
    Fit {
        /// The paint preset.
        #[arg(long, default_value = "green-blue-flip-flop")]
        paint: String,
        /// Frame size, WxH.
        #[arg(long, default_value = "128x96", value_parser = parse_resolution)]
        resolution: (u32, u32),
        /// Session directory (must not exist); a temporary one if omitted.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Write the sample sets here (`samples.json` and raw f32 arrays).
        #[arg(long)]
        export: Option<PathBuf>,
    },
    /// Frames per second of the simulated dome (render, sensor, PNG encoding).
    Sim {
        #[command(flatten)]
        sim: SimArgs,
        /// Shots to render (each is one frame per camera).
        #[arg(long, default_value_t = 2)]
        shots: u16,
    },
}

#[derive(Subcommand)]
enum RigCommand {
    /// Print a rig's cameras, standards, loops and plan size.
    Show {
        /// The rig file (TOML).
        rig: PathBuf,
    },
    /// Validate a rig file; exits non-zero and lists every problem.
    Check {
        /// The rig file (TOML).
        rig: PathBuf,
    },
    /// Write a generated rig file (bonn-dome-151 or mini-dome).
    Generate {
        /// Which layout.
        #[arg(value_parser = rig::bonn::GENERATED_NAMES)]
        layout: String,
        /// Output file; standard output if omitted.
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    match run(Cli::parse()) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Command::Rig(RigCommand::Show { rig }) => {
            print!("{}", Rig::load(&rig)?.describe());
        }
        Command::Rig(RigCommand::Check { rig }) => match Rig::load(&rig) {
            Ok(r) => println!(
                "{}: ok ({} cameras, {} loops)",
                rig.display(),
                r.cameras.len(),
                r.loops.len()
            ),
            Err(e) => {
                eprintln!("{e}");
                return Ok(ExitCode::FAILURE);
            }
        },
        Command::Rig(RigCommand::Generate { layout, out }) => {
            let text = rig::bonn::generated(&layout).context("unknown layout")?.to_toml();
            match out {
                Some(path) => {
                    std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?
                }
                None => print!("{text}"),
            }
        }
        Command::Sim(SimCommand::Shot {
            sim,
            exposure_loop,
            light,
            out,
        }) => {
            let scene = sim.scene()?;
            let start = std::time::Instant::now();
            let paths = scene.write_shot(exposure_loop, light, &out)?;
            println!(
                "wrote {} frames under {} in {:.2} s",
                paths.len(),
                out.display(),
                start.elapsed().as_secs_f64()
            );
        }
        Command::Sim(SimCommand::Led {
            sim,
            target,
            rotate_deg,
            iso,
            out,
        }) => {
            let scene = sim.scene()?;
            let target = LedTarget::load(&target)?;
            let pose = Pose {
                rotation: nalgebra::Rotation3::from_axis_angle(
                    &nalgebra::Vector3::z_axis(),
                    rotate_deg.to_radians(),
                ),
                center: nalgebra::Point3::origin(),
            };
            let dir = out.join("led");
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            for cam in &scene.rig.cameras {
                let img = scene.led_frame(cam.id, &target, &pose, iso)?;
                let path = dir.join(format!("{}.png", CameraId(cam.id)));
                img.save(&path)
                    .with_context(|| format!("writing {}", path.display()))?;
            }
            println!(
                "wrote {} LED frames under {}",
                scene.rig.cameras.len(),
                dir.display()
            );
        }
        Command::Capture(args) => return capture(args),
        Command::Serve { config } => {
            let loaded = paintdome::daemon::DaemonConfig::load(&config)?;
            let runtime = tokio::runtime::Runtime::new()?;
            runtime.block_on(async move {
                let listener = tokio::net::TcpListener::bind(loaded.listen)
                    .await
                    .with_context(|| format!("binding {}", loaded.listen))?;
                let addr = listener.local_addr()?;
                let daemon = paintdome::daemon::Daemon::new(loaded);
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
                let shutdown = async {
                    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
                        .expect("installing a SIGTERM handler");
                    tokio::select! {
                        _ = tokio::signal::ctrl_c() => {}
                        _ = term.recv() => {}
                    }
                    eprintln!("shutting down: running sessions pause after their current shot");
                };
                paintdome::daemon::serve(daemon, listener, shutdown).await?;
                anyhow::Ok(())
            })?;
        }
        Command::Demo {
            paint,
            out,
            resolution,
        } => return demo(&paint, &out, resolution),
        Command::Session(SessionCommand::Verify { dir }) => {
            let r = session::verify(&dir)?;
            println!("{}: {} frames intact", dir.display(), r.frames_ok);
            let mut problems = 0;
            let mut list = |what: &str, items: Vec<String>| {
                if !items.is_empty() {
                    problems += items.len();
                    println!("{what} ({}):", items.len());
                    for i in items.iter().take(20) {
                        println!("  {i}");
                    }
                    if items.len() > 20 {
                        println!("  … and {} more", items.len() - 20);
                    }
                }
            };
            list("missing", r.missing.iter().map(|f| f.to_string()).collect());
            list(
                "gaps",
                r.gaps.iter().map(|(f, why)| format!("{f}: {why}")).collect(),
            );
            list(
                "corrupt",
                r.corrupt.iter().map(|(f, why)| format!("{f}: {why}")).collect(),
            );
            list(
                "extra files",
                r.extra.iter().map(|p| p.display().to_string()).collect(),
            );
            list(
                "recorded twice",
                r.duplicates
                    .iter()
                    .map(|(l, f)| format!("{f} (journal line {l})"))
                    .collect(),
            );
            list(
                "outside the plan",
                r.outside_plan.iter().map(|f| f.to_string()).collect(),
            );
            if problems > 0 {
                return Ok(ExitCode::FAILURE);
            }
        }
        Command::Bench(BenchCommand::Capture {
            rig,
            backend,
            paint,
            resolution,
            supersample,
            out,
        }) => {
            let rig = Rig::load(&rig)?;
            let tmp;
            let dir = match out {
                Some(d) => d,
                None => {
                    tmp = std::env::temp_dir().join(format!("paintdome-bench-{}", std::process::id()));
                    tmp
                }
            };
            let spec = BackendSpec::Sim {
                seed: 1,
                resolution: [resolution.0, resolution.1],
                supersample,
            };
            let manifest = capture::new_manifest(rig, &paint, "bench", spec, CameraFailurePolicy::Stop);
            let session = Session::create(&dir, manifest)?;
            let settings = capture::settings_for(&session.manifest);
            let frames = session.plan.frame_count();
            let runtime = tokio::runtime::Runtime::new()?;
            let start = std::time::Instant::now();
            let (outcome, bytes) = if backend == "fake" {
                let dome = std::sync::Arc::new(paintdome::dome::fake::FakeDome::precomputed(
                    session.plan.camera_count,
                    resolution.0,
                    resolution.1,
                ));
                let mut e = CaptureEngine::new(
                    dome,
                    std::sync::Arc::new(DiskStorage::new()),
                    session,
                    settings,
                    CaptureControl::default(),
                );
                (runtime.block_on(e.run())?, dir_bytes(&dir))
            } else {
                let dome = std::sync::Arc::new(capture::sim_dome_for(&session.manifest)?);
                let mut e = CaptureEngine::new(
                    dome,
                    std::sync::Arc::new(DiskStorage::new()),
                    session,
                    settings,
                    CaptureControl::default(),
                );
                (runtime.block_on(e.run())?, dir_bytes(&dir))
            };
            let secs = start.elapsed().as_secs_f64();
            println!(
                "capture bench: backend {backend}, {}x{}: {frames} frames ({:?}) in {secs:.1} s = {:.1} frames/s, {:.3} ms/frame, {:.1} MB written, under {}",
                resolution.0,
                resolution.1,
                outcome,
                frames as f64 / secs,
                secs * 1e3 / frames as f64,
                bytes as f64 / 1e6,
                dir.display()
            );
        }
        Command::Fit {
            session,
            lobes,
            out,
            calibration,
            seed,
        } => run_fit(&session, lobes, &out, calibration, seed)?,
        Command::Bench(BenchCommand::Fit {
            paint,
            resolution,
            out,
            export,
        }) => bench_fit(&paint, resolution, out, export)?,
        Command::Bench(BenchCommand::Sim { sim, shots }) => {
            let scene = sim.scene()?;
            let r = scene.bench(shots)?;
            println!(
                "sim bench: rig {}, paint {}, {}x{}, supersample {}: {} frames in {:.2} s = {:.1} frames/s ({:.1} kB/frame PNG)",
                scene.rig.name,
                scene.truth.paint.name,
                sim.resolution.0,
                sim.resolution.1,
                sim.supersample,
                r.frames,
                r.seconds,
                r.frames_per_second(),
                r.encoded_bytes as f64 / r.frames as f64 / 1e3
            );
        }
        Command::Sim(SimCommand::Truth { sim, out }) => {
            let text = sim.scene()?.truth.to_toml();
            match out {
                Some(path) => {
                    std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?
                }
                None => print!("{text}"),
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// `paintdome fit`.
fn run_fit(
    session: &std::path::Path,
    lobes: usize,
    out: &std::path::Path,
    calibration: Option<PathBuf>,
    seed: u64,
) -> Result<()> {
    let options = paintdome::fit::FitOptions {
        lobes,
        calibration,
        optimise: paintdome::fit::OptimiseOptions {
            seed,
            ..Default::default()
        },
        ..Default::default()
    };
    let outcome = paintdome::fit::fit_session(session, &options)?;
    paintdome::fit::write_paint(&outcome.paint, out)?;
    println!("{}", outcome.report.summary());
    println!("k_d = {:.6}", outcome.paint.k_d);
    for (i, l) in outcome.paint.lobes.iter().enumerate() {
        println!("lobe {i}: k_s = {:.6}, m = {:.6}, F0 = {:.6}", l.k_s, l.m, l.f0);
    }
    println!(
        "wrote {} (χ table {}), {}",
        out.display(),
        paintdome::fit::chi_file_name(out),
        session.join("fit").display()
    );
    Ok(())
}

/// `paintdome bench fit`.
fn bench_fit(
    paint: &str,
    resolution: (u32, u32),
    out: Option<PathBuf>,
    export: Option<PathBuf>,
) -> Result<()> {
    use paintdome::fit::{self, ideal, samples};
    let truth = Paint::resolve(paint)?;
    let rig = rig::bonn::bonn_dome_151();
    let scene = SimScene::new(
        rig,
        &truth,
        SimConfig {
            seed: 3,
            resolution,
            supersample: 2,
            ..SimConfig::default()
        },
    );
    let tmp = tempfile_dir()?;
    let dir = out.unwrap_or_else(|| tmp.join("session"));
    let options = fit::FitOptions {
        lobes: truth.lobes.len(),
        ..Default::default()
    };
    let cal = ideal::calibration_from_truth(&scene);
    let pairs = samples::planned_pairs(&scene.rig, &cal, &options.samples);
    let t = std::time::Instant::now();
    ideal::write_ideal_session(&dir, &scene, paint, &pairs, true)?;
    let render_s = t.elapsed().as_secs_f64();
    let outcome = fit::fit_session(&dir, &options)?;
    let r = &outcome.report;
    println!(
        "fit bench: Bonn rig (151 cameras), {paint}, {}x{}, ideal radiometry ({} pairs rendered in {render_s:.1} s, not timed)",
        resolution.0,
        resolution.1,
        pairs.len()
    );
    println!(
        "  extraction {:.2} s + fit {:.2} s = {:.2} s (the paper: about 30 min); {} SR1 iterations in {} runs",
        r.extraction_seconds,
        r.fit_seconds,
        r.extraction_seconds + r.fit_seconds,
        r.iterations(),
        r.runs.len()
    );
    println!(
        "  diffuse/glitter set: {} samples, mean |log| {:.5}; gloss set: {} samples, mean |log| {:.5}",
        r.diffuse_set.samples,
        r.diffuse_set.mean_abs_log_error,
        r.gloss_set.samples,
        r.gloss_set.mean_abs_log_error
    );
    if let Some(export) = export {
        fit::report::export_samples(&export, &outcome.sets, truth.lobes.len())?;
        println!("  sample sets exported to {}", export.display());
    }
    Ok(())
}

/// A fresh directory under the system's temporary directory.
fn tempfile_dir() -> Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!("paintdome-bench-fit-{}", std::process::id()));
    if dir.exists() {
        std::fs::remove_dir_all(&dir).with_context(|| format!("removing {}", dir.display()))?;
    }
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    Ok(dir)
}
