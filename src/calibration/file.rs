//! The geometric calibration file: per camera, intrinsics at a stated readout resolution
//! and the pose in the sample frame, with reprojection errors (format in README.md,
//! "Calibration files").
//!
//! [`CalibrationFile::load`] parses with `deny_unknown_fields` and validates; every
//! problem names the file, the line, the field path and, where there is one, the camera.
//! [`CalibrationFile::save`] writes durably: a temporary file, fsync, rename, fsync of the
//! directory.

use std::io::Write;
use std::path::{Path, PathBuf};

use nalgebra::Matrix3;
use serde::{Deserialize, Serialize};

use super::geometric::{CalibrationStage, GeometricCalibration};
use crate::geometry::{CameraModel, Intrinsics, Pose};
use crate::rig::toml_file::{self, FieldProblem, Locator, Rejected, camera_suffix, format_problems};
use crate::rig::{MAX_CAMERAS, Rig, image_size_problem};

/// The calibration file format version this build reads and writes.
pub const CALIBRATION_FORMAT_VERSION: u32 = 1;

/// Largest deviation of RᵀR from I (entry-wise) for a stored rotation.
const ROTATION_TOLERANCE: f64 = 1e-6;

/// A validated calibration file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationFile {
    /// Must be [`CALIBRATION_FORMAT_VERSION`].
    pub format_version: u32,
    /// Name of the rig the cameras belong to.
    pub rig: String,
    /// Name of the LED target used.
    pub target: String,
    /// Which calibration step produced the file.
    pub stage: CalibrationStage,
    /// √(Σ‖e‖²/N) over all LEDs of all cameras, pixels (OpenCV's definition).
    pub rms_px: f64,
    /// N: the LEDs used.
    pub point_count: usize,
    pub cameras: Vec<CameraRecord>,
}

/// One camera of a calibration file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraRecord {
    /// The camera's id in the rig.
    pub id: u16,
    /// The readout (width, height) that `intrinsics` refer to, pixels.
    pub resolution_px: [u32; 2],
    pub intrinsics: Intrinsics,
    /// World-from-camera rotation, row-major: its columns are the camera's x (right),
    /// y (down) and z (optical axis) in the sample frame.
    pub rotation: [[f64; 3]; 3],
    /// Projection centre in the sample frame, metres.
    pub center_m: [f64; 3],
    /// √(Σ‖e‖²/N) over this camera's LEDs, pixels.
    pub rms_px: f64,
    pub point_count: usize,
}

impl CameraRecord {
    /// World-from-camera pose in the sample frame. Valid for a validated file.
    pub fn pose(&self) -> Pose {
        Pose::from_row_major(&self.rotation, self.center_m)
    }

    /// The camera read out at `resolution` (w, h), or at the stored resolution.
    pub fn camera_model(&self, resolution: Option<(u32, u32)>) -> CameraModel {
        let stored = (self.resolution_px[0], self.resolution_px[1]);
        let (w, h) = resolution.unwrap_or(stored);
        CameraModel {
            pose: self.pose(),
            intrinsics: self.intrinsics.scaled(stored, (w, h)),
            width_px: w,
            height_px: h,
        }
    }
}

/// One problem found in a calibration file.
pub type CalibrationFileProblem = FieldProblem;

/// A calibration file that cannot be read, used or written.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationFileError {
    #[error("{}: cannot read calibration file: {source}", path.display())]
    Read { path: PathBuf, source: std::io::Error },
    #[error("{}:{line}:{column}: {message}{}", path.display(), camera_suffix(*camera))]
    Parse {
        path: PathBuf,
        line: usize,
        column: usize,
        camera: Option<u16>,
        message: String,
    },
    #[error("{}: invalid calibration ({} problem{}):\n{}", path.display(), problems.len(),
        if problems.len() == 1 { "" } else { "s" }, format_problems(path, problems))]
    Invalid {
        path: PathBuf,
        problems: Vec<CalibrationFileProblem>,
    },
    #[error("{}: cannot write calibration file: {source}", path.display())]
    Write { path: PathBuf, source: std::io::Error },
}

impl CalibrationFileError {
    /// The individual validation problems (empty for other errors).
    pub fn problems(&self) -> &[CalibrationFileProblem] {
        match self {
            CalibrationFileError::Invalid { problems, .. } => problems,
            _ => &[],
        }
    }
}

impl CalibrationFile {
    /// The file contents of a calibration step's result.
    pub fn from_calibration(calibration: &GeometricCalibration, rig: &str, target: &str) -> CalibrationFile {
        CalibrationFile {
            format_version: CALIBRATION_FORMAT_VERSION,
            rig: rig.to_string(),
            target: target.to_string(),
            stage: calibration.stage,
            rms_px: calibration.rms_px,
            point_count: calibration.point_count,
            cameras: calibration
                .cameras
                .iter()
                .map(|c| CameraRecord {
                    id: c.camera,
                    resolution_px: [c.resolution.0, c.resolution.1],
                    intrinsics: c.intrinsics,
                    rotation: c.pose.rotation_rows(),
                    center_m: c.pose.center.coords.into(),
                    rms_px: c.rms_px,
                    point_count: c.point_count,
                })
                .collect(),
        }
    }

    /// The camera with rig id `id`.
    pub fn camera(&self, id: u16) -> Option<&CameraRecord> {
        self.cameras.iter().find(|c| c.id == id)
    }

    /// Reads, parses and validates a calibration file.
    pub fn load(path: &Path) -> Result<CalibrationFile, CalibrationFileError> {
        let text = std::fs::read_to_string(path).map_err(|source| CalibrationFileError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        CalibrationFile::from_toml(&text, path)
    }

    /// Parses and validates calibration TOML; `path` names the source in errors.
    pub fn from_toml(text: &str, path: &Path) -> Result<CalibrationFile, CalibrationFileError> {
        let path = path.to_path_buf();
        toml_file::parse_validated(
            text,
            |l, line| l.camera_id_at_line(line),
            CalibrationFile::problems,
        )
        .map_err(|r| match r {
            Rejected::Parse {
                line,
                column,
                camera,
                message,
            } => CalibrationFileError::Parse {
                path,
                line,
                column,
                camera,
                message,
            },
            Rejected::Invalid(problems) => CalibrationFileError::Invalid { path, problems },
        })
    }

    /// Everything wrong with the file on its own; empty if it is valid. Lines are not set.
    pub fn problems(&self) -> Vec<CalibrationFileProblem> {
        let mut out: Vec<CalibrationFileProblem> =
            toml_file::format_version_problem(self.format_version, CALIBRATION_FORMAT_VERSION)
                .into_iter()
                .collect();
        let mut bad = |field: String, camera: Option<u16>, message: String| {
            out.push(FieldProblem::new(field, camera, message))
        };
        if self.rig.trim().is_empty() {
            bad("rig".into(), None, "the rig name is empty".into());
        }
        if !(self.rms_px.is_finite() && self.rms_px >= 0.0) {
            bad(
                "rms_px".into(),
                None,
                format!("RMS must be finite and ≥ 0, got {}", self.rms_px),
            );
        }
        if self.cameras.is_empty() {
            bad(
                "cameras".into(),
                None,
                "no cameras: at least one [[cameras]] entry is required".into(),
            );
        }
        if self.cameras.len() > MAX_CAMERAS {
            bad(
                "cameras".into(),
                None,
                format!("{} cameras exceed the limit of {MAX_CAMERAS}", self.cameras.len()),
            );
            return out;
        }
        for (i, cam) in self.cameras.iter().enumerate() {
            let at = |f: &str| format!("cameras[{i}].{f}");
            let id = Some(cam.id);
            if let Some(j) = self.cameras[..i].iter().position(|o| o.id == cam.id) {
                bad(
                    at("id"),
                    id,
                    format!("duplicate camera id {} (also entry {j})", cam.id),
                );
            }
            let [w, h] = cam.resolution_px;
            let sized = image_size_problem(w, h)
                .map(|p| bad(at("resolution_px"), id, format!("resolution {p}")))
                .is_none();
            let k = &cam.intrinsics;
            let all = [k.fx_px, k.fy_px, k.cx_px, k.cy_px, k.k1, k.k2];
            if !all.iter().all(|v| v.is_finite()) {
                bad(at("intrinsics"), id, "intrinsics must be finite".into());
            } else if !(k.fx_px > 0.0 && k.fy_px > 0.0) {
                bad(
                    at("intrinsics"),
                    id,
                    format!(
                        "focal lengths must be positive, got fx {} fy {}",
                        k.fx_px, k.fy_px
                    ),
                );
            } else if sized
                && !((0.0..=f64::from(w)).contains(&k.cx_px) && (0.0..=f64::from(h)).contains(&k.cy_px))
            {
                bad(
                    at("intrinsics"),
                    id,
                    format!(
                        "principal point ({}, {}) lies outside the {w}×{h} image",
                        k.cx_px, k.cy_px
                    ),
                );
            } else if k.k1.abs() >= 1.0 || k.k2.abs() >= 1.0 {
                bad(
                    at("intrinsics"),
                    id,
                    format!(
                        "radial distortion k1 = {}, k2 = {} is implausibly large",
                        k.k1, k.k2
                    ),
                );
            }
            let r = cam.rotation;
            if !r.iter().flatten().all(|v| v.is_finite()) {
                bad(at("rotation"), id, "rotation must be finite".into());
            } else {
                let m = cam.pose().rotation.into_inner();
                let off = (m.transpose() * m - Matrix3::identity()).abs().max();
                if off > ROTATION_TOLERANCE || m.determinant() <= 0.0 {
                    bad(
                        at("rotation"),
                        id,
                        format!(
                            "not a rotation: |RᵀR − I| = {off:.2e}, det = {:.6} (need orthonormal, det +1)",
                            m.determinant()
                        ),
                    );
                }
            }
            if !cam.center_m.iter().all(|v| v.is_finite()) {
                bad(at("center_m"), id, "centre must be finite".into());
            } else if cam.center_m[2] <= 0.0 {
                bad(
                    at("center_m"),
                    id,
                    format!(
                        "camera centre is not above the sample plane (z = {} m)",
                        cam.center_m[2]
                    ),
                );
            }
            if !(cam.rms_px.is_finite() && cam.rms_px >= 0.0) {
                bad(
                    at("rms_px"),
                    id,
                    format!("RMS must be finite and ≥ 0, got {}", cam.rms_px),
                );
            }
        }
        out
    }

    /// Mismatches with a rig: another rig's name, cameras the rig lacks, and rig cameras
    /// the file lacks. Lines are not set.
    pub fn problems_against_rig(&self, rig: &Rig) -> Vec<CalibrationFileProblem> {
        let mut out = Vec::new();
        if self.rig != rig.name {
            out.push(FieldProblem::new(
                "rig",
                None,
                format!("calibration of rig {:?}, not of rig {:?}", self.rig, rig.name),
            ));
        }
        for (i, cam) in self.cameras.iter().enumerate() {
            if !rig.cameras.iter().any(|c| c.id == cam.id) {
                out.push(FieldProblem::new(
                    format!("cameras[{i}].id"),
                    Some(cam.id),
                    format!("rig {:?} has no camera {}", rig.name, cam.id),
                ));
            }
        }
        for c in &rig.cameras {
            if self.camera(c.id).is_none() {
                out.push(FieldProblem::new(
                    "cameras",
                    Some(c.id),
                    "camera of the rig is not calibrated",
                ));
            }
        }
        out
    }

    /// The file as TOML: one block per camera, inline tables, numbers that read back exactly.
    pub fn to_toml(&self) -> String {
        use std::fmt::Write;
        let f = |v: f64| format!("{v:?}");
        let v3 = |v: [f64; 3]| format!("[{}, {}, {}]", f(v[0]), f(v[1]), f(v[2]));
        let text = |s: &str| toml::Value::String(s.to_string()).to_string();
        let mut s = String::new();
        let _ = writeln!(s, "# Geometric calibration of the dome's cameras (paintdome).");
        let _ = writeln!(s, "format_version = {}", self.format_version);
        let _ = writeln!(s, "rig = {}", text(&self.rig));
        let _ = writeln!(s, "target = {}", text(&self.target));
        let _ = writeln!(s, "stage = \"{}\"", self.stage.name());
        let _ = writeln!(s, "rms_px = {}", f(self.rms_px));
        let _ = writeln!(s, "point_count = {}", self.point_count);
        for c in &self.cameras {
            let k = &c.intrinsics;
            let r = c.rotation;
            let _ = writeln!(
                s,
                "\n[[cameras]]\nid = {}\nresolution_px = [{}, {}]\n\
                 intrinsics = {{ fx_px = {}, fy_px = {}, cx_px = {}, cy_px = {}, k1 = {}, k2 = {} }}\n\
                 rotation = [{}, {}, {}]\ncenter_m = {}\nrms_px = {}\npoint_count = {}",
                c.id,
                c.resolution_px[0],
                c.resolution_px[1],
                f(k.fx_px),
                f(k.fy_px),
                f(k.cx_px),
                f(k.cy_px),
                f(k.k1),
                f(k.k2),
                v3(r[0]),
                v3(r[1]),
                v3(r[2]),
                v3(c.center_m),
                f(c.rms_px),
                c.point_count,
            );
        }
        s
    }

    /// Validates, then writes the file durably (temporary file, fsync, rename, fsync of
    /// the directory).
    pub fn save(&self, path: &Path) -> Result<(), CalibrationFileError> {
        let mut problems = self.problems();
        if !problems.is_empty() {
            let text = self.to_toml();
            Locator::new(&text).locate_all(&mut problems);
            return Err(CalibrationFileError::Invalid {
                path: path.to_path_buf(),
                problems,
            });
        }
        let write_error = |source| CalibrationFileError::Write {
            path: path.to_path_buf(),
            source,
        };
        let mut tmp_name = path.file_name().map(|n| n.to_os_string()).unwrap_or_default();
        tmp_name.push(".partial");
        let tmp = path.with_file_name(tmp_name);
        let mut file = std::fs::File::create(&tmp).map_err(write_error)?;
        file.write_all(self.to_toml().as_bytes()).map_err(write_error)?;
        file.sync_all().map_err(write_error)?;
        drop(file);
        std::fs::rename(&tmp, path).map_err(write_error)?;
        let dir = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d,
            _ => Path::new("."),
        };
        std::fs::File::open(dir)
            .and_then(|d| d.sync_all())
            .map_err(write_error)
    }
}
