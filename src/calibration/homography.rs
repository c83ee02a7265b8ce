//! Plane-to-plane homographies: fitted to point pairs by the normalised direct linear
//! transform (Hartley & Zisserman, Algorithm 4.2), applied to points.
//!
//! A homography maps `p` to `(H·[p, 1])` dehomogenised. The pinhole image of a planar
//! target is exactly one (lens distortion aside), so it both predicts where unseen grid
//! points lie and starts the planar calibration of a camera.

use nalgebra::{DMatrix, Matrix3, Point2, Vector3};

/// A projective map of the plane, `p ↦ H·[p, 1]` dehomogenised.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Homography {
    /// H, scaled so that its Frobenius norm is 1.
    pub matrix: Matrix3<f64>,
}

impl Homography {
    /// The least-squares (algebraic) fit mapping each `from` onto its `to`, after moving
    /// both point sets to their centroid at a mean distance of √2. `None` for fewer than
    /// four pairs or a degenerate configuration (e.g. three or more of four points on a line,
    /// or all points on one line).
    pub fn fit(pairs: &[(Point2<f64>, Point2<f64>)]) -> Option<Homography> {
        if pairs.len() < 4 {
            return None;
        }
        let from: Vec<Point2<f64>> = pairs.iter().map(|p| p.0).collect();
        let to: Vec<Point2<f64>> = pairs.iter().map(|p| p.1).collect();
        let (t_from, t_to) = (normalising_transform(&from)?, normalising_transform(&to)?);
        // Two rows per pair; at least 9 rows so that the SVD yields the full 9×9 V.
        let rows = (2 * pairs.len()).max(9);
        let mut a = DMatrix::<f64>::zeros(rows, 9);
        for (k, (p, q)) in from.iter().zip(&to).enumerate() {
            let p = t_from * Vector3::new(p.x, p.y, 1.0);
            let q = t_to * Vector3::new(q.x, q.y, 1.0);
            let (x, y, u, v) = (p.x / p.z, p.y / p.z, q.x / q.z, q.y / q.z);
            let r = 2 * k;
            // u·(h3·p) − h1·p = 0 and v·(h3·p) − h2·p = 0.
            a.row_mut(r)
                .copy_from_slice(&[-x, -y, -1.0, 0.0, 0.0, 0.0, u * x, u * y, u]);
            a.row_mut(r + 1)
                .copy_from_slice(&[0.0, 0.0, 0.0, -x, -y, -1.0, v * x, v * y, v]);
        }
        let svd = a.svd(false, true);
        let v_t = svd.v_t?;
        let mut order: Vec<usize> = (0..svd.singular_values.len()).collect();
        order.sort_by(|&i, &j| svd.singular_values[i].total_cmp(&svd.singular_values[j]));
        let (smallest, next) = (order[0], order[1]);
        // A second (near-)null vector: the points do not fix the map.
        if svd.singular_values[next] <= 1e-9 * svd.singular_values[order[order.len() - 1]] {
            return None;
        }
        let h = v_t.row(smallest);
        let normalised = Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8]);
        let matrix = t_to.try_inverse()? * normalised * t_from;
        let norm = matrix.norm();
        (norm > 0.0 && matrix.iter().all(|v| v.is_finite())).then(|| Homography {
            matrix: matrix / norm,
        })
    }

    /// The image of `p`; `None` if it maps to (or near) the line at infinity.
    pub fn apply(&self, p: &Point2<f64>) -> Option<Point2<f64>> {
        let q = self.matrix * Vector3::new(p.x, p.y, 1.0);
        let scale = q.x.abs().max(q.y.abs()).max(1.0);
        (q.z.abs() > 1e-12 * scale).then(|| Point2::new(q.x / q.z, q.y / q.z))
    }

    /// The inverse map; `None` if H is singular.
    pub fn inverse(&self) -> Option<Homography> {
        let inv = self.matrix.try_inverse()?;
        Some(Homography {
            matrix: inv / inv.norm(),
        })
    }
}

/// The similarity that moves `points` to their centroid and scales their mean distance
/// from it to √2; `None` if they all coincide.
fn normalising_transform(points: &[Point2<f64>]) -> Option<Matrix3<f64>> {
    let n = points.len() as f64;
    let centroid = points.iter().map(|p| p.coords).sum::<nalgebra::Vector2<f64>>() / n;
    let mean_distance = points.iter().map(|p| (p.coords - centroid).norm()).sum::<f64>() / n;
    if !(mean_distance > 0.0 && mean_distance.is_finite()) {
        return None;
    }
    let s = std::f64::consts::SQRT_2 / mean_distance;
    Some(Matrix3::new(
        s,
        0.0,
        -s * centroid.x,
        0.0,
        s,
        -s * centroid.y,
        0.0,
        0.0,
        1.0,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn known() -> Homography {
        Homography {
            matrix: Matrix3::new(1.2, 0.1, 300.0, -0.05, 0.9, 200.0, 1e-4, -2e-4, 1.0),
        }
    }

    #[test]
    fn homography_fit_recovers_a_known_map() {
        let h = known();
        let pairs: Vec<_> = (0..11)
            .flat_map(|r| (0..11).map(move |c| Point2::new(f64::from(c), f64::from(r)) * 8.0))
            .map(|p| (p, h.apply(&p).unwrap()))
            .collect();
        let fitted = Homography::fit(&pairs).unwrap();
        for (p, q) in &pairs {
            assert!((fitted.apply(p).unwrap() - q).norm() < 1e-9);
        }
        // Four points suffice; the inverse maps back.
        let four = [pairs[0], pairs[10], pairs[120], pairs[110]];
        let fitted = Homography::fit(&four).unwrap();
        let back = fitted.inverse().unwrap();
        for (p, q) in &pairs {
            assert!((fitted.apply(p).unwrap() - q).norm() < 1e-8);
            assert!((back.apply(q).unwrap() - p).norm() < 1e-8);
        }
    }

    #[test]
    fn homography_fit_refuses_degenerate_points() {
        let line: Vec<_> = (0..6)
            .map(|k| {
                let p = Point2::new(f64::from(k), 2.0 * f64::from(k));
                (p, p)
            })
            .collect();
        assert!(Homography::fit(&line).is_none());
        assert!(Homography::fit(&line[..3]).is_none());
    }
}
