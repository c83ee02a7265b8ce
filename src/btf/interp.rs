//! Interpolation between the rig's sampled directions: barycentric weights on a
//! triangulation of the hemisphere.
//!
//! The directions are mapped to the disk by the azimuthal equidistant projection
//! `p = θ·(cos φ, sin φ)` (θ from the normal), which keeps the rings of the dome as
//! circles and distorts little near the pole, and triangulated there (Delaunay,
//! `delaunator`). A query inside a triangle gets that triangle's barycentric weights; one
//! outside the hull (beyond the outermost ring, or below the horizon) is projected onto
//! the nearest hull edge and interpolated along it. The weights are non-negative, sum
//! to 1, and reproduce a sampled direction exactly.

use nalgebra::{Vector2, Vector3};

/// A triangulated set of directions.
#[derive(Clone, Debug)]
pub struct DirectionMesh {
    points: Vec<Vector2<f64>>,
    /// Vertex triples, counter-clockwise.
    triangles: Vec<[usize; 3]>,
    /// Hull vertices in order.
    hull: Vec<usize>,
}

/// The projection of a direction to the disk.
fn project(d: &Vector3<f64>) -> Vector2<f64> {
    let n = d.norm();
    if n == 0.0 || !n.is_finite() {
        return Vector2::zeros();
    }
    let d = d / n;
    let rho = d.x.hypot(d.y);
    if rho < 1e-15 {
        return Vector2::zeros();
    }
    let theta = rho.atan2(d.z);
    Vector2::new(d.x, d.y) * (theta / rho)
}

impl DirectionMesh {
    pub fn new(directions: &[Vector3<f64>]) -> DirectionMesh {
        let points: Vec<Vector2<f64>> = directions.iter().map(project).collect();
        let dp: Vec<delaunator::Point> = points
            .iter()
            .map(|p| delaunator::Point { x: p.x, y: p.y })
            .collect();
        let t = delaunator::triangulate(&dp);
        let triangles = t.triangles.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
        DirectionMesh {
            points,
            triangles,
            hull: t.hull,
        }
    }

    pub fn triangle_count(&self) -> usize {
        self.triangles.len()
    }

    /// Up to three (direction index, weight) pairs for `omega`; weights sum to 1.
    pub fn weights(&self, omega: &Vector3<f64>) -> [(usize, f64); 3] {
        let q = project(omega);
        let none = [(0, 0.0), (0, 0.0), (0, 0.0)];
        if self.points.is_empty() {
            return none;
        }
        for t in &self.triangles {
            let [a, b, c] = t.map(|i| self.points[i]);
            let det = (b - a).perp(&(c - a));
            if det.abs() < 1e-300 {
                continue;
            }
            let wb = (q - a).perp(&(c - a)) / det;
            let wc = (b - a).perp(&(q - a)) / det;
            let wa = 1.0 - wb - wc;
            let eps = -1e-12;
            if wa >= eps && wb >= eps && wc >= eps {
                let (wa, wb, wc) = (wa.max(0.0), wb.max(0.0), wc.max(0.0));
                let s = wa + wb + wc;
                return [(t[0], wa / s), (t[1], wb / s), (t[2], wc / s)];
            }
        }
        // Outside the hull (or a degenerate set): the nearest point on the boundary.
        let ring: Vec<usize> = if self.hull.len() >= 2 {
            self.hull.clone()
        } else {
            (0..self.points.len()).collect()
        };
        let mut best = (f64::INFINITY, [(ring[0], 1.0), (0, 0.0), (0, 0.0)]);
        for (i, &ia) in ring.iter().enumerate() {
            let ib = ring[(i + 1) % ring.len()];
            let (a, b) = (self.points[ia], self.points[ib]);
            let ab = b - a;
            let len2 = ab.norm_squared();
            let s = if len2 > 0.0 {
                ((q - a).dot(&ab) / len2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let d = (a + ab * s - q).norm_squared();
            if d < best.0 {
                best = (d, [(ia, 1.0 - s), (ib, s), (0, 0.0)]);
            }
        }
        best.1
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::direction_from_spherical;

    fn rings() -> Vec<Vector3<f64>> {
        let mut d = vec![direction_from_spherical(0.0, 0.0).into_inner()];
        for (theta, n) in [(30.0, 6), (60.0, 12)] {
            for i in 0..n {
                d.push(direction_from_spherical(theta, 360.0 * f64::from(i) / f64::from(n)).into_inner());
            }
        }
        d
    }

    #[test]
    fn sampled_directions_are_reproduced_and_weights_sum_to_one() {
        let dirs = rings();
        let mesh = DirectionMesh::new(&dirs);
        assert!(mesh.triangle_count() >= dirs.len());
        for (i, d) in dirs.iter().enumerate() {
            let w = mesh.weights(d);
            let own: f64 = w.iter().filter(|(j, _)| *j == i).map(|(_, x)| x).sum();
            assert!((own - 1.0).abs() < 1e-9, "direction {i}: weight {own}");
        }
        for (theta, phi) in [(10.0, 20.0), (45.0, -100.0), (80.0, 33.0), (95.0, 0.0)] {
            let w = mesh.weights(&direction_from_spherical(theta, phi));
            let s: f64 = w.iter().map(|(_, x)| x).sum();
            assert!((s - 1.0).abs() < 1e-12 && w.iter().all(|(_, x)| *x >= 0.0));
        }
    }

    #[test]
    fn linear_functions_of_the_projection_are_interpolated_exactly() {
        let dirs = rings();
        let mesh = DirectionMesh::new(&dirs);
        let f = |d: &Vector3<f64>| {
            let p = project(d);
            2.0 * p.x - 0.5 * p.y + 1.0
        };
        let q = direction_from_spherical(41.0, 57.0);
        let v: f64 = mesh.weights(&q).iter().map(|(i, w)| w * f(&dirs[*i])).sum();
        assert!((v - f(&q)).abs() < 1e-12);
    }
}
