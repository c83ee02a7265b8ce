//! Triangle meshes: OBJ files (read with `tobj`), a bounding-volume hierarchy for the
//! primary and shadow rays, smooth vertex normals when the file has them, and the tangent
//! frame and surface coordinates (metres) that the flake synthesis needs.
//!
//! - Tangent: `∂P/∂u` of the texture coordinates when the file has them, else the world x
//!   axis (y on faces nearly ⊥ x) projected onto the tangent plane; either way made
//!   orthogonal to the shading normal.
//! - Surface coordinates: the texture coordinates × the area-weighted mean `|∂P/∂u|` and
//!   `|∂P/∂v|` (metres per uv unit), else the hit point projected on the triangle's plane
//!   in the tangent frame of its flat normal.
//! - BVH: median split of the triangle centroids along the longest axis, ≤ 4 triangles
//!   per leaf; closest-hit and any-hit traversal with the slab test, Möller–Trumbore
//!   triangles.

use std::path::Path;

use nalgebra::Vector3;

use super::RenderError;
use super::shapes::Hit;

/// Triangles per BVH leaf, at most.
const LEAF_SIZE: usize = 4;

/// An axis-aligned box.
#[derive(Clone, Copy, Debug)]
struct Aabb {
    lo: Vector3<f64>,
    hi: Vector3<f64>,
}

impl Aabb {
    fn empty() -> Aabb {
        Aabb {
            lo: Vector3::repeat(f64::INFINITY),
            hi: Vector3::repeat(f64::NEG_INFINITY),
        }
    }

    fn grow(&mut self, p: &Vector3<f64>) {
        self.lo = self.lo.inf(p);
        self.hi = self.hi.sup(p);
    }

    /// Entry distance of the ray (origin `o`, inverse direction `inv`) in `[t_min, t_max]`.
    fn entry(&self, o: &Vector3<f64>, inv: &Vector3<f64>, t_min: f64, t_max: f64) -> Option<f64> {
        let (mut t0, mut t1) = (t_min, t_max);
        for k in 0..3 {
            let a = (self.lo[k] - o[k]) * inv[k];
            let b = (self.hi[k] - o[k]) * inv[k];
            let (near, far) = if a <= b { (a, b) } else { (b, a) };
            // NaN (0·∞ on a face) keeps the current bound.
            t0 = if near > t0 { near } else { t0 };
            t1 = if far < t1 { far } else { t1 };
            if t0 > t1 {
                return None;
            }
        }
        Some(t0)
    }
}

/// A BVH node: a leaf holds `order[start..start + count]`; an inner node (`count == 0`)
/// has its first child right after it and its second at `second`.
#[derive(Clone, Copy, Debug)]
struct Node {
    bounds: Aabb,
    start: u32,
    count: u32,
    second: u32,
}

/// A triangle mesh with its BVH.
#[derive(Clone)]
pub struct TriangleMesh {
    pub positions: Vec<Vector3<f64>>,
    /// Unit vertex normals, one per position, or empty (flat shading).
    pub normals: Vec<Vector3<f64>>,
    /// Texture coordinates, one per position, or empty.
    pub uvs: Vec<[f64; 2]>,
    pub triangles: Vec<[u32; 3]>,
    /// Metres per texture-coordinate unit, along u and along v.
    uv_scale_m: [f64; 2],
    /// [`Self::bounding_sphere`], computed once.
    sphere: (Vector3<f64>, f64),
    nodes: Vec<Node>,
    /// Triangle indices in leaf order.
    order: Vec<u32>,
}

impl std::fmt::Debug for TriangleMesh {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "TriangleMesh({} vertices, {} triangles, normals: {}, uvs: {}, {} BVH nodes)",
            self.positions.len(),
            self.triangles.len(),
            !self.normals.is_empty(),
            !self.uvs.is_empty(),
            self.nodes.len()
        )
    }
}

/// Möller–Trumbore: `(t, b1, b2)` of the ray's hit with triangle (p0, p1, p2), if any,
/// with `t > t_min`.
pub fn intersect_triangle(
    o: &Vector3<f64>,
    d: &Vector3<f64>,
    [p0, p1, p2]: [&Vector3<f64>; 3],
    t_min: f64,
) -> Option<(f64, f64, f64)> {
    let e1 = p1 - p0;
    let e2 = p2 - p0;
    let p = d.cross(&e2);
    let det = e1.dot(&p);
    if det.abs() < 1e-300 {
        return None;
    }
    let inv = 1.0 / det;
    let s = o - p0;
    let b1 = s.dot(&p) * inv;
    if !(0.0..=1.0).contains(&b1) {
        return None;
    }
    let q = s.cross(&e1);
    let b2 = d.dot(&q) * inv;
    if b2 < 0.0 || b1 + b2 > 1.0 {
        return None;
    }
    let t = e2.dot(&q) * inv;
    (t > t_min).then_some((t, b1, b2))
}

/// A unit vector ⊥ `n`: `a` (x, or y when `n` is nearly along x) projected on the plane.
fn tangent_from_axis(n: &Vector3<f64>) -> Vector3<f64> {
    let a = if n.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    (a - n * n.dot(&a)).normalize()
}

impl TriangleMesh {
    /// A mesh from its parts; degenerate (zero-area) triangles are dropped. Errors name
    /// the first bad element.
    pub fn new(
        positions: Vec<Vector3<f64>>,
        normals: Vec<Vector3<f64>>,
        uvs: Vec<[f64; 2]>,
        triangles: Vec<[u32; 3]>,
    ) -> Result<TriangleMesh, String> {
        let n = positions.len();
        if let Some(i) = positions.iter().position(|p| !p.iter().all(|v| v.is_finite())) {
            return Err(format!("vertex {i} is not finite: {:?}", positions[i]));
        }
        if !normals.is_empty() && normals.len() != n {
            return Err(format!("{} normals for {n} vertices", normals.len()));
        }
        if !uvs.is_empty() && uvs.len() != n {
            return Err(format!("{} texture coordinates for {n} vertices", uvs.len()));
        }
        if let Some(t) = triangles.iter().position(|t| t.iter().any(|&i| i as usize >= n)) {
            return Err(format!("triangle {t} indexes vertex {:?} of {n}", triangles[t]));
        }
        let mut normals = normals;
        for v in normals.iter_mut() {
            let len = v.norm();
            // A zero or broken normal falls back to the face normal (marked by zero).
            *v = if len.is_finite() && len > 0.0 {
                *v / len
            } else {
                Vector3::zeros()
            };
        }
        let area = |t: &[u32; 3]| {
            let [a, b, c] = t.map(|i| positions[i as usize]);
            0.5 * (b - a).cross(&(c - a)).norm()
        };
        let triangles: Vec<[u32; 3]> = triangles.into_iter().filter(|t| area(t) > 0.0).collect();
        if triangles.is_empty() {
            return Err("no triangle with a non-zero area".into());
        }
        // Area-weighted mean |∂P/∂u| and |∂P/∂v|.
        let mut uv_scale_m = [1.0; 2];
        if !uvs.is_empty() {
            let (mut sum, mut weight) = ([0.0; 2], 0.0);
            for t in &triangles {
                let [p, q, r] = t.map(|i| positions[i as usize]);
                let [a, b, c] = t.map(|i| uvs[i as usize]);
                let (du1, dv1, du2, dv2) = (b[0] - a[0], b[1] - a[1], c[0] - a[0], c[1] - a[1]);
                let det = du1 * dv2 - du2 * dv1;
                if det.abs() < 1e-300 {
                    continue;
                }
                let (e1, e2) = (q - p, r - p);
                let dpdu = (e1 * dv2 - e2 * dv1) / det;
                let dpdv = (e2 * du1 - e1 * du2) / det;
                let w = area(t);
                sum[0] += w * dpdu.norm();
                sum[1] += w * dpdv.norm();
                weight += w;
            }
            if weight > 0.0 && sum.iter().all(|v| v.is_finite() && *v > 0.0) {
                uv_scale_m = sum.map(|v| v / weight);
            }
        }
        let mut mesh = TriangleMesh {
            positions,
            normals,
            uvs,
            triangles,
            uv_scale_m,
            sphere: (Vector3::zeros(), 0.0),
            nodes: Vec::new(),
            order: Vec::new(),
        };
        mesh.build_bvh();
        mesh.sphere = mesh.compute_bounding_sphere();
        Ok(mesh)
    }

    /// Reads an OBJ file (every object in it, polygons triangulated). Vertex normals and
    /// texture coordinates are used when every object has them. Materials are ignored.
    pub fn load_obj(path: &Path) -> Result<TriangleMesh, RenderError> {
        let bad = |message: String| RenderError::Mesh {
            path: path.to_path_buf(),
            message,
        };
        let options = tobj::LoadOptions {
            triangulate: true,
            single_index: true,
            ignore_points: true,
            ignore_lines: true,
        };
        let (models, _materials) =
            tobj::load_obj(path, &options).map_err(|e| bad(format!("cannot read as OBJ: {e}")))?;
        if models.is_empty() {
            return Err(bad("no object in the file".into()));
        }
        let with_normals = models.iter().all(|m| !m.mesh.normals.is_empty());
        let with_uvs = models.iter().all(|m| !m.mesh.texcoords.is_empty());
        let (mut positions, mut normals, mut uvs, mut triangles) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for m in &models {
            let base = positions.len() as u32;
            let mesh = &m.mesh;
            let v3 = |a: &[f32]| {
                a.chunks_exact(3)
                    .map(|c| Vector3::new(f64::from(c[0]), f64::from(c[1]), f64::from(c[2])))
                    .collect::<Vec<_>>()
            };
            let p = v3(&mesh.positions);
            if with_normals {
                let nn = v3(&mesh.normals);
                if nn.len() != p.len() {
                    return Err(bad(format!(
                        "object {:?}: {} normals for {} vertices",
                        m.name,
                        nn.len(),
                        p.len()
                    )));
                }
                normals.extend(nn);
            }
            if with_uvs {
                let t: Vec<[f64; 2]> = mesh
                    .texcoords
                    .chunks_exact(2)
                    .map(|c| [f64::from(c[0]), f64::from(c[1])])
                    .collect();
                if t.len() != p.len() {
                    return Err(bad(format!(
                        "object {:?}: {} texture coordinates for {} vertices",
                        m.name,
                        t.len(),
                        p.len()
                    )));
                }
                uvs.extend(t);
            }
            positions.extend(p);
            triangles.extend(
                mesh.indices
                    .chunks_exact(3)
                    .map(|c| [base + c[0], base + c[1], base + c[2]]),
            );
        }
        TriangleMesh::new(positions, normals, uvs, triangles).map_err(bad)
    }

    /// The mesh as OBJ text (`v`, `vn`, `vt` when present, `f` with shared indices).
    pub fn to_obj(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        for p in &self.positions {
            let _ = writeln!(s, "v {:.6} {:.6} {:.6}", p.x, p.y, p.z);
        }
        for n in &self.normals {
            let _ = writeln!(s, "vn {:.5} {:.5} {:.5}", n.x, n.y, n.z);
        }
        for t in &self.uvs {
            let _ = writeln!(s, "vt {:.5} {:.5}", t[0], t[1]);
        }
        for t in &self.triangles {
            let [a, b, c] = t.map(|i| i + 1);
            let _ = match (self.normals.is_empty(), self.uvs.is_empty()) {
                (true, true) => writeln!(s, "f {a} {b} {c}"),
                (false, true) => writeln!(s, "f {a}//{a} {b}//{b} {c}//{c}"),
                (true, false) => writeln!(s, "f {a}/{a} {b}/{b} {c}/{c}"),
                (false, false) => writeln!(s, "f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}"),
            };
        }
        s
    }

    /// A closed superellipsoid `|x/a|^p + |y/b|^p + |z/c|^p = 1` at `center`, on an
    /// `n_lon × n_lat` grid of longitude and latitude, with its exact normals (the
    /// gradient) and (longitude, latitude) texture coordinates. `p = 2` is an ellipsoid,
    /// a sphere when a = b = c; larger `p` squares it off towards a rounded box.
    pub fn superellipsoid(
        center: Vector3<f64>,
        half_axes: [f64; 3],
        p: f64,
        n_lon: usize,
        n_lat: usize,
    ) -> TriangleMesh {
        let (n_lon, n_lat) = (n_lon.max(3), n_lat.max(2));
        let e = 2.0 / p;
        let s = |w: f64| w.signum() * w.abs().powf(e);
        let [a, b, c] = half_axes;
        let (mut positions, mut normals, mut uvs) = (Vec::new(), Vec::new(), Vec::new());
        for j in 0..=n_lat {
            let eta = -std::f64::consts::FRAC_PI_2 + std::f64::consts::PI * j as f64 / n_lat as f64;
            for i in 0..=n_lon {
                let omega = -std::f64::consts::PI + 2.0 * std::f64::consts::PI * i as f64 / n_lon as f64;
                // The pole rows collapse exactly to a point.
                let cos_eta = if j == 0 || j == n_lat { 0.0 } else { eta.cos() };
                let local = Vector3::new(
                    a * s(cos_eta) * s(omega.cos()),
                    b * s(cos_eta) * s(omega.sin()),
                    c * s(eta.sin()),
                );
                let g = |x: f64, r: f64| x.signum() * (x / r).abs().powf(p - 1.0) / r;
                let mut n = Vector3::new(g(local.x, a), g(local.y, b), g(local.z, c));
                if n.norm() < 1e-12 {
                    n = Vector3::z() * eta.signum();
                }
                positions.push(center + local);
                normals.push(n.normalize());
                uvs.push([i as f64 / n_lon as f64, j as f64 / n_lat as f64]);
            }
        }
        let row = n_lon + 1;
        let mut triangles = Vec::new();
        for j in 0..n_lat {
            for i in 0..n_lon {
                let v = |di: usize, dj: usize| ((j + dj) * row + i + di) as u32;
                // Counter-clockwise seen from outside (longitude east, latitude north).
                triangles.push([v(0, 0), v(1, 0), v(1, 1)]);
                triangles.push([v(0, 0), v(1, 1), v(0, 1)]);
            }
        }
        TriangleMesh::new(positions, normals, uvs, triangles).expect("a superellipsoid grid is a valid mesh")
    }

    /// A UV sphere (see [`Self::superellipsoid`] with p = 2).
    pub fn uv_sphere(center: Vector3<f64>, radius: f64, n_lon: usize, n_lat: usize) -> TriangleMesh {
        Self::superellipsoid(center, [radius; 3], 2.0, n_lon, n_lat)
    }

    /// The rounded body shipped as `shapes/rounded-body.obj`: a 20 × 8 × 7 cm
    /// superellipsoid (p = 3.5), a car-body-like slab with flat sides and rounded edges.
    pub fn rounded_body() -> TriangleMesh {
        Self::superellipsoid(Vector3::zeros(), [0.10, 0.04, 0.035], 3.5, 72, 36)
    }

    fn vertex_positions(&self, t: u32) -> [&Vector3<f64>; 3] {
        self.triangles[t as usize].map(|i| &self.positions[i as usize])
    }

    fn build_bvh(&mut self) {
        let centroids: Vec<Vector3<f64>> = (0..self.triangles.len() as u32)
            .map(|t| {
                let [a, b, c] = self.vertex_positions(t);
                (a + b + c) / 3.0
            })
            .collect();
        let mut order: Vec<u32> = (0..self.triangles.len() as u32).collect();
        let mut nodes = Vec::with_capacity(2 * order.len() / LEAF_SIZE + 1);
        self.build_node(&mut nodes, &mut order, 0, &centroids);
        self.nodes = nodes;
        self.order = order;
    }

    /// Builds the node for `order[start..]` (the slice given), returns its index.
    fn build_node(
        &self,
        nodes: &mut Vec<Node>,
        order: &mut [u32],
        start: usize,
        centroids: &[Vector3<f64>],
    ) -> u32 {
        let mut bounds = Aabb::empty();
        let mut cb = Aabb::empty();
        for &t in order.iter() {
            for p in self.vertex_positions(t) {
                bounds.grow(p);
            }
            cb.grow(&centroids[t as usize]);
        }
        let index = nodes.len() as u32;
        nodes.push(Node {
            bounds,
            start: start as u32,
            count: order.len() as u32,
            second: 0,
        });
        let extent = cb.hi - cb.lo;
        if order.len() <= LEAF_SIZE || extent.max() <= 0.0 {
            return index;
        }
        let axis = extent.imax();
        let mid = order.len() / 2;
        order.select_nth_unstable_by(mid, |a, b| {
            centroids[*a as usize][axis].total_cmp(&centroids[*b as usize][axis])
        });
        let (left, right) = order.split_at_mut(mid);
        self.build_node(nodes, left, start, centroids);
        let second = self.build_node(nodes, right, start + mid, centroids);
        let node = &mut nodes[index as usize];
        node.count = 0;
        node.second = second;
        index
    }

    /// Visits the triangles of the leaves whose boxes the ray enters before the current
    /// limit. `visit` returns a new limit (a nearer hit), or a limit below `t_min` to stop.
    fn traverse(
        &self,
        o: &Vector3<f64>,
        d: &Vector3<f64>,
        t_min: f64,
        mut visit: impl FnMut(u32) -> Option<f64>,
    ) {
        let inv = d.map(|v| 1.0 / v);
        let mut t_max = f64::INFINITY;
        let mut stack = [0u32; 64];
        let mut top = 1;
        while top > 0 {
            top -= 1;
            let index = stack[top];
            let node = &self.nodes[index as usize];
            if node.bounds.entry(o, &inv, t_min, t_max).is_none() {
                continue;
            }
            if node.count > 0 {
                for &t in &self.order[node.start as usize..(node.start + node.count) as usize] {
                    if let Some(limit) = visit(t) {
                        if limit < t_min {
                            return;
                        }
                        t_max = t_max.min(limit);
                    }
                }
            } else {
                // A median split halves the triangles: the depth stays far below 64.
                stack[top] = node.second;
                stack[top + 1] = index + 1;
                top += 2;
            }
        }
    }

    /// The nearest hit with `t > t_min`.
    pub fn intersect(&self, o: &Vector3<f64>, d: &Vector3<f64>, t_min: f64) -> Option<Hit> {
        let mut best: Option<(f64, u32, f64, f64)> = None;
        self.traverse(o, d, t_min, |t| {
            let (s, b1, b2) = intersect_triangle(o, d, self.vertex_positions(t), t_min)?;
            if best.is_none_or(|b| s < b.0) {
                best = Some((s, t, b1, b2));
                Some(s)
            } else {
                None
            }
        });
        let (t, tri, b1, b2) = best?;
        Some(self.hit(o, d, t, tri, b1, b2))
    }

    /// Whether anything lies along the ray from `hit` (offset off the surface) towards `w`.
    pub fn occluded(&self, hit: &Hit, w: &Vector3<f64>) -> bool {
        let (_, r) = self.bounding_sphere();
        let eps = 1e-7 * r.max(1e-9);
        let o = hit.point + hit.geometric_normal * eps;
        let mut blocked = false;
        self.traverse(&o, w, eps, |t| {
            intersect_triangle(&o, w, self.vertex_positions(t), eps).map(|_| {
                blocked = true;
                f64::NEG_INFINITY
            })
        });
        blocked
    }

    fn hit(&self, o: &Vector3<f64>, d: &Vector3<f64>, t: f64, tri: u32, b1: f64, b2: f64) -> Hit {
        let idx = self.triangles[tri as usize].map(|i| i as usize);
        let [p0, p1, p2] = idx.map(|i| self.positions[i]);
        let (e1, e2) = (p1 - p0, p2 - p0);
        let mut ng = e1.cross(&e2).normalize();
        if ng.dot(d) > 0.0 {
            ng = -ng;
        }
        let b0 = 1.0 - b1 - b2;
        let mut n = ng;
        if !self.normals.is_empty() {
            let [n0, n1, n2] = idx.map(|i| self.normals[i]);
            let s = n0 * b0 + n1 * b1 + n2 * b2;
            if n0 != Vector3::zeros() && n1 != Vector3::zeros() && n2 != Vector3::zeros() && s.norm() > 1e-12
            {
                n = s.normalize();
                if n.dot(&ng) < 0.0 {
                    n = -n;
                }
                // At a silhouette the interpolated normal can turn away from the viewer.
                if n.dot(d) >= 0.0 {
                    n = ng;
                }
            }
        }
        let point = o + t * d;
        let (tangent, surface_m) = if self.uvs.is_empty() {
            let tg = tangent_from_axis(&ng);
            let bg = ng.cross(&tg);
            (
                (tg - n * n.dot(&tg)).normalize(),
                [point.dot(&tg), point.dot(&bg)],
            )
        } else {
            let [u0, u1, u2] = idx.map(|i| self.uvs[i]);
            let (du1, dv1, du2, dv2) = (u1[0] - u0[0], u1[1] - u0[1], u2[0] - u0[0], u2[1] - u0[1]);
            let det = du1 * dv2 - du2 * dv1;
            let dpdu = (e1 * dv2 - e2 * dv1) / det;
            let along = dpdu - n * n.dot(&dpdu);
            let tangent = if det.abs() > 1e-300
                && along.norm() > 1e-12 * dpdu.norm().max(1e-300)
                && along.iter().all(|v| v.is_finite())
            {
                along.normalize()
            } else {
                tangent_from_axis(&n)
            };
            let uv = [0, 1].map(|k| (u0[k] * b0 + u1[k] * b1 + u2[k] * b2) * self.uv_scale_m[k]);
            (tangent, uv)
        };
        Hit {
            t,
            point,
            normal: n,
            geometric_normal: ng,
            tangent,
            surface_m,
        }
    }

    /// Centre and radius of a sphere around the mesh: its box's centre, and the farthest
    /// vertex from it.
    pub fn bounding_sphere(&self) -> (Vector3<f64>, f64) {
        self.sphere
    }

    fn compute_bounding_sphere(&self) -> (Vector3<f64>, f64) {
        let b = self.nodes[0].bounds;
        let c = (b.lo + b.hi) / 2.0;
        let r = self
            .triangles
            .iter()
            .flatten()
            .map(|&i| (self.positions[i as usize] - c).norm())
            .fold(0.0, f64::max);
        (c, r)
    }
}
