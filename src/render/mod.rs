//! Synthesis and rendering (Rump et al. 2008, §6): the measured paint on a shape under an
//! HDR environment.
//!
//! - [`synthesis`]: random copying of ~16×16-texel patches of the flake BTF over the
//!   surface, with a stored, serialisable source→destination map.
//! - [`flakes`]: the flake layer interface `BTF‾` (eq. 9), the zero layer, and a synthetic
//!   procedural layer for previews before a measured BTF exists.
//! - [`bsdf`]: eq. 9 at a point: M_X (eq. 6) plus the synthesised flake residual at the MIP
//!   level of the pixel footprint.
//! - [`sampling`]: importance sampling of the whole BRDF (diffuse and every lobe).
//! - [`envmap`]: lat-long HDR maps, their piecewise-constant 2D distribution, bilinear
//!   lookup for the background, and two procedural maps: sun and sky, and a photo studio.
//! - [`shapes`]: sphere, curved panel, triangle mesh, pinhole camera.
//! - [`mesh`]: OBJ triangle meshes with a BVH, smooth normals and a tangent frame.
//! - [`integrator`]: the balance-heuristic combination of BRDF and environment sampling.
//! - [`tonemap`]: HDR → PNG through a measured camera response.
//!
//! [`render`] renders an image in parallel (deterministic per seed); [`write_preview`]
//! writes it as OpenEXR and tone-mapped PNG; [`preview_stage`] is the pipeline stage that
//! previews a fitted session.

use std::path::{Path, PathBuf};
use std::time::Instant;

use rayon::prelude::*;

use crate::model::{Paint, PaintError};
use crate::radiometry::RadiometryError;

pub mod bsdf;
pub mod envmap;
pub mod flakes;
pub mod integrator;
pub mod mesh;
pub mod sampling;
pub mod shapes;
pub mod synthesis;
pub mod tonemap;

pub use envmap::{EnvironmentMap, Softbox, Studio, SunSky};
pub use flakes::{FlakeLayer, NoFlakes, ProceduralFlakes};
pub use integrator::{Scene, Strategy};
pub use mesh::TriangleMesh;
pub use sampling::LobeSampler;
pub use shapes::{PinholeCamera, Shape};
pub use synthesis::PatchMap;
pub use tonemap::ResponseCurve;

/// A render that could not be made. Variants name the file.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("{source_name}: {message}")]
    Environment { source_name: String, message: String },
    #[error("patch map: {0}")]
    PatchMap(String),
    #[error(transparent)]
    Paint(#[from] PaintError),
    #[error(transparent)]
    Radiometry(#[from] RadiometryError),
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{}: cannot write OpenEXR: {message}", path.display())]
    Exr { path: PathBuf, message: String },
    #[error("{}: cannot write PNG: {source}", path.display())]
    Png {
        path: PathBuf,
        source: image::ImageError,
    },
    #[error("{}: {message}", path.display())]
    Mesh { path: PathBuf, message: String },
    #[error(transparent)]
    Btf(#[from] crate::btf::BtfError),
    #[error("{0}")]
    Options(String),
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> RenderError + '_ {
    move |source| RenderError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Writes linear RGB as an OpenEXR f32 file (through a temporary file renamed into place).
pub fn write_exr(path: &Path, width: usize, height: usize, rgb: &[[f32; 3]]) -> Result<(), RenderError> {
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(io_err(parent))?;
    }
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".partial");
    let tmp = PathBuf::from(tmp);
    exr::prelude::write_rgb_file(&tmp, width, height, |x, y| {
        let c = rgb[y * width + x];
        (c[0], c[1], c[2])
    })
    .map_err(|e| RenderError::Exr {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    std::fs::rename(&tmp, path).map_err(io_err(path))
}

/// Default width of the procedural environment maps for a preview: 2048 × 1024, 0.18° per
/// pixel, so the sun disc (2°) spans 11 pixels.
pub const ENV_WIDTH: usize = 2048;

impl EnvironmentMap {
    /// `sky` (the procedural sun and sky), `studio` (the procedural studio), both
    /// `width` wide, or the path of a lat-long OpenEXR file.
    pub fn named(spec: &str, width: usize) -> Result<EnvironmentMap, RenderError> {
        match spec {
            "sky" => Ok(EnvironmentMap::sun_and_sky(width, &SunSky::default())),
            "studio" => Ok(EnvironmentMap::studio(width, &Studio::default())),
            path => EnvironmentMap::load(Path::new(path)),
        }
    }
}

impl Shape {
    /// `sphere`, `panel`, or the path of an OBJ triangle mesh.
    pub fn named(spec: &str) -> Result<Shape, RenderError> {
        match spec {
            "sphere" => Ok(Shape::sphere()),
            "panel" => Ok(Shape::panel()),
            path if path.to_ascii_lowercase().ends_with(".obj") => Ok(Shape::Mesh(std::sync::Arc::new(
                TriangleMesh::load_obj(Path::new(path))?,
            ))),
            other => Err(RenderError::Options(format!(
                "unknown shape {other:?}: use sphere, panel or FILE.obj"
            ))),
        }
    }
}

/// Image and sampling options.
#[derive(Clone, Debug)]
pub struct RenderOptions {
    pub width: u32,
    pub height: u32,
    /// Paths per pixel (each with one BRDF and one environment sample under MIS).
    pub spp: u32,
    pub seed: u64,
    pub strategy: Strategy,
    /// Show a progress bar on standard error.
    pub progress: bool,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions {
            width: 512,
            height: 512,
            spp: 64,
            seed: 1,
            strategy: Strategy::Mis,
            progress: false,
        }
    }
}

/// A rendered HDR image.
#[derive(Clone, Debug)]
pub struct RenderedImage {
    pub width: u32,
    pub height: u32,
    /// Linear RGB radiance, row-major from the top.
    pub rgb: Vec<[f32; 3]>,
    /// Pixels where at least half the samples hit the shape.
    pub mask: Vec<bool>,
    pub seconds: f64,
    /// Shading samples taken (paths that hit the shape).
    pub paths: u64,
}

/// Renders `paint` with flake layer `flakes` on `shape` under `env`, in parallel over rows.
/// The result depends only on the inputs and `opts.seed`.
pub fn render<F: FlakeLayer>(
    paint: &Paint,
    flakes: &F,
    patch_map: &PatchMap,
    env: &EnvironmentMap,
    shape: &Shape,
    opts: &RenderOptions,
) -> Result<RenderedImage, RenderError> {
    if opts.width == 0 || opts.height == 0 || opts.spp == 0 {
        return Err(RenderError::Options(format!(
            "size {}x{} and spp {} must be positive",
            opts.width, opts.height, opts.spp
        )));
    }
    if patch_map.source_texels != flakes.texels() {
        return Err(RenderError::PatchMap(format!(
            "the map copies from {} texels but the flake layer has {}",
            patch_map.source_texels,
            flakes.texels()
        )));
    }
    let start = Instant::now();
    let sampler = LobeSampler::new(paint);
    let camera = PinholeCamera::framing(shape, opts.width, opts.height);
    let scene = Scene {
        shape,
        camera: &camera,
        env,
        sampler: &sampler,
        flakes,
        patch_map,
    };
    let bar = crate::progress::Reporter::new(
        crate::progress::Style::for_stderr(!opts.progress),
        "rendering",
        u64::from(opts.height),
        "rows",
    );
    let rows: Vec<Vec<([f64; 3], f64)>> = (0..opts.height)
        .into_par_iter()
        .map(|y| {
            let row = (0..opts.width)
                .map(|x| scene.pixel(x, y, opts.spp, opts.strategy, opts.seed))
                .collect();
            bar.inc(1);
            row
        })
        .collect();
    bar.finish_and_clear();
    let mut rgb = Vec::with_capacity((opts.width * opts.height) as usize);
    let mut mask = Vec::with_capacity(rgb.capacity());
    let mut paths = 0u64;
    for (c, cover) in rows.into_iter().flatten() {
        rgb.push(c.map(|v| v as f32));
        mask.push(cover >= 0.5);
        paths += (cover * f64::from(opts.spp)).round() as u64;
    }
    Ok(RenderedImage {
        width: opts.width,
        height: opts.height,
        rgb,
        mask,
        seconds: start.elapsed().as_secs_f64(),
        paths,
    })
}

/// Mean colour of the shape's middle and of its rim, to quantify a colour shift such as a
/// flip-flop's: the shape's pixels within 0.3 R of their centroid, and between 0.75 R and
/// 0.95 R, with R = √(pixels/π) (the radius of a disc of the same area).
#[derive(Clone, Debug)]
pub struct CentreAndRim {
    pub centre_rgb: [f64; 3],
    pub rim_rgb: [f64; 3],
}

/// Chromaticity `c / (r + g + b)` of a linear RGB colour.
pub fn chromaticity(c: [f64; 3]) -> [f64; 3] {
    let s = c.iter().sum::<f64>().max(f64::MIN_POSITIVE);
    c.map(|v| v / s)
}

impl RenderedImage {
    /// See [`CentreAndRim`]; `None` when the shape covers no pixel.
    pub fn centre_and_rim(&self) -> Option<CentreAndRim> {
        let w = self.width as usize;
        let pixels: Vec<(f64, f64, [f32; 3])> = self
            .mask
            .iter()
            .enumerate()
            .filter(|(_, m)| **m)
            .map(|(i, _)| ((i % w) as f64 + 0.5, (i / w) as f64 + 0.5, self.rgb[i]))
            .collect();
        if pixels.is_empty() {
            return None;
        }
        let n = pixels.len() as f64;
        let (cx, cy) = pixels
            .iter()
            .fold((0.0, 0.0), |a, p| (a.0 + p.0 / n, a.1 + p.1 / n));
        let r = (n / std::f64::consts::PI).sqrt();
        let mean = |lo: f64, hi: f64| {
            let (mut sum, mut k) = ([0.0; 3], 0usize);
            for (x, y, c) in &pixels {
                let d = ((x - cx).powi(2) + (y - cy).powi(2)).sqrt() / r;
                if d >= lo && d < hi {
                    (0..3).for_each(|j| sum[j] += f64::from(c[j]));
                    k += 1;
                }
            }
            sum.map(|v| v / k.max(1) as f64)
        };
        Some(CentreAndRim {
            centre_rgb: mean(0.0, 0.3),
            rim_rgb: mean(0.75, 0.95),
        })
    }
}

/// What [`write_preview`] wrote.
#[derive(Clone, Debug)]
pub struct PreviewFiles {
    pub png: PathBuf,
    pub exr: PathBuf,
    /// The exposure used, EV.
    pub exposure: f64,
}

/// Writes `image` as `png` (tone-mapped with `curve` at `exposure`, automatic if `None`)
/// and as OpenEXR beside it (same name, `.exr`).
pub fn write_preview(
    image: &RenderedImage,
    curve: &ResponseCurve,
    exposure: Option<f64>,
    png: &Path,
) -> Result<PreviewFiles, RenderError> {
    let exr = png.with_extension("exr");
    write_exr(&exr, image.width as usize, image.height as usize, &image.rgb)?;
    let ev = exposure.unwrap_or_else(|| tonemap::auto_exposure(&image.rgb, &image.mask));
    let bytes = tonemap::tone_map(&image.rgb, curve, ev);
    let buf = image::RgbImage::from_raw(image.width, image.height, bytes).expect("three bytes per pixel");
    let mut tmp = png.as_os_str().to_owned();
    tmp.push(".partial");
    let tmp = PathBuf::from(tmp);
    buf.save_with_format(&tmp, image::ImageFormat::Png)
        .map_err(|source| RenderError::Png {
            path: png.to_path_buf(),
            source,
        })?;
    std::fs::rename(&tmp, png).map_err(io_err(png))?;
    Ok(PreviewFiles {
        png: png.to_path_buf(),
        exr,
        exposure: ev,
    })
}

/// The last pipeline stage: renders `SESSION/fit/paint.toml` on a sphere under the
/// procedural sun and sky (256×256, 16 paths per pixel) and writes
/// `SESSION/preview/preview.png` and `preview.exr`. The flake BTF (`SESSION/btf/paint.btf`)
/// is not yet read: the preview shows the homogeneous model M_X, and the summary says so.
pub fn preview_stage(session_dir: &Path) -> Result<String, RenderError> {
    let layout = crate::capture::session::SessionLayout::new(session_dir);
    let paint_path = layout.fitted_paint();
    let paint = Paint::load(&paint_path)?;
    let btf = layout.btf();
    let env = EnvironmentMap::sun_and_sky(1024, &SunSky::default());
    let shape = Shape::sphere();
    let opts = RenderOptions {
        width: 256,
        height: 256,
        spp: 16,
        ..RenderOptions::default()
    };
    let (image, flakes) = if btf.exists() {
        let layer = crate::btf::BtfFile::open(&btf)?;
        let map = PatchMap::default_for(opts.seed, layer.texels())?;
        (
            render(&paint, &layer, &map, &env, &shape, &opts)?,
            "with the measured flake BTF",
        )
    } else {
        let map = PatchMap::default_for(opts.seed, NoFlakes.texels())?;
        (
            render(&paint, &NoFlakes, &map, &env, &shape, &opts)?,
            "no flake BTF: homogeneous model only",
        )
    };
    let out = layout.preview_dir().join("preview.png");
    let files = write_preview(&image, &ResponseCurve::default(), None, &out)?;
    Ok(format!(
        "preview of {} ({}x{}, {} spp, {:.1} s, EV {:+.2}; {flakes}): {}",
        paint.name,
        opts.width,
        opts.height,
        opts.spp,
        image.seconds,
        files.exposure,
        files.png.display()
    ))
}
