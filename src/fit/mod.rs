//! Fitting the homogeneous part of the paint (Rump et al. 2008, §5.1): from a calibrated,
//! white-balanced HDR session to the multi-lobe Cook–Torrance intensity (eq. 1) and the
//! colour table χ (eq. 5–6).
//!
//! - [`samples`]: the diffuse/glitter and gloss sample sets (§5.1.1), with the flash as L
//!   point lights over its window.
//! - [`objective`]: the log error of eq. 7 and the penalty of eq. 8.
//! - [`optimise`]: SR1 trust-region runs, multi-start, the three steps of §5.1.2.
//! - [`chi`]: χ tabulated over (θ_h, θ_d).
//! - [`report`]: the fit report.
//! - [`plot`]: data against model, in the manner of the paper's Fig. 8.
//! - [`ideal`]: a synthetic session written straight from the simulator's radiance
//!   (ideal radiometry), for tests and the benchmark.
//!
//! Inputs: `SESSION/manifest.toml` (the rig), `SESSION/HDR/LNNN/CNNN.exr` (radiometry's
//! output, BRDF in sr⁻¹) and a geometric calibration (`SESSION/calibration/geometric.toml`
//! unless given). Outputs, under `SESSION/fit/`: `paint.toml` with its χ table
//! `paint.chi.toml`, `report.toml` and `fit.png`.

use std::path::{Path, PathBuf};

use crate::calibration::file::{CalibrationFile, CalibrationFileError};
use crate::model::{ColourTable, CookTorranceLobe, PAINT_FORMAT_VERSION, Paint};

pub mod chi;
pub mod ideal;
pub mod objective;
pub mod optimise;
pub mod plot;
pub mod report;
pub mod samples;

pub use optimise::OptimiseOptions;
pub use report::FitReport;
pub use samples::{SampleOptions, SampleSets};

/// Why a fit failed. Every variant names the file, camera or set.
#[derive(Debug, thiserror::Error)]
pub enum FitError {
    #[error(
        "{}: no geometric calibration; calibrate the session or give one with --calibration FILE",
        path.display()
    )]
    NoCalibration { path: PathBuf },
    #[error(transparent)]
    Calibration(#[from] CalibrationFileError),
    #[error("{}: camera {camera} is not in the calibration", path.display())]
    NotCalibrated { path: PathBuf, camera: u16 },
    #[error(transparent)]
    Session(#[from] crate::capture::session::SessionError),
    #[error("{}: no HDR images (run the radiometry stage first)", dir.display())]
    NoHdr { dir: PathBuf },
    #[error(transparent)]
    Hdr(#[from] crate::radiometry::RadiometryError),
    #[error("{}: HDR units are {units:?}; the fit needs white-balanced \"brdf-per-sr\"", path.display())]
    Units { path: PathBuf, units: String },
    #[error(
        "{}: no usable gloss frames: {candidates} pairs see the mirror reflection on the sample, none passed the highlight check{}",
        dir.display(),
        if detail.is_empty() { String::new() } else { format!(" ({detail})") }
    )]
    NoGlossFrames {
        dir: PathBuf,
        candidates: usize,
        detail: String,
    },
    #[error("{}: the {set} set has only {count} samples", dir.display())]
    TooFewSamples {
        dir: PathBuf,
        set: &'static str,
        count: usize,
    },
    #[error("--lobes must be at least 1 (the clear-coat gloss), got {lobes}")]
    Lobes { lobes: usize },
    #[error("optimiser: {0}")]
    Optimiser(String),
    #[error("{}: no colour could be tabulated", dir.display())]
    NoColour { dir: PathBuf },
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{}: {message}", path.display())]
    Plot { path: PathBuf, message: String },
}

/// Everything a fit can be told.
#[derive(Clone, Debug, PartialEq)]
pub struct FitOptions {
    /// K, the number of lobes; the last is the clear-coat gloss.
    pub lobes: usize,
    /// The geometric calibration, else `SESSION/calibration/geometric.toml`.
    pub calibration: Option<PathBuf>,
    pub samples: SampleOptions,
    pub optimise: OptimiseOptions,
    /// Write the PNG plot.
    pub plot: bool,
}

impl Default for FitOptions {
    fn default() -> Self {
        FitOptions {
            lobes: 4,
            calibration: None,
            samples: SampleOptions::default(),
            optimise: OptimiseOptions::default(),
            plot: true,
        }
    }
}

/// The result of [`fit_session`].
#[derive(Clone, Debug)]
pub struct FitOutcome {
    pub paint: Paint,
    pub sets: SampleSets,
    pub report: FitReport,
    /// `SESSION/fit/paint.toml`.
    pub paint_file: PathBuf,
}

/// File name of the χ table beside a paint file `stem.toml`: `stem.chi.toml`.
pub fn chi_file_name(paint_file: &Path) -> String {
    let stem = paint_file
        .file_stem()
        .map_or("paint".into(), |s| s.to_string_lossy().into_owned());
    format!("{stem}.chi.toml")
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> FitError + '_ {
    move |source| FitError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Writes `paint` (with a tabulated χ) to `path` and its table beside it.
pub fn write_paint(paint: &Paint, path: &Path) -> Result<(), FitError> {
    let mut paint = paint.clone();
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    }
    if let ColourTable::Tabulated { file, table } = &mut paint.chi {
        *file = chi_file_name(path);
        let table_path = path.with_file_name(&*file);
        std::fs::write(&table_path, table.to_toml()).map_err(io_err(&table_path))?;
    }
    std::fs::write(path, paint.to_toml()).map_err(io_err(path))
}

/// Fits the session in `session_dir` and writes `SESSION/fit/`.
pub fn fit_session(session_dir: &Path, options: &FitOptions) -> Result<FitOutcome, FitError> {
    let t0 = std::time::Instant::now();
    if options.lobes == 0 {
        return Err(FitError::Lobes { lobes: 0 });
    }
    let manifest = crate::capture::session::read_manifest(session_dir)?;
    let rig = manifest.rig;
    let cal_path = options
        .calibration
        .clone()
        .unwrap_or_else(|| samples::default_calibration_path(session_dir));
    if !cal_path.is_file() {
        return Err(FitError::NoCalibration { path: cal_path });
    }
    let cal = CalibrationFile::load(&cal_path)?;
    let hdr_dir = crate::capture::session::SessionLayout::new(session_dir).hdr_dir();
    if !hdr_dir.is_dir() {
        return Err(FitError::NoHdr { dir: hdr_dir });
    }
    let sets = samples::extract(&hdr_dir, &rig, &cal, &cal_path, &options.samples)?;
    let extraction_s = t0.elapsed().as_secs_f64();
    if sets.gloss.samples.is_empty() {
        let detail = sets
            .gloss_rejected
            .iter()
            .take(3)
            .map(|((c, f), why)| format!("C{c:03}/L{f:03}: {why}"))
            .collect::<Vec<_>>()
            .join("; ");
        return Err(FitError::NoGlossFrames {
            dir: hdr_dir,
            candidates: sets.gloss_rejected.len(),
            detail,
        });
    }
    let min_samples = 3 * options.lobes + 1;
    if sets.diffuse.samples.len() < min_samples {
        return Err(FitError::TooFewSamples {
            dir: hdr_dir,
            set: "diffuse/glitter",
            count: sets.diffuse.samples.len(),
        });
    }
    let template = Paint {
        format_version: PAINT_FORMAT_VERSION,
        name: format!("fit of {}", manifest.sample),
        k_d: 0.0,
        lobes: vec![
            CookTorranceLobe {
                k_s: 0.0,
                m: 0.1,
                f0: 0.1,
            };
            options.lobes
        ],
        chi: ColourTable::constant([1.0; 3]),
        flakes: None,
    };
    let t1 = std::time::Instant::now();
    let (mut paint, runs) = optimise::fit(&sets.diffuse, &sets.gloss, &template, &options.optimise)?;
    let fit_s = t1.elapsed().as_secs_f64();
    let table = chi::build_chi(&sets.diffuse, &paint, chi::CHI_STEP_DEG)
        .ok_or_else(|| FitError::NoColour { dir: hdr_dir.clone() })?;
    paint.chi = ColourTable::Tabulated {
        file: "paint.chi.toml".into(),
        table,
    };
    let out_dir = crate::capture::session::SessionLayout::new(session_dir).fit_dir();
    let paint_file = out_dir.join("paint.toml");
    write_paint(&paint, &paint_file)?;
    let report = FitReport::new(
        &paint,
        &sets,
        &runs,
        &cal_path,
        extraction_s,
        fit_s,
        &options.optimise,
    );
    let report_path = out_dir.join("report.toml");
    std::fs::write(&report_path, report.to_toml()).map_err(io_err(&report_path))?;
    if options.plot {
        plot::plot_fit(&out_dir.join("fit.png"), &sets, &paint)?;
    }
    Ok(FitOutcome {
        paint,
        sets,
        report,
        paint_file,
    })
}

/// The fit as a pipeline stage: default options (K = 4, seed 1), outputs in
/// `SESSION/fit/`; returns a one-line summary.
pub fn fit_stage(session_dir: &Path) -> Result<String, FitError> {
    let outcome = fit_session(session_dir, &FitOptions::default())?;
    Ok(outcome.report.summary())
}
