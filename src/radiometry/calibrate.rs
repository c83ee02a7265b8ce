//! Radiometric calibration from a session's frames (paper §4.3): response curve and black
//! levels per camera and channel, ISO gain per camera, flash-quantity ratios per flash.
//!
//! Samples. For every (camera, flash) the frames of all loops see the same radiance,
//! scaled by the loop's exposure, so every pixel seen in two or more loops above the
//! noise floor and below clipping is a Debevec–Malik sample. Two kinds are taken:
//! - the eroded pixels of the four reflectance standards ([`super::standards`]), as one
//!   cluster per frame group whose pixels share one unknown: a standard pixel's signal is
//!   `ρ·G·E/π` with the certified reflectance ρ and the flash's irradiance geometry G. The
//!   known ratios between the standards (2.3 % to 96.9 %) pin the curve's shape, which
//!   exposure ratios alone leave ambiguous (Grossberg & Nayar 2003: with unknown
//!   exposure ratios, `h^α` and `t^α` explain the data as well as h and t). Each standard
//!   enters twice, with complementary weights: as single pixels (up to
//!   `pixels_per_standard`) where its predicted code is above the single-pixel noise
//!   floor, and as the mean of `h(Z)` over all its lit pixels from
//!   `standard_floor_codes` above black up to there
//!   ([`StandardPixels`](super::response::StandardPixels)), which is where a reading of
//!   the dim standard lies;
//! - the unlit surround, the pixels off the standards within 3 codes of the brightest
//!   loop's dark code, as a mean observation of signal 0 in every loop: the black level
//!   of each ISO where the read noise dithers its codes. The simulated surround is
//!   black; a real one with stray light would lift the black level by it, and the white
//!   balance's offset would take it back out;
//! - other pixels (paint, edges) as lone samples, stratified over their brightest code so
//!   that the whole code range is covered: the standards alone reach about half of full
//!   scale, and only the paint's highlight is above the noise floor in the darkest loop.
//!
//! Solve: [`super::joint`], one Levenberg–Marquardt problem over every camera's curves
//! and all exposures, in the code domain, with the exposures factorised as
//! `ln t_c,f,k = φ_f(fq_k) + κ_c(iso_k)` (φ_f(fq_0) = κ_c(iso_0) = 0). A flash step or
//! ISO that no frame carries above the noise floor falls back to nominal plus the mean
//! deviation of the measured ones (a weak prior) and is marked unmeasured.
//!
//! Identifiability. A flash's dim steps (FQ2, FQ1) lift only the paint's highlight above
//! the noise floor, and only in the cameras near the flash's mirror direction; the lone
//! pixels are therefore also drawn per number of clipped loops (the highlight pixels
//! clip in the bright loops), so that every flash's dim steps are constrained by all the
//! highlight pixels there are rather than by a proportional few. A flash whose highlight
//! no camera of the rig sees stays near its prior for the dim steps.
//!
//! Status, against the simulator (mini rig, 256×192, seed 7, `tests/pipeline/radiometry.rs` prints
//! the figures, README "Radiometric calibration files" has the table).

use std::path::Path;
use std::sync::Arc;

use rayon::prelude::*;

use super::calibration::{
    CALIBRATION_FORMAT_VERSION, CALIBRATION_KIND, CameraCalibration, CameraFit, FitSummary, FlashCalibration,
    InverseResponseTables, IsoCalibration, LoopSettings, QuantityRatio, RadiometricCalibration,
};
use super::frames::SessionFrames;
use super::joint::{JointOptions, solve_joint};
use super::response::{
    ANCHOR_CODES, CameraSamples, ChannelFit, Cluster, GroupInfo, ObservationFilter, StandardPixels,
};
use super::standards::{
    DomeGeometry, GeometrySource, LocateOptions, StandardLayout, locate_standards_in, percentile,
};
use super::{CODES, RadiometryError};

/// Tunables of [`calibrate_session`].
#[derive(Clone, Debug, PartialEq)]
pub struct CalibrateOptions {
    pub locate: LocateOptions,
    /// The dome geometry that locates the standards and gives their flash geometry G
    /// (default: the session's geometric calibration if it has one).
    pub geometry: GeometrySource,
    /// Codes above this count as clipped.
    pub max_code: u8,
    /// Codes within this many codes above the black level count as noise floor.
    pub noise_floor_codes: f64,
    /// Lone pixel samples per (camera, flash) among the pixels that clip in no loop.
    pub samples_per_group: usize,
    /// Lone pixel samples per (camera, flash) and number of clipped loops, among the
    /// pixels that clip in some loops and are seen in at least two others.
    pub clipped_samples_per_group: usize,
    /// A standard's mean code within this many codes above the black level counts as
    /// noise floor: the mean over its pixels is unbiased below the single-pixel floor,
    /// where the noise still dithers the codes.
    pub standard_floor_codes: f64,
    /// At most this many pixels per standard per (camera, flash) as single pixels.
    pub pixels_per_standard: usize,
    /// Smoothness λ relative to the data (see [`super::joint`]), on the second
    /// differences of the log code width relative to the generic gamma curve's.
    pub smoothness: f64,
    /// The same from code 95.6 up. A camera's top codes are reached only by its few
    /// brightest unclipped pixels (mini rig, 256×192: 40–90 observations above code 200
    /// per camera-channel up to θ = 60°, none in the red channel of three θ = 75°
    /// cameras), so the curve's top follows the prior: with 0.4 there, the top codes
    /// were off by up to 3.6 % of full scale (the noise of a few observations,
    /// extrapolated), with 1.5 everywhere by 1.6 %, with 6 from code 95.6 up by 0.85 %.
    pub top_smoothness: f64,
    /// Rounds of the joint solve (observation selection and noise weights renewed
    /// between rounds).
    pub max_iterations: usize,
    /// Levenberg–Marquardt steps per round.
    pub steps: usize,
    /// Convergence: largest change of a log exposure in one round, in its standard
    /// errors. The rounds converge linearly, each taking about 2/3 of the last change
    /// (mini rig, 256×192, seed 7: 78, 2.7, 0.91, 0.41, 0.21, 0.15, 0.10, 0.074
    /// standard errors in rounds 1–8, the standard errors about 5·10⁻⁴); after round 4
    /// no figure of the calibration test moved by more than 0.02 percentage points.
    pub tolerance: f64,
}

impl Default for CalibrateOptions {
    fn default() -> Self {
        CalibrateOptions {
            locate: LocateOptions::default(),
            geometry: GeometrySource::default(),
            max_code: 250,
            noise_floor_codes: 8.0,
            samples_per_group: 512,
            clipped_samples_per_group: 1024,
            standard_floor_codes: 2.0,
            pixels_per_standard: 96,
            smoothness: 0.4,
            top_smoothness: 6.0,
            max_iterations: 10,
            steps: 8,
            tolerance: 0.1,
        }
    }
}

/// What [`calibrate_session`] produced.
#[derive(Clone, Debug)]
pub struct CalibrationReport {
    pub calibration: RadiometricCalibration,
    /// The dome geometry used: the geometric calibration file, or `nominal`.
    pub geometry: String,
    /// Where each camera found its standards.
    pub layouts: Vec<StandardLayout>,
}

/// One camera's extracted samples and what it learnt about its images.
struct Extracted {
    samples: CameraSamples,
    layout: StandardLayout,
    /// Dark code estimate per ISO slot and channel (median over the frames of the mean code
    /// of the unlit surround).
    dark: Vec<[f64; 3]>,
    pixel_samples: usize,
}

/// Distinct ISOs of the loops, ascending, and each loop's slot.
fn iso_slots(loops: &[LoopSettings]) -> (Vec<u16>, Vec<usize>) {
    let mut isos: Vec<u16> = loops.iter().map(|l| l.iso).collect();
    isos.sort_unstable();
    isos.dedup();
    let slot = loops
        .iter()
        .map(|l| isos.iter().position(|&i| i == l.iso).unwrap_or(0))
        .collect();
    (isos, slot)
}

/// Distinct flash-quantity steps of the loops, ascending (strongest first), and each
/// loop's slot.
fn fq_slots(loops: &[LoopSettings]) -> (Vec<u8>, Vec<usize>) {
    let mut fqs: Vec<u8> = loops.iter().map(|l| l.flash_quantity).collect();
    fqs.sort_unstable();
    fqs.dedup();
    let slot = loops
        .iter()
        .map(|l| fqs.iter().position(|&q| q == l.flash_quantity).unwrap_or(0))
        .collect();
    (fqs, slot)
}

/// Evenly spaced picks of at most `n` items.
fn spread<T: Copy>(items: &[T], n: usize) -> Vec<T> {
    if items.len() <= n {
        return items.to_vec();
    }
    (0..n).map(|i| items[i * items.len() / n]).collect()
}

fn extract_camera(
    sf: &SessionFrames,
    geometry: &Arc<DomeGeometry>,
    camera: u16,
    loops: &[LoopSettings],
    options: &CalibrateOptions,
) -> Result<Option<Extracted>, RadiometryError> {
    let rig = &sf.manifest.rig;
    let n_loops = loops.len();
    let (isos, slot) = iso_slots(loops);
    // The brightest loop by nominal exposure locates the standards.
    let bright_loop = (0..n_loops)
        .max_by(|&a, &b| {
            rig.loops[a]
                .nominal_relative_exposure
                .total_cmp(&rig.loops[b].nominal_relative_exposure)
        })
        .unwrap_or(0);
    let flashes: Vec<u16> = (0..sf.flash_count())
        .filter(|&f| sf.has_group(camera, f))
        .collect();
    if flashes.is_empty() {
        return Ok(None);
    }
    let lit: Vec<u16> = flashes
        .iter()
        .copied()
        .filter(|&f| sf.has_frame(camera, f, bright_loop))
        .collect();
    let mut bright = Vec::new();
    for f in spread(&lit, options.locate.max_frames) {
        if let Some(img) = sf.read_frame(camera, f, bright_loop)? {
            bright.push(img);
        }
    }
    let refs: Vec<&image::RgbImage> = bright.iter().collect();
    let layout = locate_standards_in(rig, geometry, camera, &refs, &options.locate)?;
    drop(bright);
    let (w, h) = (layout.width, layout.height);
    let mut on_standard = vec![false; (w * h) as usize];
    for p in &layout.pixels {
        on_standard[p.index as usize] = true;
    }

    let mut dark_lists: Vec<[Vec<f32>; 3]> = vec![Default::default(); isos.len()];
    let mut groups = Vec::new();
    let mut clusters = Vec::new();
    let mut pixel_samples = 0usize;
    for &flash in &flashes {
        let group = sf.read_group(camera, flash)?;
        let dims = group.dimensions().unwrap_or((w, h));
        if dims != (w, h) {
            let k = group.loops_present().first().copied().unwrap_or(0);
            let id = SessionFrames::frame_id(camera, flash, k);
            return Err(RadiometryError::FrameSize {
                path: crate::capture::session::frame_path(&sf.dir, &id, sf.manifest.frame_encoding),
                frame: id.to_string(),
                camera,
                width: dims.0,
                height: dims.1,
                expected_width: w,
                expected_height: h,
            });
        }
        let present: Vec<bool> = group.frames.iter().map(Option::is_some).collect();
        // Per-frame dark code: the mean code of the pixels within 3 codes of the 30th
        // percentile of each channel (the unlit surround, most of the frame; the window is
        // symmetric about the dark mode, so it does not cut the read noise one-sided).
        let mut dark_frame = vec![[f64::INFINITY; 3]; n_loops];
        for (k, frame) in group.frames.iter().enumerate() {
            let Some(img) = frame else { continue };
            for ch in 0..3 {
                let codes: Vec<f32> = img.pixels().map(|p| f32::from(p[ch])).collect();
                let mid = percentile(&codes, 0.3);
                let dark: Vec<f32> = codes
                    .iter()
                    .copied()
                    .filter(|&c| (c - mid).abs() <= 3.0)
                    .collect();
                let d = dark.iter().sum::<f32>() / dark.len().max(1) as f32;
                dark_frame[k][ch] = f64::from(d);
                dark_lists[slot[k]][ch].push(d);
            }
        }
        let gi = u32::try_from(groups.len()).unwrap_or(u32::MAX);
        groups.push(GroupInfo { flash, present });
        let code_at = |idx: u32| -> Vec<[u8; 3]> {
            group
                .frames
                .iter()
                .map(|f| f.as_ref().map_or([0; 3], |img| img.get_pixel(idx % w, idx / w).0))
                .collect()
        };

        // The standards of this frame group: one cluster, each standard observed as up to
        // `pixels_per_standard` single pixels and as the mean over all its lit pixels
        // (multiplier ρ·G/π), as a reading takes it.
        let mut std_cluster = Cluster {
            group: gi,
            multipliers: Vec::new(),
            codes: Vec::new(),
            standards: Vec::new(),
        };
        for (s, st) in rig.standards.iter().enumerate() {
            let (mut multipliers, mut codes) = (Vec::new(), Vec::new());
            for p in layout.pixels_of(s) {
                let point = nalgebra::Point3::from(p.point);
                let Some(g) = layout.irradiance_factor(flash, &point) else {
                    continue;
                };
                multipliers.push((st.reflectance * g / std::f64::consts::PI) as f32);
                codes.extend(code_at(p.index));
            }
            let lit: Vec<usize> = (0..multipliers.len()).collect();
            for p in spread(&lit, options.pixels_per_standard) {
                std_cluster.multipliers.push(multipliers[p]);
                std_cluster
                    .codes
                    .extend_from_slice(&codes[p * n_loops..(p + 1) * n_loops]);
            }
            if !multipliers.is_empty() {
                pixel_samples += multipliers.len();
                std_cluster
                    .standards
                    .push(StandardPixels::new(&multipliers, &codes, n_loops));
            }
        }
        // The unlit surround: the pixels off the standards within 3 codes of the brightest
        // loop's dark code in every channel, as one more "standard" of multiplier 0, whose
        // mean `h(Z)` in each loop is that loop's black level.
        if let Some(bright) = group.frames[bright_loop].as_ref() {
            let (mut zeros, mut codes) = (Vec::new(), Vec::new());
            for idx in 0..w * h {
                let z = bright.get_pixel(idx % w, idx / w).0;
                if !on_standard[idx as usize]
                    && (0..3).all(|ch| (f64::from(z[ch]) - dark_frame[bright_loop][ch]).abs() <= 3.0)
                {
                    zeros.push(0.0f32);
                    codes.extend(code_at(idx));
                }
            }
            if !zeros.is_empty() {
                std_cluster
                    .standards
                    .push(StandardPixels::new(&zeros, &codes, n_loops));
            }
        }
        if !std_cluster.standards.is_empty() {
            clusters.push(std_cluster);
        }

        // Lone pixels: selected by their brightest code alone, which must lie well above
        // the noise floor and below clipping in some channel, and binned by it. A
        // condition on the dimmer loops would select the samples that noise lifted
        // above the floor and bias the toe; which of their observations count is decided
        // in the fit, by predicted codes. Pixels are also stratified by how many loops
        // they clip in: the dark loops' flash step (FQ2) is seen above the noise floor
        // only in the few highlight pixels of the cameras near the flash's mirror
        // direction, which bright loops clip; drawn in proportion to their number they
        // would be a few of the group's samples and leave that flash's step to the
        // noise of a handful of pixels. Clipping is decided by the clipped loops' own
        // codes, whose noise is independent of the dimmer loops' observations.
        const BINS: usize = 8;
        let n_strata = n_loops.saturating_sub(1).max(1);
        let mut bins: Vec<Vec<Vec<u32>>> = vec![vec![Vec::new(); BINS]; n_strata];
        let present_loops = group.frames.iter().filter(|f| f.is_some()).count();
        if present_loops >= 2 {
            for idx in 0..w * h {
                if on_standard[idx as usize] {
                    continue;
                }
                let codes = code_at(idx);
                let mut brightest: Option<u8> = None;
                let mut clipped = 0usize;
                for (k, c) in codes.iter().enumerate() {
                    if group.frames[k].is_none() {
                        continue;
                    }
                    if c.iter().any(|&z| z > options.max_code) {
                        clipped += 1;
                    }
                    for ch in 0..3 {
                        let z = c[ch];
                        let anchor = dark_frame[k][ch] + options.noise_floor_codes + ANCHOR_CODES;
                        if z <= options.max_code && f64::from(z) > anchor {
                            brightest = Some(brightest.map_or(z, |b| b.max(z)));
                        }
                    }
                }
                if let Some(b) = brightest
                    && clipped + 2 <= present_loops
                {
                    bins[clipped.min(n_strata - 1)][usize::from(b) * BINS / CODES].push(idx);
                }
            }
        }
        let per_bin = options.samples_per_group.div_ceil(BINS);
        let per_bin_clipped = options.clipped_samples_per_group.div_ceil(BINS);
        for (stratum, stratum_bins) in bins.iter().enumerate() {
            let quota = if stratum == 0 { per_bin } else { per_bin_clipped };
            for bin in stratum_bins {
                for idx in spread(bin, quota) {
                    clusters.push(Cluster {
                        group: gi,
                        multipliers: vec![1.0],
                        codes: code_at(idx),
                        standards: Vec::new(),
                    });
                    pixel_samples += 1;
                }
            }
        }
    }
    let dark = dark_lists
        .iter()
        .map(|lists| {
            std::array::from_fn(|ch| {
                if lists[ch].is_empty() {
                    0.0
                } else {
                    f64::from(percentile(&lists[ch], 0.5))
                }
            })
        })
        .collect();
    Ok(Some(Extracted {
        samples: CameraSamples {
            camera,
            loops: n_loops,
            iso_slot: slot,
            iso_count: isos.len(),
            groups,
            clusters,
        },
        layout,
        dark,
        pixel_samples,
    }))
}

/// The global exposure model: parameter indices of φ_f(fq) and κ_c(iso).
pub(super) struct ExposureModel {
    pub(super) fq_count: usize,
    pub(super) iso_count: usize,
    /// Slot of loop 0's step and ISO (fixed at 0).
    pub(super) fq_ref: usize,
    pub(super) iso_ref: usize,
    pub(super) fq_slot: Vec<usize>,
    pub(super) iso_slot: Vec<usize>,
    pub(super) flashes: usize,
    pub(super) cameras: usize,
}

impl ExposureModel {
    /// Free parameters: (fq_count − 1) per flash, then (iso_count − 1) per camera.
    pub(super) fn len(&self) -> usize {
        self.flashes * (self.fq_count - 1) + self.cameras * (self.iso_count - 1)
    }

    pub(super) fn phi_index(&self, flash: usize, fq: usize) -> Option<usize> {
        (fq != self.fq_ref).then(|| {
            let q = if fq > self.fq_ref { fq - 1 } else { fq };
            flash * (self.fq_count - 1) + q
        })
    }

    pub(super) fn kappa_index(&self, camera: usize, iso: usize) -> Option<usize> {
        (iso != self.iso_ref).then(|| {
            let i = if iso > self.iso_ref { iso - 1 } else { iso };
            self.flashes * (self.fq_count - 1) + camera * (self.iso_count - 1) + i
        })
    }

    /// Design row of loop k for (camera, flash).
    pub(super) fn row(&self, camera: usize, flash: usize, k: usize) -> Vec<usize> {
        self.phi_index(flash, self.fq_slot[k])
            .into_iter()
            .chain(self.kappa_index(camera, self.iso_slot[k]))
            .collect()
    }

    pub(super) fn log_t(&self, p: &[f64], camera: usize, flash: usize, k: usize) -> f64 {
        self.row(camera, flash, k).iter().map(|&i| p[i]).sum()
    }
}

/// Calibrates from the session in `session_dir` and writes the calibration to `out_file`.
pub fn calibrate_session(
    session_dir: &Path,
    out_file: &Path,
    options: &CalibrateOptions,
) -> Result<CalibrationReport, RadiometryError> {
    let sf = SessionFrames::open(session_dir)?;
    let report = calibrate(&sf, options)?;
    report.calibration.save(out_file)?;
    Ok(report)
}

/// Calibrates from an opened session (see the module documentation), in the dome
/// geometry of [`CalibrateOptions::geometry`].
pub fn calibrate(
    sf: &SessionFrames,
    options: &CalibrateOptions,
) -> Result<CalibrationReport, RadiometryError> {
    let rig = &sf.manifest.rig;
    let loops: Vec<LoopSettings> = rig.loops.iter().map(LoopSettings::from).collect();
    if loops.len() < 2 {
        return Err(RadiometryError::NoData {
            path: sf.dir.clone(),
            message: format!("{} exposure loop(s): calibration needs at least two", loops.len()),
        });
    }
    let geometry = Arc::new(DomeGeometry::for_session(&sf.dir, rig, &options.geometry)?);
    let n_cam = sf.camera_count();
    let extracted: Vec<Extracted> = (0..n_cam)
        .into_par_iter()
        .map(|c| extract_camera(sf, &geometry, c, &loops, options))
        .collect::<Result<Vec<_>, _>>()?
        .into_iter()
        .flatten()
        .collect();
    if extracted.is_empty() {
        return Err(RadiometryError::NoData {
            path: sf.dir.clone(),
            message: "no captured frames".into(),
        });
    }
    let (isos, iso_slot) = iso_slots(&loops);
    let (fqs, fq_slot) = fq_slots(&loops);
    let model = ExposureModel {
        fq_count: fqs.len(),
        iso_count: isos.len(),
        fq_ref: fq_slot[0],
        iso_ref: iso_slot[0],
        fq_slot: fq_slot.clone(),
        iso_slot: iso_slot.clone(),
        flashes: usize::from(sf.flash_count()),
        cameras: usize::from(n_cam),
    };
    // Nominal exposures: K(iso) = iso / iso_0, and the flash step carries the rest of the
    // loop's nominal relative exposure.
    let mut nominal = vec![0.0; model.len()];
    let iso0 = f64::from(loops[0].iso);
    for c in 0..model.cameras {
        for (i, &iso) in isos.iter().enumerate() {
            if let Some(idx) = model.kappa_index(c, i) {
                nominal[idx] = (f64::from(iso) / iso0).ln();
            }
        }
    }
    for q in 0..model.fq_count {
        let Some(k) = (0..loops.len()).find(|&k| fq_slot[k] == q) else {
            continue;
        };
        let ln_q =
            rig.loops[k].nominal_relative_exposure.max(1e-12).ln() - (f64::from(loops[k].iso) / iso0).ln();
        for f in 0..model.flashes {
            if let Some(idx) = model.phi_index(f, q) {
                nominal[idx] = ln_q;
            }
        }
    }
    let filters: Vec<ObservationFilter> = extracted
        .iter()
        .map(|e| ObservationFilter {
            max_code: options.max_code,
            floor_code: e
                .dark
                .iter()
                .map(|d| d.map(|v| v + options.noise_floor_codes))
                .collect(),
            mean_floor_code: e
                .dark
                .iter()
                .map(|d| d.map(|v| v + options.standard_floor_codes))
                .collect(),
            dark_code: e.dark.first().copied().unwrap_or([0.0; 3]),
        })
        .collect();
    let samples: Vec<CameraSamples> = extracted.iter().map(|e| e.samples.clone()).collect();
    let dark: Vec<Vec<[f64; 3]>> = extracted.iter().map(|e| e.dark.clone()).collect();
    let solution = solve_joint(
        &model,
        &samples,
        &filters,
        &dark,
        &nominal,
        &JointOptions {
            rounds: options.max_iterations,
            steps: options.steps,
            smoothness: options.smoothness,
            top_smoothness: options.top_smoothness,
            prior_sigma: 0.3,
            tolerance: options.tolerance,
        },
    )?;
    drop(samples);
    let p = solution.exposures;
    let cov = solution.covariance;
    let sigma2: f64 = 1.0;
    let (iterations, converged, last_change, last_change_se) = (
        solution.rounds,
        solution.converged,
        solution.last_change,
        solution.last_change_se,
    );
    let mut fits = solution.fits;
    // Full scale: h(255) = 1.
    for (e, f) in extracted.iter().zip(fits.iter_mut()) {
        for (ch, fit) in f.iter_mut().enumerate() {
            let scale = fit.response.h[CODES - 1];
            if !(scale.is_finite() && scale > 0.0) {
                return Err(RadiometryError::Fit {
                    camera: e.samples.camera,
                    reason: format!(
                        "channel {}: the curve ends at h(255) = {scale:.4}",
                        super::CHANNELS[ch]
                    ),
                });
            }
            fit.rescale(scale);
        }
    }
    let se_diff = |a: Option<usize>, b: Option<usize>| -> f64 {
        let var = |i: Option<usize>, j: Option<usize>| match (i, j) {
            (Some(i), Some(j)) => cov[(i, j)],
            _ => 0.0,
        };
        (sigma2 * (var(a, a) + var(b, b) - 2.0 * var(a, b)))
            .max(0.0)
            .sqrt()
    };
    let param = |idx: Option<usize>| idx.map_or(0.0, |i| p[i]);

    let mut cameras = Vec::new();
    for (e, f) in extracted.iter().zip(&fits) {
        let c = usize::from(e.samples.camera);
        let spec = &rig.cameras[c];
        let table = |ch: usize| fits_table(&f[ch]);
        let k_min = model.kappa_index(c, 0);
        let iso = isos
            .iter()
            .enumerate()
            .map(|(i, &iso)| {
                let ki = model.kappa_index(c, i);
                IsoCalibration {
                    iso,
                    gain: (param(ki) - param(k_min)).exp(),
                    gain_standard_error: se_diff(ki, k_min),
                    black_level: std::array::from_fn(|ch| f[ch].black[i]),
                    black_code: e.dark[i],
                }
            })
            .collect();
        let (rss, nobs) = f
            .iter()
            .fold((0.0, 0), |a, x| (a.0 + x.rss_codes, a.1 + x.observations));
        cameras.push(CameraCalibration {
            id: e.samples.camera,
            serial: spec.usb.serial.clone(),
            inverse_response: InverseResponseTables {
                r: table(0),
                g: table(1),
                b: table(2),
            },
            iso,
            fit: CameraFit {
                samples: e.pixel_samples,
                observations: nobs,
                rms_codes: (rss / nobs.max(1) as f64).sqrt(),
                standards_located: e.layout.located.iter().filter(|l| l.is_some()).count(),
                standard_pixels: e.layout.counts(rig.standards.len()),
                registration_residual_px: e.layout.residual_px,
                uncalibrated_channels: (0..3)
                    .filter(|&ch| f[ch].observations == 0)
                    .map(|ch| super::CHANNELS[ch].to_string())
                    .collect(),
            },
        });
    }
    let flashes = (0..model.flashes)
        .map(|f| {
            let q_min = model.phi_index(f, 0);
            FlashCalibration {
                id: u16::try_from(f).unwrap_or(u16::MAX),
                quantity: fqs
                    .iter()
                    .enumerate()
                    .map(|(q, &fq)| {
                        let qi = model.phi_index(f, q);
                        QuantityRatio {
                            flash_quantity: fq,
                            ratio: (param(qi) - param(q_min)).exp(),
                            standard_error: se_diff(qi, q_min),
                            measured: se_diff(qi, q_min) < 0.02,
                        }
                    })
                    .collect(),
            }
        })
        .collect();
    let calibration = RadiometricCalibration {
        format_version: CALIBRATION_FORMAT_VERSION,
        kind: CALIBRATION_KIND.into(),
        rig: rig.name.clone(),
        software: format!("paintdome {}", env!("CARGO_PKG_VERSION")),
        created: crate::capture::session::now_rfc3339(),
        source_session: sf.dir.display().to_string(),
        loops,
        cameras,
        flashes,
        fit: FitSummary {
            iterations,
            converged,
            last_change,
            last_change_standard_errors: last_change_se,
            max_code: options.max_code,
            noise_floor_codes: options.noise_floor_codes,
            smoothness: options.smoothness,
        },
    };
    Ok(CalibrationReport {
        calibration,
        geometry: geometry.label(),
        layouts: extracted.into_iter().map(|e| e.layout).collect(),
    })
}

fn fits_table(fit: &ChannelFit) -> Vec<f64> {
    fit.response.h.to_vec()
}

/// The prior mean for the second exposure solve: nominal plus the information-weighted
/// mean deviation of the measured flashes (per step) and cameras (per ISO).
pub(super) fn hierarchical_prior(
    model: &ExposureModel,
    nominal: &[f64],
    p: &[f64],
    info: &[f64],
    sigma2: f64,
) -> Vec<f64> {
    let mut prior = nominal.to_vec();
    // Information above that of the prior alone (σ = 0.3): actually measured.
    let threshold = 10.0 * sigma2 / 0.09;
    let mean_dev = |idx: &mut dyn Iterator<Item = usize>| -> Option<f64> {
        let (mut s, mut w) = (0.0, 0.0);
        for i in idx {
            if info[i] > threshold {
                s += info[i] * (p[i] - nominal[i]);
                w += info[i];
            }
        }
        (w > 0.0).then(|| s / w)
    };
    for q in 0..model.fq_count {
        let mut it = (0..model.flashes).filter_map(|f| model.phi_index(f, q));
        if let Some(d) = mean_dev(&mut it) {
            for f in 0..model.flashes {
                if let Some(i) = model.phi_index(f, q) {
                    prior[i] = nominal[i] + d;
                }
            }
        }
    }
    for s in 0..model.iso_count {
        let mut it = (0..model.cameras).filter_map(|c| model.kappa_index(c, s));
        if let Some(d) = mean_dev(&mut it) {
            for c in 0..model.cameras {
                if let Some(i) = model.kappa_index(c, s) {
                    prior[i] = nominal[i] + d;
                }
            }
        }
    }
    prior
}
