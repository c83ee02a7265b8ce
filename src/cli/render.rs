//! `paintdome render`: a paint on a shape under an HDR environment, written as OpenEXR
//! and a tone-mapped PNG.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result};

use paintdome::btf::BtfFile;
use paintdome::model::Paint;
use paintdome::render::{
    self, EnvironmentMap, NoFlakes, PatchMap, ProceduralFlakes, RenderOptions, RenderedImage, Shape,
};

use super::parse_resolution;

/// Options of `paintdome render`.
#[derive(clap::Args)]
pub struct RenderArgs {
    /// The paint: a paint file (TOML) or a preset name.
    paint: String,
    /// The flake BTF of the paint.
    #[arg(long)]
    btf: Option<PathBuf>,
    /// Synthetic flakes (a procedural residual, not measured) when no BTF is given.
    #[arg(long)]
    synthetic_flakes: bool,
    /// The light: `sky` (procedural sun and sky, the default), `studio` (procedural photo
    /// studio with softboxes), or a lat-long HDR environment map (OpenEXR).
    #[arg(long, default_value = "sky")]
    env: String,
    /// The built-in procedural sun and sky (same as `--env sky`).
    #[arg(long)]
    sky: bool,
    /// Width of the procedural environment map (height: half of it).
    #[arg(long, default_value_t = paintdome::render::ENV_WIDTH)]
    env_width: usize,
    /// `sphere`, `panel`, or a triangle mesh `FILE.obj`.
    #[arg(long, default_value = "sphere")]
    shape: String,
    /// The PNG to write; the OpenEXR goes beside it.
    #[arg(long)]
    out: PathBuf,
    /// Paths per pixel.
    #[arg(long, default_value_t = 64)]
    spp: u32,
    /// Image size, WxH.
    #[arg(long, default_value = "512x512", value_parser = parse_resolution)]
    size: (u32, u32),
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Exposure in EV (linear value × 2^EV = fraction of white); automatic if omitted.
    #[arg(long, allow_negative_numbers = true)]
    exposure: Option<f64>,
    /// A radiometric calibration file whose camera response maps linear to 8-bit.
    #[arg(long)]
    response: Option<PathBuf>,
    /// The camera of the calibration file (default: its first).
    #[arg(long)]
    camera: Option<u16>,
    /// Writes the patch-synthesis map (JSON) here, or reuses it if the file exists.
    #[arg(long)]
    patch_map: Option<PathBuf>,
}

/// `paintdome render`: prints the shape's centre and rim colour and the render's figures.
pub fn render(args: RenderArgs) -> Result<ExitCode> {
    let btf = args.btf.as_ref().map(|p| BtfFile::open(p)).transpose()?;
    let paint = Paint::resolve(&args.paint)?;
    let env = EnvironmentMap::named(if args.sky { "sky" } else { &args.env }, args.env_width)?;
    let shape = Shape::named(&args.shape)?;
    let curve = match &args.response {
        Some(path) => render::ResponseCurve::from_calibration(path, args.camera)?,
        None => render::ResponseCurve::default(),
    };
    let map = patch_map(args.patch_map.as_deref(), args.seed, btf.as_ref())?;
    let opts = RenderOptions {
        width: args.size.0,
        height: args.size.1,
        spp: args.spp,
        seed: args.seed,
        progress: true,
        ..RenderOptions::default()
    };
    let (image, layer) = if let Some(btf) = &btf {
        (
            render::render(&paint, btf, &map, &env, &shape, &opts)?,
            "measured flake BTF",
        )
    } else if args.synthetic_flakes {
        let flakes = ProceduralFlakes::for_paint(&paint, args.seed);
        (
            render::render(&paint, &flakes, &map, &env, &shape, &opts)?,
            "synthetic flakes",
        )
    } else {
        (
            render::render(&paint, &NoFlakes, &map, &env, &shape, &opts)?,
            "homogeneous model only",
        )
    };
    let files = render::write_preview(&image, &curve, args.exposure, &args.out)?;
    print_centre_and_rim(&image);
    println!(
        "{} on {} ({layer}), {}x{}, {} spp: {:.2} s, {:.2} M shading samples/s; EV {:+.2}, response {}; wrote {} and {}",
        paint.name,
        args.shape,
        opts.width,
        opts.height,
        opts.spp,
        image.seconds,
        image.paths as f64 / image.seconds / 1e6,
        files.exposure,
        curve.source,
        files.png.display(),
        files.exr.display()
    );
    Ok(ExitCode::SUCCESS)
}

/// The patch-synthesis map: read from `path` if it exists, else the default for the seed
/// and the BTF's texels (written to `path` if given).
fn patch_map(path: Option<&Path>, seed: u64, btf: Option<&BtfFile>) -> Result<PatchMap> {
    let map = match path {
        Some(path) if path.exists() => {
            let text =
                std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
            PatchMap::from_json(&text).with_context(|| path.display().to_string())?
        }
        _ => PatchMap::default_for(seed, btf.map_or(128, |b| b.texels()))?,
    };
    if let Some(path) = path.filter(|p| !p.exists()) {
        std::fs::write(path, map.to_json()).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(map)
}

/// The colour at the shape's centre and at its rim, if the image has both.
fn print_centre_and_rim(image: &RenderedImage) {
    if let Some(cr) = image.centre_and_rim() {
        let (c, r) = (
            render::chromaticity(cr.centre_rgb),
            render::chromaticity(cr.rim_rgb),
        );
        println!(
            "shape's centre: RGB {:.4?}, chromaticity rgb {:.3?}; rim: RGB {:.4?}, chromaticity {:.3?}",
            cr.centre_rgb, c, cr.rim_rgb, r
        );
    }
}
