//! The LED calibration board seen in darkness: black everywhere except the LED spots.
//!
//! Each LED is a disk of the target's spot diameter in the board plane, emitting a uniform
//! radiance (the target's radiance × the LED's relative emission, equal in R, G and B) in
//! every direction of the board's front side (+z). Nothing else emits or reflects.
//!
//! A pixel's value is the box-filtered radiance over its square footprint. Only pixels near
//! an LED are computed: the disk's outline is projected to bound a window, and inside it
//! each pixel is split into `supersample × supersample` cells. The rays through a cell's
//! corners ([`CameraModel::pixel_ray`], lens distortion included) meet the board plane in
//! a quadrilateral, and the cell contributes the exact fraction of that quadrilateral
//! covered by the disk. The approximations (straight cell edges under lens distortion, and
//! the covered fraction taken in board-plane rather than image-plane area) are second
//! order in the cell size, so spots from a tenth of a pixel to many pixels across render
//! with their true flux and centroid: at θ = 75° flux is within 2·10⁻³ at `supersample` 1
//! and 5·10⁻⁵ at 4.

use nalgebra::{Point2, Point3, Vector2, Vector3};
use rayon::prelude::*;

use crate::dome::sim::image::LinearImage;
use crate::geometry::{CameraModel, Pose};
use crate::rig::target::{Led, LedTarget};

/// Vertices of the polygon that bounds a spot's projection when choosing its window.
const OUTLINE_VERTICES: usize = 64;

/// Renders the board at `board_to_world` (`world = rotation · board + center`) as seen by
/// `camera` in darkness. A camera on the back side of the board (board z ≤ 0) sees a black
/// image. `supersample` (at least 1) is the number of cells per pixel side.
pub fn render_led_board(
    target: &LedTarget,
    board_to_world: &Pose,
    camera: &CameraModel,
    supersample: u32,
) -> LinearImage {
    let mut image = LinearImage::new(camera.width_px, camera.height_px);
    let Some(view) = BoardView::new(board_to_world, camera) else {
        return image;
    };
    let cells = supersample.max(1) as usize;
    let leds: Vec<Led> = target.leds().collect();
    let patches: Vec<Patch> = leds
        .par_iter()
        .filter_map(|led| render_spot(target, led, &view, cells))
        .collect();
    // Summed in LED order: the image does not depend on the thread count.
    for patch in &patches {
        for (j, row) in patch.values.chunks(patch.width).enumerate() {
            for (i, &v) in row.iter().enumerate() {
                let px = image.get_mut((patch.x0 + i) as u32, (patch.y0 + j) as u32);
                for c in px.iter_mut() {
                    *c += v as f32;
                }
            }
        }
    }
    image
}

/// The true projections of the LED centres that `camera` sees: (row, col, pixel) for every
/// LED in front of the camera whose centre falls inside the image (pixel centres at integer
/// coordinates, so inside means −0.5 ≤ x ≤ width − 0.5). Empty if the camera is on the
/// back side of the board.
pub fn led_projections(
    target: &LedTarget,
    board_to_world: &Pose,
    camera: &CameraModel,
) -> Vec<(usize, usize, Point2<f64>)> {
    if BoardView::new(board_to_world, camera).is_none() {
        return Vec::new();
    }
    let (w, h) = (f64::from(camera.width_px), f64::from(camera.height_px));
    target
        .leds()
        .filter_map(|led| {
            let px = camera.project(&board_to_world.to_world(&led.position))?;
            let inside = (-0.5..=w - 0.5).contains(&px.x) && (-0.5..=h - 0.5).contains(&px.y);
            inside.then_some((led.row, led.col, px))
        })
        .collect()
}

/// A camera looking at the front side of a board.
struct BoardView<'a> {
    board_to_world: &'a Pose,
    camera: &'a CameraModel,
    /// The camera centre in the board frame; z > 0.
    eye: Point3<f64>,
}

impl<'a> BoardView<'a> {
    /// `None` if the camera is not on the board's front side.
    fn new(board_to_world: &'a Pose, camera: &'a CameraModel) -> Option<Self> {
        // `Pose::to_camera` is the inverse map: here world → board.
        let eye = board_to_world.to_camera(&camera.pose.center);
        (eye.z > 0.0).then_some(BoardView {
            board_to_world,
            camera,
            eye,
        })
    }

    /// Where the ray through pixel position `px` meets the board plane, board frame (x, y).
    fn board_hit(&self, px: &Point2<f64>) -> Option<Vector2<f64>> {
        let ray = self.camera.pixel_ray(px);
        let d: Vector3<f64> = self.board_to_world.rotation.inverse() * ray.direction.into_inner();
        // The eye is above the plane: only rays going down reach it.
        if d.z >= 0.0 {
            return None;
        }
        let t = -self.eye.z / d.z;
        Some(Vector2::new(self.eye.x + t * d.x, self.eye.y + t * d.y))
    }
}

/// One LED's contribution to a window of the image, radiance per pixel.
struct Patch {
    x0: usize,
    y0: usize,
    width: usize,
    values: Vec<f64>,
}

/// The pixels around one LED's spot, or `None` if it is not in the image.
fn render_spot(target: &LedTarget, led: &Led, view: &BoardView<'_>, cells: usize) -> Option<Patch> {
    let radius = target.spot_radius_m();
    let (x0, y0, width, height) = spot_window(led.position, radius, view)?;
    let radiance = target.radiance * led.relative_emission;

    // Board-plane hits of the cell-corner rays, relative to the LED centre.
    let (nx, ny) = (width * cells + 1, height * cells + 1);
    let step = 1.0 / cells as f64;
    let centre = led.position.coords.xy();
    let corners: Vec<Option<Vector2<f64>>> = (0..ny)
        .flat_map(|j| (0..nx).map(move |i| (i, j)))
        .map(|(i, j)| {
            let px = Point2::new(
                x0 as f64 - 0.5 + i as f64 * step,
                y0 as f64 - 0.5 + j as f64 * step,
            );
            view.board_hit(&px).map(|p| p - centre)
        })
        .collect();

    let mut values = vec![0.0; width * height];
    let cell_weight = radiance / (cells * cells) as f64;
    for j in 0..ny - 1 {
        for i in 0..nx - 1 {
            let quad = [
                corners[j * nx + i],
                corners[j * nx + i + 1],
                corners[(j + 1) * nx + i + 1],
                corners[(j + 1) * nx + i],
            ];
            let [Some(a), Some(b), Some(c), Some(d)] = quad else {
                continue;
            };
            let coverage = covered_fraction(&[a, b, c, d], radius);
            if coverage > 0.0 {
                values[(j / cells) * width + i / cells] += coverage * cell_weight;
            }
        }
    }
    Some(Patch {
        x0,
        y0,
        width,
        values,
    })
}

/// The pixel window (x0, y0, width, height) that holds a spot's projection, with one pixel
/// of margin, clipped to the image; `None` if the spot is outside it or straddles the
/// camera's focal plane.
fn spot_window(
    centre: Point3<f64>,
    radius: f64,
    view: &BoardView<'_>,
) -> Option<(usize, usize, usize, usize)> {
    let (mut lo, mut hi) = (Point2::new(f64::MAX, f64::MAX), Point2::new(f64::MIN, f64::MIN));
    for k in 0..OUTLINE_VERTICES {
        let a = std::f64::consts::TAU * k as f64 / OUTLINE_VERTICES as f64;
        let rim = centre + Vector3::new(radius * a.cos(), radius * a.sin(), 0.0);
        let px = view.camera.project(&view.board_to_world.to_world(&rim))?;
        lo = lo.inf(&px);
        hi = hi.sup(&px);
    }
    // Pixel u covers [u − 0.5, u + 0.5].
    let range = |lo: f64, hi: f64, n: u32| {
        let last = f64::from(n) - 1.0;
        let first_px = ((lo + 0.5).floor() - 1.0).max(0.0);
        let last_px = ((hi + 0.5).floor() + 1.0).min(last);
        (first_px <= last_px).then(|| (first_px as usize, (last_px - first_px) as usize + 1))
    };
    let (x0, width) = range(lo.x, hi.x, view.camera.width_px)?;
    let (y0, height) = range(lo.y, hi.y, view.camera.height_px)?;
    Some((x0, y0, width, height))
}

/// The fraction of a cell's quadrilateral footprint (vertices relative to the disk centre)
/// inside the disk of `radius`.
fn covered_fraction(quad: &[Vector2<f64>; 4], radius: f64) -> f64 {
    let (lo, hi) = quad[1..]
        .iter()
        .fold((quad[0], quad[0]), |(lo, hi), p| (lo.inf(p), hi.sup(p)));
    if lo.x >= radius || lo.y >= radius || hi.x <= -radius || hi.y <= -radius {
        return 0.0;
    }
    let area = polygon_area(quad);
    if area.abs() < f64::MIN_POSITIVE {
        return 0.0;
    }
    (polygon_disk_area(quad, radius) / area).clamp(0.0, 1.0)
}

/// Signed (counter-clockwise positive) area of a simple polygon.
fn polygon_area(polygon: &[Vector2<f64>]) -> f64 {
    edges(polygon).map(|(a, b)| 0.5 * a.perp(&b)).sum()
}

/// Signed area of a simple polygon's intersection with the disk of `radius` about the
/// origin: the sum over edges of the signed area of (origin, a, b) ∩ disk.
fn polygon_disk_area(polygon: &[Vector2<f64>], radius: f64) -> f64 {
    edges(polygon)
        .map(|(a, b)| triangle_disk_area(a, b, radius))
        .sum()
}

fn edges(polygon: &[Vector2<f64>]) -> impl Iterator<Item = (Vector2<f64>, Vector2<f64>)> + '_ {
    polygon
        .iter()
        .zip(polygon.iter().cycle().skip(1))
        .map(|(a, b)| (*a, *b))
}

/// Signed area of the triangle (origin, a, b) intersected with the disk of `radius` about
/// the origin. The edge a→b is split where it crosses the circle; pieces inside contribute
/// their triangle, pieces outside the circular sector they subtend.
fn triangle_disk_area(a: Vector2<f64>, b: Vector2<f64>, radius: f64) -> f64 {
    let r2 = radius * radius;
    let d = b - a;
    // |a + t·d|² = r²  ⇔  qa·t² + qb·t + qc = 0.
    let (qa, qb, qc) = (d.norm_squared(), 2.0 * a.dot(&d), a.norm_squared() - r2);
    let mut splits = [0.0, 1.0, 1.0, 1.0];
    let mut n = 1;
    let disc = qb * qb - 4.0 * qa * qc;
    if qa > 0.0 && disc > 0.0 {
        let sq = disc.sqrt();
        for t in [(-qb - sq) / (2.0 * qa), (-qb + sq) / (2.0 * qa)] {
            if t > 0.0 && t < 1.0 {
                splits[n] = t;
                n += 1;
            }
        }
    }
    splits[n] = 1.0;
    splits[..=n]
        .windows(2)
        .map(|w| {
            let (p, q) = (a + d * w[0], a + d * w[1]);
            let mid = a + d * (0.5 * (w[0] + w[1]));
            if mid.norm_squared() <= r2 {
                0.5 * p.perp(&q)
            } else {
                0.5 * r2 * p.perp(&q).atan2(p.dot(&q))
            }
        })
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    fn square(cx: f64, cy: f64, half: f64) -> [Vector2<f64>; 4] {
        [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
            .map(|(x, y)| Vector2::new(cx + x * half, cy + y * half))
    }

    #[test]
    fn led_disk_area_of_enclosing_and_enclosed_polygons() {
        // Square around the disk: the whole disk.
        assert!((polygon_disk_area(&square(0.1, -0.2, 3.0), 1.0) - PI).abs() < 1e-12);
        // Square inside the disk: the whole square.
        assert!((polygon_disk_area(&square(0.1, 0.1, 0.3), 1.0) - 0.36).abs() < 1e-12);
        // Far away: nothing. Clockwise: negative.
        assert!(polygon_disk_area(&square(5.0, 0.0, 1.0), 1.0).abs() < 1e-12);
        let mut cw = square(0.0, 0.0, 3.0);
        cw.reverse();
        assert!((polygon_disk_area(&cw, 1.0) + PI).abs() < 1e-12);
    }

    #[test]
    fn led_disk_area_of_half_plane_and_quadrant() {
        // The half plane x ≥ 0.5 cuts a segment of area acos(h) − h·√(1 − h²).
        let h = 0.5_f64;
        let segment = h.acos() - h * (1.0 - h * h).sqrt();
        let right = [
            Vector2::new(h, -2.0),
            Vector2::new(3.0, -2.0),
            Vector2::new(3.0, 2.0),
            Vector2::new(h, 2.0),
        ];
        assert!((polygon_disk_area(&right, 1.0) - segment).abs() < 1e-12);
        // A quadrant with its corner at the centre.
        assert!((polygon_disk_area(&square(1.5, 1.5, 1.5), 1.0) - PI / 4.0).abs() < 1e-12);
    }
}
