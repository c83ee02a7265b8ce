//! Joint refinement of cameras and board placements: Zhang's maximum-likelihood estimate
//! (Zhang 2000, eq. 14, with the radial model of eq. 11–12 in OpenCV's form) generalised
//! to many cameras that see shared placements of one board, minimised by
//! Levenberg–Marquardt over accumulated normal equations.
//!
//! Cost: Σ ‖m_ij − m̆(K_i, k_i, R_i, t_i, Q_j, b_j, M_k)‖² over every observed LED, where
//! camera i maps world X to p = R_i·X + t_i, placement j maps board point M to world
//! X = Q_j·M + b_j, and m̆ is [`Intrinsics::distort_to_pixel`] of (p_x/p_z, p_y/p_z).
//!
//! Structure: every residual depends on one camera's block (its extrinsics, and its
//! intrinsics when they are per camera) and on the global block (the shared intrinsics
//! and the free placements). JᵀJ is block-arrow shaped; the camera blocks are eliminated
//! by the Schur complement, so memory and time grow linearly with the number of cameras
//! and only a small global system (≤ 6 + 6·placements unknowns) is solved densely.
//!
//! Updates: rotations are perturbed on the left, R ← exp([ω]×)·R, translations and
//! intrinsics additively. Damping is Marquardt's λ·diag(JᵀJ), applied as λ·I after Jacobi
//! scaling.

use nalgebra::{DMatrix, DVector, Matrix2x3, Matrix3, Point2, Rotation3, SMatrix, Vector2, Vector3};
use rayon::prelude::*;

use crate::geometry::{Intrinsics, Pose};

/// Nearest a projected point may come to the camera's focal plane, metres.
const MIN_DEPTH_M: f64 = 1e-6;

/// One LED seen by one camera.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Observation {
    /// Index of the board placement.
    pub placement: usize,
    /// The LED in the board frame, metres.
    pub board_point: Vector3<f64>,
    /// Where it was detected, pixels.
    pub pixel: Point2<f64>,
}

/// One camera's unknowns: camera-from-world `p = rotation·X + translation`, and its own
/// intrinsics (used when intrinsics are per camera).
#[derive(Clone, Copy, Debug)]
pub(crate) struct CameraParams {
    pub rotation: Rotation3<f64>,
    pub translation: Vector3<f64>,
    pub intrinsics: Intrinsics,
}

impl CameraParams {
    /// From a world-from-camera pose.
    pub fn from_pose(pose: &Pose, intrinsics: Intrinsics) -> CameraParams {
        let rotation = pose.rotation.inverse();
        CameraParams {
            rotation,
            translation: -(rotation * pose.center.coords),
            intrinsics,
        }
    }

    /// The world-from-camera pose.
    pub fn pose(&self) -> Pose {
        let rotation = self.rotation.inverse();
        Pose {
            rotation,
            center: (-(rotation * self.translation)).into(),
        }
    }
}

/// Whether the cameras share one set of intrinsics.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum IntrinsicsSharing {
    /// [`Parameters::shared`] serves every camera (paper step I).
    Shared,
    /// Each camera uses its own [`CameraParams::intrinsics`].
    PerCamera,
}

/// Everything the solver adjusts (and what it holds fixed).
#[derive(Clone, Debug)]
pub(crate) struct Parameters {
    pub cameras: Vec<CameraParams>,
    /// Board-to-world pose of each placement: `world = rotation·board + center`.
    pub placements: Vec<Pose>,
    pub shared: Intrinsics,
    pub sharing: IntrinsicsSharing,
}

impl Parameters {
    pub fn intrinsics(&self, camera: usize) -> &Intrinsics {
        match self.sharing {
            IntrinsicsSharing::Shared => &self.shared,
            IntrinsicsSharing::PerCamera => &self.cameras[camera].intrinsics,
        }
    }
}

/// Which parameters are free.
#[derive(Clone, Debug)]
pub(crate) struct FreeParameters {
    pub camera_extrinsics: bool,
    /// Intrinsics (shared or per camera, by [`Parameters::sharing`]) free, in the
    /// order fx, fy, cx, cy, k1, k2.
    pub intrinsics: [bool; 6],
    /// With per-camera intrinsics: whose are free (the others are held).
    pub camera_intrinsics: Vec<bool>,
    /// Per placement; a fixed placement fixes the gauge (the world frame).
    pub placements: Vec<bool>,
}

/// Levenberg–Marquardt stopping rules.
#[derive(Clone, Copy, Debug)]
pub(crate) struct LmSettings {
    pub max_iterations: usize,
    /// Stop when an accepted step lowers the cost by less than this fraction.
    pub relative_cost_tolerance: f64,
}

/// What a refinement did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SolverReport {
    /// Accepted steps.
    pub iterations: usize,
    /// The stopping rule was met (rather than the iteration limit).
    pub converged: bool,
    /// Σ‖e‖² before and after, px².
    pub initial_cost_px2: f64,
    pub final_cost_px2: f64,
    /// Unknowns adjusted, and residual components (2 per LED).
    pub unknowns: usize,
    pub residuals: usize,
}

/// Why a refinement could not run.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub(crate) enum BundleError {
    #[error("camera {camera} (solver index): an LED of placement {placement} lies behind it")]
    BehindCamera { camera: usize, placement: usize },
}

/// Pixel of camera point `p`, with ∂pixel/∂p and ∂pixel/∂(fx, fy, cx, cy, k1, k2).
pub(crate) fn project_with_jacobians(
    k: &Intrinsics,
    p: &Vector3<f64>,
) -> Option<(Vector2<f64>, Matrix2x3<f64>, SMatrix<f64, 2, 6>)> {
    if p.z <= MIN_DEPTH_M {
        return None;
    }
    let (x, y) = (p.x / p.z, p.y / p.z);
    let r2 = x * x + y * y;
    let s = 1.0 + k.k1 * r2 + k.k2 * r2 * r2;
    // ds/d(r²).
    let ds = k.k1 + 2.0 * k.k2 * r2;
    let pixel = Vector2::new(k.fx_px * x * s + k.cx_px, k.fy_px * y * s + k.cy_px);
    // ∂(u, v)/∂(x, y), then ∂(x, y)/∂p.
    let d_xy = nalgebra::Matrix2::new(
        k.fx_px * (s + 2.0 * x * x * ds),
        k.fx_px * 2.0 * x * y * ds,
        k.fy_px * 2.0 * x * y * ds,
        k.fy_px * (s + 2.0 * y * y * ds),
    );
    let iz = 1.0 / p.z;
    let xy_p = Matrix2x3::new(iz, 0.0, -x * iz, 0.0, iz, -y * iz);
    let r4 = r2 * r2;
    #[rustfmt::skip]
    let d_k = SMatrix::<f64, 2, 6>::new(
        x * s, 0.0, 1.0, 0.0, k.fx_px * x * r2, k.fx_px * x * r4,
        0.0, y * s, 0.0, 1.0, k.fy_px * y * r2, k.fy_px * y * r4,
    );
    Some((pixel, d_xy * xy_p, d_k))
}

/// [a]×, so that [a]×·v = a × v.
fn skew(a: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -a.z, a.y, a.z, 0.0, -a.x, -a.y, a.x, 0.0)
}

/// Where one camera's unknowns sit in its block: extrinsics (ω, t) at 0..6 when free, then
/// its own intrinsics when free.
#[derive(Clone, Copy, Debug)]
pub(crate) struct CameraLayout {
    pub extrinsics: Option<usize>,
    pub intrinsics: Option<usize>,
    pub size: usize,
}

/// Where the unknowns sit in the camera and global vectors.
pub(crate) struct Layout {
    /// Free intrinsic indices (fx, fy, cx, cy, k1, k2 = 0..6).
    pub intrinsic_indices: Vec<usize>,
    pub cameras: Vec<CameraLayout>,
    /// Global block: shared intrinsics, then 6 per free placement.
    pub shared_intrinsics: Option<usize>,
    pub placement_offsets: Vec<Option<usize>>,
    pub global_size: usize,
}

impl Layout {
    pub(crate) fn new(params: &Parameters, free: &FreeParameters) -> Layout {
        let intrinsic_indices: Vec<usize> = (0..6).filter(|&i| free.intrinsics[i]).collect();
        let n_k = intrinsic_indices.len();
        let per_camera = params.sharing == IntrinsicsSharing::PerCamera && n_k > 0;
        let cameras = (0..params.cameras.len())
            .map(|c| {
                let extrinsics = free.camera_extrinsics.then_some(0);
                let mut size = if free.camera_extrinsics { 6 } else { 0 };
                let own = per_camera && free.camera_intrinsics.get(c).copied().unwrap_or(false);
                let intrinsics = own.then(|| {
                    let at = size;
                    size += n_k;
                    at
                });
                CameraLayout {
                    extrinsics,
                    intrinsics,
                    size,
                }
            })
            .collect();
        let mut global_size = 0;
        let shared_intrinsics = (params.sharing == IntrinsicsSharing::Shared && n_k > 0).then(|| {
            global_size += n_k;
            0
        });
        let placement_offsets = (0..params.placements.len())
            .map(|j| {
                free.placements.get(j).copied().unwrap_or(false).then(|| {
                    let at = global_size;
                    global_size += 6;
                    at
                })
            })
            .collect();
        Layout {
            intrinsic_indices,
            cameras,
            shared_intrinsics,
            placement_offsets,
            global_size,
        }
    }

    fn unknowns(&self) -> usize {
        self.global_size + self.cameras.iter().map(|c| c.size).sum::<usize>()
    }
}

/// One camera's share of the normal equations: U = J_cᵀJ_c, W = J_cᵀJ_g, its part of
/// V = J_gᵀJ_g, and the right-hand sides −J_cᵀr, −J_gᵀr.
struct CameraSystem {
    u: DMatrix<f64>,
    w: DMatrix<f64>,
    v: DMatrix<f64>,
    rhs_camera: DVector<f64>,
    rhs_global: DVector<f64>,
    cost: f64,
}

/// The accumulated normal equations at one parameter point.
struct NormalEquations {
    cameras: Vec<CameraSystem>,
    v: DMatrix<f64>,
    rhs_global: DVector<f64>,
    cost: f64,
}

fn camera_system(
    layout: &Layout,
    params: &Parameters,
    camera: usize,
    observations: &[Observation],
) -> Result<CameraSystem, BundleError> {
    let cl = layout.cameras[camera];
    let (nc, ng) = (cl.size, layout.global_size);
    let mut sys = CameraSystem {
        u: DMatrix::zeros(nc, nc),
        w: DMatrix::zeros(nc, ng),
        v: DMatrix::zeros(ng, ng),
        rhs_camera: DVector::zeros(nc),
        rhs_global: DVector::zeros(ng),
        cost: 0.0,
    };
    let cam = &params.cameras[camera];
    let k = params.intrinsics(camera);
    // Rows of the camera and global Jacobians; the global one is sparse: `global_cols`
    // lists its non-zero columns.
    let mut jc = vec![[0.0; 2]; nc];
    let mut jg: Vec<(usize, [f64; 2])> = Vec::with_capacity(12);
    for obs in observations {
        let placement = &params.placements[obs.placement];
        let q = placement.rotation * obs.board_point;
        let world = q + placement.center.coords;
        let rotated = cam.rotation * world;
        let p = rotated + cam.translation;
        let (pixel, d_p, d_k) = project_with_jacobians(k, &p).ok_or(BundleError::BehindCamera {
            camera,
            placement: obs.placement,
        })?;
        let r = pixel - obs.pixel.coords;
        sys.cost += r.norm_squared();

        if let Some(at) = cl.extrinsics {
            let d_omega = d_p * (-skew(&rotated));
            for a in 0..3 {
                jc[at + a] = [d_omega[(0, a)], d_omega[(1, a)]];
                jc[at + 3 + a] = [d_p[(0, a)], d_p[(1, a)]];
            }
        }
        if let Some(at) = cl.intrinsics {
            for (c, &i) in layout.intrinsic_indices.iter().enumerate() {
                jc[at + c] = [d_k[(0, i)], d_k[(1, i)]];
            }
        }
        jg.clear();
        if let Some(at) = layout.shared_intrinsics {
            for (c, &i) in layout.intrinsic_indices.iter().enumerate() {
                jg.push((at + c, [d_k[(0, i)], d_k[(1, i)]]));
            }
        }
        if let Some(at) = layout.placement_offsets[obs.placement] {
            let d_world = d_p * cam.rotation.matrix();
            let d_eta = d_world * (-skew(&q));
            for a in 0..3 {
                jg.push((at + a, [d_eta[(0, a)], d_eta[(1, a)]]));
            }
            for a in 0..3 {
                jg.push((at + 3 + a, [d_world[(0, a)], d_world[(1, a)]]));
            }
        }

        let dot = |a: &[f64; 2], b: &[f64; 2]| a[0] * b[0] + a[1] * b[1];
        let res = [r.x, r.y];
        for a in 0..nc {
            for b in a..nc {
                sys.u[(a, b)] += dot(&jc[a], &jc[b]);
            }
            for (g, col) in &jg {
                sys.w[(a, *g)] += dot(&jc[a], col);
            }
            sys.rhs_camera[a] -= dot(&jc[a], &res);
        }
        for (ga, col_a) in &jg {
            for (gb, col_b) in &jg {
                if gb >= ga {
                    sys.v[(*ga, *gb)] += dot(col_a, col_b);
                }
            }
            sys.rhs_global[*ga] -= dot(col_a, &res);
        }
    }
    sys.u.fill_lower_triangle_with_upper_triangle();
    sys.v.fill_lower_triangle_with_upper_triangle();
    Ok(sys)
}

fn normal_equations(
    layout: &Layout,
    params: &Parameters,
    observations: &[Vec<Observation>],
) -> Result<NormalEquations, BundleError> {
    let cameras: Vec<CameraSystem> = observations
        .par_iter()
        .enumerate()
        .map(|(c, obs)| camera_system(layout, params, c, obs))
        .collect::<Result<_, _>>()?;
    let ng = layout.global_size;
    let mut v = DMatrix::zeros(ng, ng);
    let mut rhs_global = DVector::zeros(ng);
    let mut cost = 0.0;
    // Summed in camera order: the result does not depend on the thread count.
    for sys in &cameras {
        v += &sys.v;
        rhs_global += &sys.rhs_global;
        cost += sys.cost;
    }
    Ok(NormalEquations {
        cameras,
        v,
        rhs_global,
        cost,
    })
}

/// Σ‖e‖² of the observations, +∞ if an LED falls behind its camera.
fn cost(params: &Parameters, observations: &[Vec<Observation>]) -> f64 {
    observations
        .par_iter()
        .enumerate()
        .map(|(c, obs)| {
            let (sum, _) = camera_residuals(params, c, obs);
            sum
        })
        .collect::<Vec<f64>>()
        .iter()
        .sum()
}

/// (Σ‖e‖², count) for one camera; the sum is +∞ if an LED falls behind it.
pub(crate) fn camera_residuals(
    params: &Parameters,
    camera: usize,
    observations: &[Observation],
) -> (f64, usize) {
    let cam = &params.cameras[camera];
    let k = params.intrinsics(camera);
    let mut sum = 0.0;
    for obs in observations {
        let placement = &params.placements[obs.placement];
        let world = placement.rotation * obs.board_point + placement.center.coords;
        let p = cam.rotation * world + cam.translation;
        if p.z <= MIN_DEPTH_M {
            return (f64::INFINITY, observations.len());
        }
        let px = k.distort_to_pixel(p.x / p.z, p.y / p.z);
        sum += (px - obs.pixel).norm_squared();
    }
    (sum, observations.len())
}

/// Jacobi scale of a block: √diag, or 1 where the diagonal vanishes.
fn jacobi_scale(m: &DMatrix<f64>) -> DVector<f64> {
    DVector::from_iterator(
        m.nrows(),
        (0..m.nrows()).map(|i| {
            let d = m[(i, i)];
            if d > 0.0 && d.is_finite() { d.sqrt() } else { 1.0 }
        }),
    )
}

fn scale_rows_cols(m: &DMatrix<f64>, rows: &DVector<f64>, cols: &DVector<f64>) -> DMatrix<f64> {
    DMatrix::from_fn(m.nrows(), m.ncols(), |i, j| m[(i, j)] / (rows[i] * cols[j]))
}

/// The damped step (camera blocks, global block), or `None` if a damped system is not
/// positive definite.
fn damped_step(ne: &NormalEquations, lambda: f64) -> Option<(Vec<DVector<f64>>, DVector<f64>)> {
    let ng = ne.v.nrows();
    let dg = jacobi_scale(&ne.v);
    let mut schur = scale_rows_cols(&ne.v, &dg, &dg);
    for i in 0..ng {
        schur[(i, i)] += lambda;
    }
    let mut rhs_g = ne.rhs_global.component_div(&dg);
    // Per camera: X = Û⁻¹Ŵ and y = Û⁻¹b̂, kept for the back-substitution.
    let mut back = Vec::with_capacity(ne.cameras.len());
    for sys in &ne.cameras {
        let dc = jacobi_scale(&sys.u);
        let mut u = scale_rows_cols(&sys.u, &dc, &dc);
        for i in 0..u.nrows() {
            u[(i, i)] += lambda;
        }
        let w = scale_rows_cols(&sys.w, &dc, &dg);
        let b = sys.rhs_camera.component_div(&dc);
        let chol = u.cholesky()?;
        let x = chol.solve(&w);
        let y = chol.solve(&b);
        if ng > 0 {
            schur -= w.transpose() * &x;
            rhs_g -= w.transpose() * &y;
        }
        back.push((dc, x, y));
    }
    let step_g_scaled = if ng > 0 {
        schur.cholesky()?.solve(&rhs_g)
    } else {
        DVector::zeros(0)
    };
    let steps_c = back
        .into_iter()
        .map(|(dc, x, y)| (y - x * &step_g_scaled).component_div(&dc))
        .collect();
    let step_g = step_g_scaled.component_div(&dg);
    let finite = step_g.iter().all(|v| v.is_finite());
    finite.then_some((steps_c, step_g))
}

fn add_intrinsics(k: &Intrinsics, indices: &[usize], delta: &[f64]) -> Intrinsics {
    let mut v = [k.fx_px, k.fy_px, k.cx_px, k.cy_px, k.k1, k.k2];
    for (&i, d) in indices.iter().zip(delta) {
        v[i] += d;
    }
    Intrinsics {
        fx_px: v[0],
        fy_px: v[1],
        cx_px: v[2],
        cy_px: v[3],
        k1: v[4],
        k2: v[5],
    }
}

fn rotate_left(r: &Rotation3<f64>, omega: Vector3<f64>) -> Rotation3<f64> {
    let mut updated = Rotation3::from_scaled_axis(omega) * r;
    updated.renormalize();
    updated
}

fn apply_step(
    params: &Parameters,
    layout: &Layout,
    steps_c: &[DVector<f64>],
    step_g: &DVector<f64>,
) -> Parameters {
    let mut out = params.clone();
    let idx = &layout.intrinsic_indices;
    for ((cam, step), cl) in out.cameras.iter_mut().zip(steps_c).zip(&layout.cameras) {
        if let Some(at) = cl.extrinsics {
            cam.rotation = rotate_left(&cam.rotation, Vector3::new(step[at], step[at + 1], step[at + 2]));
            cam.translation += Vector3::new(step[at + 3], step[at + 4], step[at + 5]);
        }
        if let Some(at) = cl.intrinsics {
            cam.intrinsics = add_intrinsics(&cam.intrinsics, idx, &step.as_slice()[at..at + idx.len()]);
        }
    }
    if let Some(at) = layout.shared_intrinsics {
        out.shared = add_intrinsics(&out.shared, idx, &step_g.as_slice()[at..at + idx.len()]);
    }
    for (placement, offset) in out.placements.iter_mut().zip(&layout.placement_offsets) {
        if let Some(at) = *offset {
            let s = step_g.as_slice();
            placement.rotation = rotate_left(&placement.rotation, Vector3::new(s[at], s[at + 1], s[at + 2]));
            placement.center += Vector3::new(s[at + 3], s[at + 4], s[at + 5]);
        }
    }
    out
}

/// Minimises the reprojection cost over the free parameters, in place.
pub(crate) fn refine(
    params: &mut Parameters,
    free: &FreeParameters,
    observations: &[Vec<Observation>],
    settings: &LmSettings,
) -> Result<SolverReport, BundleError> {
    let layout = Layout::new(params, free);
    let residuals = 2 * observations.iter().map(Vec::len).sum::<usize>();
    let mut ne = normal_equations(&layout, params, observations)?;
    let initial_cost = ne.cost;
    let mut report = SolverReport {
        iterations: 0,
        converged: false,
        initial_cost_px2: initial_cost,
        final_cost_px2: initial_cost,
        unknowns: layout.unknowns(),
        residuals,
    };
    if report.unknowns == 0 || initial_cost == 0.0 {
        report.converged = true;
        return Ok(report);
    }
    let mut lambda = 1e-3;
    while report.iterations < settings.max_iterations {
        let current = ne.cost;
        let mut accepted = None;
        while lambda < 1e16 {
            if let Some((steps_c, step_g)) = damped_step(&ne, lambda) {
                let candidate = apply_step(params, &layout, &steps_c, &step_g);
                let c = cost(&candidate, observations);
                if c < current {
                    accepted = Some((candidate, c));
                    break;
                }
            }
            lambda *= 10.0;
        }
        let Some((candidate, new_cost)) = accepted else {
            // No damping lowers the cost: a minimum to working precision.
            report.converged = true;
            break;
        };
        *params = candidate;
        report.iterations += 1;
        lambda = (lambda / 10.0).max(1e-12);
        ne = normal_equations(&layout, params, observations)?;
        if current - new_cost <= settings.relative_cost_tolerance * current {
            report.converged = true;
            break;
        }
    }
    report.final_cost_px2 = ne.cost;
    Ok(report)
}

/// Marginal covariances of the free parameters at the current point, as the
/// Gauss–Newton approximation σ²·(JᵀJ)⁻¹ with σ² = Σ‖e‖²/(residuals − unknowns): they hold
/// if the model is right and the detection errors are independent.
pub(crate) struct Covariances {
    pub layout: Layout,
    /// Per camera, over its block (order of [`CameraLayout`]).
    pub cameras: Vec<DMatrix<f64>>,
    /// Over the global block: shared intrinsics, then the free placements.
    pub global: DMatrix<f64>,
}

/// The covariances at `params`; `None` if there are no more residuals than unknowns or
/// JᵀJ is singular (a parameter is not determined).
pub(crate) fn covariances(
    params: &Parameters,
    free: &FreeParameters,
    observations: &[Vec<Observation>],
) -> Result<Option<Covariances>, BundleError> {
    let layout = Layout::new(params, free);
    let residuals = 2 * observations.iter().map(Vec::len).sum::<usize>();
    let unknowns = layout.unknowns();
    if residuals <= unknowns {
        return Ok(None);
    }
    let ne = normal_equations(&layout, params, observations)?;
    let sigma2 = ne.cost / (residuals - unknowns) as f64;
    // Inverse of the block-arrow matrix, in Jacobi-scaled form: with X = U⁻¹W and the
    // Schur complement S = V − WᵀX, Cov_gg = S⁻¹ and Cov_cc = U⁻¹ + X·S⁻¹·Xᵀ.
    let dg = jacobi_scale(&ne.v);
    let mut schur = scale_rows_cols(&ne.v, &dg, &dg);
    let mut parts = Vec::with_capacity(ne.cameras.len());
    for sys in &ne.cameras {
        let dc = jacobi_scale(&sys.u);
        let u = scale_rows_cols(&sys.u, &dc, &dc);
        let w = scale_rows_cols(&sys.w, &dc, &dg);
        let Some(chol) = u.cholesky() else {
            return Ok(None);
        };
        let x = chol.solve(&w);
        if !dg.is_empty() {
            schur -= w.transpose() * &x;
        }
        parts.push((dc, chol.inverse(), x));
    }
    let schur_inv = if !dg.is_empty() {
        match schur.cholesky() {
            Some(c) => c.inverse(),
            None => return Ok(None),
        }
    } else {
        DMatrix::zeros(0, 0)
    };
    let unscale = |m: &DMatrix<f64>, d: &DVector<f64>| scale_rows_cols(m, d, d) * sigma2;
    let cameras = parts
        .into_iter()
        .map(|(dc, u_inv, x)| {
            let scaled = if !dg.is_empty() {
                u_inv + &x * &schur_inv * x.transpose()
            } else {
                u_inv
            };
            unscale(&scaled, &dc)
        })
        .collect();
    let global = unscale(&schur_inv, &dg);
    Ok(Some(Covariances {
        layout,
        cameras,
        global,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    fn lens() -> Intrinsics {
        Intrinsics {
            fx_px: 1500.0,
            fy_px: 1490.0,
            cx_px: 322.0,
            cy_px: 236.0,
            k1: -0.2,
            k2: 0.1,
        }
    }

    #[test]
    fn bundle_projection_jacobians_match_finite_differences() {
        let k = lens();
        let p = Vector3::new(0.05, -0.03, 0.4);
        let (px, d_p, d_k) = project_with_jacobians(&k, &p).unwrap();
        for a in 0..3 {
            let mut q = p;
            let h = 1e-7;
            q[a] += h;
            let (qx, ..) = project_with_jacobians(&k, &q).unwrap();
            let num = (qx - px) / h;
            assert!((num - d_p.column(a)).norm() < 1e-4 * d_p.column(a).norm().max(1.0));
        }
        for i in 0..6 {
            let h = 1e-6;
            let mut delta = [0.0; 6];
            delta[i] = h;
            let kk = add_intrinsics(&k, &[0, 1, 2, 3, 4, 5], &delta);
            let (qx, ..) = project_with_jacobians(&kk, &p).unwrap();
            let num = (qx - px) / h;
            assert!(
                (num - d_k.column(i)).norm() < 1e-5 * d_k.column(i).norm().max(1.0),
                "{i}"
            );
        }
    }

    /// Two cameras, two placements (the first fixed), exact data: the solver recovers a
    /// perturbed start, with per-camera or shared intrinsics.
    #[test]
    fn bundle_recovers_a_perturbed_start_exactly() {
        let board: Vec<Vector3<f64>> = (0..7)
            .flat_map(|r| {
                (0..7).map(move |c| Vector3::new(f64::from(c) - 3.0, f64::from(r) - 3.0, 0.0) * 0.02)
            })
            .collect();
        let placements = vec![
            Pose {
                rotation: Rotation3::identity(),
                center: Point3::origin(),
            },
            Pose {
                rotation: Rotation3::from_euler_angles(0.3, -0.2, 0.5),
                center: Point3::new(0.01, -0.02, 0.03),
            },
        ];
        let poses = [
            Pose::look_at(Point3::new(0.1, -0.2, 0.5), Point3::origin(), 5.0).unwrap(),
            Pose::look_at(Point3::new(-0.3, 0.1, 0.45), Point3::origin(), -10.0).unwrap(),
        ];
        for sharing in [IntrinsicsSharing::Shared, IntrinsicsSharing::PerCamera] {
            let truth = Parameters {
                cameras: poses.iter().map(|p| CameraParams::from_pose(p, lens())).collect(),
                placements: placements.clone(),
                shared: lens(),
                sharing,
            };
            let observations: Vec<Vec<Observation>> = (0..2)
                .map(|c| {
                    (0..2)
                        .flat_map(|j| board.iter().map(move |m| (j, *m)))
                        .map(|(j, m)| {
                            let pl = &truth.placements[j];
                            let world = pl.rotation * m + pl.center.coords;
                            let cam = &truth.cameras[c];
                            let p = cam.rotation * world + cam.translation;
                            Observation {
                                placement: j,
                                board_point: m,
                                pixel: truth.intrinsics(c).distort_to_pixel(p.x / p.z, p.y / p.z),
                            }
                        })
                        .collect()
                })
                .collect();
            let mut start = truth.clone();
            let nudge = |k: &Intrinsics| Intrinsics {
                fx_px: k.fx_px * 1.03,
                fy_px: k.fy_px * 0.98,
                cx_px: k.cx_px + 4.0,
                k1: 0.0,
                k2: 0.0,
                ..*k
            };
            start.shared = nudge(&start.shared);
            for cam in &mut start.cameras {
                cam.intrinsics = nudge(&cam.intrinsics);
                cam.rotation = rotate_left(&cam.rotation, Vector3::new(0.01, -0.02, 0.015));
                cam.translation += Vector3::new(0.004, -0.003, 0.01);
            }
            start.placements[1].center += Vector3::new(0.003, 0.002, -0.001);
            let free = FreeParameters {
                camera_extrinsics: true,
                intrinsics: [true; 6],
                camera_intrinsics: vec![true; 2],
                placements: vec![false, true],
            };
            let settings = LmSettings {
                max_iterations: 100,
                relative_cost_tolerance: 1e-15,
            };
            let report = refine(&mut start, &free, &observations, &settings).unwrap();
            assert!(report.final_cost_px2 < 1e-12, "{sharing:?}: {report:?}");
            for c in 0..2 {
                let (a, b) = (start.intrinsics(c), truth.intrinsics(c));
                assert!(
                    (a.fx_px - b.fx_px).abs() < 1e-5 && (a.k1 - b.k1).abs() < 1e-7,
                    "{a:?}"
                );
                let (pa, pb) = (start.cameras[c].pose(), truth.cameras[c].pose());
                assert!((pa.center - pb.center).norm() < 1e-9);
            }
        }
    }
}
