//! `paintdome fit`: the homogeneous BRDF fitted to a session's HDR images, written as a
//! paint file with its χ table.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Result;

/// `paintdome fit`.
pub fn fit(
    session: &Path,
    lobes: usize,
    out: &Path,
    calibration: Option<PathBuf>,
    seed: u64,
) -> Result<ExitCode> {
    let options = paintdome::fit::FitOptions {
        lobes,
        calibration,
        optimise: paintdome::fit::OptimiseOptions {
            seed,
            ..Default::default()
        },
        ..Default::default()
    };
    let outcome = paintdome::fit::fit_session(session, &options)?;
    paintdome::fit::write_paint(&outcome.paint, out)?;
    println!("{}", outcome.report.summary());
    println!("k_d = {:.6}", outcome.paint.k_d);
    for (i, l) in outcome.paint.lobes.iter().enumerate() {
        println!("lobe {i}: k_s = {:.6}, m = {:.6}, F0 = {:.6}", l.k_s, l.m, l.f0);
    }
    println!(
        "wrote {} (χ table {}), {}",
        out.display(),
        paintdome::fit::chi_file_name(out),
        paintdome::pipeline::SessionLayout::new(session)
            .fit_dir()
            .display()
    );
    Ok(ExitCode::SUCCESS)
}
