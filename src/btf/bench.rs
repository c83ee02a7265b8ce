//! `paintdome bench btf`: the per-view PCA at the Bonn size (151 views of 16384 × 453,
//! k = 25) on synthetic flake-like matrices, the three [`PcaMethod`]s, and numpy on the
//! same matrices (`benches/btf_numpy.py`, run in the same process tree).
//!
//! A synthetic view: every texel holds 0–3 flakes, each a mirror with a normal within
//! about 10° of the sample normal; under light l its value is a glint
//! `a·exp(−∠(h_l, n)² / 2σ²)` (σ = 4°, h_l the half vector of light l and the view),
//! tinted per channel, plus 1 % noise. Dense factorisations cost the same whatever the
//! content; the content makes the captured-energy figures meaningful.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::pca::{ComponentCount, PcaMethod, factorise, relative_rms};
use super::{BtfError, io_err};
use crate::geometry::direction_from_spherical;

/// The Bonn dome's nominal directions (btflib's `create_ubo_dome1_sampling.m`, listed in
/// `tests/data/dome1-directions.csv`): rings of θ with
/// their camera counts and azimuth offsets.
pub fn dome1_directions() -> Vec<Vector3<f64>> {
    const RINGS: [(f64, u32, f64); 10] = [
        (0.0, 1, 0.0),
        (11.0, 6, 15.0),
        (23.5, 12, 0.0),
        (30.0, 12, 15.0),
        (37.5, 12, 0.0),
        (45.0, 18, 0.0),
        (52.5, 18, 7.5),
        (60.0, 24, 0.0),
        (67.5, 24, 7.5),
        (75.0, 24, 0.0),
    ];
    let mut out = Vec::new();
    for (theta, n, offset) in RINGS {
        for i in 0..n {
            out.push(
                direction_from_spherical(theta, offset + 360.0 * f64::from(i) / f64::from(n)).into_inner(),
            );
        }
    }
    out
}

/// One synthetic view matrix, `rows × 3·lights`, row-major.
pub fn synthetic_view(rows: usize, lights: &[Vector3<f64>], view: &Vector3<f64>, seed: u64) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let cols = 3 * lights.len();
    let halves: Vec<Vector3<f64>> = lights.iter().map(|l| (l + view).normalize()).collect();
    let sigma = 4f64.to_radians();
    let tilt = Normal::new(0.0, 10f64.to_radians()).unwrap_or_else(|_| unreachable!());
    let noise = Normal::new(0.0, 0.01).unwrap_or_else(|_| unreachable!());
    let mut x = vec![0f32; rows * cols];
    for row in x.chunks_exact_mut(cols) {
        let flakes = rng.random_range(0..4);
        for _ in 0..flakes {
            let n = Vector3::new(tilt.sample(&mut rng), tilt.sample(&mut rng), 1.0).normalize();
            let a: f64 = rng.random_range(0.2..2.0);
            let tint = [rng.random_range(0.8..1.2), 1.0, rng.random_range(0.8..1.2)];
            for (l, h) in halves.iter().enumerate() {
                let ang = h.dot(&n).clamp(-1.0, 1.0).acos();
                let g = a * (-ang * ang / (2.0 * sigma * sigma)).exp();
                for c in 0..3 {
                    row[3 * l + c] += (g * tint[c]) as f32;
                }
            }
        }
        for v in row.iter_mut() {
            *v += noise.sample(&mut rng) as f32;
        }
    }
    x
}

/// Options of the benchmark.
#[derive(Clone, Debug)]
pub struct BenchOptions {
    pub views: usize,
    pub texels: usize,
    pub k: usize,
    /// Views on which the slower methods are also timed.
    pub method_views: usize,
    /// The numpy script, or `None` to skip it.
    pub numpy_script: Option<PathBuf>,
    pub python: String,
}

/// Times per method and the numpy comparison.
#[derive(Clone, Debug)]
pub struct BenchReport {
    pub lines: Vec<String>,
}

fn time_method(
    x: &[f32],
    rows: usize,
    cols: usize,
    k: usize,
    m: PcaMethod,
) -> Result<(f64, f64, f64), BtfError> {
    let t = Instant::now();
    let p = factorise(x, rows, cols, ComponentCount::Fixed(k), m)?;
    let s = t.elapsed().as_secs_f64();
    Ok((s, p.captured_energy(), relative_rms(x, cols, &p, k)))
}

/// Runs the benchmark; matrices for numpy go to a temporary file in `tmp_dir`.
pub fn run(options: &BenchOptions, tmp_dir: &Path) -> Result<BenchReport, BtfError> {
    let lights = dome1_directions();
    let cols = 3 * lights.len();
    let rows = options.texels;
    let mut lines = vec![format!(
        "btf bench: {} views of {rows} × {cols} (synthetic flake-like matrices), k = {}",
        options.views, options.k
    )];
    // The methods on a few views.
    let methods = [
        PcaMethod::Gram,
        PcaMethod::ThinSvd,
        PcaMethod::Randomised {
            oversample: 10,
            power_iterations: 2,
        },
    ];
    let mv = options.method_views.min(options.views).max(1);
    for m in methods {
        let (mut secs, mut energy, mut rms) = (0.0, 0.0, 0.0);
        for v in 0..mv {
            let x = synthetic_view(rows, &lights, &lights[v % lights.len()], v as u64);
            let (s, e, r) = time_method(&x, rows, cols, options.k, m)?;
            secs += s;
            energy += e;
            rms += r;
        }
        lines.push(format!(
            "  {:<11} {:.3} s/view over {mv} views (captured energy {:.4}, relative RMS {:.4})",
            m.name(),
            secs / mv as f64,
            energy / mv as f64,
            rms / mv as f64
        ));
    }
    // The chosen method on every view, writing the matrices for numpy as we go.
    let data_path = tmp_dir.join("btf-bench-matrices.f32");
    let mut data = options
        .numpy_script
        .as_ref()
        .map(|_| std::fs::File::create(&data_path).map(std::io::BufWriter::new))
        .transpose()
        .map_err(io_err(&data_path))?;
    let mut total = 0.0;
    for v in 0..options.views {
        let x = synthetic_view(rows, &lights, &lights[v % lights.len()], v as u64);
        let t = Instant::now();
        factorise(&x, rows, cols, ComponentCount::Fixed(options.k), PcaMethod::Gram)?;
        total += t.elapsed().as_secs_f64();
        if let Some(d) = data.as_mut() {
            let bytes: Vec<u8> = x.iter().flat_map(|f| f.to_le_bytes()).collect();
            d.write_all(&bytes).map_err(io_err(&data_path))?;
        }
    }
    lines.push(format!(
        "  paintdome gram-eigen (faer): {:.2} s for {} views ({:.3} s/view)",
        total,
        options.views,
        total / options.views as f64
    ));
    if let (Some(script), Some(d)) = (&options.numpy_script, data) {
        drop(d);
        let out = std::process::Command::new(&options.python)
            .arg(script)
            .arg(&data_path)
            .args([
                options.views.to_string(),
                rows.to_string(),
                cols.to_string(),
                options.k.to_string(),
            ])
            .output()
            .map_err(io_err(script));
        let _ = std::fs::remove_file(&data_path);
        let out = out?;
        if !out.status.success() {
            return Err(BtfError::Input(format!(
                "{}: {}",
                script.display(),
                String::from_utf8_lossy(&out.stderr)
            )));
        }
        let text = String::from_utf8_lossy(&out.stdout);
        for line in text.lines() {
            lines.push(format!("  {line}"));
            // "numpy eigh: T s ..." gives the ratio against the same method.
            if let Some(rest) = line.strip_prefix("numpy eigh: ")
                && let Some(t) = rest.split_whitespace().next().and_then(|s| s.parse::<f64>().ok())
            {
                lines.push(format!(
                    "  ratio numpy eigh / paintdome gram-eigen: {:.2}",
                    t / total
                ));
            }
        }
    }
    Ok(BenchReport { lines })
}
