//! The flake field: the glitter lobes of a paint realised as individual flakes.
//!
//! Each flake is a small mirror under the clear coat, 10–50 µm across, at a depth, with a
//! normal drawn for one glitter lobe j from a Beckmann distribution p_j (internal
//! roughness m_j / IOR, since refraction compresses angles inside the coat). Light and
//! view refract at the coat (Snell); a flake reflects where the internal half vector h'
//! meets its normal, within a Gaussian kernel K of width σ (the flake's own curvature and
//! roughness).
//!
//! A flake's BRDF contribution, per unit of flake-covered area, is
//! `lobe_j(ω_i, ω_o) · K(h', n_f) / (c_j · p̃_j(h'))`, where c_j is lobe j's coverage and
//! `p̃_j = p_j ∗ K` is the flake-normal density convolved with the kernel. Its expectation
//! over the random flake field is exactly `lobe_j(ω_i, ω_o)`: the spatial mean of the
//! flakes is the glitter lobes, so the homogeneous BRDF has a known truth. The spatial
//! pattern, which flakes glint and where, follows the refracted geometry and the depth
//! (parallax: the depth impression).

use std::f64::consts::PI;

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::model::{CookTorranceLobe, FlakeStatistics, Paint, beckmann_d};

/// One flake.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Flake {
    /// Centre in the sample plane, metres.
    pub position: [f32; 2],
    /// Depth under the coat surface, metres.
    pub depth: f32,
    /// Area, m².
    pub area: f32,
    /// Unit normal in the sample frame.
    pub normal: [f32; 3],
    /// Index of its glitter lobe.
    pub lobe: u8,
}

/// Per-lobe statistics the flake weights need.
#[derive(Clone, Debug)]
struct LobeFlakes {
    lobe: CookTorranceLobe,
    /// Beckmann roughness of the flake normals inside the coat.
    internal_m: f64,
    /// Fraction of the sample area covered by this lobe's flakes, c_j.
    coverage: f64,
    /// p̃_j(θ) on a uniform grid of θ ∈ [0, π/2]: the convolved normal density per sr.
    convolved_pdf: Vec<f64>,
}

/// A flake field over a square region of the sample plane, with an index by normal.
pub struct FlakeField {
    pub stats: FlakeStatistics,
    /// Half edge length of the covered square, metres.
    pub half_size_m: f64,
    flakes: Vec<Flake>,
    lobes: Vec<LobeFlakes>,
    sigma: f64,
    /// cos(KERNEL_CUTOFF_SIGMAS·σ).
    cos_cutoff: f64,
    kernel_norm: f64,
    /// `flakes` is sorted by spatial tile (TILES × TILES over the field), then by the bin
    /// of (n_x, n_y) on a BINS × BINS grid over [−1, 1]²; bin b is
    /// `flakes[bin_start[b]..bin_start[b + 1]]`.
    bin_start: Vec<u32>,
}

const BINS: usize = 96;
/// Spatial tiles per side: within a tile the near-field h' varies little, so a frame
/// visits only the flakes whose normals lie near each tile's own h'.
pub const TILES: usize = 8;
const PDF_STEPS: usize = 1024;
/// K is cut off at this many σ (K and p̃ alike, so the flake mean stays exact).
const KERNEL_CUTOFF_SIGMAS: f64 = 3.0;

impl FlakeField {
    /// Generates the flakes for a paint over a `size_m` square centred at the origin,
    /// deterministically from `seed`, with the paint's flake statistics or, without
    /// them, the defaults ([`Paint::simulated_flakes`]). `None` if the paint has no
    /// glitter lobes.
    pub fn generate(paint: &Paint, size_m: f64, seed: u64) -> Option<FlakeField> {
        let stats = paint.simulated_flakes()?;
        let glitter = paint.glitter_lobes();
        if glitter.is_empty() {
            return None;
        }
        let sigma = stats.glint_sigma_deg.to_radians();
        let kernel_norm = kernel_normalisation(sigma);
        let per_lobe = stats.coverage / glitter.len() as f64;
        let mut lobes: Vec<LobeFlakes> = glitter
            .iter()
            .map(|l| {
                let internal_m = l.m / stats.coat_ior;
                LobeFlakes {
                    lobe: *l,
                    internal_m,
                    coverage: per_lobe,
                    convolved_pdf: convolved_pdf_table(internal_m, sigma, kernel_norm),
                }
            })
            .collect();

        let [d0, d1] = stats.diameter_um.map(|d| d * 1e-6);
        let [z0, z1] = stats.depth_um.map(|d| d * 1e-6);
        // E[area] for diameters uniform in [d0, d1]: (π/4)·(d0² + d0·d1 + d1²)/3.
        let mean_area = PI / 4.0 * (d0 * d0 + d0 * d1 + d1 * d1) / 3.0;
        let per_lobe_count = (per_lobe * size_m * size_m / mean_area).round() as usize;
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xF1A4_E5F1_E1D5_0001);
        let h = size_m / 2.0;
        let mut flakes = Vec::with_capacity(per_lobe_count * lobes.len());
        for (j, lf) in lobes.iter().enumerate() {
            // Positions are jittered on a grid (one flake per cell: no clumping, and any
            // region holds the expected number of flakes). Then the flakes, taken in
            // Morton (Z-curve) order of their cells, get normals and diameters from
            // consecutive points of the R3 low-discrepancy sequence, so any compact region
            // holds a well-stratified sample of p_j and of the size distribution: its
            // mean matches the lobe far more closely than independent draws would.
            let cells = (per_lobe_count as f64).sqrt().round().max(1.0) as usize;
            let cell = size_m / cells as f64;
            let mut placed: Vec<(u64, [f32; 2], f32)> = (0..cells * cells)
                .map(|c| {
                    let (cx, cy) = (c % cells, c / cells);
                    let x = -h + (cx as f64 + rng.random::<f64>()) * cell;
                    let y = -h + (cy as f64 + rng.random::<f64>()) * cell;
                    let depth = z0 + (z1 - z0) * rng.random::<f64>();
                    let key = morton(cx as u64, cy as u64);
                    (key, [x as f32, y as f32], depth as f32)
                })
                .collect();
            placed.sort_unstable_by_key(|p| p.0);
            let offset: [f64; 3] = [rng.random(), rng.random(), rng.random()];
            for (k, (_, position, depth)) in placed.into_iter().enumerate() {
                let [u, v, w] = r3_point(k, offset);
                let d = d0 + (d1 - d0) * w;
                let area = (PI / 4.0 * d * d) as f32;
                // Beckmann sampling: tan²θ = −m² ln(1 − u), φ = 2πv; density p_j = D_std cos θ.
                let tan2 = -lf.internal_m * lf.internal_m * (1.0 - u).ln();
                let cos_t = 1.0 / (1.0 + tan2).sqrt();
                let sin_t = (1.0 - cos_t * cos_t).max(0.0).sqrt();
                let phi = 2.0 * PI * v;
                flakes.push(Flake {
                    position,
                    depth,
                    area,
                    normal: [
                        (sin_t * phi.cos()) as f32,
                        (sin_t * phi.sin()) as f32,
                        cos_t as f32,
                    ],
                    lobe: j as u8,
                });
            }
        }
        // c_j is the coverage actually realised (the grid rounds the count).
        for (j, lf) in lobes.iter_mut().enumerate() {
            let area: f64 = flakes
                .iter()
                .filter(|f| usize::from(f.lobe) == j)
                .map(|f| f64::from(f.area))
                .sum();
            lf.coverage = area / (size_m * size_m);
        }
        let (bin_start, flakes) = sort_by_tile_and_normal(flakes, h);
        Some(FlakeField {
            stats,
            half_size_m: h,
            flakes,
            lobes,
            sigma,
            cos_cutoff: (KERNEL_CUTOFF_SIGMAS * sigma).cos(),
            kernel_norm,
            bin_start,
        })
    }

    pub fn flakes(&self) -> &[Flake] {
        &self.flakes
    }

    /// The coat's refractive index.
    pub fn ior(&self) -> f64 {
        self.stats.coat_ior
    }

    /// Refracts an air direction (unit, z up) into the coat: the internal direction
    /// pointing back up, by Snell's law `sin θ' = sin θ / n`.
    pub fn refract_in(&self, omega: &Vector3<f64>) -> Vector3<f64> {
        let n = self.stats.coat_ior;
        let sin_t = (1.0 - omega.z * omega.z).max(0.0).sqrt();
        let sin_r = sin_t / n;
        let cos_r = (1.0 - sin_r * sin_r).sqrt();
        if sin_t < 1e-12 {
            return Vector3::z();
        }
        let s = sin_r / sin_t;
        Vector3::new(omega.x * s, omega.y * s, cos_r)
    }

    /// The flake's glitter BRDF value (intensity; χ not applied) for air directions ω_i,
    /// ω_o at the flake, per unit of flake-covered area. Zero outside the kernel.
    pub fn flake_brdf(&self, flake: &Flake, omega_i: &Vector3<f64>, omega_o: &Vector3<f64>) -> f64 {
        let h_int = (self.refract_in(omega_i) + self.refract_in(omega_o)).normalize();
        self.flake_brdf_internal(flake, &h_int, omega_i, omega_o)
    }

    /// [`Self::flake_brdf`] with the internal half vector h' already computed.
    pub fn flake_brdf_internal(
        &self,
        flake: &Flake,
        h_int: &Vector3<f64>,
        omega_i: &Vector3<f64>,
        omega_o: &Vector3<f64>,
    ) -> f64 {
        let n = Vector3::new(
            f64::from(flake.normal[0]),
            f64::from(flake.normal[1]),
            f64::from(flake.normal[2]),
        );
        let cos_a = n.dot(h_int).clamp(-1.0, 1.0);
        if cos_a < self.cos_cutoff {
            return 0.0;
        }
        let alpha = cos_a.acos();
        let lf = &self.lobes[usize::from(flake.lobe)];
        let k = (-alpha * alpha / (2.0 * self.sigma * self.sigma)).exp() / self.kernel_norm;
        let p = lookup(&lf.convolved_pdf, h_int.z.clamp(-1.0, 1.0).acos());
        if p <= 0.0 {
            return 0.0;
        }
        lf.lobe.eval(omega_i, omega_o) * k / (lf.coverage * p)
    }

    /// Calls `visit(flake)` for every flake whose normal may lie within the kernel of
    /// any internal half vector within `spread` radians of `h_int`.
    pub fn for_each_candidate(&self, h_int: &Vector3<f64>, spread: f64, mut visit: impl FnMut(&Flake)) {
        for tile in 0..TILES * TILES {
            self.for_each_candidate_in_tile(tile, h_int, spread, &mut visit);
        }
    }

    /// The square `([x0, x1], [y0, y1])` of spatial tile `tile` (0..TILES²).
    pub fn tile_bounds(&self, tile: usize) -> ([f64; 2], [f64; 2]) {
        let size = 2.0 * self.half_size_m / TILES as f64;
        let (tx, ty) = ((tile % TILES) as f64, (tile / TILES) as f64);
        let x0 = -self.half_size_m + tx * size;
        let y0 = -self.half_size_m + ty * size;
        ([x0, x0 + size], [y0, y0 + size])
    }

    /// [`Self::for_each_candidate`] restricted to the flakes of one spatial tile.
    pub fn for_each_candidate_in_tile(
        &self,
        tile: usize,
        h_int: &Vector3<f64>,
        spread: f64,
        visit: &mut impl FnMut(&Flake),
    ) {
        let reach = KERNEL_CUTOFF_SIGMAS * self.sigma + spread;
        let cos_reach = reach.min(PI).cos();
        // The chord length bounds the distance in the (n_x, n_y) projection.
        let r = 2.0 * (reach / 2.0).min(PI / 2.0).sin();
        let cell = 2.0 / BINS as f64;
        let range = |c: f64| {
            let lo = (((c - r) + 1.0) / cell).floor().max(0.0) as usize;
            let hi = ((((c + r) + 1.0) / cell).floor() as usize).min(BINS - 1);
            lo..=hi
        };
        let base = tile * BINS * BINS;
        for by in range(h_int.y) {
            let row = base + by * BINS;
            let xs = range(h_int.x);
            let (first, last) = (row + xs.start(), row + xs.end());
            for f in &self.flakes[self.bin_start[first] as usize..self.bin_start[last + 1] as usize] {
                let n = f.normal;
                let c = f64::from(n[0]) * h_int.x + f64::from(n[1]) * h_int.y + f64::from(n[2]) * h_int.z;
                if c >= cos_reach {
                    visit(f);
                }
            }
        }
    }

    /// The mean glitter intensity over the square `[x0, x1] × [y0, y1]` for distant light
    /// and view (the same ω_i, ω_o at every flake): Σ area·brdf / region area. Its
    /// expectation is `Σ_j lobe_j(ω_i, ω_o)`.
    pub fn region_mean(
        &self,
        x: [f64; 2],
        y: [f64; 2],
        omega_i: &Vector3<f64>,
        omega_o: &Vector3<f64>,
    ) -> f64 {
        let h_int = (self.refract_in(omega_i) + self.refract_in(omega_o)).normalize();
        let mut sum = 0.0;
        self.for_each_candidate(&h_int, 0.0, |f| {
            let (px, py) = (f64::from(f.position[0]), f64::from(f.position[1]));
            if px >= x[0] && px < x[1] && py >= y[0] && py < y[1] {
                sum += f64::from(f.area) * self.flake_brdf_internal(f, &h_int, omega_i, omega_o);
            }
        });
        sum / ((x[1] - x[0]) * (y[1] - y[0]))
    }
}

/// The k-th point of the 3D R-sequence (Roberts 2018): frac(offset + k·(1/g, 1/g², 1/g³)),
/// g the real root of x⁴ = x + 1.
fn r3_point(k: usize, offset: [f64; 3]) -> [f64; 3] {
    const G: f64 = 1.220_744_084_605_759_5;
    let k = k as f64;
    [
        (offset[0] + k / G).fract(),
        (offset[1] + k / (G * G)).fract(),
        (offset[2] + k / (G * G * G)).fract(),
    ]
}

/// Interleaves the bits of two 21-bit cell indices: the Z-order curve key.
fn morton(x: u64, y: u64) -> u64 {
    fn spread(v: u64) -> u64 {
        let mut v = v & 0x1F_FFFF;
        v = (v | v << 32) & 0x001F_0000_0000_FFFF;
        v = (v | v << 16) & 0x001F_0000_FF00_00FF;
        v = (v | v << 8) & 0x100F_00F0_0F00_F00F;
        v = (v | v << 4) & 0x10C3_0C30_C30C_30C3;
        (v | v << 2) & 0x1249_2492_4924_9249
    }
    spread(x) | spread(y) << 1
}

/// ∫ exp(−α²/2σ²) dω over the sphere, so that K integrates to 1.
fn kernel_normalisation(sigma: f64) -> f64 {
    let n = 20_000;
    let top = (KERNEL_CUTOFF_SIGMAS * sigma).min(PI);
    let da = top / n as f64;
    (0..n)
        .map(|k| {
            let a = (k as f64 + 0.5) * da;
            (-a * a / (2.0 * sigma * sigma)).exp() * a.sin() * 2.0 * PI * da
        })
        .sum()
}

/// p̃(θ) = ∫ K(h, n) p(n) dn for h at polar angle θ, with p(n) = D_AxF(n, m)·cos θ_n / π
/// (normalised over the hemisphere), by quadrature in polar coordinates around h.
fn convolved_pdf_table(m: f64, sigma: f64, kernel_norm: f64) -> Vec<f64> {
    let (na, nphi) = (48, 96);
    let top = KERNEL_CUTOFF_SIGMAS * sigma;
    (0..=PDF_STEPS)
        .map(|s| {
            let theta = s as f64 / PDF_STEPS as f64 * PI / 2.0;
            let h = Vector3::new(theta.sin(), 0.0, theta.cos());
            // An orthonormal frame (h, t, b).
            let t = Vector3::new(theta.cos(), 0.0, -theta.sin());
            let b = Vector3::y();
            let mut sum = 0.0;
            for ia in 0..na {
                let a = (ia as f64 + 0.5) / na as f64 * top;
                let k = (-a * a / (2.0 * sigma * sigma)).exp() / kernel_norm;
                let w = k * a.sin() * (top / na as f64) * (2.0 * PI / nphi as f64);
                for ip in 0..nphi {
                    let p = (ip as f64 + 0.5) / nphi as f64 * 2.0 * PI;
                    let n = h * a.cos() + (t * p.cos() + b * p.sin()) * a.sin();
                    if n.z > 0.0 {
                        sum += w * beckmann_d(n.z, m) * n.z / PI;
                    }
                }
            }
            sum
        })
        .collect()
}

fn lookup(table: &[f64], theta: f64) -> f64 {
    let x = (theta / (PI / 2.0)).clamp(0.0, 1.0) * PDF_STEPS as f64;
    let i = (x.floor() as usize).min(PDF_STEPS - 1);
    let f = x - i as f64;
    table[i] * (1.0 - f) + table[i + 1] * f
}

fn bin_of(f: &Flake, half_size: f64) -> usize {
    let cell = |c: f32| ((((c + 1.0) / 2.0) * BINS as f32) as usize).min(BINS - 1);
    let tile = |p: f32| ((((f64::from(p) / half_size) + 1.0) / 2.0 * TILES as f64) as usize).min(TILES - 1);
    let t = tile(f.position[1]) * TILES + tile(f.position[0]);
    (t * BINS + cell(f.normal[1])) * BINS + cell(f.normal[0])
}

/// Sorts flakes by (tile, normal bin) and returns the bin starts.
fn sort_by_tile_and_normal(mut flakes: Vec<Flake>, half_size: f64) -> (Vec<u32>, Vec<Flake>) {
    let n_bins = TILES * TILES * BINS * BINS;
    // A stable sort keeps generation order within a bin: deterministic.
    flakes.sort_by_key(|f| bin_of(f, half_size));
    let mut start = vec![0u32; n_bins + 1];
    for f in &flakes {
        start[bin_of(f, half_size) + 1] += 1;
    }
    for b in 1..start.len() {
        start[b] += start[b - 1];
    }
    (start, flakes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::direction_from_spherical;

    #[test]
    fn convolved_density_integrates_to_one() {
        let sigma = 2.5f64.to_radians();
        let norm = kernel_normalisation(sigma);
        for m in [0.1, 0.5, 0.9] {
            let t = convolved_pdf_table(m, sigma, norm);
            let total: f64 = (0..PDF_STEPS)
                .map(|s| {
                    let th = (s as f64 + 0.5) / PDF_STEPS as f64 * PI / 2.0;
                    lookup(&t, th) * th.sin() * 2.0 * PI * (PI / 2.0 / PDF_STEPS as f64)
                })
                .sum();
            // Mass leaks below the horizon only for wide lobes, by a fraction of σ.
            assert!((total - 1.0).abs() < 0.01, "m = {m}: {total}");
        }
    }

    #[test]
    fn refraction_obeys_snell() {
        let paint = Paint::preset("silver-metallic").unwrap();
        let field = FlakeField::generate(&paint, 0.004, 1).unwrap();
        let w = direction_from_spherical(60.0, 30.0).into_inner();
        let r = field.refract_in(&w);
        let sin_r = (1.0 - r.z * r.z).sqrt();
        assert!((sin_r * 1.5 - 60f64.to_radians().sin()).abs() < 1e-12);
        assert!((r.norm() - 1.0).abs() < 1e-12);
        assert!(
            (r.y / r.x - w.y / w.x).abs() < 1e-12,
            "stays in the plane of incidence"
        );
    }

    #[test]
    fn candidates_include_every_contributing_flake() {
        let paint = Paint::preset("green-blue-flip-flop").unwrap();
        let field = FlakeField::generate(&paint, 0.006, 3).unwrap();
        let wi = direction_from_spherical(40.0, 10.0).into_inner();
        let wo = direction_from_spherical(20.0, -120.0).into_inner();
        let h = (field.refract_in(&wi) + field.refract_in(&wo)).normalize();
        let mut via_index = 0.0;
        field.for_each_candidate(&h, 0.0, |f| {
            via_index += f64::from(f.area) * field.flake_brdf(f, &wi, &wo)
        });
        let brute: f64 = field
            .flakes()
            .iter()
            .map(|f| f64::from(f.area) * field.flake_brdf(f, &wi, &wo))
            .sum();
        assert!(brute > 0.0);
        assert!(
            (via_index - brute).abs() < 1e-12 * brute,
            "{via_index} vs {brute}"
        );
    }
}
