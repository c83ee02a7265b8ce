//! `paintdome session verify` and `paintdome run`: checking a captured session, and the
//! processing pipeline on it with one numbered line per stage.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Result;
use clap::Subcommand;

use paintdome::capture::session;
use paintdome::pipeline::{SessionLayout, StageEvent, StageName};

#[derive(Subcommand)]
pub enum SessionCommand {
    /// Re-read every frame against the journal; report missing, corrupt and extra files.
    Verify {
        /// The session directory.
        dir: PathBuf,
    },
}

/// `paintdome session …`.
pub fn session(command: SessionCommand) -> Result<ExitCode> {
    match command {
        SessionCommand::Verify { dir } => verify(&dir),
    }
}

/// `paintdome session verify`: fails if any frame is missing, corrupt, extra, recorded
/// twice or outside the plan.
fn verify(dir: &Path) -> Result<ExitCode> {
    let r = session::verify(dir)?;
    println!("{}: {} frames intact", dir.display(), r.frames_ok);
    let problems = [
        list("missing", r.missing.iter().map(|f| f.to_string()).collect()),
        list(
            "gaps",
            r.gaps.iter().map(|(f, why)| format!("{f}: {why}")).collect(),
        ),
        list(
            "corrupt",
            r.corrupt.iter().map(|(f, why)| format!("{f}: {why}")).collect(),
        ),
        list(
            "extra files",
            r.extra.iter().map(|p| p.display().to_string()).collect(),
        ),
        list(
            "recorded twice",
            r.duplicates
                .iter()
                .map(|(l, f)| format!("{f} (journal line {l})"))
                .collect(),
        ),
        list(
            "outside the plan",
            r.outside_plan.iter().map(|f| f.to_string()).collect(),
        ),
    ]
    .iter()
    .sum::<usize>();
    Ok(if problems > 0 {
        ExitCode::FAILURE
    } else {
        ExitCode::SUCCESS
    })
}

/// Prints a non-empty list of problems under `what` (the first 20 of them); how many.
fn list(what: &str, items: Vec<String>) -> usize {
    if !items.is_empty() {
        println!("{what} ({}):", items.len());
        for i in items.iter().take(20) {
            println!("  {i}");
        }
        if items.len() > 20 {
            println!("  … and {} more", items.len() - 20);
        }
    }
    items.len()
}

/// `paintdome run`: the given stages (all if none) on the session in `dir`.
pub fn run(dir: &Path, stages: &[String]) -> Result<ExitCode> {
    let stages: Vec<StageName> = if stages.is_empty() {
        StageName::ALL.to_vec()
    } else {
        stages.iter().map(|s| s.parse()).collect::<Result<_, _>>()?
    };
    if !paintdome::capture::is_session(dir) {
        anyhow::bail!("{}: not a session directory (no session.toml)", dir.display());
    }
    let layout = SessionLayout::new(dir);
    Ok(if run_stages(&layout, &stages, 1) {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

/// Runs `stages` of the pipeline on a session, numbering the printed lines from `first`;
/// whether every stage succeeded.
pub fn run_stages(layout: &SessionLayout, stages: &[StageName], first: usize) -> bool {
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
