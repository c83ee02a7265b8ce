//! `paintdome hdr`: a session's exposure loops merged into white-balanced HDR images,
//! with a progress bar per merge pass.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Mutex;

use anyhow::Result;

use paintdome::progress::Reporter;
use paintdome::radiometry::{self, MergeOptions, MergePass, MergeProgress};

use super::geometry_source;

/// `paintdome hdr`: the calibration and output directory default to the session's.
pub fn hdr(
    session: &Path,
    calibration: Option<PathBuf>,
    out: Option<PathBuf>,
    geometric_calibration: Option<&str>,
) -> Result<ExitCode> {
    let calibration = calibration.unwrap_or_else(|| radiometry::session_calibration_file(session));
    let out = out.unwrap_or_else(|| radiometry::session_hdr_dir(session));
    // The pass under way and its progress.
    let current = Mutex::new(None::<(MergePass, Reporter)>);
    let report = radiometry::merge_session(
        session,
        &calibration,
        &out,
        &MergeOptions {
            geometry: geometry_source(geometric_calibration),
            ..Default::default()
        },
        &|p| show_pass(&current, p),
    )?;
    if let Some((_, bar)) = current
        .into_inner()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
    {
        bar.finish();
    }
    println!("{}", radiometry::merge_summary(&report, &out));
    Ok(ExitCode::SUCCESS)
}

/// Moves the bar of the pass under way, finishing the last pass's bar when a new one starts.
fn show_pass(current: &Mutex<Option<(MergePass, Reporter)>>, p: &MergeProgress) {
    let mut pass = current.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    if pass.as_ref().is_none_or(|(kind, _)| *kind != p.pass) {
        if let Some((_, done)) = pass.take() {
            done.finish();
        }
        let label = match p.pass {
            MergePass::Merge => "merged",
            MergePass::Write => "balanced and written",
        };
        *pass = Some((p.pass, Reporter::stderr(label, p.total as u64, "groups")));
    }
    if let Some((_, bar)) = pass.as_ref() {
        bar.set_position(p.done as u64);
    }
}
