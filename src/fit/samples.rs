//! The two sample sets of §5.1.1, extracted from white-balanced HDR images (BRDF in sr⁻¹)
//! with per-pixel directions from the geometric calibration.
//!
//! Every sample carries its measured value Ψ (intensity, eq. 4, and RGB) and the L probes
//! of its flash (eq. 7): the flash is L point lights on a grid over its window, the
//! window at its nominal offset in the calibrated frame of its camera
//! ([`flash_position`]). The HDR value is `Ψ = radiance / (a·G_file)`, G_file the
//! point-flash geometry `cos θ_e·cos θ_i / r²` that the merge divided out (stored per
//! pixel in the file), while a window of L equal cells gives radiance
//! `a·(1/L)·Σ_l f(ω_i,l, ω_o)·G_l`. So the model of a sample is
//! `M̄ = (1/L)·Σ_l w_l·M(ω_i,l, ω_o)` with `w_l = G_l / G_file` (≈ 1): the paper's mean
//! over the flash points, with the window's own geometry.
//!
//! - Diffuse/glitter set: pairs spread evenly over (θ_h, θ_d) at the sample centre
//!   ([`select_diffuse_pairs`]); each image tiled into square patches of adaptive size
//!   `p = w_low + √(θ_H/θ_H,max)·(w_high − w_low)` (7 and 70 px at 700 px, scaled with the
//!   width), box-averaged, with the directions at the patch's mean plane point. Patches
//!   touching the gloss highlight (θ_h below the window's angular radius plus a margin)
//!   are left to the gloss set.
//! - Gloss set: only pairs whose mirror point lies on the sample ([`select_gloss_pairs`])
//!   and whose highlight check passes ([`check_highlight`]); patches of 4×4 px at 700 px
//!   (1 px at low resolution) over the highlight, each with its own directions.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use image::RgbImage;
use nalgebra::{Point2, Point3, Vector3};

use super::FitError;
use crate::calibration::detect::CodeLinearization;
use crate::calibration::file::CalibrationFile;
use crate::calibration::highlight::{HighlightParams, check_highlight, flash_position};
use crate::geometry::{CameraModel, mirror_point};
use crate::model::ChiTable;
use crate::radiometry::hdr::{HdrFile, read_hdr};
use crate::radiometry::merge::hdr_path;
use crate::rig::Rig;

/// A pair in a bin, with its rank there.
type RankedPair = (u64, (u16, u16));
/// The samples of one frame, and its (camera, flash).
type FramePatches = (Vec<Sample>, (u16, u16));

/// Reference image width of the paper's patch sizes.
pub const PAPER_WIDTH_PX: f64 = 700.0;

/// Tunables of the extraction.
#[derive(Clone, Debug, PartialEq)]
pub struct SampleOptions {
    /// L, point lights over the flash window for the gloss set (the paper: 90).
    pub flash_points: usize,
    /// L for the diffuse/glitter set. The window subtends under 1° while the glitter
    /// lobes are several degrees wide, so 9 points average them as well as 90 do.
    pub diffuse_flash_points: usize,
    /// At most this many patches per diffuse/glitter frame (evenly strided).
    pub max_patches_per_frame: usize,
    /// w_low, w_high at a 700-pixel width.
    pub patch_px: [f64; 2],
    /// θ_H,max, degrees: pairs and patches beyond are not used.
    pub theta_h_max_deg: f64,
    /// Pairs with θ_i or θ_o beyond this at the sample centre are not used, degrees.
    pub theta_max_deg: f64,
    /// Binning of the pair selection over (θ_h, θ_d) at the sample centre, degrees.
    pub pair_bin_deg: [f64; 2],
    /// Pairs kept per (θ_h, θ_d) bin.
    pub pairs_per_bin: usize,
    /// Patches closer to the highlight than the window radius plus this are gloss, degrees.
    pub gloss_margin_deg: f64,
    /// Gloss patch size at a 700-pixel width.
    pub gloss_patch_px: f64,
    /// At most this many gloss frames, spread over the camera elevations.
    pub max_gloss_frames: usize,
    /// Inset from the sample edge for patches, metres.
    pub edge_margin_m: f64,
    /// Highlight check: largest accepted distance of the found highlight from the
    /// prediction, pixels at a 700-pixel width.
    pub highlight_max_error_px: f64,
}

impl Default for SampleOptions {
    fn default() -> Self {
        SampleOptions {
            flash_points: 90,
            diffuse_flash_points: 9,
            max_patches_per_frame: 24,
            patch_px: [7.0, 70.0],
            theta_h_max_deg: 75.0,
            theta_max_deg: 80.0,
            pair_bin_deg: [5.0, 5.0],
            pairs_per_bin: 3,
            gloss_margin_deg: 0.4,
            gloss_patch_px: 4.0,
            max_gloss_frames: 24,
            edge_margin_m: 0.002,
            highlight_max_error_px: 10.0,
        }
    }
}

/// A flash window as L point lights (eq. 7).
#[derive(Clone, Debug)]
pub struct FlashWindow {
    pub centre: Point3<f64>,
    pub normal: Vector3<f64>,
    /// The L point lights.
    pub points: Vec<Point3<f64>>,
    /// Half the window's diagonal, metres.
    pub half_diagonal_m: f64,
}

impl FlashWindow {
    /// The window of `flash`: the rig's nominal offset and size in the calibrated frame
    /// of its camera, as a grid of about `l` equal cells matching the window's aspect.
    pub fn from_calibration(cal: &CalibrationFile, rig: &Rig, flash: u16, l: usize) -> Option<FlashWindow> {
        let pose = cal.camera(flash)?.pose();
        let spec = rig.cameras.get(usize::from(flash))?;
        let [w, h] = spec.flash.window_m;
        let ny = ((l as f64 * h / w).sqrt().round() as usize).max(1);
        let nx = ((l as f64 / ny as f64).round() as usize).max(1);
        let centre = flash_position(&pose, spec.flash.offset_m);
        let (ax, ay) = (pose.rotation * Vector3::x(), pose.rotation * Vector3::y());
        let mut points = Vec::with_capacity(nx * ny);
        for j in 0..ny {
            for i in 0..nx {
                let u = ((i as f64 + 0.5) / nx as f64 - 0.5) * w;
                let v = ((j as f64 + 0.5) / ny as f64 - 0.5) * h;
                points.push(centre + ax * u + ay * v);
            }
        }
        Some(FlashWindow {
            centre,
            normal: pose.rotation * Vector3::z(),
            points,
            half_diagonal_m: 0.5 * w.hypot(h),
        })
    }

    /// `G = cos θ_e·cos θ_i / r²` of an emitter point `q` at plane point `p`, and ω_i.
    pub fn geometry(&self, q: &Point3<f64>, p: &Point3<f64>) -> (f64, Vector3<f64>) {
        let d = q - p;
        let r2 = d.norm_squared();
        let wi = d / r2.sqrt();
        let cos_e = (-wi).dot(&self.normal).max(0.0);
        (cos_e * wi.z.max(0.0) / r2, wi)
    }

    /// Angular radius of the window seen from `p`, radians.
    pub fn angular_radius(&self, p: &Point3<f64>) -> f64 {
        self.half_diagonal_m / (self.centre - p).norm()
    }
}

/// One point light of a sample: ω_i towards it and its weight `w_l = G_l / G_file`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Probe {
    pub omega_i: [f32; 3],
    pub weight: f32,
}

/// One data sample Ψ with its directions.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    pub camera: u16,
    pub flash: u16,
    /// Patch centre, pixels.
    pub pixel: [f64; 2],
    /// Patch size, pixels.
    pub size_px: u32,
    /// Ψ: the intensity `(R+G+B)/3` (eq. 4), sr⁻¹.
    pub psi: f64,
    pub rgb: [f64; 3],
    /// Towards the window centre and the camera, at the patch's mean plane point.
    pub omega_i: Vector3<f64>,
    pub omega_o: Vector3<f64>,
    pub probes: Vec<Probe>,
    /// (θ_h, θ_d) of the window centre, degrees, averaged over the patch's pixels weighted
    /// by their intensity: the angles at which the patch's colour, an intensity-weighted
    /// mean of χ, equals χ to first order.
    pub chi_angles_deg: [f64; 2],
}

impl Sample {
    /// θ_h of the window centre, degrees.
    pub fn theta_h_deg(&self) -> f64 {
        (self.omega_i + self.omega_o)
            .normalize()
            .z
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees()
    }
}

/// A sample set and the frames it came from.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SampleSet {
    pub samples: Vec<Sample>,
    /// (camera, flash) of the frames used.
    pub frames: Vec<(u16, u16)>,
}

/// Both sets, with the pairs checked for gloss.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SampleSets {
    pub diffuse: SampleSet,
    pub gloss: SampleSet,
    /// Gloss candidates whose highlight check failed, with why.
    pub gloss_rejected: Vec<((u16, u16), String)>,
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// (θ_h, θ_d, θ_i, θ_o) in degrees at the sample centre, from the calibrated camera centre
/// and the flash window centre.
fn centre_angles(cal: &CalibrationFile, rig: &Rig, camera: u16, flash: u16) -> Option<[f64; 4]> {
    let cam = cal.camera(camera)?.pose().center;
    let spec = rig.cameras.get(usize::from(flash))?;
    let light = flash_position(&cal.camera(flash)?.pose(), spec.flash.offset_m);
    let (wi, wo) = (light.coords.normalize(), cam.coords.normalize());
    if wi.z <= 0.0 || wo.z <= 0.0 {
        return None;
    }
    let h = (wi + wo).normalize();
    let deg = |c: f64| c.clamp(-1.0, 1.0).acos().to_degrees();
    Some([deg(h.z), deg(wi.dot(&h)), deg(wi.z), deg(wo.z)])
}

/// The diffuse/glitter pairs: at most `pairs_per_bin` per (θ_h, θ_d) bin of the centre
/// directions, in a fixed pseudo-random order within a bin, so view and light are spread
/// evenly, and near-specular configurations (rare among all pairs) are all kept.
pub fn select_diffuse_pairs(
    rig: &Rig,
    cal: &CalibrationFile,
    available: &BTreeSet<(u16, u16)>,
    opts: &SampleOptions,
) -> Vec<(u16, u16)> {
    let mut bins: std::collections::BTreeMap<(i64, i64), Vec<RankedPair>> = Default::default();
    for &(c, f) in available {
        let Some([th, td, ti, to]) = centre_angles(cal, rig, c, f) else {
            continue;
        };
        if th > opts.theta_h_max_deg || ti > opts.theta_max_deg || to > opts.theta_max_deg {
            continue;
        }
        let key = (
            (th / opts.pair_bin_deg[0]) as i64,
            (td / opts.pair_bin_deg[1]) as i64,
        );
        let rank = splitmix(u64::from(c) << 16 | u64::from(f));
        bins.entry(key).or_default().push((rank, (c, f)));
    }
    let mut pairs: Vec<(u16, u16)> = bins
        .into_values()
        .flat_map(|mut v| {
            v.sort_unstable();
            v.into_iter().take(opts.pairs_per_bin).map(|(_, p)| p)
        })
        .collect();
    pairs.sort_unstable();
    pairs
}

/// The gloss candidates: pairs whose flash mirrors into the camera at a point of the
/// sample (inset by a fifth of its half size), at most `max_gloss_frames`, spread evenly
/// over the camera elevation.
pub fn select_gloss_pairs(
    rig: &Rig,
    cal: &CalibrationFile,
    available: &BTreeSet<(u16, u16)>,
    opts: &SampleOptions,
) -> Vec<(u16, u16)> {
    let half = 0.8 * rig.sample.size_m / 2.0;
    let mut cands: Vec<(f64, (u16, u16))> = Vec::new();
    for &(c, f) in available {
        let (Some(cam), Some(fcam), Some(spec)) =
            (cal.camera(c), cal.camera(f), rig.cameras.get(usize::from(f)))
        else {
            continue;
        };
        let light = flash_position(&fcam.pose(), spec.flash.offset_m);
        let Some(m) = mirror_point(&light, &cam.pose().center) else {
            continue;
        };
        let Some([_, _, _, to]) = centre_angles(cal, rig, c, f) else {
            continue;
        };
        if m.x.abs() <= half && m.y.abs() <= half && to <= opts.theta_max_deg {
            cands.push((to, (c, f)));
        }
    }
    cands.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let n = cands.len();
    let k = opts.max_gloss_frames.min(n);
    let mut out: Vec<(u16, u16)> = (0..k).map(|i| cands[(i * n) / k.max(1)].1).collect();
    out.sort_unstable();
    out.dedup();
    out
}

/// The (camera, flash) pairs with an HDR file under `hdr_dir` (`LNNN/CNNN.exr`).
pub fn available_pairs(hdr_dir: &Path) -> Result<BTreeSet<(u16, u16)>, FitError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| FitError::Io { path, source }
    };
    let mut pairs = BTreeSet::new();
    for l in std::fs::read_dir(hdr_dir).map_err(io(hdr_dir))? {
        let l = l.map_err(io(hdr_dir))?;
        let name = l.file_name().to_string_lossy().into_owned();
        let Some(flash) = name.strip_prefix('L').and_then(|n| n.parse::<u16>().ok()) else {
            continue;
        };
        let dir = l.path();
        for c in std::fs::read_dir(&dir).map_err(io(&dir))? {
            let c = c.map_err(io(&dir))?;
            let name = c.file_name().to_string_lossy().into_owned();
            if let Some(cam) = name
                .strip_prefix('C')
                .and_then(|n| n.strip_suffix(".exr"))
                .and_then(|n| n.parse::<u16>().ok())
            {
                pairs.insert((cam, flash));
            }
        }
    }
    Ok(pairs)
}

/// One HDR image with its calibrated camera and flash.
struct Frame {
    camera: u16,
    flash: u16,
    hdr: HdrFile,
    model: CameraModel,
    window: FlashWindow,
    /// Plane point of each pixel centre that lies on the sample (inset), else `None`.
    points: Vec<Option<Point3<f64>>>,
}

fn load_frame(
    hdr_dir: &Path,
    rig: &Rig,
    cal: &CalibrationFile,
    cal_path: &Path,
    (camera, flash): (u16, u16),
    opts: &SampleOptions,
    flash_points: usize,
) -> Result<Frame, FitError> {
    let path = hdr_path(hdr_dir, camera, flash);
    let hdr = read_hdr(&path)?;
    if hdr.attributes.get("units").is_some_and(|u| u != "brdf-per-sr") {
        return Err(FitError::Units {
            path,
            units: hdr.attributes["units"].clone(),
        });
    }
    let not_calibrated = |id: u16| FitError::NotCalibrated {
        path: cal_path.to_path_buf(),
        camera: id,
    };
    let model = cal
        .camera(camera)
        .ok_or_else(|| not_calibrated(camera))?
        .camera_model(Some((hdr.width, hdr.height)));
    let window =
        FlashWindow::from_calibration(cal, rig, flash, flash_points).ok_or_else(|| not_calibrated(flash))?;
    let half = rig.sample.size_m / 2.0 - opts.edge_margin_m;
    let points = (0..hdr.height)
        .flat_map(|y| (0..hdr.width).map(move |x| (x, y)))
        .map(|(x, y)| {
            model
                .sample_point(&Point2::new(f64::from(x), f64::from(y)))
                .filter(|p| p.x.abs() <= half && p.y.abs() <= half)
        })
        .collect();
    Ok(Frame {
        camera,
        flash,
        hdr,
        model,
        window,
        points,
    })
}

impl Frame {
    fn pixel_valid(&self, i: usize) -> bool {
        self.points[i].is_some()
            && !self.hdr.valid[i].contains(&0)
            && self.hdr.flash_geometry[i] > 0.0
            && self.hdr.rgb[i].iter().all(|v| v.is_finite())
    }

    fn theta_h(&self, p: &Point3<f64>) -> f64 {
        let wi = (self.window.centre - p).normalize();
        let wo = (self.model.pose.center - p).normalize();
        (wi + wo).normalize().z.clamp(-1.0, 1.0).acos()
    }

    /// The sample of a block of pixels (all valid), or `None`.
    fn block_sample(&self, pixels: &[usize], size_px: u32) -> Option<Sample> {
        let w = self.hdr.width as usize;
        let n = pixels.len() as f64;
        let mut rgb = [0.0; 3];
        let (mut p, mut g, mut px) = (Vector3::zeros(), 0.0, [0.0; 2]);
        let (mut angles, mut weight) = ([0.0; 2], 0.0);
        for &i in pixels {
            let q = self.points[i]?;
            let rgb_i = self.hdr.rgb[i].map(f64::from);
            let w_i = crate::model::intensity(rgb_i).max(0.0);
            let (th, td) = ChiTable::angles_deg(
                &(self.window.centre - q).normalize(),
                &(self.model.pose.center - q).normalize(),
            );
            angles[0] += w_i * th;
            angles[1] += w_i * td;
            weight += w_i;
            for (c, v) in rgb.iter_mut().enumerate() {
                *v += f64::from(self.hdr.rgb[i][c]) / n;
            }
            p += self.points[i]?.coords / n;
            g += f64::from(self.hdr.flash_geometry[i]) / n;
            px[0] += (i % w) as f64 / n;
            px[1] += (i / w) as f64 / n;
        }
        let p = Point3::from(p);
        let omega_o = (self.model.pose.center - p).normalize();
        let omega_i = (self.window.centre - p).normalize();
        let chi_angles_deg = if weight > 0.0 {
            angles.map(|a| a / weight)
        } else {
            let (th, td) = ChiTable::angles_deg(&omega_i, &omega_o);
            [th, td]
        };
        let probes = self
            .window
            .points
            .iter()
            .map(|q| {
                let (gl, wi) = self.window.geometry(q, &p);
                Probe {
                    omega_i: [wi.x as f32, wi.y as f32, wi.z as f32],
                    weight: (gl / g) as f32,
                }
            })
            .collect();
        Some(Sample {
            camera: self.camera,
            flash: self.flash,
            pixel: px,
            size_px,
            psi: crate::model::intensity(rgb),
            rgb,
            omega_i,
            omega_o,
            probes,
            chi_angles_deg,
        })
    }

    /// Tiles the image into `size × size` blocks; keeps the blocks whose pixels are all
    /// valid and for which `keep(min θ_h over the block)` holds.
    fn tiled(&self, size: u32, keep: impl Fn(f64) -> bool) -> Vec<Sample> {
        let (w, h) = (self.hdr.width, self.hdr.height);
        let mut out = Vec::new();
        for by in (0..h.saturating_sub(size - 1)).step_by(size as usize) {
            for bx in (0..w.saturating_sub(size - 1)).step_by(size as usize) {
                let pixels: Vec<usize> = (by..by + size)
                    .flat_map(|y| (bx..bx + size).map(move |x| (y * w + x) as usize))
                    .collect();
                if !pixels.iter().all(|&i| self.pixel_valid(i)) {
                    continue;
                }
                let min_theta_h = pixels
                    .iter()
                    .filter_map(|&i| self.points[i].map(|p| self.theta_h(&p)))
                    .fold(f64::INFINITY, f64::min);
                if !keep(min_theta_h) {
                    continue;
                }
                if let Some(s) = self.block_sample(&pixels, size) {
                    out.push(s);
                }
            }
        }
        out
    }

    /// The gloss limit of this frame: the window's angular radius plus the margin.
    fn gloss_limit(&self, opts: &SampleOptions) -> f64 {
        self.window.angular_radius(&Point3::origin()) + opts.gloss_margin_deg.to_radians()
    }
}

/// An 8-bit rendering of an HDR intensity for the highlight check: the brightest pixel
/// at code 250, gamma 1/2.2 (the check's default linearisation).
fn tone_map(hdr: &HdrFile) -> RgbImage {
    let peak = hdr
        .rgb
        .iter()
        .map(|p| crate::model::intensity([f64::from(p[0]), f64::from(p[1]), f64::from(p[2])]))
        .fold(0.0, f64::max)
        .max(f64::MIN_POSITIVE);
    let mut img = RgbImage::new(hdr.width, hdr.height);
    for (px, v) in img.pixels_mut().zip(&hdr.rgb) {
        let i = crate::model::intensity([f64::from(v[0]), f64::from(v[1]), f64::from(v[2])]);
        let code = (250.0 * (i / peak).max(0.0).powf(1.0 / 2.2))
            .round()
            .clamp(0.0, 255.0) as u8;
        *px = image::Rgb([code; 3]);
    }
    img
}

/// Extracts both sample sets from the HDR images under `hdr_dir`.
pub fn extract(
    hdr_dir: &Path,
    rig: &Rig,
    cal: &CalibrationFile,
    cal_path: &Path,
    opts: &SampleOptions,
) -> Result<SampleSets, FitError> {
    use rayon::prelude::*;
    let available = available_pairs(hdr_dir)?;
    if available.is_empty() {
        return Err(FitError::NoHdr {
            dir: hdr_dir.to_path_buf(),
        });
    }
    let diffuse_pairs = select_diffuse_pairs(rig, cal, &available, opts);
    let gloss_pairs = select_gloss_pairs(rig, cal, &available, opts);
    let theta_max = opts.theta_h_max_deg.to_radians();
    let diffuse: Vec<(Vec<Sample>, (u16, u16))> = diffuse_pairs
        .par_iter()
        .map(|&pair| {
            // A frame the radiometry could not white-balance (a flagged misfire, standards
            // out of view) is left out, not fitted in camera units.
            let frame = match load_frame(hdr_dir, rig, cal, cal_path, pair, opts, opts.diffuse_flash_points) {
                Err(FitError::Units { .. }) => return Ok((Vec::new(), pair)),
                r => r?,
            };
            let theta_h = frame.theta_h(&Point3::origin());
            let scale = f64::from(frame.hdr.width) / PAPER_WIDTH_PX;
            let [lo, hi] = opts.patch_px;
            let p = (lo + (theta_h / theta_max).clamp(0.0, 1.0).sqrt() * (hi - lo)) * scale;
            let size = (p.round() as u32).max(1);
            let limit = frame.gloss_limit(opts);
            let patches = frame.tiled(size, |t| t > limit && t <= theta_max);
            let n = patches.len();
            let k = opts.max_patches_per_frame.max(1);
            let kept = if n > k {
                (0..k).map(|i| patches[(i * n) / k].clone()).collect()
            } else {
                patches
            };
            Ok((kept, pair))
        })
        .collect::<Result<_, FitError>>()?;
    let gloss: Vec<Result<FramePatches, String>> = gloss_pairs
        .par_iter()
        .map(|&pair| -> Result<_, FitError> {
            let frame = match load_frame(hdr_dir, rig, cal, cal_path, pair, opts, opts.flash_points) {
                Err(FitError::Units { units, .. }) => {
                    return Ok(Err(format!("not white-balanced ({units})")));
                }
                r => r?,
            };
            let scale = f64::from(frame.hdr.width) / PAPER_WIDTH_PX;
            let params = HighlightParams {
                linearization: CodeLinearization::gamma(2.2),
                min_area_px: ((12.0 * scale * scale).round() as usize).max(3),
                ..HighlightParams::default()
            };
            let max_err = (opts.highlight_max_error_px * scale).max(1.0);
            let frame_img = tone_map(&frame.hdr);
            let check = check_highlight(&frame_img, &frame.model, &frame.window.centre, &params, max_err);
            let Some(check) = check.filter(|c| c.accurate) else {
                let why = match check {
                    None => "no mirror reflection in view".to_string(),
                    Some(c) => match c.error_px {
                        None => "no highlight found".to_string(),
                        Some(e) => format!("highlight {e:.2} px from the prediction (limit {max_err:.2} px)"),
                    },
                };
                return Ok(Err(why));
            };
            let _ = check;
            let size = ((opts.gloss_patch_px * scale).round() as u32).max(1);
            let limit = frame.gloss_limit(opts);
            Ok(Ok((frame.tiled(size, |t| t <= limit), pair)))
        })
        .collect::<Result<_, FitError>>()?;
    let mut sets = SampleSets::default();
    for (s, pair) in diffuse {
        if !s.is_empty() {
            sets.diffuse.samples.extend(s);
            sets.diffuse.frames.push(pair);
        }
    }
    for (r, pair) in gloss.into_iter().zip(&gloss_pairs) {
        match r {
            Ok((s, pair)) if !s.is_empty() => {
                sets.gloss.samples.extend(s);
                sets.gloss.frames.push(pair);
            }
            Ok(_) => sets
                .gloss_rejected
                .push((*pair, "no valid pixels around the highlight".into())),
            Err(why) => sets.gloss_rejected.push((*pair, why)),
        }
    }
    Ok(sets)
}

/// The pairs [`extract`] may read when every pair is available: what a synthetic session
/// needs to hold.
pub fn planned_pairs(rig: &Rig, cal: &CalibrationFile, opts: &SampleOptions) -> Vec<(u16, u16)> {
    let n = rig.cameras.len() as u16;
    let all: BTreeSet<(u16, u16)> = (0..n).flat_map(|c| (0..n).map(move |f| (c, f))).collect();
    let mut pairs: BTreeSet<(u16, u16)> = select_diffuse_pairs(rig, cal, &all, opts).into_iter().collect();
    pairs.extend(select_gloss_pairs(rig, cal, &all, opts));
    pairs.into_iter().collect()
}

/// The calibration path a session uses by default.
pub fn default_calibration_path(session_dir: &Path) -> PathBuf {
    crate::capture::session::SessionLayout::new(session_dir).geometric_calibration()
}
