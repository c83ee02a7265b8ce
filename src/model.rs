//! The reflectance model of the paper, shared by the simulator, the fit and the renderer.
//!
//! - [`CookTorranceLobe`]: one lobe of eq. 1, with Beckmann D in the X-Rite AxF car-paint
//!   form, Cook–Torrance G and Schlick F.
//! - [`ColourTable`]: χ of eq. 5–6, the angle-dependent scaled colour (mean of RGB = 1):
//!   an analytic flip-flop, or a measured table ([`ChiTable`]) in a file beside the paint.
//! - [`Paint`]: k_d, K lobes (the last is the uncoloured clear-coat gloss) and χ: eq. 6.
//!   Paint files are TOML; the presets carry the paper's Table 1.
//! - [`FlakeStatistics`]: how the simulator realises the glitter lobes as flakes.

use std::f64::consts::PI;
use std::path::{Path, PathBuf};

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::rig::toml_file::{Locator, line_col_suffix};

/// The paint file format version this build reads and writes.
pub const PAINT_FORMAT_VERSION: u32 = 1;

/// Most lobes a paint may have: the paper fits up to 3 (its Table 1 has 3 glitter lobes
/// and the gloss) and AxF CPA2 fixes 3; 8 leaves room to experiment while bounding the
/// fit's parameters, and keeps lobe indices small (the simulator's flakes store one in
/// a byte).
pub const MAX_LOBES: usize = 8;

/// Smallest flake diameter, µm: car-paint aluminium flakes are 5–50 µm. The simulator
/// places coverage·(sample area)/(mean flake area) flakes, so this bounds their number:
/// at most 5·10⁴ per mm², 2·10⁸ (6 GiB) on a fully covered 6.5 cm sample.
pub const MIN_FLAKE_DIAMETER_UM: f64 = 5.0;

/// Largest flake diameter, µm (flakes far larger than 50 µm are not car paint).
pub const MAX_FLAKE_DIAMETER_UM: f64 = 1000.0;

/// Deepest flake under the coat surface, µm (clear coats are about 40 µm thick).
pub const MAX_FLAKE_DEPTH_UM: f64 = 1000.0;

/// Most nodes of a χ table along each axis: θ_h and θ_d span 0–90°, so 1024 nodes is a
/// step below 0.1°.
pub const MAX_CHI_NODES: usize = 1024;

/// Beckmann distribution in the AxF CPA2 form, `D(θh) = exp(−tan²θh / m²) / (m² cos⁴θh)`:
/// no 1/π, so `∫ D cos θh dω = π`. `cos_h` is n·h.
pub fn beckmann_d(cos_h: f64, m: f64) -> f64 {
    if cos_h <= 0.0 {
        return 0.0;
    }
    let c2 = cos_h * cos_h;
    let tan2 = (1.0 - c2) / c2;
    let m2 = m * m;
    (-tan2 / m2).exp() / (m2 * c2 * c2)
}

/// Pdf (per sr of h) of a half vector sampled in proportion to eq. 1's Beckmann term,
/// `p_h(h) = D(θh)·cos θh / π` (normalised because `∫ D cos θh dω_h = π`).
pub fn beckmann_h_pdf(cos_h: f64, m: f64) -> f64 {
    beckmann_d(cos_h, m) * cos_h.max(0.0) / PI
}

/// Draws h with pdf [`beckmann_h_pdf`] from `u ∈ [0, 1)²`, in the sample frame (z = normal):
/// inverting the CDF of `p_h` gives `tan²θh = −m² ln(1 − u₀)` and `φ = 2π u₁`.
pub fn sample_beckmann_h(m: f64, u: [f64; 2]) -> Vector3<f64> {
    let tan2 = -m * m * (1.0 - u[0]).max(f64::MIN_POSITIVE).ln();
    let cos_t = 1.0 / (1.0 + tan2).sqrt();
    let sin_t = (1.0 - cos_t * cos_t).max(0.0).sqrt();
    let phi = 2.0 * PI * u[1];
    Vector3::new(sin_t * phi.cos(), sin_t * phi.sin(), cos_t)
}

/// Mirror of `omega_o` about `h`: `ω_i = 2(ω_o·h)h − ω_o`.
pub fn reflect(omega_o: &Vector3<f64>, h: &Vector3<f64>) -> Vector3<f64> {
    2.0 * omega_o.dot(h) * h - omega_o
}

/// Pdf (per sr) of the cosine-weighted hemisphere, `cos θ / π`: the sampling density of
/// eq. 1's diffuse term k_d/π.
pub fn cosine_pdf(omega: &Vector3<f64>) -> f64 {
    omega.z.max(0.0) / PI
}

/// Draws a direction with pdf [`cosine_pdf`] from `u ∈ [0, 1)²` (Malley: a uniform disc
/// point lifted to the hemisphere).
pub fn sample_cosine(u: [f64; 2]) -> Vector3<f64> {
    let r = u[0].sqrt();
    let phi = 2.0 * PI * u[1];
    Vector3::new(r * phi.cos(), r * phi.sin(), (1.0 - u[0]).max(0.0).sqrt())
}

/// Cook–Torrance geometric attenuation `G = min(1, 2(n·h)(n·v)/(v·h), 2(n·h)(n·l)/(v·h))`.
pub fn cook_torrance_g(n_h: f64, n_v: f64, n_l: f64, v_h: f64) -> f64 {
    if v_h <= 0.0 {
        return 0.0;
    }
    (2.0 * n_h * n_v.min(n_l) / v_h).min(1.0)
}

/// Schlick's Fresnel approximation `F = F0 + (1 − F0)(1 − v·h)⁵`.
pub fn schlick_f(f0: f64, v_h: f64) -> f64 {
    f0 + (1.0 - f0) * (1.0 - v_h.clamp(0.0, 1.0)).powi(5)
}

/// One Cook–Torrance lobe of eq. 1: `(k_s/π)·F·D·G / (cos θi cos θo)`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CookTorranceLobe {
    /// Specular coefficient k_s.
    pub k_s: f64,
    /// Beckmann roughness m.
    pub m: f64,
    /// Fresnel reflectance at normal incidence F0.
    pub f0: f64,
}

impl CookTorranceLobe {
    /// The lobe's BRDF value for unit directions in the sample frame (z = normal).
    pub fn eval(&self, omega_i: &Vector3<f64>, omega_o: &Vector3<f64>) -> f64 {
        let (n_l, n_v) = (omega_i.z, omega_o.z);
        if n_l <= 0.0 || n_v <= 0.0 {
            return 0.0;
        }
        let h = (omega_i + omega_o).normalize();
        let (n_h, v_h) = (h.z, omega_o.dot(&h));
        let d = beckmann_d(n_h, self.m);
        let g = cook_torrance_g(n_h, n_v, n_l, v_h);
        let f = schlick_f(self.f0, v_h);
        self.k_s / PI * f * d * g / (n_l * n_v)
    }
}

/// Eq. 1's lobe factored into what depends on the directions only and what on (k_s, m,
/// F0): `lobe = k_s·(F0 + (1 − F0)·s₅)·exp(−tan²θh / m²)/m² · a`, with
/// `a = G / (π·cos⁴θh·cos θi·cos θo)` and `s₅ = (1 − v·h)⁵`. The same value as
/// [`CookTorranceLobe::eval`], for evaluating many lobes (and their derivatives) on fixed
/// directions.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LobeGeometry {
    /// tan²θh.
    pub tan2: f64,
    /// (1 − v·h)⁵ of Schlick's F.
    pub s5: f64,
    /// `G / (π·cos⁴θh·cos θi·cos θo)`; 0 where the lobe vanishes.
    pub a: f64,
}

impl LobeGeometry {
    pub fn new(omega_i: &Vector3<f64>, omega_o: &Vector3<f64>) -> LobeGeometry {
        let (n_l, n_v) = (omega_i.z, omega_o.z);
        if n_l <= 0.0 || n_v <= 0.0 {
            return LobeGeometry::default();
        }
        let h = (omega_i + omega_o).normalize();
        let (n_h, v_h) = (h.z, omega_o.dot(&h));
        if n_h <= 0.0 || v_h <= 0.0 {
            return LobeGeometry::default();
        }
        let c2 = n_h * n_h;
        let g = cook_torrance_g(n_h, n_v, n_l, v_h);
        LobeGeometry {
            tan2: (1.0 - c2) / c2,
            s5: (1.0 - v_h.clamp(0.0, 1.0)).powi(5),
            a: g / (PI * c2 * c2 * n_l * n_v),
        }
    }

    /// The lobe's value (eq. 1).
    pub fn eval(&self, lobe: &CookTorranceLobe) -> f64 {
        let m2 = lobe.m * lobe.m;
        lobe.k_s * (lobe.f0 + (1.0 - lobe.f0) * self.s5) * (-self.tan2 / m2).exp() / m2 * self.a
    }

    /// The value and its derivatives `[∂/∂ln k_s, ∂/∂ln m, ∂/∂F0]`: `lobe`,
    /// `lobe·(2 tan²θh/m² − 2)` and `k_s·(1 − s₅)·exp(−tan²θh/m²)/m²·a`.
    pub fn eval_with_gradient(&self, lobe: &CookTorranceLobe) -> (f64, [f64; 3]) {
        let m2 = lobe.m * lobe.m;
        let q = lobe.k_s * (-self.tan2 / m2).exp() / m2 * self.a;
        let v = q * (lobe.f0 + (1.0 - lobe.f0) * self.s5);
        (v, [v, v * (2.0 * self.tan2 / m2 - 2.0), q * (1.0 - self.s5)])
    }
}

impl CookTorranceLobe {
    /// Draws ω_i for the lobe: h from [`sample_beckmann_h`], then ω_i = mirror of ω_o.
    /// The result can lie below the horizon (the lobe is zero there).
    pub fn sample_omega_i(&self, omega_o: &Vector3<f64>, u: [f64; 2]) -> Vector3<f64> {
        reflect(omega_o, &sample_beckmann_h(self.m, u))
    }

    /// Pdf (per sr of ω_i) of [`Self::sample_omega_i`]: `p_h(h) / (4 |ω_o·h|)` with
    /// `h = (ω_i + ω_o)/|ω_i + ω_o|` taken in the upper hemisphere. Integrates to 1 over the
    /// sphere of ω_i.
    pub fn pdf_omega_i(&self, omega_o: &Vector3<f64>, omega_i: &Vector3<f64>) -> f64 {
        let sum = omega_i + omega_o;
        let norm = sum.norm();
        if norm < 1e-12 {
            return 0.0;
        }
        let mut h = sum / norm;
        if h.z < 0.0 {
            h = -h;
        }
        let o_h = omega_o.dot(&h).abs();
        if o_h < 1e-12 {
            return 0.0;
        }
        beckmann_h_pdf(h.z, self.m) / (4.0 * o_h)
    }
}

/// χ(ω_i, ω_o): the scaled colour of eq. 5, each value with mean(R, G, B) = 1.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum ColourTable {
    /// A smooth flip-flop: the colour blends from `face_rgb` at θ_H = 0 to `flop_rgb` at
    /// θ_H ≥ `flop_theta_h_deg` (smoothstep). Equal colours give an angle-free colour.
    FlipFlop {
        face_rgb: [f64; 3],
        flop_rgb: [f64; 3],
        flop_theta_h_deg: f64,
    },
    /// A measured table in the file `file` (relative to the paint file's directory),
    /// read when the paint is loaded.
    Tabulated {
        file: String,
        #[serde(skip)]
        table: ChiTable,
    },
}

/// The chi table file format version this build reads and writes.
pub const CHI_TABLE_FORMAT_VERSION: u32 = 1;

/// χ tabulated over (θ_h, θ_d): θ_h the angle of the half vector h to the normal, θ_d the
/// angle between ω_i and h (Rusinkiewicz's half/difference angles, the 2D index of the
/// AxF colour table). Node (a, b) sits at `(a·step_h, b·step_d)` degrees and holds a
/// mean-1 RGB; between nodes χ is bilinear (continuous), beyond the grid it is clamped.
/// Rows are θ_h, so `rgb[a·n_d + b]`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChiTable {
    pub format_version: u32,
    pub theta_h_step_deg: f64,
    pub theta_d_step_deg: f64,
    pub n_h: usize,
    pub n_d: usize,
    pub rgb: Vec<[f64; 3]>,
    /// Data samples that informed each node (0: filled from a neighbour).
    #[serde(default)]
    pub samples: Vec<u32>,
}

impl ChiTable {
    /// (θ_h, θ_d) in degrees of a direction pair.
    pub fn angles_deg(omega_i: &Vector3<f64>, omega_o: &Vector3<f64>) -> (f64, f64) {
        let h = (omega_i + omega_o).normalize();
        let theta_h = h.z.clamp(-1.0, 1.0).acos().to_degrees();
        let theta_d = omega_i.normalize().dot(&h).clamp(-1.0, 1.0).acos().to_degrees();
        (theta_h, theta_d)
    }

    /// Bilinear lookup at (θ_h, θ_d) in degrees, renormalised to mean 1.
    pub fn lookup(&self, theta_h_deg: f64, theta_d_deg: f64) -> [f64; 3] {
        if self.n_h == 0 || self.n_d == 0 || self.rgb.len() != self.n_h * self.n_d {
            return [1.0; 3];
        }
        let coord = |t: f64, step: f64, n: usize| {
            let x = (t / step).clamp(0.0, (n - 1) as f64);
            let i = (x.floor() as usize).min(n.saturating_sub(2));
            (i, if n > 1 { x - i as f64 } else { 0.0 })
        };
        let (a, ta) = coord(theta_h_deg, self.theta_h_step_deg, self.n_h);
        let (b, tb) = coord(theta_d_deg, self.theta_d_step_deg, self.n_d);
        let at = |i: usize, j: usize| self.rgb[i.min(self.n_h - 1) * self.n_d + j.min(self.n_d - 1)];
        let (c00, c10, c01, c11) = (at(a, b), at(a + 1, b), at(a, b + 1), at(a + 1, b + 1));
        normalise_mean(std::array::from_fn(|k| {
            (1.0 - ta) * (1.0 - tb) * c00[k]
                + ta * (1.0 - tb) * c10[k]
                + (1.0 - ta) * tb * c01[k]
                + ta * tb * c11[k]
        }))
    }

    /// Structural problems, if any.
    pub fn validate(&self) -> Result<(), String> {
        if self.format_version != CHI_TABLE_FORMAT_VERSION {
            return Err(format!(
                "chi table version {} is not supported",
                self.format_version
            ));
        }
        if self.n_h > MAX_CHI_NODES || self.n_d > MAX_CHI_NODES {
            return Err(format!(
                "{}×{} grid exceeds the limit of {MAX_CHI_NODES} nodes per axis",
                self.n_h, self.n_d
            ));
        }
        if self.n_h == 0 || self.n_d == 0 || self.rgb.len() != self.n_h * self.n_d {
            return Err(format!(
                "{}×{} grid but {} colours",
                self.n_h,
                self.n_d,
                self.rgb.len()
            ));
        }
        if !(self.theta_h_step_deg > 0.0
            && self.theta_d_step_deg > 0.0
            && self.theta_h_step_deg.is_finite()
            && self.theta_d_step_deg.is_finite())
        {
            return Err("grid steps must be finite and > 0".into());
        }
        if self
            .rgb
            .iter()
            .any(|c| c.iter().any(|v| !(*v >= 0.0 && v.is_finite())) || intensity(*c) <= 0.0)
        {
            return Err("colours must be finite, non-negative and not black".into());
        }
        Ok(())
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a chi table serialises to TOML")
    }

    /// Reads and validates a chi table file; the error names the file.
    pub fn load(path: &Path) -> Result<ChiTable, String> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| format!("{}: cannot read chi table: {e}", path.display()))?;
        let table: ChiTable =
            toml::from_str(&text).map_err(|e| format!("{}: {}", path.display(), e.message().trim()))?;
        table.validate().map_err(|m| format!("{}: {m}", path.display()))?;
        Ok(table)
    }
}

impl ColourTable {
    /// A constant colour.
    pub fn constant(rgb: [f64; 3]) -> ColourTable {
        ColourTable::FlipFlop {
            face_rgb: rgb,
            flop_rgb: rgb,
            flop_theta_h_deg: 90.0,
        }
    }

    /// χ for unit directions in the sample frame.
    pub fn chi(&self, omega_i: &Vector3<f64>, omega_o: &Vector3<f64>) -> [f64; 3] {
        match self {
            ColourTable::FlipFlop {
                face_rgb,
                flop_rgb,
                flop_theta_h_deg,
            } => {
                let h = (omega_i + omega_o).normalize();
                let theta_h = h.z.clamp(-1.0, 1.0).acos();
                let t = (theta_h / flop_theta_h_deg.to_radians()).clamp(0.0, 1.0);
                let s = t * t * (3.0 - 2.0 * t);
                let c: [f64; 3] = std::array::from_fn(|k| face_rgb[k] + s * (flop_rgb[k] - face_rgb[k]));
                normalise_mean(c)
            }
            ColourTable::Tabulated { table, .. } => {
                let (theta_h, theta_d) = ChiTable::angles_deg(omega_i, omega_o);
                table.lookup(theta_h, theta_d)
            }
        }
    }
}

/// Scales an RGB triple to mean 1 (eq. 5 with I = (R+G+B)/3, eq. 4).
pub fn normalise_mean(c: [f64; 3]) -> [f64; 3] {
    let i = (c[0] + c[1] + c[2]) / 3.0;
    if i <= 0.0 {
        return [1.0; 3];
    }
    c.map(|v| v / i)
}

/// Intensity of eq. 4: `I = (R + G + B)/3`.
pub fn intensity(rgb: [f64; 3]) -> f64 {
    (rgb[0] + rgb[1] + rgb[2]) / 3.0
}

/// How the simulator realises the glitter lobes (all lobes but the last) as flakes under
/// the clear coat. The flakes' spatial mean equals the glitter lobes by construction.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlakeStatistics {
    /// Fraction of the sample area covered by flakes (0–1): the flake density.
    pub coverage: f64,
    /// Flake diameters are uniform in this range, micrometres.
    pub diameter_um: [f64; 2],
    /// Flake depths under the coat surface are uniform in this range, micrometres.
    pub depth_um: [f64; 2],
    /// Refractive index of the clear coat.
    pub coat_ior: f64,
    /// Angular width (Gaussian σ) of one flake's reflection, degrees.
    pub glint_sigma_deg: f64,
}

impl Default for FlakeStatistics {
    /// The flakes the simulator realises a paint's glitter lobes with when the paint has
    /// no `[flakes]` (a fitted paint never has): the presets' flakes, 10–50 µm across at
    /// 5–40 µm under a coat of index 1.5, glinting with σ = 3°, covering 12 % of the
    /// sample (the middle preset; the presets span 7–30 %). The flakes' mean is the
    /// glitter lobes whatever these are; they set only the glitter's pattern.
    fn default() -> Self {
        FlakeStatistics {
            coverage: 0.12,
            diameter_um: [10.0, 50.0],
            depth_um: [5.0, 40.0],
            coat_ior: 1.5,
            glint_sigma_deg: 3.0,
        }
    }
}

/// A homogeneous car-paint BRDF (eq. 6), optionally with flake statistics for the simulator.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Paint {
    pub format_version: u32,
    pub name: String,
    /// Diffuse intensity k_d.
    pub k_d: f64,
    /// K lobes; the last is the clear-coat gloss, which χ does not colour.
    pub lobes: Vec<CookTorranceLobe>,
    pub chi: ColourTable,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub flakes: Option<FlakeStatistics>,
}

/// A paint file that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum PaintError {
    #[error("{}: cannot read paint file: {source}", path.display())]
    Read { path: PathBuf, source: std::io::Error },
    #[error("{}:{line}:{column}: {message}", path.display())]
    Parse {
        path: PathBuf,
        line: usize,
        column: usize,
        message: String,
    },
    #[error("{}{}: {field}: {message}", path.display(), line_col_suffix(*at))]
    Invalid {
        path: PathBuf,
        /// 1-based (line, column) of the field's key, where the text has it.
        at: Option<(usize, usize)>,
        field: String,
        message: String,
    },
    #[error("unknown paint {name:?}: not a file, and not a preset ({})", Paint::PRESETS.join(", "))]
    Unknown { name: String },
}

impl Paint {
    /// Names of the built-in paints (the paper's Table 1).
    pub const PRESETS: [&'static str; 3] = ["green-blue-flip-flop", "silver-metallic", "specular-blue"];

    /// The intensity part of eq. 6 without χ: `k_d/π + Σ_{i<K} lobe_i`.
    pub fn coloured_intensity(&self, omega_i: &Vector3<f64>, omega_o: &Vector3<f64>) -> f64 {
        self.k_d / PI + self.glitter_intensity(omega_i, omega_o)
    }

    /// The glitter lobes, all but the last: `Σ_{i<K} lobe_i`.
    pub fn glitter_intensity(&self, omega_i: &Vector3<f64>, omega_o: &Vector3<f64>) -> f64 {
        self.glitter_lobes()
            .iter()
            .map(|l| l.eval(omega_i, omega_o))
            .sum()
    }

    pub fn glitter_lobes(&self) -> &[CookTorranceLobe] {
        &self.lobes[..self.lobes.len().saturating_sub(1)]
    }

    /// The flakes the simulator realises the glitter lobes with: the paint's own, else
    /// the defaults ([`FlakeStatistics::default`]); `None` for a paint without glitter
    /// lobes, which has nothing for flakes to show.
    pub fn simulated_flakes(&self) -> Option<FlakeStatistics> {
        if self.glitter_lobes().is_empty() {
            return None;
        }
        Some(self.flakes.clone().unwrap_or_default())
    }

    /// The paint as the simulator renders it: `flakes` is [`Paint::simulated_flakes`].
    /// The simulator's truth holds this, so it says which flakes were rendered.
    pub fn as_simulated(&self) -> Paint {
        Paint {
            flakes: self.simulated_flakes(),
            ..self.clone()
        }
    }

    /// The clear-coat gloss lobe, the last one.
    pub fn gloss_lobe(&self) -> Option<&CookTorranceLobe> {
        self.lobes.last()
    }

    /// Eq. 1: the full intensity BRDF `k_d/π + Σ_i lobe_i`.
    pub fn eval_intensity(&self, omega_i: &Vector3<f64>, omega_o: &Vector3<f64>) -> f64 {
        self.k_d / PI + self.lobes.iter().map(|l| l.eval(omega_i, omega_o)).sum::<f64>()
    }

    /// Eq. 6: `M_X = χ·(k_d/π + Σ_{i<K} lobe_i) + lobe_K`, per RGB channel.
    pub fn eval_rgb(&self, omega_i: &Vector3<f64>, omega_o: &Vector3<f64>) -> [f64; 3] {
        if omega_i.z <= 0.0 || omega_o.z <= 0.0 {
            return [0.0; 3];
        }
        let chi = self.chi.chi(omega_i, omega_o);
        let coloured = self.coloured_intensity(omega_i, omega_o);
        let gloss = self.gloss_lobe().map_or(0.0, |l| l.eval(omega_i, omega_o));
        chi.map(|c| c * coloured + gloss)
    }

    /// A preset by name, with the parameters of the paper's Table 1.
    pub fn preset(name: &str) -> Option<Paint> {
        let lobe = |k_s, m, f0| CookTorranceLobe { k_s, m, f0 };
        let flakes = |coverage| {
            Some(FlakeStatistics {
                coverage,
                ..FlakeStatistics::default()
            })
        };
        let paint = match name {
            "green-blue-flip-flop" => Paint {
                format_version: PAINT_FORMAT_VERSION,
                name: name.into(),
                k_d: 0.0201372,
                lobes: vec![
                    lobe(0.140216, 0.851337, 0.115703),
                    lobe(0.0993458, 0.248163, 0.172867),
                    lobe(0.145249, 0.142194, 0.285121),
                    lobe(0.15, 0.003, 0.0851148),
                ],
                chi: ColourTable::FlipFlop {
                    face_rgb: [0.55, 1.45, 1.0],
                    flop_rgb: [0.45, 0.9, 1.65],
                    flop_theta_h_deg: 35.0,
                },
                flakes: flakes(0.12),
            },
            "silver-metallic" => Paint {
                format_version: PAINT_FORMAT_VERSION,
                name: name.into(),
                k_d: 0.0717947,
                lobes: vec![
                    lobe(0.167496, 1.29319, 0.442487),
                    lobe(0.226424, 0.453529, 0.558767),
                    lobe(0.290604, 0.227447, 0.807962),
                    lobe(0.2, 0.002, 0.0942766),
                ],
                chi: ColourTable::FlipFlop {
                    face_rgb: [0.99, 1.0, 1.01],
                    flop_rgb: [0.98, 1.0, 1.03],
                    flop_theta_h_deg: 45.0,
                },
                flakes: flakes(0.30),
            },
            "specular-blue" => Paint {
                format_version: PAINT_FORMAT_VERSION,
                name: name.into(),
                k_d: 0.038105,
                lobes: vec![
                    lobe(0.0435869, 1.04887, 0.120618),
                    lobe(0.0834049, 0.215455, 0.108905),
                    lobe(0.030003, 0.00282852, 0.0351793),
                ],
                chi: ColourTable::FlipFlop {
                    face_rgb: [0.35, 0.75, 1.9],
                    flop_rgb: [0.33, 0.72, 1.95],
                    flop_theta_h_deg: 45.0,
                },
                flakes: flakes(0.07),
            },
            _ => return None,
        };
        Some(paint)
    }

    /// A preset name or a paint file path.
    pub fn resolve(name_or_path: &str) -> Result<Paint, PaintError> {
        if let Some(p) = Paint::preset(name_or_path) {
            return Ok(p);
        }
        let path = Path::new(name_or_path);
        if path.exists() {
            return Paint::load(path);
        }
        Err(PaintError::Unknown {
            name: name_or_path.into(),
        })
    }

    /// Reads and validates a paint file.
    pub fn load(path: &Path) -> Result<Paint, PaintError> {
        let text = std::fs::read_to_string(path).map_err(|source| PaintError::Read {
            path: path.into(),
            source,
        })?;
        Paint::from_toml(&text, path)
    }

    /// Parses and validates paint TOML; `path` names the source in errors.
    pub fn from_toml(text: &str, path: &Path) -> Result<Paint, PaintError> {
        let paint: Paint = toml::from_str(text).map_err(|e| {
            let offset = e.span().map(|s| s.start).unwrap_or(0);
            let (line, column) = Locator::new(text).line_col(offset);
            PaintError::Parse {
                path: path.into(),
                line,
                column,
                message: e.message().trim().into(),
            }
        })?;
        let mut paint = paint;
        if let ColourTable::Tabulated { file, table } = &mut paint.chi {
            let table_path = path.parent().unwrap_or(Path::new("")).join(&*file);
            *table = ChiTable::load(&table_path).map_err(|message| PaintError::Invalid {
                path: path.into(),
                at: Locator::new(text).locate_at("chi.file"),
                field: "chi.file".into(),
                message,
            })?;
        }
        paint.validate().map_err(|(field, message)| PaintError::Invalid {
            path: path.into(),
            at: Locator::new(text).locate_at(&field),
            field,
            message,
        })?;
        Ok(paint)
    }

    /// Physical plausibility: the conditions the fit's penalty P(X) (eq. 8) also enforces.
    pub fn validate(&self) -> Result<(), (String, String)> {
        let err = |f: &str, m: String| Err((f.to_string(), m));
        if self.format_version != PAINT_FORMAT_VERSION {
            return err(
                "format_version",
                format!("version {} is not supported", self.format_version),
            );
        }
        if !(self.k_d >= 0.0 && self.k_d.is_finite()) {
            return err("k_d", format!("must be ≥ 0, got {}", self.k_d));
        }
        if self.lobes.is_empty() {
            return err(
                "lobes",
                "at least one lobe (the clear-coat gloss) is required".into(),
            );
        }
        if self.lobes.len() > MAX_LOBES {
            return err(
                "lobes",
                format!("{} lobes exceed the limit of {MAX_LOBES}", self.lobes.len()),
            );
        }
        for (i, l) in self.lobes.iter().enumerate() {
            if !(l.k_s >= 0.0 && l.k_s.is_finite()) {
                return err(&format!("lobes[{i}].k_s"), format!("must be ≥ 0, got {}", l.k_s));
            }
            if !(l.m > 0.0 && l.m.is_finite()) {
                return err(&format!("lobes[{i}].m"), format!("must be > 0, got {}", l.m));
            }
            if !(0.0..=1.0).contains(&l.f0) {
                return err(
                    &format!("lobes[{i}].f0"),
                    format!("must lie in [0, 1], got {}", l.f0),
                );
            }
        }
        let (face_rgb, flop_rgb, flop_theta_h_deg) = match &self.chi {
            ColourTable::FlipFlop {
                face_rgb,
                flop_rgb,
                flop_theta_h_deg,
            } => (face_rgb, flop_rgb, flop_theta_h_deg),
            ColourTable::Tabulated { table, .. } => {
                table.validate().map_err(|m| ("chi.file".to_string(), m))?;
                (&[1.0; 3], &[1.0; 3], &90.0)
            }
        };
        if face_rgb
            .iter()
            .chain(flop_rgb)
            .any(|c| !(*c >= 0.0 && c.is_finite()))
            || intensity(*face_rgb) <= 0.0
            || intensity(*flop_rgb) <= 0.0
        {
            return err("chi", "colours must be non-negative and not black".into());
        }
        if !(*flop_theta_h_deg > 0.0 && flop_theta_h_deg.is_finite()) {
            return err("chi.flop_theta_h_deg", "must be finite and > 0".into());
        }
        if let Some(f) = &self.flakes {
            if !(f.coverage > 0.0 && f.coverage < 1.0) {
                return err(
                    "flakes.coverage",
                    format!("must lie in (0, 1), got {}", f.coverage),
                );
            }
            let [d0, d1] = f.diameter_um;
            if !(MIN_FLAKE_DIAMETER_UM <= d0 && d0 <= d1 && d1 <= MAX_FLAKE_DIAMETER_UM) {
                return err(
                    "flakes.diameter_um",
                    format!(
                        "must be [min, max] with {MIN_FLAKE_DIAMETER_UM} ≤ min ≤ max ≤ {MAX_FLAKE_DIAMETER_UM} µm, got {:?}",
                        f.diameter_um
                    ),
                );
            }
            let [z0, z1] = f.depth_um;
            if !(0.0 <= z0 && z0 <= z1 && z1 <= MAX_FLAKE_DEPTH_UM) {
                return err(
                    "flakes.depth_um",
                    format!(
                        "must be [min, max] with 0 ≤ min ≤ max ≤ {MAX_FLAKE_DEPTH_UM} µm, got {:?}",
                        f.depth_um
                    ),
                );
            }
            if !(f.coat_ior >= 1.0 && f.coat_ior < 3.0) {
                return err(
                    "flakes.coat_ior",
                    format!("must lie in [1, 3), got {}", f.coat_ior),
                );
            }
            if !(f.glint_sigma_deg > 0.0 && f.glint_sigma_deg < 20.0) {
                return err("flakes.glint_sigma_deg", "must lie in (0°, 20°)".into());
            }
        }
        Ok(())
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a paint serialises to TOML")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::direction_from_spherical;

    /// ∫ D_AxF(h) cos θh dω_h = π, by quadrature over the hemisphere of h.
    #[test]
    fn beckmann_axf_form_integrates_to_pi() {
        for m in [0.05, 0.2, 0.85, 1.29] {
            let n = 4000;
            let mut sum = 0.0;
            for k in 0..n {
                let t = (k as f64 + 0.5) / n as f64 * PI / 2.0;
                sum += beckmann_d(t.cos(), m) * t.cos() * t.sin() * 2.0 * PI * (PI / 2.0 / n as f64);
            }
            assert!((sum - PI).abs() < 1e-3 * PI, "m = {m}: {sum}");
        }
    }

    #[test]
    fn lobe_is_reciprocal_and_peaks_at_the_mirror_direction() {
        let lobe = CookTorranceLobe {
            k_s: 0.1,
            m: 0.2,
            f0: 0.1,
        };
        let wi = direction_from_spherical(35.0, 20.0).into_inner();
        let wo = direction_from_spherical(50.0, -140.0).into_inner();
        assert!((lobe.eval(&wi, &wo) - lobe.eval(&wo, &wi)).abs() < 1e-12);
        let mirror = direction_from_spherical(35.0, -160.0).into_inner();
        let off = direction_from_spherical(45.0, -160.0).into_inner();
        assert!(lobe.eval(&wi, &mirror) > lobe.eval(&wi, &off));
        // At the mirror direction h = n: (k_s/π)·F0-ish·(1/m²)·G/cos².
        let n_l = wi.z;
        let expect = 0.1 / PI * schlick_f(0.1, n_l) / (0.04) / (n_l * n_l);
        assert!((lobe.eval(&wi, &mirror) - expect).abs() < 1e-9 * expect);
    }

    /// The reflectance a sharp lobe of eq. 1 (AxF D, no 1/π) gives: ∫ f cos θi dω_i ≈
    /// 4·k_s·F(θo), since dω_i = 4(v·h) dω_h and ∫ D cos θh dω_h = π. Table 1's clear coat
    /// of specular-blue therefore reflects 4·0.030·0.035 ≈ 0.42 % at normal incidence
    /// (a bare n = 1.5 interface reflects 4 %), rising with Schlick's term at grazing.
    #[test]
    fn a_sharp_lobe_reflects_four_k_s_times_fresnel() {
        let paint = Paint::preset("specular-blue").expect("a preset");
        let lobe = *paint.gloss_lobe().expect("a gloss lobe");
        let albedo = |theta_o_deg: f64| {
            let wo = direction_from_spherical(theta_o_deg, 0.0).into_inner();
            // Quadrature over h about the normal, θh up to 12 m, where D has fallen by e^-144.
            let (nt, np) = (3000, 64);
            let t_max = 12.0 * lobe.m;
            let mut sum = 0.0;
            for i in 0..nt {
                let t = (i as f64 + 0.5) / nt as f64 * t_max;
                for j in 0..np {
                    let p = (j as f64 + 0.5) / np as f64 * 2.0 * PI;
                    let h = Vector3::new(t.sin() * p.cos(), t.sin() * p.sin(), t.cos());
                    let wi = reflect(&wo, &h);
                    if wi.z <= 0.0 {
                        continue;
                    }
                    let jacobian = 4.0 * wo.dot(&h);
                    sum += lobe.eval(&wi, &wo) * wi.z * jacobian * t.sin();
                }
            }
            sum * (t_max / nt as f64) * (2.0 * PI / np as f64)
        };
        for theta_o in [0.0, 45.0, 60.0, 75.0] {
            let a = albedo(theta_o);
            let expect = 4.0 * lobe.k_s * schlick_f(lobe.f0, theta_o.to_radians().cos());
            eprintln!(
                "specular-blue gloss lobe at θo = {theta_o}°: reflects {:.3} % (4·k_s·F = {:.3} %)",
                a * 100.0,
                expect * 100.0
            );
            assert!((a / expect - 1.0).abs() < 0.02, "θo = {theta_o}: {a} vs {expect}");
        }
    }

    #[test]
    fn factored_lobe_matches_eq_1_and_its_derivatives() {
        let lobe = CookTorranceLobe {
            k_s: 0.15,
            m: 0.3,
            f0: 0.2,
        };
        let mut worst = 0.0f64;
        for (ti, pi, to, po) in [
            (35.0, 20.0, 50.0, -140.0),
            (10.0, 0.0, 12.0, 180.0),
            (80.0, 90.0, 70.0, -60.0),
            (45.0, 0.0, 45.0, 0.0),
            (89.0, 0.0, 5.0, 180.0),
        ] {
            let wi = direction_from_spherical(ti, pi).into_inner();
            let wo = direction_from_spherical(to, po).into_inner();
            let geo = LobeGeometry::new(&wi, &wo);
            let exact = lobe.eval(&wi, &wo);
            let (v, grad) = geo.eval_with_gradient(&lobe);
            assert!((geo.eval(&lobe) - exact).abs() <= 1e-12 * exact.max(1e-300));
            assert!((v - exact).abs() <= 1e-12 * exact.max(1e-300));
            // Central differences in ln k_s, ln m and F0.
            let h = 1e-6;
            let at = |k: f64, m: f64, f: f64| {
                CookTorranceLobe {
                    k_s: lobe.k_s * k.exp(),
                    m: lobe.m * m.exp(),
                    f0: lobe.f0 + f,
                }
                .eval(&wi, &wo)
            };
            let fd = [
                (at(h, 0.0, 0.0) - at(-h, 0.0, 0.0)) / (2.0 * h),
                (at(0.0, h, 0.0) - at(0.0, -h, 0.0)) / (2.0 * h),
                (at(0.0, 0.0, h) - at(0.0, 0.0, -h)) / (2.0 * h),
            ];
            for k in 0..3 {
                let e = (grad[k] - fd[k]).abs() / exact.max(1e-12);
                worst = worst.max(e);
                assert!(
                    e < 1e-6,
                    "({ti}, {pi}, {to}, {po}) d{k}: {} vs {}",
                    grad[k],
                    fd[k]
                );
            }
        }
        eprintln!("factored lobe: worst derivative error {worst:.2e} (relative to the value)");
        let below = direction_from_spherical(95.0, 0.0).into_inner();
        let up = direction_from_spherical(30.0, 0.0).into_inner();
        assert_eq!(LobeGeometry::new(&below, &up).eval(&lobe), 0.0);
    }

    #[test]
    fn chi_has_unit_mean_and_shifts_for_flip_flop() {
        let p = Paint::preset("green-blue-flip-flop").unwrap();
        let wi = direction_from_spherical(30.0, 0.0).into_inner();
        let spec = direction_from_spherical(30.0, 180.0).into_inner();
        let flop = direction_from_spherical(60.0, 60.0).into_inner();
        let a = p.chi.chi(&wi, &spec);
        let b = p.chi.chi(&wi, &flop);
        assert!((intensity(a) - 1.0).abs() < 1e-12 && (intensity(b) - 1.0).abs() < 1e-12);
        assert!(a[1] > a[2], "green at the specular direction: {a:?}");
        assert!(b[2] > b[1], "blue at the flop: {b:?}");
        // The gloss lobe is uncoloured: eq. 6 minus the χ part is equal in all channels.
        let rgb = p.eval_rgb(&wi, &spec);
        let gloss = p.gloss_lobe().unwrap().eval(&wi, &spec);
        let coloured = p.coloured_intensity(&wi, &spec);
        for k in 0..3 {
            assert!((rgb[k] - (a[k] * coloured + gloss)).abs() < 1e-9 * rgb[k]);
        }
        assert!((intensity(rgb) - p.eval_intensity(&wi, &spec)).abs() < 1e-9 * intensity(rgb));
    }

    #[test]
    fn presets_round_trip_through_toml_and_table_1_is_expressible() {
        for name in Paint::PRESETS {
            let p = Paint::preset(name).unwrap();
            let text = p.to_toml();
            assert_eq!(Paint::from_toml(&text, Path::new("x.toml")).unwrap(), p, "{text}");
        }
        let p = Paint::preset("silver-metallic").unwrap();
        assert_eq!(p.lobes.len(), 4);
        assert_eq!(p.lobes[2].m, 0.227447);
        assert_eq!(Paint::preset("specular-blue").unwrap().lobes.len(), 3);
    }

    #[test]
    fn tabulated_chi_interpolates_and_loads_beside_the_paint() {
        let table = ChiTable {
            format_version: CHI_TABLE_FORMAT_VERSION,
            theta_h_step_deg: 10.0,
            theta_d_step_deg: 30.0,
            n_h: 2,
            n_d: 2,
            rgb: vec![[0.5, 1.0, 1.5], [0.5, 1.0, 1.5], [1.5, 1.0, 0.5], [1.5, 1.0, 0.5]],
            samples: vec![1; 4],
        };
        // Halfway in θ_h: the mean of the two rows; beyond the grid: clamped.
        let mid = table.lookup(5.0, 12.0);
        assert!(
            (mid[0] - 1.0).abs() < 1e-12 && (mid[2] - 1.0).abs() < 1e-12,
            "{mid:?}"
        );
        assert_eq!(table.lookup(80.0, 80.0), [1.5, 1.0, 0.5]);
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("p.chi.toml"), table.to_toml()).unwrap();
        let mut paint = Paint::preset("specular-blue").unwrap();
        paint.chi = ColourTable::Tabulated {
            file: "p.chi.toml".into(),
            table: table.clone(),
        };
        let path = dir.path().join("p.toml");
        std::fs::write(&path, paint.to_toml()).unwrap();
        let back = Paint::load(&path).unwrap();
        assert_eq!(back, paint);
        std::fs::remove_file(dir.path().join("p.chi.toml")).unwrap();
        let e = Paint::load(&path).unwrap_err().to_string();
        assert!(e.contains("p.chi.toml") && e.contains("chi.file"), "{e}");
    }

    #[test]
    fn bad_paint_files_name_file_line_and_field() {
        let p = Paint::preset("specular-blue").unwrap().to_toml();
        let bad = p.replacen("k_s = 0.0435869", "k_s = -1.0", 1);
        let e = Paint::from_toml(&bad, Path::new("paints/blue.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("paints/blue.toml") && e.contains("lobes[0].k_s"),
            "{e}"
        );
        let bad = p.replacen("k_d =", "kd =", 1);
        let e = Paint::from_toml(&bad, Path::new("paints/blue.toml"))
            .unwrap_err()
            .to_string();
        let line = bad.lines().position(|l| l.starts_with("kd =")).unwrap() + 1;
        assert!(e.contains(&format!("paints/blue.toml:{line}:")), "{e}");
    }

    /// Semantic errors carry the line and column of the offending key, nested ones too.
    #[test]
    fn semantic_paint_errors_name_the_line_of_the_key() {
        let p = Paint::preset("specular-blue").unwrap().to_toml();
        let bad = p.replacen("m = 0.215455", "m = -0.2", 1);
        let e = Paint::from_toml(&bad, Path::new("paints/blue.toml"))
            .unwrap_err()
            .to_string();
        let line = bad.lines().position(|l| l == "m = -0.2").unwrap() + 1;
        assert!(
            e.starts_with(&format!("paints/blue.toml:{line}:1: lobes[1].m: must be > 0")),
            "{e}"
        );
        let bad = p.replacen("coverage = 0.07", "coverage = 1.5", 1);
        let e = Paint::from_toml(&bad, Path::new("p.toml"))
            .unwrap_err()
            .to_string();
        let line = bad.lines().position(|l| l.starts_with("coverage =")).unwrap() + 1;
        assert!(
            e.starts_with(&format!("p.toml:{line}:1: flakes.coverage:")),
            "{e}"
        );
    }

    #[test]
    fn a_paint_with_2000_lobes_is_refused_naming_the_limit() {
        let mut text = String::from(
            "format_version = 1\nname = \"many\"\nk_d = 0.02\n\
             [chi]\nkind = \"flip-flop\"\nface_rgb = [1.0, 1.0, 1.0]\n\
             flop_rgb = [1.0, 1.0, 1.0]\nflop_theta_h_deg = 45.0\n",
        );
        for _ in 0..2000 {
            text.push_str("[[lobes]]\nk_s = 0.1\nm = 0.2\nf0 = 0.1\n");
        }
        let e = Paint::from_toml(&text, Path::new("many.toml")).unwrap_err();
        let line = text.lines().position(|l| l == "[[lobes]]").unwrap() + 1;
        assert!(
            e.to_string().starts_with(&format!(
                "many.toml:{line}:3: lobes: 2000 lobes exceed the limit of {MAX_LOBES}"
            )),
            "{e}"
        );
        let flakes = |d: &str| {
            let mut p = Paint::preset("specular-blue").unwrap().to_toml();
            p = p.replacen("diameter_um = [10.0, 50.0]", &format!("diameter_um = {d}"), 1);
            Paint::from_toml(&p, Path::new("f.toml")).unwrap_err().to_string()
        };
        for d in ["[0.001, 50.0]", "[10.0, inf]", "[nan, 50.0]"] {
            assert!(
                flakes(d).contains("flakes.diameter_um: must be [min, max] with 5 ≤"),
                "{d}"
            );
        }
    }
}
