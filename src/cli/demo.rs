//! `paintdome demo`: a whole measurement of a preset paint on the simulated mini rig, from
//! the geometric calibration through capture and every pipeline stage.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;

use anyhow::Result;
use tokio::runtime::Runtime;

use paintdome::calibration::procedure::{ProcedureOptions, suggested_placements};
use paintdome::capture::storage::DiskStorage;
use paintdome::capture::{
    self, BackendSpec, CameraFailurePolicy, CaptureControl, CaptureEngine, Session, session,
};
use paintdome::daemon::recalibration::{LedRun, recalibrate_geometric};
use paintdome::dome::sim::{SimConfig, SimDome};
use paintdome::model::Paint;
use paintdome::pipeline::{SessionLayout, StageName};
use paintdome::rig::target::LedTarget;
use paintdome::rig::{self, Rig};

use super::capture::show_progress;
use super::session::run_stages;

/// `paintdome demo`: prints each step's result and the artifacts; fails if a stage did.
pub fn demo(paint: &str, out: &Path, resolution: (u32, u32)) -> Result<ExitCode> {
    let start = std::time::Instant::now();
    let rig = rig::bonn::mini_dome();
    Paint::resolve(paint)?;
    let led_dir = out.join("calibration-led");
    let runtime = Runtime::new()?;
    let calibration_file = calibrate(&runtime, &rig, paint, &led_dir)?;
    let dir = measure(&runtime, rig, paint, out, resolution, &calibration_file)?;
    // The processing pipeline, as the daemon runs it: verify, HDR + white balance, fit,
    // flake BTF, preview.
    let layout = SessionLayout::new(&dir);
    let failed = !run_stages(&layout, &StageName::ALL, 3);
    print_fit(&layout, paint);
    print_artifacts(&dir, &led_dir, &calibration_file);
    println!("demo finished in {:.1} s", start.elapsed().as_secs_f64());
    Ok(if !failed {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

/// Geometric calibration: the LED board at the suggested placements, photographed in
/// darkness by every camera at 640×480 through the dome backend, detected, numbered,
/// solved, and compared with the simulator's true cameras. The calibration file written.
fn calibrate(runtime: &Runtime, rig: &Rig, paint: &str, led_dir: &Path) -> Result<PathBuf> {
    let target = LedTarget::from_toml(
        paintdome::daemon::jobs::LED_TARGET_TOML,
        Path::new("led-target-11x11.toml"),
    )?;
    let led_dome = SimDome::new(
        rig.clone(),
        &Paint::resolve(paint)?,
        SimConfig {
            resolution: (640, 480),
            ..SimConfig::default()
        },
    );
    let poses = suggested_placements();
    let placements = paintdome::daemon::jobs::LED_PLACEMENTS;
    let calibrated = runtime.block_on(recalibrate_geometric(
        &led_dome,
        LedRun {
            rig,
            target: &target,
            placements,
            out: led_dir,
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
    Ok(calibrated.file)
}

/// The measurement: a new session under `out`, with a copy of the calibration in force,
/// captured on the simulated dome. The session directory.
fn measure(
    runtime: &Runtime,
    rig: Rig,
    paint: &str,
    out: &Path,
    resolution: (u32, u32),
    calibration_file: &Path,
) -> Result<PathBuf> {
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
    let dome = Arc::new(capture::sim_dome_for(&session.manifest)?);
    let settings = capture::settings_for(&session.manifest);
    // The session refers to the calibration in force: a copy inside the session.
    let layout = SessionLayout::new(&dir);
    std::fs::create_dir_all(layout.calibration_dir())?;
    std::fs::copy(calibration_file, layout.geometric_calibration())?;
    let outcome = runtime.block_on(async {
        let mut engine = CaptureEngine::new(
            dome,
            Arc::new(DiskStorage::new()),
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
    Ok(dir)
}

/// The fitted parameters beside the preset's, if the fit stage wrote a paint.
fn print_fit(layout: &SessionLayout, paint: &str) {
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
}

/// Where the demo's files are.
fn print_artifacts(dir: &Path, led_dir: &Path, calibration_file: &Path) {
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
}
