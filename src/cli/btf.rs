//! `paintdome compress` and `paintdome btf info`: writing a session's flake BTF as a
//! `.btf` file, and describing one.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Subcommand;

use paintdome::btf::pca::ComponentCount;
use paintdome::model::Paint;

#[derive(clap::Args)]
pub struct CompressArgs {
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
pub enum BtfCommand {
    /// Print a `.btf` file's header and sizes (verifies every checksum).
    Info {
        /// The `.btf` file.
        file: PathBuf,
    },
}

/// `paintdome btf …`.
pub fn btf(command: BtfCommand) -> Result<ExitCode> {
    match command {
        BtfCommand::Info { file } => info(&file),
    }
}

/// `paintdome btf info`.
fn info(file: &Path) -> Result<ExitCode> {
    let btf = paintdome::btf::BtfFile::open(file)?;
    print!("{}: {}", file.display(), btf.describe());
    Ok(ExitCode::SUCCESS)
}

/// `paintdome compress`: prints the summary and one line per view.
pub fn compress(args: CompressArgs) -> Result<ExitCode> {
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
    Ok(ExitCode::SUCCESS)
}
