//! `paintdome calibrate`: the geometric calibration from the LED board on the simulated
//! dome, and the radiometric one from a capture of the standards.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Subcommand;

use paintdome::calibration::procedure::{GeometricRun, ProcedureOptions, suggested_placements};
use paintdome::daemon::recalibration::{LedRun, recalibrate_geometric};
use paintdome::dome::sim::{SimConfig, SimDome};
use paintdome::model::Paint;
use paintdome::rig::Rig;
use paintdome::rig::target::LedTarget;

use super::{geometry_source, parse_resolution};

#[derive(Subcommand)]
pub enum CalibrateCommand {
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
pub struct GeometricArgs {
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

/// `paintdome calibrate …`.
pub fn calibrate(command: CalibrateCommand) -> Result<ExitCode> {
    match command {
        CalibrateCommand::Geometric(args) => geometric(args),
        CalibrateCommand::Radiometric {
            session,
            out,
            geometric_calibration,
        } => radiometric(&session, &out, geometric_calibration.as_deref()),
    }
}

/// `paintdome calibrate geometric`: solve, grade, write the file, compare with the truth.
fn geometric(args: GeometricArgs) -> Result<ExitCode> {
    let rig = Rig::load(&args.rig)?;
    let target = LedTarget::load(&args.target)?;
    let poses = suggested_placements();
    anyhow::ensure!(
        (1..=poses.len()).contains(&args.placements),
        "--placements: the sim backend offers 1 to {} placements",
        poses.len()
    );
    let dome = SimDome::new(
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
    let start = std::time::Instant::now();
    let (run, file) = solve(&args, &dome, &rig, &target, &run_dir, &options)?;
    print!("{}", run.quality_table());
    if let Some(parent) = args.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)?;
    }
    std::fs::copy(&file, &args.out).with_context(|| format!("writing {}", args.out.display()))?;
    against_truth(&args, &dome, &run, &rig, &run_dir)?;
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

/// The solve, from the frames of an earlier run (`--frames`) or from a capture of the
/// board at each placement on `dome`; and the calibration file it wrote in `run_dir`.
fn solve(
    args: &GeometricArgs,
    dome: &SimDome,
    rig: &Rig,
    target: &LedTarget,
    run_dir: &Path,
    options: &ProcedureOptions,
) -> Result<(GeometricRun, PathBuf)> {
    if let Some(frames) = &args.frames {
        let run = paintdome::calibration::procedure::calibrate_from_frames(
            frames,
            args.placements,
            rig,
            target,
            options,
        )?;
        std::fs::create_dir_all(run_dir)?;
        let file = run_dir.join("geometric.toml");
        paintdome::calibration::CalibrationFile::from_calibration(&run.calibration, &rig.name, &target.name)
            .save(&file)?;
        return Ok((run, file));
    }
    let poses = suggested_placements();
    let spec = LedRun {
        rig,
        target,
        placements: args.placements,
        out: run_dir,
        options,
    };
    let runtime = tokio::runtime::Runtime::new()?;
    let done = runtime.block_on(recalibrate_geometric(
        dome,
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
    Ok((done.run, done.file))
}

/// The simulated dome knows its true cameras: say how close the solve came, and with
/// `--truth` write the per-camera comparison to `run_dir/truth.json`.
fn against_truth(
    args: &GeometricArgs,
    dome: &SimDome,
    run: &GeometricRun,
    rig: &Rig,
    run_dir: &Path,
) -> Result<()> {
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
    Ok(())
}

/// `paintdome calibrate radiometric`.
fn radiometric(session: &Path, out: &Path, geometric_calibration: Option<&str>) -> Result<ExitCode> {
    let options = paintdome::radiometry::CalibrateOptions {
        geometry: geometry_source(geometric_calibration),
        ..Default::default()
    };
    let report = paintdome::radiometry::calibrate_session(session, out, &options)?;
    println!(
        "{}; geometry {}",
        paintdome::radiometry::calibration_summary(&report.calibration, out),
        report.geometry
    );
    Ok(ExitCode::SUCCESS)
}
