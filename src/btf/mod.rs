//! The flake BTF (paper §5.2, §6): the measurement minus the homogeneous model,
//! resampled onto a texel patch for every (light, view) of the rig, compressed per view
//! and MIP-mapped.
//!
//! - [`residual`]: texel grid → camera image (box-filtered bilinear), per-texel ω_i/ω_o,
//!   `BTF̄ = measurement − M_X` (eq. 9), one view at a time.
//! - [`pca`]: per-view PCA (mean, eigenvalues, components, weights).
//! - [`mip`]: box-prefiltered MIP levels of the weights.
//! - [`file`]: the `.btf` format, its writer and the reader [`BtfFile`].
//! - [`interp`]: barycentric interpolation between the rig directions.
//! - [`compress`]: the whole stage, session in, `.btf` out.
//! - [`bench`]: the PCA benchmark at the Bonn size.

use std::path::PathBuf;

pub mod bench;
pub mod compress;
pub mod file;
pub mod interp;
pub mod mip;
pub mod pca;
pub mod residual;

pub use compress::{CompressOptions, CompressReport, compress_session, compress_stage};
pub use file::BtfFile;

/// A BTF stage or file that failed. Every variant names the file, view or light.
#[derive(Debug, thiserror::Error)]
pub enum BtfError {
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{}: not a paintdome BTF file (bad magic)", path.display())]
    Magic { path: PathBuf },
    #[error("{}: format version {found}, this build reads version {supported}", path.display())]
    Version {
        path: PathBuf,
        found: u32,
        supported: u32,
    },
    #[error("{}: truncated: {what} needs {needed} bytes at offset {offset}, the file has {len}", path.display())]
    Truncated {
        path: PathBuf,
        what: String,
        offset: u64,
        needed: u64,
        len: u64,
    },
    #[error("{}: {what}: checksum mismatch (stored {stored:08x}, computed {computed:08x}): the file is corrupt", path.display())]
    Checksum {
        path: PathBuf,
        what: String,
        stored: u32,
        computed: u32,
    },
    #[error("{}: {message}", path.display())]
    Format { path: PathBuf, message: String },
    #[error(transparent)]
    Radiometry(#[from] crate::radiometry::RadiometryError),
    #[error(transparent)]
    Session(#[from] crate::capture::session::SessionError),
    #[error(transparent)]
    Calibration(#[from] crate::calibration::file::CalibrationFileError),
    #[error(transparent)]
    Paint(#[from] crate::model::PaintError),
    #[error("{0}")]
    Input(String),
    #[error("{0}")]
    Pca(String),
}

pub(crate) fn io_err(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> BtfError + '_ {
    move |source| BtfError::Io {
        path: path.to_path_buf(),
        source,
    }
}
