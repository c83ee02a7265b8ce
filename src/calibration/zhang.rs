//! Zhang's closed-form initialisation of a planar calibration (Z. Zhang, "A flexible new
//! technique for camera calibration", IEEE TPAMI 22(11), 2000): intrinsics from the
//! homographies of board views (§3.1, eq. 3–9, Appendix B) and a view's extrinsics from its
//! homography and the intrinsics (§3.1, Appendix C).
//!
//! The homographies map board coordinates (metres, z = 0) to pixels. Skew is fixed at 0
//! (Zhang's γ = 0, imposed by dropping B12 from b). Lens distortion is ignored here; the
//! maximum-likelihood refinement (eq. 14) estimates it.

use nalgebra::{DMatrix, Matrix3, Rotation3, Vector3};

use super::homography::Homography;

/// Pinhole intrinsics from the closed form: focal lengths and principal point, pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PinholeIntrinsics {
    pub fx_px: f64,
    pub fy_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
}

impl PinholeIntrinsics {
    /// Zhang's A (eq. 1) with γ = 0.
    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(
            self.fx_px, 0.0, self.cx_px, 0.0, self.fy_px, self.cy_px, 0.0, 0.0, 1.0,
        )
    }
}

/// How the principal point is treated by the closed form.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PrincipalPoint {
    /// Estimated with the focal lengths (Appendix B): b has five unknowns.
    Estimated,
    /// Held at the given pixel position; only α and β are estimated.
    Fixed { cx_px: f64, cy_px: f64 },
}

/// Zhang's v_ij (eq. 7) of the homography `h` (columns h_i = [h_i1, h_i2, h_i3]ᵀ), so that
/// h_iᵀ B h_j = v_ijᵀ b with b = [B11, B12, B22, B13, B23, B33]ᵀ (eq. 6).
fn v(h: &Matrix3<f64>, i: usize, j: usize) -> [f64; 6] {
    let (hi, hj) = (h.column(i), h.column(j));
    [
        hi[0] * hj[0],
        hi[0] * hj[1] + hi[1] * hj[0],
        hi[1] * hj[1],
        hi[2] * hj[0] + hi[0] * hj[2],
        hi[2] * hj[1] + hi[1] * hj[2],
        hi[2] * hj[2],
    ]
}

/// The closed-form intrinsics shared by the cameras that took `homographies` (all at one
/// resolution). `scale_px` and `centre_px` condition the system: pixels are mapped to
/// (p − centre)/scale before eq. 9 is solved (use the image centre and a nominal focal
/// length). `None` if the constraints admit no positive-definite B (too few or degenerate
/// views, e.g. all fronto-parallel).
pub fn closed_form_intrinsics(
    homographies: &[Homography],
    principal_point: PrincipalPoint,
    centre_px: (f64, f64),
    scale_px: f64,
) -> Option<PinholeIntrinsics> {
    if !(scale_px.is_finite() && scale_px > 0.0) {
        return None;
    }
    // Conditioning: N maps pixels to centred, scaled coordinates; N·H is then the homography
    // of a camera with intrinsics N·A.
    let (ox, oy) = match principal_point {
        PrincipalPoint::Estimated => centre_px,
        PrincipalPoint::Fixed { cx_px, cy_px } => (cx_px, cy_px),
    };
    let n = Matrix3::new(
        1.0 / scale_px,
        0.0,
        -ox / scale_px,
        0.0,
        1.0 / scale_px,
        -oy / scale_px,
        0.0,
        0.0,
        1.0,
    );
    // Which components of b are unknown: γ = 0 drops B12; a fixed principal point (at the
    // origin after N) also drops B13 and B23.
    let unknowns: &[usize] = match principal_point {
        PrincipalPoint::Estimated => &[0, 2, 3, 4, 5],
        PrincipalPoint::Fixed { .. } => &[0, 2, 5],
    };
    let rows = 2 * homographies.len();
    if rows < unknowns.len() - 1 {
        return None;
    }
    // V·b = 0 (eq. 9): per view v_12ᵀ and (v_11 − v_22)ᵀ (eq. 8), each view's pair of rows
    // weighted equally by normalising [h1 h2] (the constraints do not involve h3).
    let mut v_matrix = DMatrix::<f64>::zeros(rows.max(unknowns.len()), unknowns.len());
    for (k, h) in homographies.iter().enumerate() {
        let mut hn = n * h.matrix;
        let norm = hn.fixed_columns::<2>(0).norm();
        if !(norm > 0.0 && norm.is_finite()) {
            return None;
        }
        hn /= norm;
        let (v12, v11, v22) = (v(&hn, 0, 1), v(&hn, 0, 0), v(&hn, 1, 1));
        for (c, &u) in unknowns.iter().enumerate() {
            v_matrix[(2 * k, c)] = v12[u];
            v_matrix[(2 * k + 1, c)] = v11[u] - v22[u];
        }
    }
    let svd = v_matrix.svd(false, true);
    let v_t = svd.v_t?;
    let sv = &svd.singular_values;
    let mut order: Vec<usize> = (0..sv.len()).collect();
    order.sort_by(|&a, &b| sv[a].total_cmp(&sv[b]));
    let (smallest, next, largest) = (order[0], order[1], order[order.len() - 1]);
    // A second (near-)null vector: the views do not fix B (e.g. all fronto-parallel).
    if sv[next] <= 1e-9 * sv[largest] {
        return None;
    }
    let mut b = [0.0; 6];
    for (c, &u) in unknowns.iter().enumerate() {
        b[u] = v_t[(smallest, c)];
    }
    // b is defined up to sign: B = λ·A⁻ᵀA⁻¹ with B11 > 0.
    if b[0] < 0.0 {
        b.iter_mut().for_each(|x| *x = -*x);
    }
    let [b11, _b12, b22, b13, b23, b33] = b;
    // Appendix B with B12 = 0: v0 = −B23/B22, λ = B33 − (B13² − v0·B11·B23)/B11,
    // α = √(λ/B11), β = √(λ/B22), u0 = −B13/B11.
    if !(b11 > 0.0 && b22 > 0.0) {
        return None;
    }
    let v0 = -b23 / b22;
    let lambda = b33 - (b13 * b13 - v0 * b11 * b23) / b11;
    if lambda.is_nan() || lambda <= 0.0 {
        return None;
    }
    let alpha = (lambda / b11).sqrt();
    let beta = (lambda / b22).sqrt();
    let u0 = -b13 / b11;
    // Undo the conditioning: A = N⁻¹·A_n.
    let k = PinholeIntrinsics {
        fx_px: alpha * scale_px,
        fy_px: beta * scale_px,
        cx_px: u0 * scale_px + ox,
        cy_px: v0 * scale_px + oy,
    };
    [k.fx_px, k.fy_px, k.cx_px, k.cy_px]
        .iter()
        .all(|x| x.is_finite())
        .then_some(k)
}

/// A view's extrinsics: board-to-camera rotation and translation, `p_cam = R·P + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BoardInCamera {
    pub rotation: Rotation3<f64>,
    pub translation: Vector3<f64>,
}

/// The extrinsics of one view from its homography and the intrinsics (§3.1):
/// r1 = λA⁻¹h1, r2 = λA⁻¹h2, r3 = r1 × r2, t = λA⁻¹h3, with λ = 1/‖A⁻¹h1‖ (here the mean
/// of 1/‖A⁻¹h1‖ and 1/‖A⁻¹h2‖) and its sign chosen so that the board lies in front of the
/// camera (t_z > 0). Q = [r1 r2 r3] is replaced by the nearest rotation (Appendix C).
pub fn extrinsics_from_homography(h: &Homography, k: &PinholeIntrinsics) -> Option<BoardInCamera> {
    let a_inv = k.matrix().try_inverse()?;
    let m = a_inv * h.matrix;
    let (c1, c2, c3) = (m.column(0), m.column(1), m.column(2));
    let (n1, n2) = (c1.norm(), c2.norm());
    if !(n1 > 0.0 && n2 > 0.0) {
        return None;
    }
    let mut lambda = 2.0 / (n1 + n2);
    if c3[2] * lambda < 0.0 {
        lambda = -lambda;
    }
    let r1: Vector3<f64> = c1 * lambda;
    let r2: Vector3<f64> = c2 * lambda;
    let t: Vector3<f64> = c3 * lambda;
    let q = Matrix3::from_columns(&[r1, r2, r1.cross(&r2)]);
    Some(BoardInCamera {
        rotation: nearest_rotation(&q)?,
        translation: t,
    })
}

/// The rotation nearest to `q` in the Frobenius norm: U·diag(1, 1, det(UVᵀ))·Vᵀ from the
/// SVD q = U·S·Vᵀ (Zhang 2000, Appendix C, with the reflection case excluded).
pub fn nearest_rotation(q: &Matrix3<f64>) -> Option<Rotation3<f64>> {
    let svd = q.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let d = (u * v_t).determinant().signum();
    let r = u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * v_t;
    r.iter()
        .all(|x| x.is_finite())
        .then(|| Rotation3::from_matrix_unchecked(r))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point2;

    fn camera() -> PinholeIntrinsics {
        PinholeIntrinsics {
            fx_px: 1200.0,
            fy_px: 1190.0,
            cx_px: 330.0,
            cy_px: 235.0,
        }
    }

    fn view(rv: Vector3<f64>, t: Vector3<f64>) -> (Homography, BoardInCamera) {
        let r = Rotation3::from_scaled_axis(rv);
        let m = r.matrix();
        let h = camera().matrix() * Matrix3::from_columns(&[m.column(0).into(), m.column(1).into(), t]);
        let pairs: Vec<_> = (0..11)
            .flat_map(|i| (0..11).map(move |j| (i, j)))
            .map(|(i, j)| {
                let p = Point2::new((f64::from(i) - 5.0) * 0.01, (f64::from(j) - 5.0) * 0.01);
                let q = h * Vector3::new(p.x, p.y, 1.0);
                (p, Point2::new(q.x / q.z, q.y / q.z))
            })
            .collect();
        let fitted = Homography::fit(&pairs).expect("a regular grid");
        (
            fitted,
            BoardInCamera {
                rotation: r,
                translation: t,
            },
        )
    }

    fn views() -> Vec<(Homography, BoardInCamera)> {
        vec![
            view(Vector3::new(0.3, 0.1, 0.2), Vector3::new(0.01, -0.02, 0.5)),
            view(Vector3::new(-0.2, 0.35, -0.1), Vector3::new(-0.02, 0.01, 0.55)),
            view(Vector3::new(0.1, -0.3, 1.2), Vector3::new(0.0, 0.015, 0.45)),
        ]
    }

    #[test]
    fn zhang_closed_form_recovers_exact_intrinsics() {
        let v = views();
        let hs: Vec<_> = v.iter().map(|(h, _)| *h).collect();
        let k = closed_form_intrinsics(&hs, PrincipalPoint::Estimated, (320.0, 240.0), 1000.0).unwrap();
        let t = camera();
        for (a, b) in [
            (k.fx_px, t.fx_px),
            (k.fy_px, t.fy_px),
            (k.cx_px, t.cx_px),
            (k.cy_px, t.cy_px),
        ] {
            assert!((a - b).abs() < 1e-6, "{k:?}");
        }
        // With the principal point fixed at its true value, two views suffice.
        let fixed = PrincipalPoint::Fixed {
            cx_px: t.cx_px,
            cy_px: t.cy_px,
        };
        let k = closed_form_intrinsics(&hs[..2], fixed, (320.0, 240.0), 1000.0).unwrap();
        assert!((k.fx_px - t.fx_px).abs() < 1e-6 && (k.fy_px - t.fy_px).abs() < 1e-6);
        for (h, truth) in &v {
            let e = extrinsics_from_homography(h, &k).unwrap();
            assert!((e.rotation.matrix() - truth.rotation.matrix()).norm() < 1e-8);
            assert!((e.translation - truth.translation).norm() < 1e-9);
        }
    }

    #[test]
    fn zhang_closed_form_refuses_fronto_parallel_views() {
        let hs: Vec<_> = (0..3)
            .map(|k| {
                view(
                    Vector3::new(0.0, 0.0, 0.4 * f64::from(k)),
                    Vector3::new(0.0, 0.0, 0.5),
                )
                .0
            })
            .collect();
        assert!(closed_form_intrinsics(&hs, PrincipalPoint::Estimated, (320.0, 240.0), 1000.0).is_none());
    }
}
