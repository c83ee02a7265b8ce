//! What primary rays hit: a sphere, a curved panel (a section of a horizontal cylinder,
//! like a car door seen side-on) and triangle meshes ([`super::mesh`]), plus the pinhole
//! camera that looks at them.
//!
//! A [`Hit`] carries the shading frame (tangent, bitangent, normal) and the surface
//! coordinates in metres that the flake synthesis maps to texels.

use std::f64::consts::PI;

use std::sync::Arc;

use nalgebra::{Unit, Vector3};

use super::mesh::TriangleMesh;

/// A ray–surface intersection.
#[derive(Clone, Copy, Debug)]
pub struct Hit {
    /// Ray parameter (distance, for a unit direction).
    pub t: f64,
    pub point: Vector3<f64>,
    /// Outward unit shading normal (interpolated on a smooth mesh).
    pub normal: Vector3<f64>,
    /// Unit normal of the surface actually hit (a mesh's flat triangle), on the side of the
    /// ray's origin.
    pub geometric_normal: Vector3<f64>,
    /// Unit tangent along the first surface coordinate, ⊥ normal.
    pub tangent: Vector3<f64>,
    /// Surface coordinates, metres of arc length.
    pub surface_m: [f64; 2],
}

impl Hit {
    /// World → shading frame (x = tangent, y = normal × tangent, z = normal).
    pub fn to_local(&self, w: &Vector3<f64>) -> Vector3<f64> {
        let b = self.normal.cross(&self.tangent);
        Vector3::new(w.dot(&self.tangent), w.dot(&b), w.dot(&self.normal))
    }

    /// Shading frame → world.
    pub fn to_world(&self, l: &Vector3<f64>) -> Vector3<f64> {
        let b = self.normal.cross(&self.tangent);
        l.x * self.tangent + l.y * b + l.z * self.normal
    }
}

/// A renderable shape.
#[derive(Clone, Debug)]
pub enum Shape {
    /// A sphere of `radius` metres at `center`.
    Sphere { center: Vector3<f64>, radius: f64 },
    /// The outer face of a cylinder with axis along x through `axis_point`, radius `radius`,
    /// for |x| ≤ `half_width` and angles |α| ≤ `half_angle` (radians) about the −y direction
    /// (the face turned towards a camera on −y).
    Panel {
        axis_point: Vector3<f64>,
        radius: f64,
        half_width: f64,
        half_angle: f64,
    },
    /// A triangle mesh (OBJ units taken as metres), with its BVH.
    Mesh(Arc<TriangleMesh>),
}

impl Shape {
    /// A 5 cm radius sphere at the origin.
    pub fn sphere() -> Shape {
        Shape::Sphere {
            center: Vector3::zeros(),
            radius: 0.05,
        }
    }

    /// A 10 cm × ~10 cm panel bent over a 12 cm radius, its front at the origin.
    pub fn panel() -> Shape {
        Shape::Panel {
            axis_point: Vector3::new(0.0, 0.12, 0.0),
            radius: 0.12,
            half_width: 0.05,
            half_angle: 0.42,
        }
    }

    /// Centre and radius of a sphere that bounds the shape (for framing).
    pub fn bounds(&self) -> (Vector3<f64>, f64) {
        match self {
            Shape::Sphere { center, radius } => (*center, *radius),
            Shape::Panel {
                axis_point,
                radius,
                half_width,
                half_angle,
            } => {
                let front = axis_point - Vector3::new(0.0, *radius, 0.0);
                let chord = radius * half_angle.sin();
                (front, (chord * chord + half_width * half_width).sqrt())
            }
            Shape::Mesh(mesh) => mesh.bounding_sphere(),
        }
    }

    /// Whether the shape blocks the ray leaving `hit` in world direction `w`. The sphere
    /// and the panel are convex (never); a mesh is tested with a shadow ray.
    pub fn occluded(&self, hit: &Hit, w: &Vector3<f64>) -> bool {
        match self {
            Shape::Sphere { .. } | Shape::Panel { .. } => false,
            Shape::Mesh(mesh) => mesh.occluded(hit, w),
        }
    }

    /// The nearest hit of the ray `origin + t·dir` (unit `dir`) with `t > t_min`.
    pub fn intersect(&self, origin: &Vector3<f64>, dir: &Vector3<f64>, t_min: f64) -> Option<Hit> {
        match self {
            Shape::Sphere { center, radius } => {
                let oc = origin - center;
                let b = oc.dot(dir);
                let c = oc.norm_squared() - radius * radius;
                let disc = b * b - c;
                if disc < 0.0 {
                    return None;
                }
                let s = disc.sqrt();
                let t = [-b - s, -b + s].into_iter().find(|&t| t > t_min)?;
                let point = origin + t * dir;
                let normal = (point - center) / *radius;
                let phi = normal.y.atan2(normal.x);
                let theta = normal.z.clamp(-1.0, 1.0).acos();
                let mut tangent = Vector3::new(-phi.sin(), phi.cos(), 0.0);
                tangent = (tangent - normal * normal.dot(&tangent)).normalize();
                Some(Hit {
                    t,
                    point,
                    normal,
                    geometric_normal: normal,
                    tangent,
                    surface_m: [radius * (phi + PI), radius * theta],
                })
            }
            Shape::Panel {
                axis_point,
                radius,
                half_width,
                half_angle,
            } => {
                // (y − a_y)² + (z − a_z)² = R²: the quadratic in t restricted to the y–z plane.
                let (oy, oz) = (origin.y - axis_point.y, origin.z - axis_point.z);
                let a = dir.y * dir.y + dir.z * dir.z;
                if a < 1e-15 {
                    return None;
                }
                let b = oy * dir.y + oz * dir.z;
                let c = oy * oy + oz * oz - radius * radius;
                let disc = b * b - a * c;
                if disc < 0.0 {
                    return None;
                }
                let s = disc.sqrt();
                for t in [(-b - s) / a, (-b + s) / a] {
                    if t <= t_min {
                        continue;
                    }
                    let point = origin + t * dir;
                    let normal = Vector3::new(0.0, point.y - axis_point.y, point.z - axis_point.z) / *radius;
                    let alpha = normal.z.atan2(-normal.y);
                    if point.x.abs() > *half_width || alpha.abs() > *half_angle || normal.dot(dir) > 0.0 {
                        continue;
                    }
                    return Some(Hit {
                        t,
                        point,
                        normal,
                        geometric_normal: normal,
                        tangent: Vector3::x(),
                        surface_m: [point.x + half_width, radius * (alpha + half_angle)],
                    });
                }
                None
            }
            Shape::Mesh(mesh) => mesh.intersect(origin, dir, t_min),
        }
    }
}

/// A pinhole camera: `eye` looking at `target`, z up, vertical field of view `fov_y`.
#[derive(Clone, Debug)]
pub struct PinholeCamera {
    pub eye: Vector3<f64>,
    pub forward: Unit<Vector3<f64>>,
    pub right: Unit<Vector3<f64>>,
    pub up: Unit<Vector3<f64>>,
    /// Vertical field of view, radians.
    pub fov_y: f64,
    pub width: u32,
    pub height: u32,
}

impl PinholeCamera {
    pub fn look_at(
        eye: Vector3<f64>,
        target: Vector3<f64>,
        fov_y: f64,
        width: u32,
        height: u32,
    ) -> PinholeCamera {
        let forward = Unit::new_normalize(target - eye);
        let right = Unit::new_normalize(forward.cross(&Vector3::z()));
        let up = Unit::new_normalize(right.cross(&forward));
        PinholeCamera {
            eye,
            forward,
            right,
            up,
            fov_y,
            width,
            height,
        }
    }

    /// A camera on −y, 8° above the shape's centre, framing its bounding sphere to 85 %
    /// of the image height.
    pub fn framing(shape: &Shape, width: u32, height: u32) -> PinholeCamera {
        let (c, r) = shape.bounds();
        let dist = 6.0 * r;
        let el = 8f64.to_radians();
        let eye = c + dist * Vector3::new(0.0, -el.cos(), el.sin());
        let fov_y = 2.0 * (r / dist).asin() / 0.85;
        PinholeCamera::look_at(eye, c, fov_y, width, height)
    }

    /// Unit direction through image point (px, py), pixel units, (0, 0) the top-left corner.
    pub fn ray(&self, px: f64, py: f64) -> Vector3<f64> {
        let tan = (self.fov_y / 2.0).tan();
        let aspect = self.width as f64 / self.height as f64;
        let x = (2.0 * px / self.width as f64 - 1.0) * tan * aspect;
        let y = (1.0 - 2.0 * py / self.height as f64) * tan;
        (self.forward.into_inner() + x * self.right.into_inner() + y * self.up.into_inner()).normalize()
    }

    /// Angle one pixel subtends at the centre, radians: the ray differential's spread.
    pub fn pixel_angle(&self) -> f64 {
        2.0 * (self.fov_y / 2.0).tan() / self.height as f64
    }
}
