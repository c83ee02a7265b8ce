//! Directions, camera poses and the sample frame.
//!
//! World frame: the sample is the plane z = 0 centred at the origin, z is the sample normal
//! (the paper's convention), metres. Spherical angles: θ from +z, φ = atan2(y, x) in
//! [−180°, 180°). Camera frame: x right, y down, z along the optical axis (OpenCV).

use nalgebra::{Point2, Point3, Rotation3, Unit, Vector3};

/// A unit direction in the world frame.
pub type Direction = Unit<Vector3<f64>>;

/// The sample normal.
pub fn normal() -> Direction {
    Vector3::z_axis()
}

/// The direction with polar angle θ and azimuth φ, both in degrees.
pub fn direction_from_spherical(theta_deg: f64, phi_deg: f64) -> Direction {
    let (st, ct) = theta_deg.to_radians().sin_cos();
    let (sp, cp) = phi_deg.to_radians().sin_cos();
    Unit::new_normalize(Vector3::new(st * cp, st * sp, ct))
}

/// (θ, φ) in degrees of a direction, φ in [−180°, 180°).
pub fn spherical_from_direction(d: &Vector3<f64>) -> (f64, f64) {
    let d = d.normalize();
    let theta = d.z.clamp(-1.0, 1.0).acos().to_degrees();
    let mut phi = d.y.atan2(d.x).to_degrees();
    if phi >= 180.0 {
        phi -= 360.0;
    }
    if d.x.abs() < 1e-15 && d.y.abs() < 1e-15 {
        phi = 0.0;
    }
    (theta, phi)
}

/// The half vector h = (ω_i + ω_o)/‖ω_i + ω_o‖.
pub fn half_vector(omega_i: &Direction, omega_o: &Direction) -> Direction {
    Unit::new_normalize(omega_i.into_inner() + omega_o.into_inner())
}

/// θ_H: the angle in radians between the half vector and the sample normal.
pub fn theta_h(omega_i: &Direction, omega_o: &Direction) -> f64 {
    half_vector(omega_i, omega_o).z.clamp(-1.0, 1.0).acos()
}

/// The mirror direction of `d` about the normal `n`: 2(n·d)n − d.
pub fn mirror(d: &Direction, n: &Direction) -> Direction {
    Unit::new_normalize(n.into_inner() * (2.0 * n.dot(d)) - d.into_inner())
}

/// A rigid pose: `world = rotation · camera + center`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    /// World-from-camera rotation; its columns are the camera axes in world coordinates.
    pub rotation: Rotation3<f64>,
    /// The camera centre (projection centre) in world coordinates, metres.
    pub center: Point3<f64>,
}

impl Pose {
    /// A camera at `center` whose optical axis passes through `aim`, rolled by `roll_deg`
    /// about that axis. With zero roll the image "up" (−y) points as close to world +z as
    /// possible; for a camera looking straight down (or up) it points along world +y.
    pub fn look_at(center: Point3<f64>, aim: Point3<f64>, roll_deg: f64) -> Option<Pose> {
        let forward = (aim - center).try_normalize(1e-12)?;
        let up_ref = if forward.cross(&Vector3::z()).norm() < 1e-9 {
            Vector3::y()
        } else {
            Vector3::z()
        };
        // x right = forward × up_ref, y down = forward × x.
        let x = forward.cross(&up_ref).normalize();
        let y = forward.cross(&x);
        let base = Rotation3::from_basis_unchecked(&[x, y, forward]);
        let roll = Rotation3::from_axis_angle(&Vector3::z_axis(), roll_deg.to_radians());
        Some(Pose {
            rotation: base * roll,
            center,
        })
    }

    /// A pose from a row-major world-from-camera rotation and a centre, as files store it.
    pub fn from_row_major(rotation: &[[f64; 3]; 3], center: [f64; 3]) -> Pose {
        let r = rotation;
        let m = nalgebra::Matrix3::new(
            r[0][0], r[0][1], r[0][2], r[1][0], r[1][1], r[1][2], r[2][0], r[2][1], r[2][2],
        );
        Pose {
            rotation: Rotation3::from_matrix_unchecked(m),
            center: Point3::from(center),
        }
    }

    /// The rotation as rows, the inverse of [`Pose::from_row_major`].
    pub fn rotation_rows(&self) -> [[f64; 3]; 3] {
        let m = self.rotation.matrix();
        [0, 1, 2].map(|i| [m[(i, 0)], m[(i, 1)], m[(i, 2)]])
    }

    /// The optical axis (camera +z) in world coordinates.
    pub fn forward(&self) -> Direction {
        Unit::new_normalize(self.rotation * Vector3::z())
    }

    /// Camera-frame point to world frame.
    pub fn to_world(&self, p_cam: &Point3<f64>) -> Point3<f64> {
        self.center + self.rotation * p_cam.coords
    }

    /// World-frame point to camera frame.
    pub fn to_camera(&self, p_world: &Point3<f64>) -> Point3<f64> {
        Point3::from(self.rotation.inverse() * (p_world - self.center))
    }
}

/// Pinhole intrinsics with two-term radial distortion, in pixels.
///
/// A normalised point (x, y) = (X/Z, Y/Z) maps to the pixel
/// `(fx·x·s + cx, fy·y·s + cy)` with `s = 1 + k1·r² + k2·r⁴`, `r² = x² + y²`
/// (the OpenCV model without tangential terms).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    pub fx_px: f64,
    pub fy_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
    #[serde(default)]
    pub k1: f64,
    #[serde(default)]
    pub k2: f64,
}

impl Intrinsics {
    /// The same lens on a sensor read out at `width × height` instead of
    /// `from_width × from_height` pixels.
    pub fn scaled(&self, from: (u32, u32), to: (u32, u32)) -> Intrinsics {
        let sx = f64::from(to.0) / f64::from(from.0);
        let sy = f64::from(to.1) / f64::from(from.1);
        Intrinsics {
            fx_px: self.fx_px * sx,
            fy_px: self.fy_px * sy,
            // Pixel centres: continuous coordinate c maps to (c + 0.5)·s − 0.5.
            cx_px: (self.cx_px + 0.5) * sx - 0.5,
            cy_px: (self.cy_px + 0.5) * sy - 0.5,
            k1: self.k1,
            k2: self.k2,
        }
    }

    fn radial(&self, r2: f64) -> f64 {
        1.0 + self.k1 * r2 + self.k2 * r2 * r2
    }

    /// Normalised, undistorted image coordinates to pixel coordinates.
    pub fn distort_to_pixel(&self, xn: f64, yn: f64) -> Point2<f64> {
        let s = self.radial(xn * xn + yn * yn);
        Point2::new(self.fx_px * xn * s + self.cx_px, self.fy_px * yn * s + self.cy_px)
    }

    /// Pixel coordinates to normalised, undistorted image coordinates, inverting the
    /// radial model by Newton iteration on r.
    pub fn pixel_to_normalized(&self, px: &Point2<f64>) -> (f64, f64) {
        let xd = (px.x - self.cx_px) / self.fx_px;
        let yd = (px.y - self.cy_px) / self.fy_px;
        let rd = (xd * xd + yd * yd).sqrt();
        if rd < 1e-300 || (self.k1 == 0.0 && self.k2 == 0.0) {
            return (xd, yd);
        }
        // Solve r·(1 + k1 r² + k2 r⁴) = rd for r.
        let mut r = rd;
        for _ in 0..50 {
            let r2 = r * r;
            let f = r * self.radial(r2) - rd;
            let df = 1.0 + 3.0 * self.k1 * r2 + 5.0 * self.k2 * r2 * r2;
            let step = f / df;
            r -= step;
            if step.abs() < 1e-16 * rd.max(1.0) {
                break;
            }
        }
        let s = r / rd;
        (xd * s, yd * s)
    }
}

/// A ray in the world frame.
#[derive(Clone, Copy, Debug)]
pub struct Ray {
    pub origin: Point3<f64>,
    pub direction: Direction,
}

impl Ray {
    /// The intersection with the sample plane z = 0, if the ray goes towards it.
    pub fn hit_sample_plane(&self) -> Option<Point3<f64>> {
        let dz = self.direction.z;
        if dz.abs() < 1e-15 {
            return None;
        }
        let t = -self.origin.z / dz;
        (t > 0.0).then(|| self.origin + self.direction.into_inner() * t)
    }
}

/// A calibrated (or nominal) camera: pose, intrinsics and image size.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CameraModel {
    pub pose: Pose,
    pub intrinsics: Intrinsics,
    pub width_px: u32,
    pub height_px: u32,
}

impl CameraModel {
    /// The viewing ray through a pixel position (continuous coordinates; the centre of
    /// pixel (u, v) is at (u, v)).
    pub fn pixel_ray(&self, px: &Point2<f64>) -> Ray {
        let (xn, yn) = self.intrinsics.pixel_to_normalized(px);
        Ray {
            origin: self.pose.center,
            direction: Unit::new_normalize(self.pose.rotation * Vector3::new(xn, yn, 1.0)),
        }
    }

    /// Projects a world point to pixel coordinates; `None` behind the camera.
    pub fn project(&self, p_world: &Point3<f64>) -> Option<Point2<f64>> {
        let pc = self.pose.to_camera(p_world);
        (pc.z > 1e-12).then(|| self.intrinsics.distort_to_pixel(pc.x / pc.z, pc.y / pc.z))
    }

    /// The point of the sample plane seen at a pixel position.
    pub fn sample_point(&self, px: &Point2<f64>) -> Option<Point3<f64>> {
        self.pixel_ray(px).hit_sample_plane()
    }
}

/// The directions at one point of the sample for one light position and one viewpoint.
/// The paper relies on these varying across the sample, since flash and camera are near.
#[derive(Clone, Copy, Debug)]
pub struct PointDirections {
    /// Towards the light, ω_i.
    pub omega_i: Direction,
    /// Towards the viewer, ω_o.
    pub omega_o: Direction,
    /// Distance from the point to the light, metres.
    pub light_distance_m: f64,
    /// Distance from the point to the viewer, metres.
    pub view_distance_m: f64,
}

impl PointDirections {
    pub fn at(point: &Point3<f64>, light: &Point3<f64>, viewer: &Point3<f64>) -> PointDirections {
        let to_light = light - point;
        let to_view = viewer - point;
        PointDirections {
            omega_i: Unit::new_normalize(to_light),
            omega_o: Unit::new_normalize(to_view),
            light_distance_m: to_light.norm(),
            view_distance_m: to_view.norm(),
        }
    }

    pub fn half_vector(&self) -> Direction {
        half_vector(&self.omega_i, &self.omega_o)
    }

    pub fn theta_h(&self) -> f64 {
        theta_h(&self.omega_i, &self.omega_o)
    }

    /// cos θ_i, cos θ_o with respect to the sample normal.
    pub fn cosines(&self) -> (f64, f64) {
        (self.omega_i.z, self.omega_o.z)
    }
}

/// The point of the sample plane where a light at `light` mirrors into `viewer`, if both
/// are above the plane: the line from `viewer` to the mirror image of `light` meets z = 0.
pub fn mirror_point(light: &Point3<f64>, viewer: &Point3<f64>) -> Option<Point3<f64>> {
    if light.z <= 0.0 || viewer.z <= 0.0 {
        return None;
    }
    let t = viewer.z / (viewer.z + light.z);
    let mirrored = Point3::new(light.x, light.y, -light.z);
    Some(viewer + (mirrored - viewer) * t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spherical_round_trip() {
        for &(t, p) in &[(0.0, 0.0), (11.0, 15.0), (75.0, -172.5), (45.0, 179.0)] {
            let d = direction_from_spherical(t, p);
            let (t2, p2) = spherical_from_direction(&d);
            assert!((t - t2).abs() < 1e-9);
            if t > 0.0 {
                assert!((p - p2).abs() < 1e-9, "{p} vs {p2}");
            }
        }
    }

    #[test]
    fn mirror_and_half_vector() {
        let wi = direction_from_spherical(40.0, 30.0);
        let wo = mirror(&wi, &normal());
        let (t, p) = spherical_from_direction(&wo);
        assert!((t - 40.0).abs() < 1e-9 && (p - (-150.0)).abs() < 1e-9);
        assert!(theta_h(&wi, &wo) < 1e-9);
    }

    #[test]
    fn look_at_aims_and_is_orthonormal() {
        for &(t, p) in &[(0.0, 0.0), (30.0, 15.0), (75.0, -90.0)] {
            let c = Point3::from(direction_from_spherical(t, p).into_inner() * 1.1);
            let pose = Pose::look_at(c, Point3::origin(), 12.0).unwrap();
            let to_center = (Point3::origin() - c).normalize();
            assert!((pose.forward().into_inner() - to_center).norm() < 1e-12);
            let m = pose.rotation.matrix();
            assert!((m.transpose() * m - nalgebra::Matrix3::identity()).norm() < 1e-12);
            assert!((m.determinant() - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn distortion_inverts() {
        let k = Intrinsics {
            fx_px: 900.0,
            fy_px: 905.0,
            cx_px: 320.2,
            cy_px: 239.7,
            k1: -0.12,
            k2: 0.03,
        };
        for &(x, y) in &[(0.0, 0.0), (0.1, -0.2), (-0.3, 0.25)] {
            let px = k.distort_to_pixel(x, y);
            let (x2, y2) = k.pixel_to_normalized(&px);
            assert!((x - x2).abs() < 1e-12 && (y - y2).abs() < 1e-12);
        }
    }

    #[test]
    fn mirror_point_obeys_reflection_law() {
        let light = Point3::new(0.3, -0.2, 0.9);
        let viewer = Point3::new(-0.5, 0.4, 0.7);
        let m = mirror_point(&light, &viewer).unwrap();
        assert!(m.z.abs() < 1e-15);
        let d = PointDirections::at(&m, &light, &viewer);
        assert!(d.theta_h() < 1e-9);
    }
}
