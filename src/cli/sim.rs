//! `paintdome sim`: the simulated dome's shots, LED-board frames and ground truth.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Subcommand;

use paintdome::dome::sim::{SimConfig, SimScene};
use paintdome::geometry::Pose;
use paintdome::model::Paint;
use paintdome::plan::CameraId;
use paintdome::rig::Rig;
use paintdome::rig::target::LedTarget;

use super::parse_resolution;

/// Options shared by the simulator commands.
#[derive(clap::Args)]
pub struct SimArgs {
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
    pub resolution: (u32, u32),
    /// Rays per pixel along each axis.
    #[arg(long, default_value_t = 3)]
    pub supersample: u32,
}

impl SimArgs {
    /// The simulated scene these options describe.
    pub fn scene(&self) -> Result<SimScene> {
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

#[derive(Subcommand)]
pub enum SimCommand {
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

/// `paintdome sim …`.
pub fn sim(command: SimCommand) -> Result<ExitCode> {
    match command {
        SimCommand::Shot {
            sim,
            exposure_loop,
            light,
            out,
        } => shot(&sim, exposure_loop, light, &out),
        SimCommand::Led {
            sim,
            target,
            rotate_deg,
            iso,
            out,
        } => led(&sim, &target, rotate_deg, iso, &out),
        SimCommand::Truth { sim, out } => truth(&sim, out),
    }
}

/// `paintdome sim shot`.
fn shot(sim: &SimArgs, exposure_loop: u8, light: u16, out: &Path) -> Result<ExitCode> {
    let scene = sim.scene()?;
    let start = std::time::Instant::now();
    let paths = scene.write_shot(exposure_loop, light, out)?;
    println!(
        "wrote {} frames under {} in {:.2} s",
        paths.len(),
        out.display(),
        start.elapsed().as_secs_f64()
    );
    Ok(ExitCode::SUCCESS)
}

/// `paintdome sim led`: the board on the sample plane, turned by `rotate_deg`.
fn led(sim: &SimArgs, target: &Path, rotate_deg: f64, iso: u16, out: &Path) -> Result<ExitCode> {
    let scene = sim.scene()?;
    let target = LedTarget::load(target)?;
    let pose = Pose {
        rotation: nalgebra::Rotation3::from_axis_angle(&nalgebra::Vector3::z_axis(), rotate_deg.to_radians()),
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
    Ok(ExitCode::SUCCESS)
}

/// `paintdome sim truth`: to `out`, or standard output.
fn truth(sim: &SimArgs, out: Option<PathBuf>) -> Result<ExitCode> {
    let text = sim.scene()?.truth.to_toml();
    match out {
        Some(path) => std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?,
        None => print!("{text}"),
    }
    Ok(ExitCode::SUCCESS)
}
