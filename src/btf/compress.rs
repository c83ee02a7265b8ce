//! The BTF stage: a session's HDR images and the fitted paint in, a `.btf` file out.
//!
//! Inputs: `SESSION/HDR/LNNN/CNNN.exr` (white-balanced, "brdf-per-sr"), the geometric
//! calibration (`SESSION/calibration/geometric.toml` unless given), the rig from the
//! session manifest, and the paint. Views stream: one view's residual matrix
//! (texels × 3·lights, f32) is built from its images (in parallel over lights),
//! factorised, MIP-mapped and written before the next view is read.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;

use super::file::{BtfHeader, BtfWriter, Scalar};
use super::mip::{full_chain, level_side, pyramid};
use super::pca::{ComponentCount, PcaMethod, factorise, relative_rms};
use super::residual::{Filter, FlashGeometry, TexelGrid, ViewGeometry, subtract};
use super::{BtfError, io_err};
use crate::calibration::file::CalibrationFile;
use crate::capture::session::SessionLayout;
use crate::model::Paint;
use crate::radiometry::hdr::read_hdr;
use crate::radiometry::merge::hdr_path;
use crate::rig::Rig;

/// Tunables of the stage.
#[derive(Clone, Debug, PartialEq)]
pub struct CompressOptions {
    pub grid: TexelGrid,
    pub components: ComponentCount,
    pub method: PcaMethod,
    /// MIP levels including level 0; `None`: down to 1 × 1.
    pub levels: Option<u32>,
    pub scalar: Scalar,
    pub filter: Filter,
    /// `None`: `SESSION/HDR`.
    pub hdr_dir: Option<PathBuf>,
    /// `None`: `SESSION/calibration/geometric.toml`.
    pub calibration: Option<PathBuf>,
}

impl Default for CompressOptions {
    /// The paper's patch (128 × 128 texels over 1.2 cm, §6), 25 components, f16.
    fn default() -> Self {
        CompressOptions {
            grid: TexelGrid {
                texels: 128,
                size_m: 0.012,
                center_m: [0.0, 0.0],
            },
            components: ComponentCount::Fixed(25),
            method: PcaMethod::Gram,
            levels: None,
            scalar: Scalar::F16,
            filter: Filter::Box,
            hdr_dir: None,
            calibration: None,
        }
    }
}

/// One view's residual matrix and its statistics.
#[derive(Clone, Debug)]
pub struct ViewResidual {
    pub camera: u16,
    /// Row-major texels × (3·lights), column `3·l + c`.
    pub matrix: Vec<f32>,
    pub rows: usize,
    pub cols: usize,
    /// Mean over texels, lights and channels of the resampled measurement.
    pub measured_mean: f64,
    /// The same mean of the residual.
    pub residual_mean: f64,
    /// Largest |per-light mean residual| / per-light mean measurement.
    pub worst_light_mean_ratio: f64,
    /// (texel, light) pairs whose centre pixel had a channel without a valid loop.
    pub invalid: usize,
    pub subsamples: usize,
}

/// A session opened for the BTF stage: the views, lights and geometry.
pub struct BtfInput {
    pub rig: Rig,
    pub calibration: CalibrationFile,
    pub paint: Paint,
    pub hdr_dir: PathBuf,
    /// Flash ids (the lights) and camera ids (the views), ascending.
    pub lights: Vec<u16>,
    pub views: Vec<u16>,
    pub grid: TexelGrid,
    pub filter: Filter,
    flashes: Vec<FlashGeometry>,
}

fn ids_in(dir: &Path, prefix: char, ext: Option<&str>) -> Result<BTreeSet<u16>, BtfError> {
    let mut out = BTreeSet::new();
    for e in std::fs::read_dir(dir).map_err(io_err(dir))? {
        let e = e.map_err(io_err(dir))?;
        let name = e.file_name().to_string_lossy().into_owned();
        let stem = match ext {
            Some(x) => match name.strip_suffix(x) {
                Some(s) => s.to_string(),
                None => continue,
            },
            None => name.clone(),
        };
        if let Some(id) = stem.strip_prefix(prefix).and_then(|s| s.parse::<u16>().ok()) {
            out.insert(id);
        }
    }
    Ok(out)
}

impl BtfInput {
    pub fn open(session_dir: &Path, paint: Paint, options: &CompressOptions) -> Result<BtfInput, BtfError> {
        let manifest = crate::capture::session::read_manifest(session_dir)?;
        let rig = manifest.rig;
        let hdr_dir = options
            .hdr_dir
            .clone()
            .unwrap_or_else(|| SessionLayout::new(session_dir).hdr_dir());
        let cal_path = options
            .calibration
            .clone()
            .unwrap_or_else(|| session_dir.join("calibration/geometric.toml"));
        let calibration = CalibrationFile::load(&cal_path)?;
        let g = options.grid;
        if g.texels == 0 || g.size_m.is_nan() || g.size_m <= 0.0 {
            return Err(BtfError::Input(format!(
                "texel grid {} texels over {} m is empty",
                g.texels, g.size_m
            )));
        }
        let lights: Vec<u16> = ids_in(&hdr_dir, 'L', None)?.into_iter().collect();
        let mut views = BTreeSet::new();
        for &l in &lights {
            views.extend(ids_in(&hdr_dir.join(format!("L{l:03}")), 'C', Some(".exr"))?);
        }
        let views: Vec<u16> = views.into_iter().collect();
        if lights.is_empty() || views.is_empty() {
            return Err(BtfError::Input(format!(
                "{}: no HDR images (LNNN/CNNN.exr)",
                hdr_dir.display()
            )));
        }
        for &l in &lights {
            for &v in &views {
                let p = hdr_path(&hdr_dir, v, l);
                if !p.is_file() {
                    return Err(BtfError::Input(format!(
                        "{}: missing: every view needs every light ({} lights × {} views)",
                        p.display(),
                        lights.len(),
                        views.len()
                    )));
                }
            }
        }
        let record = |id: u16| {
            calibration.camera(id).ok_or_else(|| {
                BtfError::Input(format!(
                    "{}: camera {id} is not in the calibration",
                    cal_path.display()
                ))
            })
        };
        let spec = |id: u16| {
            rig.cameras
                .get(usize::from(id))
                .ok_or_else(|| BtfError::Input(format!("camera {id} is not in rig {}", rig.name)))
        };
        let mut flashes = Vec::new();
        for &l in &lights {
            flashes.push(FlashGeometry::of(record(l)?, spec(l)?));
        }
        for &v in &views {
            record(v)?;
        }
        Ok(BtfInput {
            rig,
            calibration,
            paint,
            hdr_dir,
            lights,
            views,
            grid: options.grid,
            filter: options.filter,
            flashes,
        })
    }

    /// The file header for these views and lights.
    pub fn header(&self, k_max: u32, levels: u32, scalar: Scalar) -> BtfHeader {
        let c = self.grid.point(
            f64::from(self.grid.texels) / 2.0,
            f64::from(self.grid.texels) / 2.0,
        );
        BtfHeader {
            texels: self.grid.texels,
            levels,
            k_max,
            scalar,
            patch_size_m: self.grid.size_m,
            patch_center_m: self.grid.center_m,
            light_ids: self.lights.iter().map(|&l| u32::from(l)).collect(),
            light_directions: self.flashes.iter().map(|f| (f.center - c).normalize()).collect(),
            view_ids: self.views.iter().map(|&v| u32::from(v)).collect(),
            view_directions: self
                .views
                .iter()
                .filter_map(|&v| self.calibration.camera(v))
                .map(|r| (r.pose().center - c).normalize())
                .collect(),
            paint: self.paint.name.clone(),
        }
    }

    /// The residual matrix of view number `index` (into [`BtfInput::views`]).
    pub fn view_residual(&self, index: usize) -> Result<ViewResidual, BtfError> {
        let camera = self.views[index];
        let first = read_hdr(&hdr_path(&self.hdr_dir, camera, self.lights[0]))?;
        let record = self
            .calibration
            .camera(camera)
            .ok_or_else(|| BtfError::Input(format!("camera {camera} is not in the calibration")))?;
        let model = record.camera_model(Some((first.width, first.height)));
        let geometry = ViewGeometry::new(model, self.grid, &format!("view camera {camera}"))?;
        drop(first);
        let rows = self.grid.count();
        let cols = 3 * self.lights.len();
        // Per light: (residual per texel, sum of the measurement, invalid texels).
        type LightResult = Result<(Vec<[f32; 3]>, f64, usize), BtfError>;
        let per_light: Vec<LightResult> = self
            .lights
            .par_iter()
            .zip(&self.flashes)
            .map(|(&light, flash)| {
                let path = hdr_path(&self.hdr_dir, camera, light);
                let hdr = read_hdr(&path)?;
                if let Some(u) = hdr
                    .attributes
                    .get("units")
                    .filter(|u| u.as_str() != "brdf-per-sr")
                {
                    return Err(BtfError::Input(format!(
                        "{}: units are \"{u}\", the BTF needs white-balanced \"brdf-per-sr\"",
                        path.display()
                    )));
                }
                let measured = geometry.resample(&hdr, self.filter);
                let invalid = (0..rows)
                    .filter(|&t| {
                        let c = geometry.camera.project(&self.grid.center(t));
                        c.is_some_and(|c| {
                            let i = (c.y.round() as usize).min(hdr.height as usize - 1) * hdr.width as usize
                                + (c.x.round() as usize).min(hdr.width as usize - 1);
                            hdr.valid.get(i).is_some_and(|v| v.contains(&0))
                        })
                    })
                    .count();
                let sum: f64 = measured
                    .iter()
                    .flat_map(|p| p.iter().map(|v| f64::from(*v)))
                    .sum();
                let m = geometry.model(&self.paint, flash);
                Ok((subtract(&measured, &m), sum, invalid))
            })
            .collect();
        let mut matrix = vec![0f32; rows * cols];
        let (mut measured_sum, mut residual_sum, mut invalid) = (0f64, 0f64, 0usize);
        let mut worst: f64 = 0.0;
        for (l, r) in per_light.into_iter().enumerate() {
            let (res, sum, inv) = r?;
            let rsum: f64 = res.iter().flat_map(|p| p.iter().map(|v| f64::from(*v))).sum();
            if sum > 0.0 {
                worst = worst.max(rsum.abs() / sum);
            }
            measured_sum += sum;
            residual_sum += rsum;
            invalid += inv;
            for (t, px) in res.iter().enumerate() {
                matrix[t * cols + 3 * l..t * cols + 3 * l + 3].copy_from_slice(px);
            }
        }
        let n = (rows * cols) as f64;
        Ok(ViewResidual {
            camera,
            matrix,
            rows,
            cols,
            measured_mean: measured_sum / n,
            residual_mean: residual_sum / n,
            worst_light_mean_ratio: worst,
            invalid,
            subsamples: geometry.subsamples,
        })
    }
}

/// What one view became.
#[derive(Clone, Debug, Serialize)]
pub struct ViewReport {
    pub camera: u16,
    pub k: usize,
    pub captured_energy: f64,
    /// `‖X − X̂‖_F / ‖X‖_F` of the stored (f32) factorisation at level 0.
    pub relative_rms: f64,
    pub measured_mean: f64,
    pub residual_mean: f64,
    pub worst_light_mean_ratio: f64,
    pub invalid: usize,
}

/// What [`compress_session`] did.
#[derive(Clone, Debug, Serialize)]
pub struct CompressReport {
    pub out: PathBuf,
    pub lights: usize,
    pub views: usize,
    pub texels: u32,
    pub levels: u32,
    pub method: String,
    pub file_bytes: u64,
    /// The same file without the levels above 0.
    pub bytes_without_mip: u64,
    /// The uncompressed level-0 BTF as f16 and as f32.
    pub raw_f16_bytes: u64,
    pub raw_f32_bytes: u64,
    pub resample_seconds: f64,
    pub pca_seconds: f64,
    pub view_reports: Vec<ViewReport>,
}

impl CompressReport {
    pub fn summary(&self) -> String {
        let n = self.view_reports.len().max(1) as f64;
        let mean_e = self.view_reports.iter().map(|v| v.captured_energy).sum::<f64>() / n;
        let mean_rms = self.view_reports.iter().map(|v| v.relative_rms).sum::<f64>() / n;
        format!(
            "{}: {} views × {} lights, {}² texels, {} levels, {}: captured energy {:.4}, relative RMS {:.4} (view means); {:.2} MB ({:.2} MB without MIP) vs raw {:.2} MB f16",
            self.out.display(),
            self.views,
            self.lights,
            self.texels,
            self.levels,
            self.method,
            mean_e,
            mean_rms,
            self.file_bytes as f64 / 1e6,
            self.bytes_without_mip as f64 / 1e6,
            self.raw_f16_bytes as f64 / 1e6
        )
    }
}

/// Subtracts `paint` from the session's HDR images, compresses per view and writes `out`.
pub fn compress_session(
    session_dir: &Path,
    paint: Paint,
    out: &Path,
    options: &CompressOptions,
) -> Result<CompressReport, BtfError> {
    let input = BtfInput::open(session_dir, paint, options)?;
    let levels = options.levels.unwrap_or_else(|| full_chain(input.grid.texels));
    if levels == 0 || levels > full_chain(input.grid.texels) {
        return Err(BtfError::Input(format!(
            "{levels} MIP levels for {} texels (at most {})",
            input.grid.texels,
            full_chain(input.grid.texels)
        )));
    }
    let k_max = match options.components {
        ComponentCount::Fixed(k) | ComponentCount::Energy { max: k, .. } => k,
    };
    if k_max == 0 {
        return Err(BtfError::Input("at least one component is needed".into()));
    }
    let header = input.header(k_max as u32, levels, options.scalar);
    let mut writer = BtfWriter::create(out, header.clone())?;
    let (mut t_res, mut t_pca) = (0f64, 0f64);
    let mut reports = Vec::new();
    let mut bytes_without_mip = 0u64;
    for v in 0..input.views.len() {
        let t0 = Instant::now();
        let r = input.view_residual(v)?;
        t_res += t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let pca = factorise(&r.matrix, r.rows, r.cols, options.components, options.method)?;
        let levels_w = pyramid(&pca.weights, input.grid.texels, levels, pca.k);
        t_pca += t1.elapsed().as_secs_f64();
        let upper: u64 = (1..levels)
            .map(|l| u64::from(level_side(input.grid.texels, l)).pow(2))
            .sum();
        bytes_without_mip +=
            header.view_block_bytes(pca.k) - upper * pca.k as u64 * options.scalar.bytes() as u64;
        reports.push(ViewReport {
            camera: r.camera,
            k: pca.k,
            captured_energy: pca.captured_energy(),
            relative_rms: relative_rms(&r.matrix, r.cols, &pca, pca.k),
            measured_mean: r.measured_mean,
            residual_mean: r.residual_mean,
            worst_light_mean_ratio: r.worst_light_mean_ratio,
            invalid: r.invalid,
        });
        writer.write_view(&pca, &levels_w)?;
    }
    let file_bytes = writer.finish()?;
    // Magic, header and end marker, shared by both sizes.
    let fixed = file_bytes
        - (0..input.views.len())
            .map(|i| header.view_block_bytes(reports[i].k))
            .sum::<u64>();
    Ok(CompressReport {
        out: out.to_path_buf(),
        lights: input.lights.len(),
        views: input.views.len(),
        texels: input.grid.texels,
        levels,
        method: options.method.name().into(),
        file_bytes,
        bytes_without_mip: bytes_without_mip + fixed,
        raw_f16_bytes: header.raw_bytes(2),
        raw_f32_bytes: header.raw_bytes(4),
        resample_seconds: t_res,
        pca_seconds: t_pca,
        view_reports: reports,
    })
}

/// The pipeline stage after the fit: `SESSION/fit/paint.toml` subtracted from the
/// session's HDR images, compressed with the defaults ([`CompressOptions::default`]) to
/// `SESSION/btf/paint.btf`. Returns a one-line summary.
pub fn compress_stage(session_dir: &Path) -> Result<String, BtfError> {
    let layout = SessionLayout::new(session_dir);
    let paint = Paint::load(&layout.fitted_paint())?;
    let out = layout.btf();
    let report = compress_session(session_dir, paint, &out, &CompressOptions::default())?;
    let text = serde_json::to_string_pretty(&report).map_err(|e| BtfError::Input(e.to_string()))?;
    let report_path = session_dir.join("btf/report.json");
    std::fs::write(&report_path, text).map_err(io_err(&report_path))?;
    Ok(report.summary())
}
