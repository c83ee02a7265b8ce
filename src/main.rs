//! The `paintdome` command line. Argument parsing only: the work is in the library.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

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
    /// Rig description files: show, check, generate.
    #[command(subcommand)]
    Rig(RigCommand),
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
    }
    Ok(ExitCode::SUCCESS)
}
