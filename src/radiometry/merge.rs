//! The HDR merge (paper §4.2): the loops of one (camera, flash) combined into one linear
//! image, then white-balanced and written as OpenEXR ([`super::hdr`]).
//!
//! Per pixel and channel, loop k with code Z contributes the estimate
//! `X_k = (h(Z) − b(iso_k)) / t_k` (the inverse response, black level and relative
//! exposure of the calibration; `X` is the signal loop 0 would record), with weight
//! `w_k = w(Z)·(t_k / s(Z))²`: the hat of Debevec & Malik (1997, eq. 6) times the
//! inverse variance of `X_k` when a frame's error is a constant number of codes
//! (`σ(X_k) ∝ s(Z)/t_k`, s the code width; Robertson et al. 2003 weight by the same
//! inverse variance). A sample counts only if it is neither clipped (`Z > max_code`)
//! nor in the noise floor (`Z ≤ black code + noise_floor_codes`); the merged value is
//! `Σ w_k X_k / Σ w_k`. Where no loop counts the value is a bound: the largest `X_k` of
//! a clipped pixel (a lower bound), or the brightest loop's `X_k` in the noise floor.
//!
//! [`merge_session`] streams: it holds one (camera, flash) per worker at a time, workers
//! in parallel over cameras (rayon), so memory stays bounded for a full session.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use nalgebra::Point3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::calibration::{CameraCalibration, RadiometricCalibration, write_atomic};
use super::frames::{GroupFrames, SessionFrames};
use super::hdr::{HdrFile, read_hdr, write_hdr};
use super::response::{code_in, hat};
use super::standards::{
    CorrectedCamera, DomeGeometry, GeometrySource, ImageCorrection, LocateOptions, locate_standards_in,
};
use super::whitebalance::{
    CameraOffsets, GainFactor, ImageStandards, LoopSignal, StandardReading, WhiteBalance, fit_pooled,
    read_standards,
};
use super::{CODES, RadiometryError};

/// Tunables of the merge.
#[derive(Clone, Debug, PartialEq)]
pub struct MergeOptions {
    /// Codes above this are clipped.
    pub max_code: u8,
    /// Codes within this many codes above the black code are noise floor.
    pub noise_floor_codes: f64,
    pub locate: LocateOptions,
    /// The dome geometry that locates the standards and gives every pixel's plane point
    /// and flash geometry G (default: the session's geometric calibration if it has one).
    pub geometry: GeometrySource,
    /// White-balance against the standards (else write camera-linear values).
    pub white_balance: bool,
    /// Rewrite files that exist (else skip them, which resumes an interrupted merge).
    pub overwrite: bool,
}

impl Default for MergeOptions {
    fn default() -> Self {
        MergeOptions {
            max_code: 250,
            noise_floor_codes: 3.0,
            locate: LocateOptions::default(),
            geometry: GeometrySource::default(),
            white_balance: true,
            overwrite: true,
        }
    }
}

/// One merged (camera, flash), camera-linear.
#[derive(Clone, Debug, PartialEq)]
pub struct HdrImage {
    pub width: u32,
    pub height: u32,
    /// `X` per channel: the signal loop 0 would record, units of the inverse response.
    pub rgb: Vec<[f32; 3]>,
    /// Loops that counted, per channel.
    pub valid: Vec<[u32; 3]>,
    /// Loops with a frame.
    pub loops: Vec<usize>,
}

/// The pass of [`merge_session`] that a [`MergeProgress`] comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MergePass {
    /// Merging every (camera, flash) and reading its standards; a group that is not to
    /// be white-balanced is written here.
    Merge,
    /// Merging again and writing the groups to be balanced, once the balance is fitted.
    Write,
}

/// Progress of [`merge_session`], after each (camera, flash) of a pass.
#[derive(Clone, Debug, PartialEq)]
pub struct MergeProgress {
    pub pass: MergePass,
    /// Groups this pass has done, of `total`.
    pub done: usize,
    pub total: usize,
    pub camera: u16,
    pub flash: u16,
}

/// What one (camera, flash) became.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GroupSummary {
    pub camera: u16,
    pub flash: u16,
    pub file: String,
    pub loops: Vec<usize>,
    /// Fraction of pixels with at least one valid loop in every channel.
    pub valid_fraction: f64,
    /// The empirical line, or why there is none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub white_balance: Option<WhiteBalance>,
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub note: String,
}

/// Where one camera found the standards.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraStandards {
    pub camera: u16,
    /// Standards whose centroid was measured.
    pub located: usize,
    /// RMS distance between the measured centroids and the prediction used, pixels.
    pub residual_px: f64,
    /// Largest shift of a standard by the affine image correction: applied with the
    /// nominal geometry, only measured with a calibrated one, pixels.
    pub correction_shift_px: f64,
    /// Why the standards were not located, if they were not.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub note: String,
}

/// What [`merge_session`] did; also written as `OUT/hdr.toml`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MergeReport {
    pub format_version: u32,
    pub session: String,
    pub calibration: String,
    /// The dome geometry used: the geometric calibration file, or `nominal`.
    #[serde(default)]
    pub geometry: String,
    /// "brdf-per-sr" (white-balanced) or "camera-linear".
    pub units: String,
    pub written: usize,
    pub skipped: usize,
    /// The white balance's camera factors `A_c` per channel ([`fit_pooled`]).
    #[serde(default)]
    pub camera_gains: Vec<GainFactor>,
    /// Its flash factors `Φ_f` per channel, geometric mean 1: each flash's emission
    /// (energy × colour) relative to the others.
    #[serde(default)]
    pub flash_gains: Vec<GainFactor>,
    /// Its offset `c` per camera and channel, camera-linear: as fitted, the standard
    /// error, and as applied (shrunk towards the cameras' common offset).
    #[serde(default)]
    pub camera_offsets: Vec<CameraOffsets>,
    /// Per camera: where the standards were found.
    #[serde(default)]
    pub standards: Vec<CameraStandards>,
    pub groups: Vec<GroupSummary>,
}

/// Per loop and channel: the estimate, weight and validity of each code. Every value
/// and weight is finite (weights in f64: `(t/s)²` of a dark loop underflows f32).
struct LoopTable {
    value: [[f32; CODES]; 3],
    weight: [[f64; CODES]; 3],
    valid: [[bool; CODES]; 3],
    clipped: [[bool; CODES]; 3],
}

#[allow(clippy::needless_range_loop)] // per-code tables read clearer indexed
fn loop_table(
    camera: &CameraCalibration,
    iso: u16,
    t: f64,
    options: &MergeOptions,
    what: &str,
) -> Result<LoopTable, RadiometryError> {
    let iso_cal = camera.iso(iso).ok_or_else(|| RadiometryError::Fit {
        camera: camera.id,
        reason: format!("{what}: the calibration has no ISO{iso}"),
    })?;
    let mut table = LoopTable {
        value: [[0.0; CODES]; 3],
        weight: [[0.0; CODES]; 3],
        valid: [[false; CODES]; 3],
        clipped: [[false; CODES]; 3],
    };
    for ch in 0..3 {
        let curve = camera.response(ch);
        let width = curve.code_width();
        let b = iso_cal.black_level[ch];
        let floor = iso_cal.black_code[ch] + options.noise_floor_codes;
        for z in 0..CODES {
            let zc = z as u8;
            let value = ((curve.h[z] - b) / t) as f32;
            let weight = hat(zc) * (t / width[z]).powi(2);
            if !(value.is_finite() && weight.is_finite() && weight >= 0.0) {
                return Err(RadiometryError::Fit {
                    camera: camera.id,
                    reason: format!(
                        "{what}, channel {}: code {z} gives the estimate (h − b)/t = ({} − {b})/{t} = {value} with weight {weight}: the calibration's response, black level or exposure is not usable",
                        super::CHANNELS[ch],
                        curve.h[z]
                    ),
                });
            }
            table.value[ch][z] = value;
            table.weight[ch][z] = weight;
            table.clipped[ch][z] = zc > options.max_code;
            table.valid[ch][z] = !table.clipped[ch][z] && (z as f64) > floor && hat(zc) > 0.0;
        }
    }
    Ok(table)
}

/// The calibration of `camera`, or an error saying it has none.
fn calibrated_camera(
    calibration: &RadiometricCalibration,
    camera: u16,
) -> Result<&CameraCalibration, RadiometryError> {
    calibration.camera(camera).ok_or_else(|| RadiometryError::Fit {
        camera,
        reason: "not in the calibration".into(),
    })
}

/// The [`LoopTable`] of loop `k` of a (camera, flash).
fn group_loop_table(
    group: &GroupFrames,
    camera: &CameraCalibration,
    calibration: &RadiometricCalibration,
    k: usize,
    options: &MergeOptions,
) -> Result<LoopTable, RadiometryError> {
    let l = calibration.loops.get(k).ok_or_else(|| RadiometryError::Fit {
        camera: group.camera,
        reason: format!("loop {k} is not in the calibration"),
    })?;
    let t = calibration
        .relative_exposure(group.camera, group.flash, k)
        .ok_or_else(|| RadiometryError::Fit {
            camera: group.camera,
            reason: format!("flash {}: no relative exposure for loop {k}", group.flash),
        })?;
    loop_table(camera, l.iso, t, options, &format!("loop {k}"))
}

/// One loop of a (camera, flash) per pixel, noise floor included: what the standards
/// are read from ([`LoopSignal`]).
struct LoopFrame<'a> {
    exposure_loop: usize,
    frame: &'a image::RgbImage,
    table: LoopTable,
}

impl<'a> LoopFrame<'a> {
    /// The loops of a group with a frame, brightest first.
    fn brightest_first(
        group: &'a GroupFrames,
        calibration: &RadiometricCalibration,
        options: &MergeOptions,
    ) -> Result<Vec<Self>, RadiometryError> {
        let camera = calibrated_camera(calibration, group.camera)?;
        // Loops are darkest first.
        group
            .loops_present()
            .into_iter()
            .rev()
            .filter_map(|k| group.frames[k].as_ref().map(|f| (k, f)))
            .map(|(k, frame)| {
                Ok(LoopFrame {
                    exposure_loop: k,
                    frame,
                    table: group_loop_table(group, camera, calibration, k, options)?,
                })
            })
            .collect()
    }
}

impl LoopSignal for LoopFrame<'_> {
    fn exposure_loop(&self) -> usize {
        self.exposure_loop
    }

    fn signal(&self, index: usize) -> Option<[f64; 3]> {
        let w = self.frame.width() as usize;
        let px = self
            .frame
            .get_pixel_checked((index % w) as u32, (index / w) as u32)?;
        let mut out = [0.0; 3];
        for ch in 0..3 {
            let z = usize::from(px[ch]);
            if self.table.clipped[ch][z] {
                return None;
            }
            out[ch] = f64::from(self.table.value[ch][z]);
        }
        Some(out)
    }
}

/// Merges the loops of one (camera, flash) with the camera's calibration and the loops'
/// relative exposures `t` (module documentation).
pub fn merge_group(
    group: &GroupFrames,
    calibration: &RadiometricCalibration,
    options: &MergeOptions,
) -> Result<HdrImage, RadiometryError> {
    let camera = calibrated_camera(calibration, group.camera)?;
    let (w, h) = group.dimensions().ok_or_else(|| RadiometryError::Fit {
        camera: group.camera,
        reason: format!("flash {}: no frames to merge", group.flash),
    })?;
    let loops = group.loops_present();
    let tables = loops
        .iter()
        .map(|&k| group_loop_table(group, camera, calibration, k, options))
        .collect::<Result<Vec<_>, _>>()?;
    let frames: Vec<&image::RgbImage> = loops.iter().filter_map(|&k| group.frames[k].as_ref()).collect();
    let n = (w * h) as usize;
    let mut rgb = vec![[0f32; 3]; n];
    let mut valid = vec![[0u32; 3]; n];
    rgb.par_chunks_mut(w as usize)
        .zip(valid.par_chunks_mut(w as usize))
        .enumerate()
        .for_each(|(y, (row, vrow))| {
            for x in 0..w as usize {
                for ch in 0..3 {
                    let (mut num, mut den, mut count) = (0f64, 0f64, 0u32);
                    let (mut bound, mut brightest) = (f32::NEG_INFINITY, 0f32);
                    let mut any_clipped = false;
                    for (f, t) in frames.iter().zip(&tables) {
                        let z = usize::from(f.get_pixel(x as u32, y as u32)[ch]);
                        let v = t.value[ch][z];
                        if t.valid[ch][z] {
                            let wt = t.weight[ch][z];
                            num += wt * f64::from(v);
                            den += wt;
                            count += 1;
                        } else if t.clipped[ch][z] {
                            any_clipped = true;
                            bound = bound.max(v);
                        }
                        // Loops are darkest first: the last one is the brightest present.
                        brightest = v;
                    }
                    let merged = (num / den) as f32;
                    // A weight sum of 0 (or a value beyond f32) makes the pixel invalid.
                    let (value, count) = if count > 0 && den > 0.0 && merged.is_finite() {
                        (merged, count)
                    } else if any_clipped {
                        (bound, 0)
                    } else {
                        (brightest, 0)
                    };
                    // The tables are finite, so this only guards the invariant.
                    (row[x][ch], vrow[x][ch]) = if value.is_finite() {
                        (value, count)
                    } else {
                        (0.0, 0)
                    };
                }
            }
        });
    Ok(HdrImage {
        width: w,
        height: h,
        rgb,
        valid,
        loops,
    })
}

/// The flash geometry G of every pixel's plane point (0 where the pixel sees no lit
/// plane point).
fn geometry_image(geometry: &DomeGeometry, flash: u16, points: &[Option<[f32; 3]>]) -> Vec<f32> {
    points
        .iter()
        .map(|p| {
            p.and_then(|p| {
                geometry.irradiance_factor(
                    flash,
                    &Point3::new(f64::from(p[0]), f64::from(p[1]), f64::from(p[2])),
                )
            })
            .map_or(0.0, |g| g as f32)
        })
        .collect()
}

/// `OUT/LNNN/CNNN.exr` of a (camera, flash).
pub fn hdr_path(out_dir: &Path, camera: u16, flash: u16) -> PathBuf {
    out_dir
        .join(format!("L{flash:03}"))
        .join(format!("C{camera:03}.exr"))
}

/// The standards of one image as stored in its HDR file (`paintdome.standards`), so
/// that a resumed merge pools the same readings.
#[derive(Serialize, Deserialize)]
struct StoredReadings {
    #[serde(default)]
    standard: Vec<StandardReading>,
}

/// What the first pass did with one camera's (camera, flash) groups.
struct CameraMerged {
    merged: Vec<Merged>,
    /// Where it found the standards (`None` when it merged nothing).
    standards: Option<CameraStandards>,
    /// The view of its located standards, which gives its pixels their plane points
    /// (`None`: the geometry's camera, see [`camera_view`]).
    view: Option<CorrectedCamera>,
}

/// One (camera, flash) after the first pass.
struct Merged {
    summary: GroupSummary,
    path: PathBuf,
    /// Its standards, when it takes part in the white balance (not flagged, located).
    readings: Option<Vec<StandardReading>>,
    state: FileState,
}

/// Where the file of a (camera, flash) stands after the first pass.
enum FileState {
    /// Written, and not to be balanced (flagged, standards not located, or no white
    /// balance asked for).
    Final,
    /// Kept by a resumed merge with the standards it recorded: balanced in place.
    Kept,
    /// Not written yet: merged again and written once its white balance is fitted, with
    /// these attributes.
    Pending(BTreeMap<String, String>),
}

/// The view that gives a camera's pixels their plane points: the one its standards were
/// located in, else the geometry's camera model.
fn camera_view(
    located: Option<CorrectedCamera>,
    geometry: &DomeGeometry,
    camera: u16,
    size: (u32, u32),
) -> Result<CorrectedCamera, RadiometryError> {
    match located {
        Some(view) => Ok(view),
        None => Ok(CorrectedCamera {
            model: geometry
                .camera_model(camera, size)
                .ok_or_else(|| RadiometryError::Standards {
                    camera,
                    reason: "no such camera in the rig".into(),
                })?,
            correction: ImageCorrection::IDENTITY,
        }),
    }
}

/// One camera's pixels on the sample plane, for the flash geometry of its files: the
/// plane points are derived from its view on first use and kept for its other flashes.
struct CameraPlane<'a> {
    geometry: &'a DomeGeometry,
    camera: u16,
    located: Option<CorrectedCamera>,
    points: Option<Vec<Option<[f32; 3]>>>,
}

impl<'a> CameraPlane<'a> {
    fn new(geometry: &'a DomeGeometry, camera: u16, located: Option<CorrectedCamera>) -> Self {
        CameraPlane {
            geometry,
            camera,
            located,
            points: None,
        }
    }

    /// The flash geometry image of its `size` file lit by `flash`.
    fn flash_geometry(&mut self, flash: u16, size: (u32, u32)) -> Result<Vec<f32>, RadiometryError> {
        let points = match &mut self.points {
            Some(points) => points,
            slot => {
                let view = camera_view(self.located, self.geometry, self.camera, size)?;
                slot.insert(plane_points(&view, size.0, size.1))
            }
        };
        Ok(geometry_image(self.geometry, flash, points))
    }
}

/// The plane point of every pixel of a `width`×`height` view (`None` off the plane).
fn plane_points(view: &CorrectedCamera, width: u32, height: u32) -> Vec<Option<[f32; 3]>> {
    (0..width * height)
        .into_par_iter()
        .map(|i| {
            view.plane_point(f64::from(i % width), f64::from(i / width))
                .map(|p| [p.x as f32, p.y as f32, p.z as f32])
        })
        .collect()
}

/// Merges every (camera, flash) of the session in `session_dir` with the calibration in
/// `calibration_file` and the dome geometry of [`MergeOptions::geometry`],
/// white-balances it, and writes `out_dir/LNNN/CNNN.exr` and the summary
/// `out_dir/hdr.toml`. `progress` is called after each (camera, flash) of each pass,
/// from worker threads.
///
/// Two passes, and every file is written once. The first merges each (camera, flash),
/// checks its loops and reads its standards; a group that is not to be balanced
/// (flagged, standards not located, or [`MergeOptions::white_balance`] off) is written
/// then, camera-linear. The white balance ([`fit_pooled`]) then fits all images'
/// standards at once, and the second pass merges each remaining group again and writes it
/// in BRDF units: merging again costs a tenth of reading and rewriting a 12-megapixel
/// file. An interrupted second pass resumes with the files it wrote.
pub fn merge_session(
    session_dir: &Path,
    calibration_file: &Path,
    out_dir: &Path,
    options: &MergeOptions,
    progress: &(dyn Fn(&MergeProgress) + Sync),
) -> Result<MergeReport, RadiometryError> {
    let sf = SessionFrames::open(session_dir)?;
    let calibration = RadiometricCalibration::load(calibration_file)?;
    let rig = &sf.manifest.rig;
    calibration.check_rig(rig, calibration_file)?;
    let geometry = Arc::new(DomeGeometry::for_session(session_dir, rig, &options.geometry)?);
    let geometry_label = geometry.label();
    let bright_loop = (0..sf.loop_count())
        .max_by(|&a, &b| {
            rig.loops[a]
                .nominal_relative_exposure
                .total_cmp(&rig.loops[b].nominal_relative_exposure)
        })
        .unwrap_or(0);
    let groups_of = |camera: u16| -> Vec<u16> {
        (0..sf.flash_count())
            .filter(|&f| sf.has_group(camera, f))
            .collect()
    };
    let total: usize = (0..sf.camera_count()).map(|c| groups_of(c).len()).sum();
    let done = AtomicUsize::new(0);
    let units = if options.white_balance {
        "brdf-per-sr"
    } else {
        "camera-linear"
    };
    let mut per_camera: Vec<CameraMerged> = (0..sf.camera_count())
        .into_par_iter()
        .map(|camera| -> Result<CameraMerged, RadiometryError> {
            let flashes = groups_of(camera);
            let mut out = Vec::new();
            // Resumed: a file that exists is kept, with the standards it recorded, if it
            // was merged in the same geometry.
            let mut todo = Vec::new();
            for &flash in &flashes {
                let path = hdr_path(out_dir, camera, flash);
                let kept = if !options.overwrite && path.is_file() {
                    resumed(out_dir, &path, camera, flash, &geometry_label)?
                } else {
                    None
                };
                match kept {
                    Some(m) => out.push(m),
                    None => todo.push(flash),
                }
            }
            if todo.is_empty() {
                return Ok(CameraMerged {
                    merged: out,
                    standards: None,
                    view: None,
                });
            }
            // Where the standards are (for the white balance) and every pixel's plane point.
            let lit: Vec<u16> = flashes
                .iter()
                .copied()
                .filter(|&f| sf.has_frame(camera, f, bright_loop))
                .collect();
            let step = lit.len().div_ceil(options.locate.max_frames.max(1)).max(1);
            let mut bright = Vec::new();
            for &f in lit.iter().step_by(step) {
                if let Some(img) = sf.read_frame(camera, f, bright_loop)? {
                    bright.push(img);
                }
            }
            let refs: Vec<&image::RgbImage> = bright.iter().collect();
            let layout = locate_standards_in(rig, &geometry, camera, &refs, &options.locate);
            drop(bright);
            let located = CameraStandards {
                camera,
                located: layout
                    .as_ref()
                    .map_or(0, |l| l.located.iter().filter(|c| c.is_some()).count()),
                residual_px: layout.as_ref().map_or(f64::NAN, |l| l.residual_px),
                correction_shift_px: layout.as_ref().map_or(f64::NAN, |l| l.correction_shift_px),
                note: layout.as_ref().err().map(|e| e.to_string()).unwrap_or_default(),
            };
            let located_view = layout.as_ref().ok().map(|l| l.view);
            let mut plane = CameraPlane::new(&geometry, camera, located_view);
            for flash in todo {
                let path = hdr_path(out_dir, camera, flash);
                let file = path.strip_prefix(out_dir).unwrap_or(&path).display().to_string();
                let group = sf.read_group(camera, flash)?;
                let hdr = merge_group(&group, &calibration, options)?;
                let flagged = check_loops(&group, &hdr, &calibration, options);
                let (readings, note) = match (&flagged, &layout) {
                    (Some(problem), _) => (None, format!("flagged, not white-balanced: {problem}")),
                    (None, Err(e)) => (None, format!("standards not located: {e}")),
                    (None, Ok(l)) => {
                        let loops = LoopFrame::brightest_first(&group, &calibration, options)?;
                        let loops: Vec<&dyn LoopSignal> =
                            loops.iter().map(|f| f as &dyn LoopSignal).collect();
                        (Some(read_standards(rig, flash, l, &loops)), String::new())
                    }
                };
                drop(group);
                let list = |v: &[f64]| v.iter().map(|x| format!("{x:e}")).collect::<Vec<_>>().join(" ");
                let exposures: Vec<f64> = hdr
                    .loops
                    .iter()
                    .map(|&k| {
                        calibration
                            .relative_exposure(camera, flash, k)
                            .unwrap_or(f64::NAN)
                    })
                    .collect();
                let mut attributes = BTreeMap::new();
                attributes.insert("camera".to_string(), camera.to_string());
                attributes.insert("flash".to_string(), flash.to_string());
                attributes.insert(
                    "loops".to_string(),
                    hdr.loops
                        .iter()
                        .map(|k| k.to_string())
                        .collect::<Vec<_>>()
                        .join(" "),
                );
                attributes.insert("relative_exposure".to_string(), list(&exposures));
                attributes.insert("units".to_string(), "camera-linear".to_string());
                if let Some(r) = &readings {
                    attributes.insert("standards".to_string(), store_readings(r));
                }
                if !note.is_empty() {
                    attributes.insert("note".to_string(), note.clone());
                }
                attributes.insert("calibration".to_string(), calibration_file.display().to_string());
                attributes.insert("geometry".to_string(), geometry_label.clone());
                attributes.insert("session".to_string(), session_dir.display().to_string());
                let n = hdr.rgb.len() as f64;
                let valid_fraction = hdr.valid.iter().filter(|v| !v.contains(&0)).count() as f64 / n.max(1.0);
                let state = if options.white_balance && readings.is_some() {
                    FileState::Pending(attributes)
                } else {
                    write_hdr(
                        &path,
                        &HdrFile {
                            width: hdr.width,
                            height: hdr.height,
                            flash_geometry: plane.flash_geometry(flash, (hdr.width, hdr.height))?,
                            rgb: hdr.rgb,
                            valid: hdr.valid,
                            attributes,
                        },
                    )?;
                    FileState::Final
                };
                let d = done.fetch_add(1, Ordering::Relaxed) + 1;
                progress(&MergeProgress {
                    pass: MergePass::Merge,
                    done: d,
                    total,
                    camera,
                    flash,
                });
                out.push(Merged {
                    summary: GroupSummary {
                        camera,
                        flash,
                        file,
                        loops: hdr.loops,
                        valid_fraction,
                        white_balance: None,
                        note,
                    },
                    path,
                    readings,
                    state,
                });
            }
            Ok(CameraMerged {
                merged: out,
                standards: Some(located),
                view: located_view,
            })
        })
        .collect::<Result<_, _>>()?;
    let standards: Vec<CameraStandards> = per_camera.iter_mut().filter_map(|c| c.standards.take()).collect();
    // In (camera, flash) order, kept files among the others, so that a resumed merge
    // pools the same readings in the same order and fits the same balance.
    for c in &mut per_camera {
        c.merged.sort_by_key(|m| m.summary.flash);
    }
    let (mut camera_gains, mut flash_gains, mut camera_offsets) = (Vec::new(), Vec::new(), Vec::new());
    if options.white_balance {
        let inputs: Vec<ImageStandards> = per_camera
            .iter()
            .flat_map(|c| &c.merged)
            .filter_map(|m| {
                Some(ImageStandards {
                    camera: m.summary.camera,
                    flash: m.summary.flash,
                    standards: m.readings.clone()?,
                })
            })
            .collect();
        let pooled = fit_pooled(&inputs);
        camera_gains = pooled.cameras;
        flash_gains = pooled.flashes;
        camera_offsets = pooled.offsets;
        let members = per_camera
            .iter_mut()
            .flat_map(|c| &mut c.merged)
            .filter(|m| m.readings.is_some());
        for (m, result) in members.zip(pooled.images) {
            match result {
                Ok(wb) => m.summary.white_balance = Some(wb),
                Err(reason) => {
                    // Written camera-linear, saying why.
                    if let FileState::Pending(attributes) = &mut m.state {
                        attributes.insert("note".into(), reason.clone());
                    }
                    m.summary.note = reason;
                }
            }
        }
        let pending = per_camera
            .iter()
            .flat_map(|c| &c.merged)
            .filter(|m| matches!(m.state, FileState::Pending(_)))
            .count();
        let written = AtomicUsize::new(0);
        per_camera
            .par_iter()
            .enumerate()
            .try_for_each(|(camera, c)| -> Result<(), RadiometryError> {
                let camera = camera as u16;
                let mut plane = CameraPlane::new(&geometry, camera, c.view);
                for m in &c.merged {
                    let wb = m.summary.white_balance.as_ref();
                    let attributes = match (&m.state, wb) {
                        (FileState::Pending(attributes), _) => attributes,
                        (FileState::Kept, Some(wb)) => {
                            apply_white_balance(&m.path, wb)?;
                            continue;
                        }
                        _ => continue,
                    };
                    let flash = m.summary.flash;
                    let group = sf.read_group(camera, flash)?;
                    let hdr = merge_group(&group, &calibration, options)?;
                    drop(group);
                    let mut file = HdrFile {
                        width: hdr.width,
                        height: hdr.height,
                        flash_geometry: plane.flash_geometry(flash, (hdr.width, hdr.height))?,
                        rgb: hdr.rgb,
                        valid: hdr.valid,
                        attributes: attributes.clone(),
                    };
                    if let Some(wb) = wb {
                        balance(&mut file, wb);
                    }
                    write_hdr(&m.path, &file)?;
                    let d = written.fetch_add(1, Ordering::Relaxed) + 1;
                    progress(&MergeProgress {
                        pass: MergePass::Write,
                        done: d,
                        total: pending,
                        camera,
                        flash,
                    });
                }
                Ok(())
            })?;
    }
    let mut groups: Vec<GroupSummary> = per_camera
        .into_iter()
        .flat_map(|c| c.merged)
        .map(|m| m.summary)
        .collect();
    groups.sort_by_key(|g| (g.camera, g.flash));
    let skipped = groups.iter().filter(|g| g.note.starts_with("skipped")).count();
    let report = MergeReport {
        format_version: 1,
        session: session_dir.display().to_string(),
        calibration: calibration_file.display().to_string(),
        geometry: geometry_label,
        units: units.into(),
        written: groups.len() - skipped,
        skipped,
        camera_gains,
        flash_gains,
        camera_offsets,
        standards,
        groups,
    };
    let text = toml::to_string(&report).map_err(|e| RadiometryError::HdrFile {
        path: out_dir.join("hdr.toml"),
        message: e.to_string(),
    })?;
    write_atomic(&out_dir.join("hdr.toml"), text.as_bytes())?;
    Ok(report)
}

/// The `paintdome.standards` attribute of a list of readings.
fn store_readings(readings: &[StandardReading]) -> String {
    toml::to_string(&StoredReadings {
        standard: readings.to_vec(),
    })
    .unwrap_or_default()
}

/// A file kept by a resumed merge: it joins the white balance with the standards it
/// recorded, and is balanced again (see [`apply_white_balance`]). `None` if it was merged
/// in another geometry than `geometry` (files without the attribute were nominal): it is
/// to be merged again.
fn resumed(
    out_dir: &Path,
    path: &Path,
    camera: u16,
    flash: u16,
    geometry: &str,
) -> Result<Option<Merged>, RadiometryError> {
    let file = read_hdr(path)?;
    let attr = |k: &str| file.attributes.get(k).cloned().unwrap_or_default();
    if file.attributes.get("geometry").map_or("nominal", String::as_str) != geometry {
        return Ok(None);
    }
    let readings = match file.attributes.get("standards") {
        Some(text) => Some(
            toml::from_str::<StoredReadings>(text)
                .map_err(|e| RadiometryError::HdrFile {
                    path: path.to_path_buf(),
                    message: format!("attribute paintdome.standards: {e}"),
                })?
                .standard,
        ),
        None => None,
    };
    let n = file.valid.len() as f64;
    let note = attr("note");
    Ok(Some(Merged {
        summary: GroupSummary {
            camera,
            flash,
            file: path.strip_prefix(out_dir).unwrap_or(path).display().to_string(),
            loops: attr("loops")
                .split_whitespace()
                .filter_map(|k| k.parse().ok())
                .collect(),
            valid_fraction: file.valid.iter().filter(|v| !v.contains(&0)).count() as f64 / n.max(1.0),
            white_balance: None,
            note: if note.is_empty() {
                "skipped: exists".into()
            } else {
                format!("skipped: exists; {note}")
            },
        },
        path: path.to_path_buf(),
        state: if readings.is_some() {
            FileState::Kept
        } else {
            FileState::Final
        },
        readings,
    }))
}

/// Rewrites an HDR file in BRDF units with its white balance. A file that a resumed
/// merge kept in BRDF units under another balance is first taken back to camera-linear
/// (`L = f_r·a·G + c` with the balance it records); under the same balance it is left
/// alone.
fn apply_white_balance(path: &Path, wb: &WhiteBalance) -> Result<(), RadiometryError> {
    let list = |v: &[f64]| v.iter().map(|x| format!("{x:e}")).collect::<Vec<_>>().join(" ");
    let (gain, offset) = (list(&wb.gain), list(&wb.offset));
    let mut file = read_hdr(path)?;
    if file.attributes.get("units").map(String::as_str) == Some("brdf-per-sr") {
        if file.attributes.get("wb_gain") == Some(&gain) && file.attributes.get("wb_offset") == Some(&offset)
        {
            return Ok(());
        }
        let recorded = |k: &str| -> Result<[f64; 3], RadiometryError> {
            let v: Vec<f64> = file
                .attributes
                .get(k)
                .map(|t| t.split_whitespace().filter_map(|x| x.parse().ok()).collect())
                .unwrap_or_default();
            v.try_into().map_err(|_| RadiometryError::HdrFile {
                path: path.to_path_buf(),
                message: format!("units are brdf-per-sr but attribute paintdome.{k} is not three numbers"),
            })
        };
        let (a, c) = (recorded("wb_gain")?, recorded("wb_offset")?);
        for (px, &g) in file.rgb.iter_mut().zip(&file.flash_geometry) {
            for ch in 0..3 {
                px[ch] = (f64::from(px[ch]) * a[ch] * f64::from(g) + c[ch]) as f32;
            }
        }
    }
    balance(&mut file, wb);
    write_hdr(path, &file)
}

/// Takes a camera-linear HDR file to BRDF units with its white balance (pixels the
/// balance cannot take, or takes beyond f32, become 0 and invalid) and records the balance.
fn balance(file: &mut HdrFile, wb: &WhiteBalance) {
    let list = |v: &[f64]| v.iter().map(|x| format!("{x:e}")).collect::<Vec<_>>().join(" ");
    for ((px, v), &g) in file
        .rgb
        .iter_mut()
        .zip(file.valid.iter_mut())
        .zip(&file.flash_geometry)
    {
        for ch in 0..3 {
            match wb.brdf(ch, f64::from(px[ch]), f64::from(g)).map(|f| f as f32) {
                Some(f) if f.is_finite() => px[ch] = f,
                _ => {
                    px[ch] = 0.0;
                    v[ch] = 0;
                }
            }
        }
    }
    file.attributes.insert("units".into(), "brdf-per-sr".into());
    file.attributes.insert("wb_gain".into(), list(&wb.gain));
    file.attributes.insert("wb_offset".into(), list(&wb.offset));
}

/// One benchmarked group: camera, flash, and per loop (relative exposure, frame file).
pub type BenchInput = (u16, u16, Vec<(f64, PathBuf)>);

/// Throughput of [`merge_group`] (merge only: frames decoded beforehand, no white balance
/// and no file written), on the current rayon pool.
#[derive(Clone, Debug, PartialEq)]
pub struct MergeBench {
    pub groups: usize,
    /// Output pixels merged (each from every loop and channel).
    pub pixels: usize,
    pub seconds: f64,
    /// Per group: (camera, flash, [(relative exposure, frame file)]), for other tools.
    pub inputs: Vec<BenchInput>,
}

impl MergeBench {
    pub fn megapixels_per_second(&self) -> f64 {
        self.pixels as f64 / 1e6 / self.seconds
    }
}

/// Merges the first `groups` (camera, flash) of a session `repeat` times and times it.
pub fn bench_merge(
    session_dir: &Path,
    calibration_file: &Path,
    groups: usize,
    repeat: usize,
) -> Result<MergeBench, RadiometryError> {
    let sf = SessionFrames::open(session_dir)?;
    let calibration = RadiometricCalibration::load(calibration_file)?;
    calibration.check_rig(&sf.manifest.rig, calibration_file)?;
    let mut loaded = Vec::new();
    let mut inputs = Vec::new();
    'outer: for camera in 0..sf.camera_count() {
        for flash in 0..sf.flash_count() {
            if loaded.len() >= groups {
                break 'outer;
            }
            if !sf.has_group(camera, flash) {
                continue;
            }
            let group = sf.read_group(camera, flash)?;
            let files = group
                .loops_present()
                .into_iter()
                .map(|k| {
                    let id = SessionFrames::frame_id(camera, flash, k);
                    (
                        calibration
                            .relative_exposure(camera, flash, k)
                            .unwrap_or(f64::NAN),
                        crate::capture::session::frame_path(&sf.dir, &id, sf.manifest.frame_encoding),
                    )
                })
                .collect();
            inputs.push((camera, flash, files));
            loaded.push(group);
        }
    }
    let options = MergeOptions::default();
    let start = std::time::Instant::now();
    let mut pixels = 0usize;
    for _ in 0..repeat.max(1) {
        for g in &loaded {
            let hdr = merge_group(g, &calibration, &options)?;
            pixels += hdr.rgb.len();
        }
    }
    Ok(MergeBench {
        groups: loaded.len(),
        pixels,
        seconds: start.elapsed().as_secs_f64(),
        inputs,
    })
}

/// Checks every loop of a merged (camera, flash) against the others: a pixel that the
/// merged value predicts well inside loop k's valid codes (12 codes above the noise floor
/// to `max_code`) must read, in loop k, within 25 % of the merged value. A frame where
/// fewer than half of at least 50 such pixels agree (a flash misfire, a blocked or
/// mistimed frame) is reported; the merge then writes the group without white balance.
pub fn check_loops(
    group: &GroupFrames,
    hdr: &HdrImage,
    calibration: &RadiometricCalibration,
    options: &MergeOptions,
) -> Option<String> {
    let camera = calibration.camera(group.camera)?;
    let mut problems = Vec::new();
    for &k in &hdr.loops {
        let frame = group.frames.get(k)?.as_ref()?;
        let l = calibration.loops.get(k)?;
        let iso = camera.iso(l.iso)?;
        let t = calibration.relative_exposure(group.camera, group.flash, k)?;
        let (mut predicted, mut agree) = (0usize, 0usize);
        for ch in 0..3 {
            let curve = camera.response(ch);
            let mono = curve.monotone();
            let b = iso.black_level[ch];
            let floor = iso.black_code[ch] + options.noise_floor_codes + 12.0;
            for (i, (px, v)) in hdr.rgb.iter().zip(&hdr.valid).enumerate() {
                if v[ch] == 0 || px[ch] <= 0.0 {
                    continue;
                }
                let x = f64::from(px[ch]);
                let zp = code_in(&mono, b + x * t);
                if zp <= floor || zp > f64::from(options.max_code) {
                    continue;
                }
                predicted += 1;
                let z = usize::from(frame.as_raw()[3 * i + ch]);
                let xk = (curve.h[z] - b) / t;
                if (xk / x - 1.0).abs() < 0.25 {
                    agree += 1;
                }
            }
        }
        if predicted >= 50 && 2 * agree < predicted {
            problems.push(format!(
                "loop {k}: only {agree} of {predicted} pixel readings agree with the other loops (flash misfire or blocked frame?)"
            ));
        }
    }
    (!problems.is_empty()).then(|| problems.join("; "))
}
