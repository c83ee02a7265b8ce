//! `paintdome rig`: showing, checking and generating rig description files.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::Subcommand;

use paintdome::rig::{self, Rig};

#[derive(Subcommand)]
pub enum RigCommand {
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

/// `paintdome rig …`.
pub fn rig(command: RigCommand) -> Result<ExitCode> {
    match command {
        RigCommand::Show { rig } => show(&rig),
        RigCommand::Check { rig } => Ok(check(&rig)),
        RigCommand::Generate { layout, out } => generate(&layout, out),
    }
}

/// `paintdome rig show`.
fn show(rig: &Path) -> Result<ExitCode> {
    print!("{}", Rig::load(rig)?.describe());
    Ok(ExitCode::SUCCESS)
}

/// `paintdome rig check`: the problems go to standard error.
fn check(rig: &Path) -> ExitCode {
    match Rig::load(rig) {
        Ok(r) => {
            println!(
                "{}: ok ({} cameras, {} loops)",
                rig.display(),
                r.cameras.len(),
                r.loops.len()
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("{e}");
            ExitCode::FAILURE
        }
    }
}

/// `paintdome rig generate`: to `out`, or standard output.
fn generate(layout: &str, out: Option<PathBuf>) -> Result<ExitCode> {
    let text = rig::bonn::generated(layout).context("unknown layout")?.to_toml();
    match out {
        Some(path) => std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?,
        None => print!("{text}"),
    }
    Ok(ExitCode::SUCCESS)
}
