//! The `paintdome` command line. Argument parsing only: the work is in the library.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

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

#[derive(Subcommand)]
enum BenchCommand {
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
