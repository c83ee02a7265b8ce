//! Per-view PCA (Sattler et al. 2003, the per-view factorisation the paper uses in §6).
//!
//! For one view v the residuals form a matrix X of texels × (lights × RGB), column
//! `3·l + c`. With the column mean `M_v` over the texels and the centred matrix
//! `A = X − 1·M_vᵀ`, the top-k principal directions `C_v` (columns, orthonormal) and the
//! weights `W_v = A·C_v` give the reconstruction
//!
//! `X̂[x, (c, l)] = Σ_k W_v[x, k]·C_v[(c, l), k] + M_v[(c, l)]`   (Sattler et al. 2003's
//! per-view layout; stored as docs/formats.md, "BTF files", describes).
//!
//! Three ways to get `C_v` are implemented, and measured by `paintdome bench btf`:
//! - [`PcaMethod::Gram`]: the eigenvectors of the Gram matrix `AᵀA` (n × n, n = 3·lights),
//!   faer `self_adjoint_eigen` (ascending order, so taken from the end);
//! - [`PcaMethod::ThinSvd`]: the right singular vectors of A, faer `thin_svd`;
//! - [`PcaMethod::Randomised`]: a randomised range finder with power iterations
//!   (Halko, Martinsson & Tropp 2011, alg. 4.4) and an SVD of the small projected matrix.
//!
//! The eigenvalues `λ_k = σ_k²` (the energy of the centred data along `C_v[:, k]`) are
//! kept; the captured energy of k components is `Σ_{j<k} λ_j / Σ_j λ_j`.

use faer::{Mat, Side};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::BtfError;

/// How the principal directions are computed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PcaMethod {
    /// Eigenvectors of `AᵀA` (the default: fastest for tall matrices, see README).
    Gram,
    /// Right singular vectors of A.
    ThinSvd,
    /// Randomised range finder, `oversample` extra columns, `power_iterations` passes.
    Randomised {
        oversample: usize,
        power_iterations: usize,
    },
}

impl PcaMethod {
    pub fn name(&self) -> &'static str {
        match self {
            PcaMethod::Gram => "gram-eigen",
            PcaMethod::ThinSvd => "thin-svd",
            PcaMethod::Randomised { .. } => "randomised",
        }
    }
}

/// How many components to keep.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ComponentCount {
    /// Exactly k (capped at the rank bound min(texels, columns)).
    Fixed(usize),
    /// The fewest components whose captured energy reaches this fraction, at most `max`.
    Energy { fraction: f64, max: usize },
}

/// One view's factorisation.
#[derive(Clone, Debug, PartialEq)]
pub struct ViewPca {
    /// `M_v`, per column `3·l + c`.
    pub mean: Vec<f32>,
    /// `λ_k` of the kept components, descending.
    pub eigenvalues: Vec<f64>,
    /// Σ of all eigenvalues (the total centred energy ‖A‖²_F).
    pub total_energy: f64,
    /// `C_v`, row-major: `components[col·k + j]`.
    pub components: Vec<f32>,
    /// `W_v`, row-major: `weights[texel·k + j]`.
    pub weights: Vec<f32>,
    pub k: usize,
}

impl ViewPca {
    /// Captured energy fraction of the kept components.
    pub fn captured_energy(&self) -> f64 {
        if self.total_energy > 0.0 {
            self.eigenvalues.iter().sum::<f64>() / self.total_energy
        } else {
            1.0
        }
    }

    /// The reconstruction of one entry with the first `k` components.
    pub fn reconstruct(&self, texel: usize, column: usize, k: usize) -> f32 {
        let w = &self.weights[texel * self.k..texel * self.k + k.min(self.k)];
        let c = &self.components[column * self.k..column * self.k + k.min(self.k)];
        w.iter().zip(c).map(|(a, b)| a * b).sum::<f32>() + self.mean[column]
    }
}

/// Factorises `x` (row-major, `rows × cols`).
pub fn factorise(
    x: &[f32],
    rows: usize,
    cols: usize,
    count: ComponentCount,
    method: PcaMethod,
) -> Result<ViewPca, BtfError> {
    if rows == 0 || cols == 0 || x.len() != rows * cols {
        return Err(BtfError::Input(format!(
            "PCA: a {rows} × {cols} matrix needs {} values, got {}",
            rows * cols,
            x.len()
        )));
    }
    if let Some(i) = x.iter().position(|v| !v.is_finite()) {
        return Err(BtfError::Input(format!(
            "PCA: entry (texel {}, column {}) is not finite",
            i / cols,
            i % cols
        )));
    }
    // Column mean in f64, then the centred matrix.
    let mut mean = vec![0f64; cols];
    for row in x.chunks_exact(cols) {
        for (m, v) in mean.iter_mut().zip(row) {
            *m += f64::from(*v);
        }
    }
    mean.iter_mut().for_each(|m| *m /= rows as f64);
    let a = Mat::<f64>::from_fn(rows, cols, |i, j| f64::from(x[i * cols + j]) - mean[j]);
    let total_energy: f64 = (0..cols)
        .map(|j| (0..rows).map(|i| a[(i, j)] * a[(i, j)]).sum::<f64>())
        .sum();
    let rank_bound = rows.min(cols);
    let k_max = match count {
        ComponentCount::Fixed(k) => k,
        ComponentCount::Energy { max, .. } => max,
    }
    .clamp(1, rank_bound);
    let wanted = match count {
        ComponentCount::Fixed(_) => k_max,
        ComponentCount::Energy { .. } => rank_bound,
    };
    // Principal directions (columns of `c`, descending) and their eigenvalues.
    let (c, lambda) = directions(&a, wanted, method)?;
    let k = match count {
        ComponentCount::Fixed(_) => k_max.min(lambda.len()),
        ComponentCount::Energy { fraction, .. } => {
            let mut acc = 0.0;
            let mut k = lambda.len();
            for (j, l) in lambda.iter().enumerate() {
                acc += l.max(0.0);
                if total_energy <= 0.0 || acc >= fraction * total_energy {
                    k = j + 1;
                    break;
                }
            }
            k.min(k_max)
        }
    };
    let c = c.subcols(0, k).to_owned();
    let w = &a * &c;
    let mut components = vec![0f32; cols * k];
    for col in 0..cols {
        for j in 0..k {
            components[col * k + j] = c[(col, j)] as f32;
        }
    }
    let mut weights = vec![0f32; rows * k];
    for t in 0..rows {
        for j in 0..k {
            weights[t * k + j] = w[(t, j)] as f32;
        }
    }
    Ok(ViewPca {
        mean: mean.iter().map(|m| *m as f32).collect(),
        eigenvalues: lambda[..k].iter().map(|l| l.max(0.0)).collect(),
        total_energy,
        components,
        weights,
        k,
    })
}

/// The top `k` right singular directions of `a` and their eigenvalues σ², descending.
fn directions(a: &Mat<f64>, k: usize, method: PcaMethod) -> Result<(Mat<f64>, Vec<f64>), BtfError> {
    let cols = a.ncols();
    match method {
        PcaMethod::Gram => {
            let g = a.transpose() * a;
            let eig = g
                .self_adjoint_eigen(Side::Lower)
                .map_err(|e| BtfError::Pca(format!("eigendecomposition of AᵀA: {e:?}")))?;
            // Ascending order: the largest eigenvalues are last.
            let s = eig.S().column_vector();
            let u = eig.U();
            let c = Mat::<f64>::from_fn(cols, k, |i, j| u[(i, cols - 1 - j)]);
            let lambda = (0..k).map(|j| s[cols - 1 - j]).collect();
            Ok((c, lambda))
        }
        PcaMethod::ThinSvd => {
            let svd = a
                .thin_svd()
                .map_err(|e| BtfError::Pca(format!("thin SVD: {e:?}")))?;
            let s = svd.S().column_vector();
            let v = svd.V();
            let c = v.subcols(0, k).to_owned();
            let lambda = (0..k).map(|j| s[j] * s[j]).collect();
            Ok((c, lambda))
        }
        PcaMethod::Randomised {
            oversample,
            power_iterations,
        } => {
            let l = (k + oversample).min(cols);
            let mut rng = ChaCha8Rng::seed_from_u64(0x05EE_DB7F);
            let omega = Mat::<f64>::from_fn(cols, l, |_, _| StandardNormal.sample(&mut rng));
            // Range of A (alg. 4.4: re-orthonormalise between the power passes).
            let mut q = (a * &omega).qr().compute_thin_Q();
            for _ in 0..power_iterations {
                let z = (a.transpose() * &q).qr().compute_thin_Q();
                q = (a * &z).qr().compute_thin_Q();
            }
            let b = q.transpose() * a;
            let svd = b
                .thin_svd()
                .map_err(|e| BtfError::Pca(format!("randomised SVD: {e:?}")))?;
            let s = svd.S().column_vector();
            let kk = k.min(l);
            let c = svd.V().subcols(0, kk).to_owned();
            let lambda = (0..kk).map(|j| s[j] * s[j]).collect();
            Ok((c, lambda))
        }
    }
}

/// Relative error of a reconstruction with the first `k` components:
/// `‖X − X̂_k‖_F / ‖X‖_F`.
pub fn relative_rms(x: &[f32], cols: usize, pca: &ViewPca, k: usize) -> f64 {
    let (mut err, mut norm) = (0f64, 0f64);
    for (t, row) in x.chunks_exact(cols).enumerate() {
        for (col, v) in row.iter().enumerate() {
            let d = f64::from(*v) - f64::from(pca.reconstruct(t, col, k));
            err += d * d;
            norm += f64::from(*v) * f64::from(*v);
        }
    }
    if norm > 0.0 {
        (err / norm).sqrt()
    } else {
        err.sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn low_rank(rows: usize, cols: usize, rank: usize) -> Vec<f32> {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let u: Vec<f64> = (0..rows * rank)
            .map(|_| StandardNormal.sample(&mut rng))
            .collect();
        let v: Vec<f64> = (0..cols * rank)
            .map(|_| StandardNormal.sample(&mut rng))
            .collect();
        (0..rows * cols)
            .map(|i| {
                let (r, c) = (i / cols, i % cols);
                (0..rank)
                    .map(|j| u[r * rank + j] * v[c * rank + j] / (j + 1) as f64)
                    .sum::<f64>() as f32
                    + 0.5
            })
            .collect()
    }

    #[test]
    fn methods_agree_on_a_low_rank_matrix() {
        let (rows, cols) = (300, 40);
        let x = low_rank(rows, cols, 6);
        let methods = [
            PcaMethod::Gram,
            PcaMethod::ThinSvd,
            PcaMethod::Randomised {
                oversample: 10,
                power_iterations: 2,
            },
        ];
        let fits: Vec<ViewPca> = methods
            .iter()
            .map(|m| factorise(&x, rows, cols, ComponentCount::Fixed(6), *m).unwrap())
            .collect();
        for (m, f) in methods.iter().zip(&fits) {
            let e = relative_rms(&x, cols, f, 6);
            assert!(e < 1e-5, "{}: rank-6 data, 6 components, error {e}", m.name());
            let rel = (f.eigenvalues[0] - fits[0].eigenvalues[0]).abs() / fits[0].eigenvalues[0];
            assert!(rel < 1e-9, "{}: λ0 differs by {rel}", m.name());
        }
    }

    #[test]
    fn energy_threshold_picks_the_fewest_components() {
        let (rows, cols) = (200, 30);
        let x = low_rank(rows, cols, 4);
        let f = factorise(
            &x,
            rows,
            cols,
            ComponentCount::Energy {
                fraction: 0.999_999,
                max: 30,
            },
            PcaMethod::Gram,
        )
        .unwrap();
        assert_eq!(f.k, 4);
        assert!(f.captured_energy() > 0.999_999);
    }

    #[test]
    fn bad_input_is_an_error() {
        assert!(factorise(&[1.0, 2.0], 2, 2, ComponentCount::Fixed(1), PcaMethod::Gram).is_err());
        assert!(factorise(&[1.0, f32::NAN], 1, 2, ComponentCount::Fixed(1), PcaMethod::Gram).is_err());
    }
}
