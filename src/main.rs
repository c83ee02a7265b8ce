//! The `paintdome` command line: the arguments and the dispatch to each command in
//! [`cli`], which calls into the library.

mod cli;

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use clap::{Parser, Subcommand};

use cli::bench::BenchCommand;
use cli::btf::{BtfCommand, CompressArgs};
use cli::calibrate::CalibrateCommand;
use cli::capture::CaptureArgs;
use cli::parse_resolution;
use cli::render::RenderArgs;
use cli::rig::RigCommand;
use cli::session::SessionCommand;
use cli::sim::SimCommand;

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

/// Runs the command; its exit code.
fn run(parsed: Cli) -> Result<ExitCode> {
    match parsed.command {
        Command::Capture(args) => cli::capture::capture(args),
        Command::Session(command) => cli::session::session(command),
        Command::Serve { config } => cli::serve::serve(&config),
        Command::Run { dir, stages } => cli::session::run(&dir, &stages),
        Command::Demo {
            paint,
            out,
            resolution,
        } => cli::demo::demo(&paint, &out, resolution),
        Command::Fit {
            session,
            lobes,
            out,
            calibration,
            seed,
        } => cli::fit::fit(&session, lobes, &out, calibration, seed),
        Command::Calibrate(command) => cli::calibrate::calibrate(command),
        Command::Render(args) => cli::render::render(args),
        Command::Bench(command) => cli::bench::bench(command),
        Command::Hdr {
            session,
            calibration,
            out,
            geometric_calibration,
        } => cli::radiometry::hdr(&session, calibration, out, geometric_calibration.as_deref()),
        Command::Rig(command) => cli::rig::rig(command),
        Command::Sim(command) => cli::sim::sim(command),
        Command::Compress(args) => cli::btf::compress(args),
        Command::Btf(command) => cli::btf::btf(command),
    }
}
