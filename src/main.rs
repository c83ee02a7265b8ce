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
use paintdome::dome::ptp::spec::{FaultKind, InjectedFault, PtpBackendSpec};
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
    /// Run the processing pipeline on a captured session, as the daemon does after a
    /// capture: verify, hdr, fit, btf, preview (or the `--stages` given), each reading what
    /// the one before wrote.
    Run {
        /// The session directory.
        dir: PathBuf,
        /// The stages to run, comma-separated (all by default); they run in the
        /// pipeline's order.
        #[arg(long, value_delimiter = ',')]
        stages: Vec<String>,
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
        /// Frame size, WxH (at 256×192 every camera sees the standards well enough to white-balance).
        #[arg(long, default_value = "256x192", value_parser = parse_resolution)]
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
    /// Calibrate the dome.
    #[command(subcommand)]
    Calibrate(CalibrateCommand),
    /// Render a paint on a shape under an HDR environment: OpenEXR + tone-mapped PNG.
    Render(RenderArgs),
    /// Measure throughput.
    #[command(subcommand)]
    Bench(BenchCommand),
    /// Merge a session's exposure loops into white-balanced HDR images (OpenEXR f32).
    Hdr {
        /// The session directory.
        session: PathBuf,
        /// The radiometric calibration; default SESSION/calibration/radiometric.toml.
        #[arg(long)]
        calibration: Option<PathBuf>,
        /// Output directory; default SESSION/HDR.
        #[arg(long)]
        out: Option<PathBuf>,
        /// The dome geometry: a geometric calibration file, or `nominal`; default
        /// SESSION/calibration/geometric.toml if it exists, else nominal.
        #[arg(long, value_name = "FILE")]
        geometric_calibration: Option<String>,
    },
    /// Rig description files: show, check, generate.
    #[command(subcommand)]
    Rig(RigCommand),
    /// The simulated dome: render shots, write its ground truth.
    #[command(subcommand)]
    Sim(SimCommand),
    /// The flake BTF: subtract the paint from a session's HDR images, compress per view
    /// with PCA, MIP-map, write a `.btf` file.
    Compress(CompressArgs),
    /// `.btf` files.
    #[command(subcommand)]
    Btf(BtfCommand),
}

#[derive(clap::Args)]
struct CompressArgs {
    /// The session directory (HDR images in SESSION/HDR).
    session: PathBuf,
    /// The fitted paint (TOML), or a preset name.
    #[arg(long)]
    paint: String,
    /// Principal components per view.
    #[arg(long, default_value_t = 25)]
    components: usize,
    /// Keep the fewest components reaching this captured-energy fraction (at most
    /// --components) instead of exactly --components.
    #[arg(long)]
    energy: Option<f64>,
    /// Output file.
    #[arg(long)]
    out: PathBuf,
    /// The geometric calibration [default: SESSION/calibration/geometric.toml].
    #[arg(long)]
    calibration: Option<PathBuf>,
    /// Texels along each side of the patch.
    #[arg(long, default_value_t = 128)]
    texels: u32,
    /// Side of the patch, millimetres.
    #[arg(long, default_value_t = 12.0)]
    patch_mm: f64,
    /// Block scalar type: f16 or f32.
    #[arg(long, default_value = "f16", value_parser = ["f16", "f32"])]
    scalar: String,
}

#[derive(Subcommand)]
enum BtfCommand {
    /// Print a `.btf` file's header and sizes (verifies every checksum).
    Info {
        /// The `.btf` file.
        file: PathBuf,
    },
}

#[derive(Subcommand)]
enum CalibrateCommand {
    /// Geometric calibration: photograph the LED board at each placement with every
    /// camera, detect and number the LEDs, solve, and grade every camera.
    Geometric(GeometricArgs),
    /// Response curves, black levels and loop exposures from a capture of the standards.
    Radiometric {
        /// The (calibration) capture session.
        #[arg(long)]
        session: PathBuf,
        /// The calibration file to write, e.g. calibration/radiometric-2026-12-13.toml.
        #[arg(long)]
        out: PathBuf,
        /// The dome geometry: a geometric calibration file, or `nominal`; default
        /// SESSION/calibration/geometric.toml if it exists, else nominal.
        #[arg(long, value_name = "FILE")]
        geometric_calibration: Option<String>,
    },
}

#[derive(clap::Args)]
struct GeometricArgs {
    /// The rig file (TOML).
    #[arg(long)]
    rig: PathBuf,
    /// The dome backend; `sim` places the board itself at the suggested placements.
    #[arg(long, default_value = "sim", value_parser = ["sim"])]
    backend: String,
    /// The LED target file.
    #[arg(long, default_value = "calibration/led-target-11x11.toml")]
    target: PathBuf,
    /// Board placements: the first N suggested ones (the sim backend offers 13, the
    /// default); 0 lies flat in the sample plane, 7–12 are tilted by 45° for the grazing
    /// cameras.
    #[arg(long, default_value_t = paintdome::daemon::jobs::LED_PLACEMENTS)]
    placements: usize,
    /// Frame size of the simulated cameras, WxH.
    #[arg(long, default_value = "640x480", value_parser = parse_resolution)]
    resolution: (u32, u32),
    /// Seeds the simulated dome's true cameras and noise.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Shared intrinsics only (the paper's step I), no per-camera release.
    #[arg(long)]
    shared_intrinsics: bool,
    /// A camera with a larger RMS reprojection error is flagged, pixels.
    #[arg(long, default_value_t = 0.1)]
    max_rms_px: f64,
    /// The calibration file to write; the run's frames and quality table go beside it,
    /// in a directory of the same name without the extension.
    #[arg(long)]
    out: PathBuf,
    /// Solve again from the frames of an earlier run (its run directory), capturing none.
    #[arg(long)]
    frames: Option<PathBuf>,
    /// Compare with the simulator's true cameras: median and worst of the centre, focal
    /// length, principal point, and held-out image positions and ω_o; per camera as JSON
    /// beside the calibration (`truth.json`).
    #[arg(long)]
    truth: bool,
}

fn calibrate_geometric(args: GeometricArgs) -> Result<ExitCode> {
    use paintdome::calibration::procedure::{ProcedureOptions, suggested_placements};
    use paintdome::daemon::recalibration::{LedRun, recalibrate_geometric};
    let rig = Rig::load(&args.rig)?;
    let target = LedTarget::load(&args.target)?;
    let poses = suggested_placements();
    anyhow::ensure!(
        (1..=poses.len()).contains(&args.placements),
        "--placements: the sim backend offers 1 to {} placements",
        poses.len()
    );
    let dome = paintdome::dome::sim::SimDome::new(
        rig.clone(),
        &Paint::preset("silver-metallic").expect("a preset"),
        SimConfig {
            seed: args.seed,
            resolution: args.resolution,
            ..SimConfig::default()
        },
    );
    let run_dir = args.out.with_extension("");
    let mut options = ProcedureOptions {
        max_rms_px: args.max_rms_px,
        ..ProcedureOptions::default()
    };
    options.calibration.per_camera_intrinsics = !args.shared_intrinsics;
    let spec = LedRun {
        rig: &rig,
        target: &target,
        placements: args.placements,
        out: &run_dir,
        options: &options,
    };
    let start = std::time::Instant::now();
    let (run, file) = if let Some(frames) = &args.frames {
        let run = paintdome::calibration::procedure::calibrate_from_frames(
            frames,
            args.placements,
            &rig,
            &target,
            &options,
        )?;
        std::fs::create_dir_all(&run_dir)?;
        let file = run_dir.join("geometric.toml");
        paintdome::calibration::CalibrationFile::from_calibration(&run.calibration, &rig.name, &target.name)
            .save(&file)?;
        (run, file)
    } else {
        let runtime = tokio::runtime::Runtime::new()?;
        let done = runtime.block_on(recalibrate_geometric(
            &dome,
            spec,
            |k| {
                dome.place_board(Some((target.clone(), poses[k])));
                Ok(())
            },
            |p| {
                eprintln!(
                    "placement {}: {}/{} frames",
                    p.placement, p.frames_done, p.frames_total
                )
            },
        ))?;
        (done.run, done.file)
    };
    let run = &run;
    print!("{}", run.quality_table());
    if let Some(parent) = args.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)?;
    }
    std::fs::copy(&file, &args.out).with_context(|| format!("writing {}", args.out.display()))?;
    // The simulated dome knows its true cameras: say how close the solve came.
    let truth = &dome.scene().truth;
    let (mut centre, mut focal) = (0.0_f64, 0.0_f64);
    for c in &run.calibration.cameras {
        let t = truth.cameras[usize::from(c.camera)].camera_model(Some(args.resolution));
        centre = centre.max((c.pose.center - t.pose.center).norm());
        focal = focal.max((c.intrinsics.fx_px / t.intrinsics.fx_px - 1.0).abs());
    }
    println!(
        "against the simulator's true cameras: worst centre {:.3} mm, worst focal length {:.3} %",
        centre * 1e3,
        focal * 100.0
    );
    if args.truth {
        let report = paintdome::calibration::check::TruthReport::new(
            &run.calibration,
            |id| {
                truth
                    .cameras
                    .get(usize::from(id))
                    .map(|t| t.camera_model(Some(args.resolution)))
            },
            rig.sample.size_m,
        );
        print!("{}", report.summary());
        let path = run_dir.join("truth.json");
        std::fs::write(&path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    println!(
        "detection {:.1} ms per frame ({} frames), solve {:.2} s ({} solves), total {:.1} s",
        run.detect_seconds_per_frame * 1e3,
        run.frames,
        run.solve_seconds,
        run.solves,
        start.elapsed().as_secs_f64()
    );
    println!(
        "calibration written to {} (run directory {})",
        args.out.display(),
        run_dir.display()
    );
    Ok(ExitCode::SUCCESS)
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
    // The dome's lock before the session's, so that a dome in use leaves no new session.
    let _dome_lock;
    let session = match &args.resume {
        Some(dir) => {
            let manifest = session::read_manifest(dir)?;
            _dome_lock = dome_lock(&manifest.backend, &manifest.rig, dir)?;
            Session::open(dir)?
        }
        None => {
            let rig = Rig::load(args.rig.as_ref().expect("clap requires --rig"))?;
            let paint = args.paint.clone().expect("clap requires --paint");
            let backend = capture_backend(&args)?;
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
            _dome_lock = dome_lock(&backend, &rig, out)?;
            let manifest = capture::new_manifest(rig, &paint, &args.sample, backend, policy);
            Session::create(out, manifest)?
        }
    };
    let dir = session.dir.clone();
    let runtime = tokio::runtime::Runtime::new()?;
    let dome = std::sync::Arc::new(runtime.block_on(capture::dome_for(&session.manifest))?);
    let settings = capture::settings_for(&session.manifest);
    let control = CaptureControl::default();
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

/// The lock of the rig's dome, for a backend that drives real cameras; held while
/// capturing into `dir`.
fn dome_lock(backend: &BackendSpec, rig: &Rig, dir: &std::path::Path) -> Result<Option<capture::Lock>> {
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

fn demo(paint: &str, out: &std::path::Path, resolution: (u32, u32)) -> Result<ExitCode> {
    let start = std::time::Instant::now();
    let rig = rig::bonn::mini_dome();
    Paint::resolve(paint)?;
    // Geometric calibration: the LED board at the suggested placements, photographed in
    // darkness by every camera at 640×480 through the dome backend, detected, numbered,
    // solved, and compared with the simulator's true cameras.
    use paintdome::calibration::procedure::{ProcedureOptions, suggested_placements};
    use paintdome::daemon::recalibration::{LedRun, recalibrate_geometric};
    let target = LedTarget::from_toml(
        paintdome::daemon::jobs::LED_TARGET_TOML,
        std::path::Path::new("led-target-11x11.toml"),
    )?;
    let calib_res = (640, 480);
    let led_dome = paintdome::dome::sim::SimDome::new(
        rig.clone(),
        &Paint::resolve(paint)?,
        SimConfig {
            resolution: calib_res,
            ..SimConfig::default()
        },
    );
    let led_dir = out.join("calibration-led");
    let poses = suggested_placements();
    let placements = paintdome::daemon::jobs::LED_PLACEMENTS;
    let runtime = tokio::runtime::Runtime::new()?;
    let calibrated = runtime.block_on(recalibrate_geometric(
        &led_dome,
        LedRun {
            rig: &rig,
            target: &target,
            placements,
            out: &led_dir,
            options: &ProcedureOptions::default(),
        },
        |k| {
            led_dome.place_board(Some((target.clone(), poses[k])));
            Ok(())
        },
        |_| {},
    ))?;
    let cal = &calibrated.run.calibration;
    let worst = cal
        .cameras
        .iter()
        .map(|c| {
            let truth = &led_dome.scene().truth.cameras[usize::from(c.camera)];
            (c.pose.center - nalgebra::Point3::from(truth.position_m)).norm()
        })
        .fold(0.0, f64::max);
    let flagged = calibrated.run.cameras.iter().filter(|q| !q.is_good()).count();
    println!(
        "1. geometric calibration: {} cameras × {placements} LED-board placements; RMS reprojection {:.4} px over {} LEDs; {flagged} cameras flagged; worst camera centre {:.2} mm from the truth",
        rig.cameras.len(),
        cal.rms_px,
        cal.point_count,
        worst * 1e3,
    );
    let calibration_file = calibrated.file.clone();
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
    // The session refers to the calibration in force: a copy inside the session.
    let layout = paintdome::pipeline::SessionLayout::new(&dir);
    std::fs::create_dir_all(layout.calibration_dir())?;
    std::fs::copy(&calibration_file, layout.geometric_calibration())?;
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
    // The processing pipeline, as the daemon runs it: verify, HDR + white balance, fit,
    // flake BTF, preview.
    let failed = !run_stages(&layout, &paintdome::pipeline::StageName::ALL, 3);
    if let (Ok(fitted), Some(truth)) = (Paint::load(&layout.fitted_paint()), Paint::preset(paint)) {
        println!("fitted parameters beside the simulator's truth:");
        println!("  k_d     fitted {:.5}  true {:.5}", fitted.k_d, truth.k_d);
        for (i, (f, t)) in fitted.lobes.iter().zip(&truth.lobes).enumerate() {
            println!(
                "  lobe {i}  fitted k_s {:.4} m {:.4} F0 {:.4}   true k_s {:.4} m {:.4} F0 {:.4}",
                f.k_s, f.m, f.f0, t.k_s, t.m, t.f0
            );
        }
    }
    println!("artifacts:");
    println!("  {}", dir.join("session.toml").display());
    println!("  {}", dir.join("journal.log").display());
    println!("  {}/frames/loopK/LNNN/CNNN.png", dir.display());
    println!("  {}/PK/CNNN.png (LED calibration frames)", led_dir.display());
    println!("  {} (and quality.json beside it)", calibration_file.display());
    println!(
        "  {}/calibration/geometric.toml (the session's copy)",
        dir.display()
    );
    println!("demo finished in {:.1} s", start.elapsed().as_secs_f64());
    Ok(if !failed {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

/// Runs `stages` of the pipeline on a session, numbering the printed lines from `first`;
/// whether every stage succeeded.
fn run_stages(
    layout: &paintdome::pipeline::SessionLayout,
    stages: &[paintdome::pipeline::StageName],
    first: usize,
) -> bool {
    use paintdome::pipeline::StageEvent;
    let mut n = first;
    paintdome::pipeline::run(layout, stages, |event| {
        if let StageEvent::Finished {
            name,
            seconds,
            result,
        } = event
        {
            match result {
                Ok(report) => {
                    println!("{n}. {name} ({seconds:.1} s): {}", report.summary);
                    for w in &report.warnings {
                        println!("   warning: {w}");
                    }
                }
                Err(e) => println!("{n}. {name} FAILED ({seconds:.1} s): {e}"),
            }
            n += 1;
        }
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

/// Live progress fed from the engine's progress channel: a bar on a terminal, lines in a
/// log.
async fn show_progress(mut rx: tokio::sync::watch::Receiver<Progress>, quiet: bool) {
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
    /// Samples per second of the preview renderer (sun and sky, sphere, synthetic flakes).
    Render {
        /// A paint preset or paint file.
        #[arg(long, default_value = "silver-metallic")]
        paint: String,
        /// Image size, WxH.
        #[arg(long, default_value = "512x512", value_parser = parse_resolution)]
        size: (u32, u32),
        /// Paths per pixel.
        #[arg(long, default_value_t = 64)]
        spp: u32,
        /// `sky`, `studio` or a lat-long OpenEXR.
        #[arg(long, default_value = "sky")]
        env: String,
        /// `sphere`, `panel` or FILE.obj.
        #[arg(long, default_value = "sphere")]
        shape: String,
    },
    /// Megapixels per second of the HDR merge, and of OpenCV's MergeDebevec on the same
    /// 8-bit frames (`--opencv`: runs benches/hdr_opencv.py, which needs numpy and
    /// opencv-python-headless).
    Hdr {
        /// The session directory.
        session: PathBuf,
        /// The radiometric calibration; default SESSION/calibration/radiometric.toml.
        #[arg(long)]
        calibration: Option<PathBuf>,
        /// (camera, flash) groups to merge.
        #[arg(long, default_value_t = 40)]
        groups: usize,
        /// Passes over the groups.
        #[arg(long, default_value_t = 3)]
        repeat: usize,
        /// Worker threads.
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Also run the OpenCV comparison.
        #[arg(long)]
        opencv: bool,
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
        /// Then run `benches/fit_scipy.py` (numpy, scipy) on the exported sets.
        #[arg(long)]
        scipy: bool,
    },
    /// Frames per second of the simulated dome (render, sensor, PNG encoding).
    Sim {
        #[command(flatten)]
        sim: SimArgs,
        /// Shots to render (each is one frame per camera).
        #[arg(long, default_value_t = 2)]
        shots: u16,
    },
    /// PTP GetObject throughput: the session client over the in-memory loopback and over
    /// PTP/IP on 127.0.0.1, and `gphoto2 --get-file` of the same object from the same server.
    Ptp {
        /// Object sizes in MB (10^6 bytes).
        #[arg(long, value_delimiter = ',', default_value = "4,20")]
        sizes_mb: Vec<usize>,
        /// Downloads per size and path.
        #[arg(long, default_value_t = 3)]
        repeat: usize,
        /// The gphoto2 executable; `none` to skip it.
        #[arg(long, default_value = "gphoto2")]
        gphoto2: String,
        /// The rig whose positions the trigger-skew dome has.
        #[arg(long, default_value = "rigs/mini-dome.toml")]
        rig: PathBuf,
        /// Shots of the trigger-skew measurement; 0 skips it.
        #[arg(long, default_value_t = 20)]
        skew_shots: usize,
    },
    /// Per-view PCA at the Bonn size (synthetic flake-like matrices), against numpy.
    Btf {
        /// Views.
        #[arg(long, default_value_t = 151)]
        views: usize,
        /// Texels per view (rows).
        #[arg(long, default_value_t = 16384)]
        texels: usize,
        /// Components.
        #[arg(long, default_value_t = 25)]
        components: usize,
        /// Views on which every method is timed.
        #[arg(long, default_value_t = 4)]
        method_views: usize,
        /// The numpy script; `none` to skip it.
        #[arg(long, default_value = "benches/btf_numpy.py")]
        numpy: String,
        /// The Python interpreter.
        #[arg(long, default_value = "python3")]
        python: String,
    },
}

/// Options of `paintdome render`.
#[derive(clap::Args)]
struct RenderArgs {
    /// The paint: a paint file (TOML) or a preset name.
    paint: String,
    /// The flake BTF of the paint.
    #[arg(long)]
    btf: Option<PathBuf>,
    /// Synthetic flakes (a procedural residual, not measured) when no BTF is given.
    #[arg(long)]
    synthetic_flakes: bool,
    /// The light: `sky` (procedural sun and sky, the default), `studio` (procedural photo
    /// studio with softboxes), or a lat-long HDR environment map (OpenEXR).
    #[arg(long, default_value = "sky")]
    env: String,
    /// The built-in procedural sun and sky (same as `--env sky`).
    #[arg(long)]
    sky: bool,
    /// Width of the procedural environment map (height: half of it).
    #[arg(long, default_value_t = paintdome::render::ENV_WIDTH)]
    env_width: usize,
    /// `sphere`, `panel`, or a triangle mesh `FILE.obj`.
    #[arg(long, default_value = "sphere")]
    shape: String,
    /// The PNG to write; the OpenEXR goes beside it.
    #[arg(long)]
    out: PathBuf,
    /// Paths per pixel.
    #[arg(long, default_value_t = 64)]
    spp: u32,
    /// Image size, WxH.
    #[arg(long, default_value = "512x512", value_parser = parse_resolution)]
    size: (u32, u32),
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Exposure in EV (linear value × 2^EV = fraction of white); automatic if omitted.
    #[arg(long, allow_negative_numbers = true)]
    exposure: Option<f64>,
    /// A radiometric calibration file whose camera response maps linear to 8-bit.
    #[arg(long)]
    response: Option<PathBuf>,
    /// The camera of the calibration file (default: its first).
    #[arg(long)]
    camera: Option<u16>,
    /// Writes the patch-synthesis map (JSON) here, or reuses it if the file exists.
    #[arg(long)]
    patch_map: Option<PathBuf>,
}

fn render_command(args: RenderArgs) -> Result<ExitCode> {
    use paintdome::render::{
        self, EnvironmentMap, NoFlakes, PatchMap, ProceduralFlakes, RenderOptions, Shape,
    };
    let btf = args
        .btf
        .as_ref()
        .map(|p| paintdome::btf::BtfFile::open(p))
        .transpose()?;
    let paint = Paint::resolve(&args.paint)?;
    let env = EnvironmentMap::named(if args.sky { "sky" } else { &args.env }, args.env_width)?;
    let shape = Shape::named(&args.shape)?;
    let curve = match &args.response {
        Some(path) => render::ResponseCurve::from_calibration(path, args.camera)?,
        None => render::ResponseCurve::default(),
    };
    let map = match &args.patch_map {
        Some(path) if path.exists() => {
            let text =
                std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
            PatchMap::from_json(&text).with_context(|| path.display().to_string())?
        }
        _ => PatchMap::default_for(args.seed, btf.as_ref().map_or(128, |b| b.texels()))?,
    };
    if let Some(path) = args.patch_map.as_ref().filter(|p| !p.exists()) {
        std::fs::write(path, map.to_json()).with_context(|| format!("writing {}", path.display()))?;
    }
    let opts = RenderOptions {
        width: args.size.0,
        height: args.size.1,
        spp: args.spp,
        seed: args.seed,
        progress: true,
        ..RenderOptions::default()
    };
    let (image, layer) = if let Some(btf) = &btf {
        (
            render::render(&paint, btf, &map, &env, &shape, &opts)?,
            "measured flake BTF",
        )
    } else if args.synthetic_flakes {
        let flakes = ProceduralFlakes::for_paint(&paint, args.seed);
        (
            render::render(&paint, &flakes, &map, &env, &shape, &opts)?,
            "synthetic flakes",
        )
    } else {
        (
            render::render(&paint, &NoFlakes, &map, &env, &shape, &opts)?,
            "homogeneous model only",
        )
    };
    let files = render::write_preview(&image, &curve, args.exposure, &args.out)?;
    if let Some(cr) = image.centre_and_rim() {
        let (c, r) = (
            render::chromaticity(cr.centre_rgb),
            render::chromaticity(cr.rim_rgb),
        );
        println!(
            "shape's centre: RGB {:.4?}, chromaticity rgb {:.3?}; rim: RGB {:.4?}, chromaticity {:.3?}",
            cr.centre_rgb, c, cr.rim_rgb, r
        );
    }
    println!(
        "{} on {} ({layer}), {}x{}, {} spp: {:.2} s, {:.2} M shading samples/s; EV {:+.2}, response {}; wrote {} and {}",
        paint.name,
        args.shape,
        opts.width,
        opts.height,
        opts.spp,
        image.seconds,
        image.paths as f64 / image.seconds / 1e6,
        files.exposure,
        curve.source,
        files.png.display(),
        files.exr.display()
    );
    Ok(ExitCode::SUCCESS)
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

/// `paintdome bench hdr`: the merge on `threads` workers, then OpenCV on the same frames.
fn bench_hdr(
    session: &std::path::Path,
    calibration: Option<PathBuf>,
    groups: usize,
    repeat: usize,
    threads: usize,
    opencv: bool,
) -> Result<ExitCode> {
    let calibration = calibration.unwrap_or_else(|| paintdome::radiometry::session_calibration_file(session));
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
    let b =
        pool.install(|| paintdome::radiometry::merge::bench_merge(session, &calibration, groups, repeat))?;
    let first = b.inputs.first().map_or(0, |g| g.2.len());
    println!(
        "hdr bench (paintdome): {} groups x {repeat}, {first} loops each, {threads} threads: {:.2} MP in {:.3} s = {:.2} MP/s",
        b.groups,
        b.pixels as f64 / 1e6,
        b.seconds,
        b.megapixels_per_second()
    );
    if opencv {
        let list = std::env::temp_dir().join(format!("paintdome-hdr-bench-{}.txt", std::process::id()));
        let mut text = String::new();
        for (camera, flash, files) in &b.inputs {
            text.push_str(&format!("{camera} {flash}"));
            for (t, path) in files {
                text.push_str(&format!(" {t:e} {}", path.display()));
            }
            text.push('\n');
        }
        std::fs::write(&list, text).with_context(|| format!("writing {}", list.display()))?;
        let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/hdr_opencv.py");
        let status = std::process::Command::new("python3")
            .arg(&script)
            .arg(&list)
            .arg("--repeat")
            .arg(repeat.to_string())
            .arg("--threads")
            .arg(threads.to_string())
            .status()
            .with_context(|| format!("running python3 {}", script.display()))?;
        let _ = std::fs::remove_file(&list);
        if !status.success() {
            anyhow::bail!("{} failed: {status}", script.display());
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    match run(Cli::parse()) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", error_report(&e));
            ExitCode::FAILURE
        }
    }
}

/// An error and its causes on one line, `outer: inner: …`, each cause once. Many error
/// types write their source into their own message (for those who print only that) and
/// also return it from `source()`, so printing the whole chain would repeat it: a cause
/// whose text the line already holds is left out.
fn error_report(e: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if text.is_empty() || line.contains(&text) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&text);
    }
    line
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
            runtime.block_on(async move {
                let listener = tokio::net::TcpListener::bind(loaded.listen)
                    .await
                    .with_context(|| format!("binding {}", loaded.listen))?;
                let addr = listener.local_addr()?;
                let daemon = paintdome::daemon::Daemon::new(loaded)?;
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
            // A processing stage still running past the shutdown limit is not waited for.
            runtime.shutdown_timeout(std::time::Duration::from_secs(1));
        }
        Command::Run { dir, stages } => {
            let stages: Vec<paintdome::pipeline::StageName> = if stages.is_empty() {
                paintdome::pipeline::StageName::ALL.to_vec()
            } else {
                stages.iter().map(|s| s.parse()).collect::<Result<_, _>>()?
            };
            if !paintdome::capture::is_session(&dir) {
                anyhow::bail!("{}: not a session directory (no session.toml)", dir.display());
            }
            let layout = paintdome::pipeline::SessionLayout::new(&dir);
            return Ok(if run_stages(&layout, &stages, 1) {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            });
        }
        Command::Demo {
            paint,
            out,
            resolution,
        } => return demo(&paint, &out, resolution),
        Command::Calibrate(CalibrateCommand::Geometric(args)) => return calibrate_geometric(args),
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
        Command::Render(args) => return render_command(args),
        Command::Bench(BenchCommand::Render {
            paint,
            size,
            spp,
            env: env_name,
            shape: shape_name,
        }) => {
            use paintdome::render::{self, EnvironmentMap, PatchMap, ProceduralFlakes, RenderOptions, Shape};
            let paint = Paint::resolve(&paint)?;
            let t_env = std::time::Instant::now();
            let env = EnvironmentMap::named(&env_name, render::ENV_WIDTH)?;
            let env_s = t_env.elapsed().as_secs_f64();
            let shape = Shape::named(&shape_name)?;
            let flakes = ProceduralFlakes::for_paint(&paint, 1);
            let map = PatchMap::default_for(1, 128)?;
            let opts = RenderOptions {
                width: size.0,
                height: size.1,
                spp,
                progress: true,
                ..RenderOptions::default()
            };
            let image = render::render(&paint, &flakes, &map, &env, &shape, &opts)?;
            let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
            println!(
                "render bench: {} on {shape_name}, env {env_name} ({}x{}, built in {env_s:.2} s), synthetic flakes, load average {}",
                paint.name,
                env.width,
                env.height,
                load.split_whitespace().take(3).collect::<Vec<_>>().join(" ")
            );
            println!(
                "render bench: {} {}x{}, {} spp, {} threads: {:.2} s; {} shading samples = {:.3} M/s; {:.3} M pixel samples/s",
                paint.name,
                size.0,
                size.1,
                spp,
                rayon::current_num_threads(),
                image.seconds,
                image.paths,
                image.paths as f64 / image.seconds / 1e6,
                f64::from(size.0) * f64::from(size.1) * f64::from(spp) / image.seconds / 1e6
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
            scipy,
        }) => bench_fit(&paint, resolution, out, export, scipy)?,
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
        Command::Calibrate(CalibrateCommand::Radiometric {
            session,
            out,
            geometric_calibration,
        }) => {
            let options = paintdome::radiometry::CalibrateOptions {
                geometry: geometry_source(geometric_calibration.as_deref()),
                ..Default::default()
            };
            let report = paintdome::radiometry::calibrate_session(&session, &out, &options)?;
            println!(
                "{}; geometry {}",
                paintdome::radiometry::calibration_summary(&report.calibration, &out),
                report.geometry
            );
        }
        Command::Hdr {
            session,
            calibration,
            out,
            geometric_calibration,
        } => {
            let calibration =
                calibration.unwrap_or_else(|| paintdome::radiometry::session_calibration_file(&session));
            let out = out.unwrap_or_else(|| paintdome::radiometry::session_hdr_dir(&session));
            // The pass under way and its progress.
            let current = std::sync::Mutex::new(
                None::<(paintdome::radiometry::MergePass, paintdome::progress::Reporter)>,
            );
            let report = paintdome::radiometry::merge_session(
                &session,
                &calibration,
                &out,
                &paintdome::radiometry::MergeOptions {
                    geometry: geometry_source(geometric_calibration.as_deref()),
                    ..Default::default()
                },
                &|p| {
                    let mut pass = current.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
                    if pass.as_ref().is_none_or(|(kind, _)| *kind != p.pass) {
                        if let Some((_, done)) = pass.take() {
                            done.finish();
                        }
                        let label = match p.pass {
                            paintdome::radiometry::MergePass::Merge => "merged",
                            paintdome::radiometry::MergePass::Write => "balanced and written",
                        };
                        *pass = Some((
                            p.pass,
                            paintdome::progress::Reporter::stderr(label, p.total as u64, "groups"),
                        ));
                    }
                    if let Some((_, bar)) = pass.as_ref() {
                        bar.set_position(p.done as u64);
                    }
                },
            )?;
            if let Some((_, bar)) = current
                .into_inner()
                .unwrap_or_else(|poisoned| poisoned.into_inner())
            {
                bar.finish();
            }
            println!("{}", paintdome::radiometry::merge_summary(&report, &out));
        }
        Command::Bench(BenchCommand::Hdr {
            session,
            calibration,
            groups,
            repeat,
            threads,
            opencv,
        }) => return bench_hdr(&session, calibration, groups, repeat, threads, opencv),
        Command::Compress(args) => run_compress(args)?,
        Command::Btf(BtfCommand::Info { file }) => {
            let btf = paintdome::btf::BtfFile::open(&file)?;
            print!("{}: {}", file.display(), btf.describe());
        }
        Command::Bench(BenchCommand::Ptp {
            sizes_mb,
            repeat,
            gphoto2,
            rig,
            skew_shots,
        }) => return bench_ptp(sizes_mb, repeat, gphoto2, &rig, skew_shots),
        Command::Bench(BenchCommand::Btf {
            views,
            texels,
            components,
            method_views,
            numpy,
            python,
        }) => {
            let tmp = tempfile_dir()?;
            let report = paintdome::btf::bench::run(
                &paintdome::btf::bench::BenchOptions {
                    views,
                    texels,
                    k: components,
                    method_views,
                    numpy_script: (numpy != "none").then(|| PathBuf::from(numpy)),
                    python,
                },
                &tmp,
            )?;
            for line in report.lines {
                println!("{line}");
            }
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

/// `paintdome compress`.
fn run_compress(args: CompressArgs) -> Result<()> {
    use paintdome::btf::pca::ComponentCount;
    let paint = Paint::resolve(&args.paint)?;
    let mut options = paintdome::btf::CompressOptions {
        calibration: args.calibration,
        components: match args.energy {
            Some(fraction) => ComponentCount::Energy {
                fraction,
                max: args.components,
            },
            None => ComponentCount::Fixed(args.components),
        },
        scalar: paintdome::btf::file::Scalar::parse(&args.scalar).context("--scalar")?,
        ..Default::default()
    };
    options.grid.texels = args.texels;
    options.grid.size_m = args.patch_mm * 1e-3;
    let report = paintdome::btf::compress_session(&args.session, paint, &args.out, &options)?;
    println!("{}", report.summary());
    for v in &report.view_reports {
        println!(
            "  view camera {:3}: k {:2}, captured energy {:.4}, relative RMS {:.4}, residual mean {:+.2e} of measured {:.3e}",
            v.camera, v.k, v.captured_energy, v.relative_rms, v.residual_mean, v.measured_mean
        );
    }
    println!(
        "resampling {:.1} s, PCA {:.1} s",
        report.resample_seconds, report.pca_seconds
    );
    Ok(())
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
        paintdome::pipeline::SessionLayout::new(session)
            .fit_dir()
            .display()
    );
    Ok(())
}

/// `paintdome bench fit`.
fn bench_fit(
    paint: &str,
    resolution: (u32, u32),
    out: Option<PathBuf>,
    export: Option<PathBuf>,
    scipy: bool,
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
    let step_s = |step: &str| {
        r.runs
            .iter()
            .filter(|x| x.step == step)
            .map(|x| x.seconds)
            .sum::<f64>()
    };
    println!(
        "  SR1 runs: diffuse+glitter steps {:.2} s, gloss steps {:.2} s",
        step_s("diffuse+glitter"),
        step_s("gloss")
    );
    println!(
        "  diffuse/glitter set: {} samples, mean |log| {:.5}; gloss set: {} samples, mean |log| {:.5}",
        r.diffuse_set.samples,
        r.diffuse_set.mean_abs_log_error,
        r.gloss_set.samples,
        r.gloss_set.mean_abs_log_error
    );
    let export = export.or_else(|| scipy.then(|| tmp.join("samples")));
    if let Some(export) = export {
        fit::report::export_samples(&export, &outcome.sets, truth.lobes.len())?;
        println!("  sample sets exported to {}", export.display());
        if scipy {
            let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/fit_scipy.py");
            let status = std::process::Command::new("python3")
                .arg(&script)
                .arg(&export)
                .args(["--starts", &options.optimise.starts.to_string()])
                .args(["--rounds", &options.optimise.rounds.to_string()])
                .status()
                .with_context(|| format!("running python3 {}", script.display()))?;
            anyhow::ensure!(status.success(), "{} failed: {status}", script.display());
        }
    }
    Ok(())
}

/// A fresh scratch directory for benchmark data under the system's temporary directory.
fn bench_ptp(
    sizes_mb: Vec<usize>,
    repeat: usize,
    gphoto2: String,
    rig: &std::path::Path,
    skew_shots: usize,
) -> Result<ExitCode> {
    use paintdome::dome::ptp::bench::{BenchOptions, run, trigger_skew};
    let scratch = tempfile_dir()?;
    let options = BenchOptions {
        sizes: sizes_mb.iter().map(|mb| mb * 1_000_000).collect(),
        repeat,
        gphoto2: (gphoto2 != "none").then_some(gphoto2),
        scratch: scratch.clone(),
    };
    let runtime = tokio::runtime::Runtime::new()?;
    let rows = runtime.block_on(run(&options))?;
    println!("GetObject throughput, best (mean) of {repeat}; gphoto2 timed as a whole process:");
    for r in &rows {
        println!(
            "  {:>3} MB  {:<9} {:>8.1} MB/s ({:.1} MB/s)  {:>8.1} ms",
            r.bytes / 1_000_000,
            r.path,
            r.best_mb_s(),
            r.mean_mb_s(),
            r.best.as_secs_f64() * 1e3
        );
    }
    std::fs::remove_dir_all(&scratch).ok();
    if skew_shots > 0 {
        let rig = paintdome::rig::Rig::load(rig)?;
        let rows = runtime.block_on(trigger_skew(&rig, skew_shots))?;
        let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
        println!(
            "Trigger skew, rig {} ({} cameras), {skew_shots} shots: arm spread = first to last \
             InitiateOpenCapture confirmed; flash lead = last confirmation to the trigger:",
            rig.name,
            rig.cameras.len()
        );
        for r in &rows {
            let s = &r.summary;
            println!(
                "  {:<9} arm spread mean {:.3} ms, max {:.3} ms (latest C{:03}); flash lead min {:.3} ms; \
                 flash confirmed within {:.3} ms; {:.1} ms per shot",
                r.path,
                ms(s.mean_arm_spread()),
                ms(s.max_arm_spread),
                s.max_arm_spread_latest.map_or(0, |c| c.0),
                ms(s.min_flash_lead.unwrap_or_default()),
                ms(s.max_flash_confirmation),
                ms(r.per_shot)
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn tempfile_dir() -> Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!("paintdome-bench-{}", std::process::id()));
    if dir.exists() {
        std::fs::remove_dir_all(&dir).with_context(|| format!("removing {}", dir.display()))?;
    }
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    Ok(dir)
}

/// `--geometric-calibration`: a file, `nominal`, or (absent) the session's default.
fn geometry_source(arg: Option<&str>) -> paintdome::radiometry::standards::GeometrySource {
    arg.map(paintdome::radiometry::standards::GeometrySource::from_arg)
        .unwrap_or_default()
}
