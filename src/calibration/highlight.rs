//! The flash-highlight check of a geometric calibration (Rump et al. 2008, §5.1.1,
//! Fig. 7): in a frame of the paint sample lit by one camera's flash, the gloss highlight
//! must appear where the calibrated geometry predicts the flash's mirror reflection.
//!
//! Finding the highlight, as the paper describes it: list the n brightest pixels; from
//! the brightest, flood-fill the pixels whose signal is at least a tolerance fraction of
//! the seed's; if the filled area is below a threshold it was a flake sparkle, so try
//! the next listed pixel not yet filled, until a region is large enough. Its position is
//! the centroid of the filled region weighted by the signal above the fill limit (so that
//! pixels at the region's quantised edge carry almost no weight).
//!
//! The prediction: the flash sits at its nominal offset in the calibrated frame of its
//! camera (the flashes are fixed to the cameras, so calibrating the cameras locates them);
//! [`geometry::mirror_point`] gives the sample point that mirrors it into the viewing
//! camera, which projects it.

use image::RgbImage;
use nalgebra::{Point2, Point3};

use super::detect::CodeLinearization;
use crate::geometry::{self, CameraModel, Pose};

/// Parameters of [`find_highlight`].
#[derive(Clone, Debug, PartialEq)]
pub struct HighlightParams {
    /// Codes to linear signal.
    pub linearization: CodeLinearization,
    /// How many of the brightest pixels are candidate seeds.
    pub candidates: usize,
    /// The fill takes 4-connected pixels with signal ≥ `fill_tolerance` × the seed's.
    pub fill_tolerance: f64,
    /// Smallest filled area of a highlight; smaller regions are flake sparkles.
    pub min_area_px: usize,
}

impl Default for HighlightParams {
    fn default() -> HighlightParams {
        HighlightParams {
            linearization: CodeLinearization::gamma(2.2),
            candidates: 256,
            fill_tolerance: 0.5,
            min_area_px: 12,
        }
    }
}

/// The highlight found in a frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Highlight {
    /// Centroid of the filled region weighted by signal − fill limit, pixels.
    pub centre: Point2<f64>,
    /// The seed pixel and its linear signal (full-scale units).
    pub seed: (u32, u32),
    pub peak: f64,
    pub area_px: usize,
    /// Some pixel of the region has a channel at code 255: the centre may be biased.
    pub saturated: bool,
    /// Bright regions tried first and rejected as too small (flake sparkles).
    pub sparkles_skipped: usize,
}

/// The flash highlight of `frame`, or `None` if no candidate fills at least
/// [`HighlightParams::min_area_px`] pixels.
pub fn find_highlight(frame: &RgbImage, params: &HighlightParams) -> Option<Highlight> {
    let (w, h) = frame.dimensions();
    let (wu, hu) = (w as usize, h as usize);
    let signal: Vec<f64> = frame
        .pixels()
        .map(|p| (0..3).map(|c| params.linearization.signal(c, p[c])).sum::<f64>() / 3.0)
        .collect();
    if signal.is_empty() {
        return None;
    }
    let n = params.candidates.clamp(1, signal.len());
    let mut order: Vec<usize> = (0..signal.len()).collect();
    let brighter = |a: &usize, b: &usize| signal[*b].total_cmp(&signal[*a]);
    if n < order.len() {
        order.select_nth_unstable_by(n - 1, brighter);
        order.truncate(n);
    }
    order.sort_by(brighter);

    let mut filled = vec![false; signal.len()];
    let mut sparkles_skipped = 0;
    let mut stack = Vec::new();
    for &seed in &order {
        if filled[seed] || signal[seed].is_nan() || signal[seed] <= 0.0 {
            continue;
        }
        let limit = params.fill_tolerance * signal[seed];
        let mut region = Vec::new();
        filled[seed] = true;
        stack.push(seed);
        while let Some(i) = stack.pop() {
            region.push(i);
            let (x, y) = (i % wu, i / wu);
            let neighbours = [
                (x > 0).then(|| i - 1),
                (x + 1 < wu).then(|| i + 1),
                (y > 0).then(|| i - wu),
                (y + 1 < hu).then(|| i + wu),
            ];
            for j in neighbours.into_iter().flatten() {
                if !filled[j] && signal[j] >= limit {
                    filled[j] = true;
                    stack.push(j);
                }
            }
        }
        if region.len() < params.min_area_px {
            sparkles_skipped += 1;
            continue;
        }
        let (mut sx, mut sy, mut sw) = (0.0, 0.0, 0.0);
        let mut saturated = false;
        for &i in &region {
            // ≥ 0 in the region; all 0 only for a flat region with fill_tolerance 1.
            let v = signal[i] - limit;
            let (x, y) = ((i % wu) as f64, (i / wu) as f64);
            sx += x * v;
            sy += y * v;
            sw += v;
            saturated |= frame.as_raw()[3 * i..3 * i + 3].contains(&u8::MAX);
        }
        let centre = if sw > 0.0 {
            Point2::new(sx / sw, sy / sw)
        } else {
            Point2::new((seed % wu) as f64, (seed / wu) as f64)
        };
        return Some(Highlight {
            centre,
            seed: ((seed % wu) as u32, (seed / wu) as u32),
            peak: signal[seed],
            area_px: region.len(),
            saturated,
            sparkles_skipped,
        });
    }
    None
}

/// Centre of a flash in the world: its offset (camera frame, metres) through its
/// camera's pose.
pub fn flash_position(flash_camera: &Pose, offset_m: [f64; 3]) -> Point3<f64> {
    flash_camera.to_world(&Point3::from(offset_m))
}

/// Where `camera` sees the mirror reflection of a flash at `flash`: the projection of
/// [`geometry::mirror_point`]. `None` if flash or camera is not above the sample plane or
/// the point is behind the camera.
pub fn predicted_highlight(camera: &CameraModel, flash: &Point3<f64>) -> Option<Point2<f64>> {
    let mirror = geometry::mirror_point(flash, &camera.pose.center)?;
    camera.project(&mirror)
}

/// The outcome of checking one (camera, flash) pair.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HighlightCheck {
    /// The predicted highlight position, pixels.
    pub predicted: Point2<f64>,
    /// The highlight found, if any.
    pub found: Option<Highlight>,
    /// ‖found − predicted‖, pixels.
    pub error_px: Option<f64>,
    /// A highlight was found within the threshold of the prediction.
    pub accurate: bool,
}

/// Checks one frame: `camera` (calibrated, at the frame's resolution) looking at the
/// sample lit by a flash at `flash`. The pair counts as accurately calibrated if the
/// highlight lies within `max_error_px` of its predicted position. `None` if the geometry
/// predicts no mirror reflection in front of the camera.
pub fn check_highlight(
    frame: &RgbImage,
    camera: &CameraModel,
    flash: &Point3<f64>,
    params: &HighlightParams,
    max_error_px: f64,
) -> Option<HighlightCheck> {
    let predicted = predicted_highlight(camera, flash)?;
    let found = find_highlight(frame, params);
    let error_px = found.map(|h| (h.centre - predicted).norm());
    Some(HighlightCheck {
        predicted,
        found,
        error_px,
        accurate: error_px.is_some_and(|e| e <= max_error_px),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;

    /// A frame with one broad blob and brighter single-pixel sparkles.
    #[test]
    fn highlight_skips_sparkles_and_centres_the_blob() {
        let mut frame = RgbImage::from_pixel(80, 60, Rgb([8, 8, 8]));
        let (cx, cy) = (41.3, 22.6);
        for y in 0..60 {
            for x in 0..80 {
                let d2 = (f64::from(x) - cx).powi(2) + (f64::from(y) - cy).powi(2);
                let v = 8.0 + 200.0 * (-d2 / (2.0 * 3.0 * 3.0)).exp();
                let c = v.round() as u8;
                frame.put_pixel(x, y, Rgb([c, c, c]));
            }
        }
        for (x, y) in [(5, 5), (70, 50), (12, 40)] {
            frame.put_pixel(x, y, Rgb([250, 250, 250]));
        }
        let params = HighlightParams {
            linearization: CodeLinearization::identity(),
            ..HighlightParams::default()
        };
        let h = find_highlight(&frame, &params).unwrap();
        assert_eq!(h.sparkles_skipped, 3);
        assert!((h.centre - Point2::new(cx, cy)).norm() < 0.05, "{h:?}");
        assert!(!h.saturated);
        // Nothing large enough: no highlight.
        let strict = HighlightParams {
            min_area_px: 10_000,
            ..params
        };
        assert!(find_highlight(&frame, &strict).is_none());
    }
}
