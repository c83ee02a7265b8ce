//! The geometric calibration target: a planar board of LEDs on a square grid, photographed
//! in darkness (the paper's Figure 6).
//!
//! A target is a TOML file (`calibration/led-target-11x11.toml`). [`LedTarget::load`]
//! parses it with `deny_unknown_fields` and validates it; every problem names the file,
//! the line and the field path, as for rig files.
//!
//! Board frame: origin at the grid centre, x along the columns, y along the rows, z the
//! board normal; the LEDs emit towards +z. LED (row r, col c) lies at
//! ((c − (cols − 1)/2)·pitch, (r − (rows − 1)/2)·pitch, 0).
//!
//! One corner LED, the orientation mark, emits a documented fraction of the others'
//! radiance. Seen from the front a planar grid can only be rotated, never mirrored, so
//! that one dimmer corner numbers every LED while all of them remain correspondences.

use std::path::{Path, PathBuf};

use nalgebra::Point3;
use serde::{Deserialize, Serialize};

use super::toml_file::{self, FieldProblem, Rejected, format_problems};

/// The target file format version this build reads.
pub const TARGET_FORMAT_VERSION: u32 = 1;

/// A validated LED calibration board.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LedTarget {
    /// Must be [`TARGET_FORMAT_VERSION`].
    pub format_version: u32,
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// LED rows (along board y).
    pub rows: usize,
    /// LED columns (along board x).
    pub cols: usize,
    /// Centre-to-centre LED spacing along rows and columns, metres.
    pub pitch_m: f64,
    /// Diameter of each LED's emitting disk in the board plane, metres.
    pub spot_diameter_m: f64,
    /// Radiance of a full-brightness LED, relative units, equal in R, G and B. The disk
    /// emits uniformly and with the same radiance in every direction of the front side.
    pub radiance: f64,
    /// The dimmer corner LED that fixes the grid's numbering.
    pub mark: OrientationMark,
}

/// The orientation mark: a corner LED emitting at a fraction of the others' radiance.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OrientationMark {
    pub row: usize,
    pub col: usize,
    /// The mark's radiance over a normal LED's, in (0, 1).
    pub relative_emission: f64,
}

/// One LED of a target.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Led {
    pub row: usize,
    pub col: usize,
    /// Centre of the emitting disk in the board frame, metres (z = 0).
    pub position: Point3<f64>,
    /// Radiance relative to [`LedTarget::radiance`]: 1, or the mark's fraction.
    pub relative_emission: f64,
}

/// One problem found in a target file.
pub type TargetProblem = FieldProblem;

/// A target file that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum TargetError {
    #[error("{}: cannot read LED target file: {source}", path.display())]
    Read { path: PathBuf, source: std::io::Error },
    #[error("{}:{line}:{column}: {message}", path.display())]
    Parse {
        path: PathBuf,
        line: usize,
        column: usize,
        message: String,
    },
    #[error("{}: invalid LED target ({} problem{}):\n{}", path.display(), problems.len(),
        if problems.len() == 1 { "" } else { "s" }, format_problems(path, problems))]
    Invalid {
        path: PathBuf,
        problems: Vec<TargetProblem>,
    },
}

impl TargetError {
    /// The individual validation problems (empty for read and parse errors).
    pub fn problems(&self) -> &[TargetProblem] {
        match self {
            TargetError::Invalid { problems, .. } => problems,
            _ => &[],
        }
    }
}

impl LedTarget {
    /// Reads, parses and validates a target file.
    pub fn load(path: &Path) -> Result<LedTarget, TargetError> {
        let text = std::fs::read_to_string(path).map_err(|source| TargetError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        LedTarget::from_toml(&text, path)
    }

    /// Parses and validates target TOML; `path` names the source in errors.
    pub fn from_toml(text: &str, path: &Path) -> Result<LedTarget, TargetError> {
        let path = path.to_path_buf();
        toml_file::parse_validated(text, |_, _| None, LedTarget::problems).map_err(|r| match r {
            Rejected::Parse {
                line,
                column,
                message,
                ..
            } => TargetError::Parse {
                path,
                line,
                column,
                message,
            },
            Rejected::Invalid(problems) => TargetError::Invalid { path, problems },
        })
    }

    /// Everything wrong with the target; empty if it is valid. Lines are not yet set.
    pub fn problems(&self) -> Vec<TargetProblem> {
        let mut out: Vec<TargetProblem> =
            toml_file::format_version_problem(self.format_version, TARGET_FORMAT_VERSION)
                .into_iter()
                .collect();
        let mut bad = |field: &str, message: String| out.push(FieldProblem::new(field, None, message));
        for (field, n) in [("rows", self.rows), ("cols", self.cols)] {
            if n < 3 {
                bad(field, format!("the grid needs at least 3 LEDs per side, got {n}"));
            }
        }
        let pitch = self.pitch_m;
        let pitch_ok = pitch.is_finite() && pitch > 0.0;
        if !pitch_ok {
            bad("pitch_m", format!("pitch must be positive, got {pitch}"));
        }
        let d = self.spot_diameter_m;
        if !(d.is_finite() && d > 0.0) {
            bad(
                "spot_diameter_m",
                format!("spot diameter must be positive, got {d}"),
            );
        } else if pitch_ok && d >= pitch / 2.0 {
            bad(
                "spot_diameter_m",
                format!(
                    "spot diameter {d} m must be below half the pitch ({} m) so that spots stay apart",
                    pitch / 2.0
                ),
            );
        }
        if !(self.radiance.is_finite() && self.radiance > 0.0) {
            bad(
                "radiance",
                format!("radiance must be positive, got {}", self.radiance),
            );
        }
        let m = &self.mark;
        // Where the mark may go depends on the grid: check it only against a valid one.
        let grid_ok = self.rows >= 3 && self.cols >= 3;
        if grid_ok && m.row >= self.rows {
            bad(
                "mark.row",
                format!("mark row {} is outside the grid's rows 0..{}", m.row, self.rows),
            );
        }
        if grid_ok && m.col >= self.cols {
            bad(
                "mark.col",
                format!(
                    "mark col {} is outside the grid's columns 0..{}",
                    m.col, self.cols
                ),
            );
        }
        if grid_ok && m.row < self.rows && m.col < self.cols {
            let corner = |i: usize, n: usize| i == 0 || i + 1 == n;
            if !(corner(m.row, self.rows) && corner(m.col, self.cols)) {
                bad(
                    "mark",
                    format!(
                        "the mark ({}, {}) must be a corner LED: row 0 or {}, col 0 or {}",
                        m.row,
                        m.col,
                        self.rows - 1,
                        self.cols - 1
                    ),
                );
            }
        }
        let e = m.relative_emission;
        if !(e > 0.0 && e < 1.0) {
            bad(
                "mark.relative_emission",
                format!("the mark's relative emission must lie in (0, 1), got {e}"),
            );
        }
        out
    }

    /// Centre of LED (row, col) in the board frame, metres.
    ///
    /// # Panics
    /// If (row, col) lies outside the grid.
    pub fn led_position(&self, row: usize, col: usize) -> Point3<f64> {
        assert!(
            row < self.rows && col < self.cols,
            "LED ({row}, {col}) outside the {}×{} grid",
            self.rows,
            self.cols
        );
        let offset = |i: usize, n: usize| (i as f64 - (n as f64 - 1.0) / 2.0) * self.pitch_m;
        Point3::new(offset(col, self.cols), offset(row, self.rows), 0.0)
    }

    /// Radiance of LED (row, col) relative to [`LedTarget::radiance`].
    pub fn relative_emission(&self, row: usize, col: usize) -> f64 {
        if (row, col) == (self.mark.row, self.mark.col) {
            self.mark.relative_emission
        } else {
            1.0
        }
    }

    /// Every LED, row by row.
    pub fn leds(&self) -> impl Iterator<Item = Led> + '_ {
        (0..self.rows).flat_map(move |row| {
            (0..self.cols).map(move |col| Led {
                row,
                col,
                position: self.led_position(row, col),
                relative_emission: self.relative_emission(row, col),
            })
        })
    }

    /// The orientation mark.
    pub fn mark(&self) -> &OrientationMark {
        &self.mark
    }

    /// Radius of an LED's emitting disk, metres.
    pub fn spot_radius_m(&self) -> f64 {
        self.spot_diameter_m / 2.0
    }
}
