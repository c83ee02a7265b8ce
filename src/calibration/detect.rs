//! Finding and numbering the LEDs of the calibration board in one frame taken in darkness.
//!
//! Every camera sees up to rows × cols small bright spots on black, one of them, the
//! orientation mark, dimmer than the others ([`LedTarget`]). [`detect_leds`] turns such a
//! frame into a sub-pixel centre per LED, numbered on the board's grid:
//!
//! 1. **Linearise.** Each pixel's three codes go through [`CodeLinearization`] (the
//!    camera's inverse response, or a nominal gamma) and are averaged: linear signal in
//!    full-scale units.
//! 2. **Threshold.** The background is the frame's median, its noise σ = 1.4826·MAD;
//!    pixels above background + max(k·σ, `min_contrast`) are foreground.
//! 3. **Blobs.** 8-connected components of the foreground.
//! 4. **Shape.** A blob is rejected if it touches the frame border (its centre would be
//!    biased), is smaller than `min_area_px`, is stretched beyond `max_elongation` or fills
//!    less than `min_fill` of its moment ellipse (streaks, arcs), or if its area lies
//!    outside `area_ratio_max`^±1 times the median area of the remaining blobs (hot
//!    pixels, large reflections). The expected spot size thus comes from the frame itself.
//! 5. **Centre.** Over the blob's bounding box grown by `window_margin_px`, without the
//!    pixels of other blobs: the background-subtracted, intensity-weighted centroid
//!    ([`CentreMethod::Centroid`], the default), or a pixel-integrated elliptical Gaussian
//!    fitted by Levenberg–Marquardt ([`CentreMethod::GaussianFit`]). The flux is the
//!    background-subtracted sum over the same window.
//! 6. **Grid.** From a seed blob near the middle, the shortest neighbour vector and the
//!    shortest one at least 30° off it span a local lattice basis; the lattice grows
//!    breadth-first, each step predicted by extrapolating the last one, then a homography
//!    from lattice to image fitted to all members adds stragglers and drops outliers. This
//!    copes with the strong foreshortening of grazing views, where the nearest neighbours
//!    of an LED are not its four grid neighbours.
//! 7. **Numbering.** The mark is the one corner (vertex of the exact integer convex hull of
//!    the lattice) whose flux is below √e of the median LED flux, e = the mark's relative
//!    emission. The two hull edges leaving it run along the board's rows and columns; which
//!    is which follows from the orientation: seen from its front side, the board's +x
//!    (columns) and +y (rows) appear in the image (y down) with a negative cross product.
//!    Every LED's (row, col) follows; one outside the board is an error, never a silent
//!    renumbering.
//!
//! Centre method, measured in `tests/pipeline/led_detect.rs` on simulated frames of the mini dome
//! (the board in the sample plane, perturbed sensor with shot and read noise, LEDs at half
//! full scale, default parameters): at 640×480 the centroid's error against the true
//! projection is RMS 0.005 px (max 0.011 px) at θ = 0° and 0.023 px (max 0.045 px) at
//! θ = 75°; the pixel-integrated Gaussian fit's is 0.019 (0.034) and 0.035 (0.075) px. A
//! 2 mm LED is a uniform disk, not a Gaussian: the fit's model error exceeds the centroid's
//! pixel locking in every θ ring, in RMS and in max. Only at 256×192 and θ = 75°, where the
//! spot is 0.7 px across, has the fit the lower RMS (0.092 against 0.108 px), but still the
//! larger max (0.29 against 0.25 px). Hence the centroid is the default. Linearising with
//! the camera's true response instead of the nominal gamma 2.2 changes these RMS errors by
//! at most 0.0013 px (and reads the mark's flux ratio ≈ 0.03 closer to its true value).
//!
//! Limits: the two grid lines through the mark must each show at least its neighbour LED,
//! and an LED-like reflection exactly on the grid's extension beyond the board is reported
//! as [`DetectError::AmbiguousNumbering`].

use std::collections::{BTreeMap, VecDeque};

use image::RgbImage;
use nalgebra::{Matrix2, Point2, SMatrix, SVector, Vector2};

use super::homography::Homography;
use crate::rig::target::LedTarget;

/// Largest 8-bit code.
const CODE_MAX: usize = 255;

/// MAD of a normal distribution times this is its standard deviation.
const MAD_TO_SIGMA: f64 = 1.482_6;

/// Most pixels used to estimate the background level; larger frames are subsampled.
const BACKGROUND_SAMPLES: usize = 1 << 20;

/// Seed blobs tried for growing the lattice before giving up.
const LATTICE_SEEDS: usize = 8;

/// Sub-pixel samples per pixel side when integrating the Gaussian model over a pixel.
const GAUSS_SUBSAMPLES: usize = 3;

/// Linear signal of each 8-bit code, per channel (R, G, B), in full-scale units.
#[derive(Clone, Debug, PartialEq)]
pub struct CodeLinearization {
    tables: [[f64; CODE_MAX + 1]; 3],
}

impl CodeLinearization {
    /// `(code / 255)^gamma` on every channel: a nominal camera response.
    pub fn gamma(gamma: f64) -> CodeLinearization {
        CodeLinearization::from_fn(|_, code| (f64::from(code) / CODE_MAX as f64).powf(gamma))
    }

    /// `code / 255`: the frame is taken as linear.
    pub fn identity() -> CodeLinearization {
        CodeLinearization::gamma(1.0)
    }

    /// `signal(channel, code)`, e.g. a camera's calibrated inverse response. It must be
    /// finite and non-decreasing in `code` (checked by [`detect_leds`]).
    pub fn from_fn(signal: impl Fn(usize, u8) -> f64) -> CodeLinearization {
        CodeLinearization {
            tables: std::array::from_fn(|c| std::array::from_fn(|code| signal(c, code as u8))),
        }
    }

    /// The linear signal of `code` on `channel` (0, 1, 2).
    pub fn signal(&self, channel: usize, code: u8) -> f64 {
        self.tables[channel][usize::from(code)]
    }

    /// The mean linear signal of one RGB pixel.
    fn pixel(&self, rgb: [u8; 3]) -> f64 {
        (0..3).map(|c| self.signal(c, rgb[c])).sum::<f64>() / 3.0
    }

    fn problem(&self) -> Option<String> {
        for (c, table) in self.tables.iter().enumerate() {
            if table.iter().any(|v| !v.is_finite()) {
                return Some(format!("linearisation of channel {c} is not finite"));
            }
            if let Some(code) = table.windows(2).position(|w| w[1] < w[0]) {
                return Some(format!(
                    "linearisation of channel {c} decreases from code {code} to {}",
                    code + 1
                ));
            }
        }
        None
    }
}

/// How a blob's sub-pixel centre is measured.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CentreMethod {
    /// Background-subtracted intensity-weighted centroid over the blob's window.
    Centroid,
    /// Elliptical Gaussian plus constant, integrated over each pixel, least-squares fitted
    /// to the window; falls back to the centroid if the fit fails.
    GaussianFit,
}

/// Parameters of [`detect_leds`]. [`Default`] suits the board in darkness from every
/// camera of the dome, at any readout resolution where a spot spans at least ~2 px.
#[derive(Clone, Debug, PartialEq)]
pub struct DetectParams {
    /// Codes to linear signal.
    pub linearization: CodeLinearization,
    /// Foreground threshold above the background, in noise σ.
    pub threshold_sigmas: f64,
    /// Smallest foreground threshold above the background, linear full-scale units; it
    /// takes over when the noise is below one code step (σ from the MAD is then 0).
    pub min_contrast: f64,
    /// Smallest blob, foreground pixels: a single hot pixel is not an LED.
    pub min_area_px: usize,
    /// A blob's area must lie within this factor of the median blob area, either way.
    pub area_ratio_max: f64,
    /// Largest ratio of the principal standard deviations of a blob's pixels. A disk seen
    /// at θ appears stretched by 1/cos θ: 3.9 at 75°, 4.8 at 78°.
    pub max_elongation: f64,
    /// Smallest ratio of a blob's area to that of its moment ellipse (1 for an ellipse).
    pub min_fill: f64,
    /// Pixels added around a blob's bounding box for its centre and flux.
    pub window_margin_px: u32,
    pub centre: CentreMethod,
    /// Largest distance of an LED from its predicted grid position, as a fraction of the
    /// shorter local grid step.
    pub grid_tolerance: f64,
    /// Fewest numbered LEDs for a detection.
    pub min_leds: usize,
}

impl Default for DetectParams {
    fn default() -> DetectParams {
        DetectParams {
            linearization: CodeLinearization::gamma(2.2),
            threshold_sigmas: 6.0,
            min_contrast: 0.01,
            min_area_px: 2,
            area_ratio_max: 4.0,
            max_elongation: 8.0,
            min_fill: 0.5,
            window_margin_px: 1,
            centre: CentreMethod::Centroid,
            grid_tolerance: 0.3,
            min_leds: 8,
        }
    }
}

impl DetectParams {
    fn problem(&self) -> Option<String> {
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if let Some(p) = self.linearization.problem() {
            return Some(p);
        }
        if !(self.threshold_sigmas.is_finite() && self.threshold_sigmas >= 0.0) {
            return Some(format!("threshold_sigmas {} is negative", self.threshold_sigmas));
        }
        if !positive(self.min_contrast) {
            return Some(format!("min_contrast {} must be positive", self.min_contrast));
        }
        if !(self.area_ratio_max.is_finite() && self.area_ratio_max >= 1.0) {
            return Some(format!("area_ratio_max {} must be ≥ 1", self.area_ratio_max));
        }
        if !(self.max_elongation.is_finite() && self.max_elongation >= 1.0) {
            return Some(format!("max_elongation {} must be ≥ 1", self.max_elongation));
        }
        if !(self.min_fill.is_finite() && (0.0..1.0).contains(&self.min_fill)) {
            return Some(format!("min_fill {} must lie in [0, 1)", self.min_fill));
        }
        if !(positive(self.grid_tolerance) && self.grid_tolerance < 0.5) {
            return Some(format!(
                "grid_tolerance {} must lie in (0, 0.5)",
                self.grid_tolerance
            ));
        }
        if self.min_leds < 4 {
            return Some(format!("min_leds {} must be at least 4", self.min_leds));
        }
        None
    }
}

/// One LED found in the frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DetectedLed {
    /// Sub-pixel centre; pixel (u, v) covers [u − ½, u + ½] × [v − ½, v + ½].
    pub centre: Point2<f64>,
    /// How `centre` was measured (a failed Gaussian fit falls back to the centroid).
    pub method: CentreMethod,
    /// Background-subtracted linear signal summed over the window, full-scale units · px.
    pub flux: f64,
    /// Largest background-subtracted pixel value.
    pub peak: f64,
    /// Foreground pixels.
    pub area_px: usize,
    /// Ratio of the principal standard deviations of the foreground pixels.
    pub elongation: f64,
    /// Some pixel has a channel at code 255: flux and centre may be biased.
    pub saturated: bool,
}

/// Why a blob is not an LED.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum RejectReason {
    /// It touches the frame border, so part of it may be cut off.
    TouchesBorder,
    /// Fewer foreground pixels than the absolute or the relative minimum.
    TooSmall { area_px: usize, min_px: f64 },
    /// More foreground pixels than the relative maximum.
    TooLarge { area_px: usize, max_px: f64 },
    /// Stretched beyond [`DetectParams::max_elongation`].
    Elongated { elongation: f64, max: f64 },
    /// Fills too little of its moment ellipse.
    NotCompact { fill: f64, min: f64 },
    /// LED-like, but not on the board's grid.
    OffGrid,
}

impl std::fmt::Display for RejectReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RejectReason::TouchesBorder => write!(f, "touches the frame border"),
            RejectReason::TooSmall { area_px, min_px } => {
                write!(f, "{area_px} px, below the minimum {min_px:.1} px")
            }
            RejectReason::TooLarge { area_px, max_px } => {
                write!(f, "{area_px} px, above the maximum {max_px:.1} px")
            }
            RejectReason::Elongated { elongation, max } => {
                write!(f, "elongation {elongation:.2} above {max:.2}")
            }
            RejectReason::NotCompact { fill, min } => {
                write!(f, "fills {fill:.2} of its moment ellipse, below {min:.2}")
            }
            RejectReason::OffGrid => write!(f, "not on the LED grid"),
        }
    }
}

/// A blob that is not an LED.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RejectedBlob {
    /// Mean position of its foreground pixels.
    pub position: Point2<f64>,
    pub area_px: usize,
    pub reason: RejectReason,
}

/// The LEDs found in one frame, numbered on the board's grid.
#[derive(Clone, Debug, PartialEq)]
pub struct LedDetections {
    pub rows: usize,
    pub cols: usize,
    /// Frame size, pixels.
    pub width: u32,
    pub height: u32,
    /// Per LED, row-major (index row·cols + col): the LED if it was found.
    pub leds: Vec<Option<DetectedLed>>,
    /// Every blob that is not a numbered LED.
    pub rejected: Vec<RejectedBlob>,
    /// Grid position (col, row) to image pixels, fitted to the found LEDs.
    pub grid_to_image: Homography,
    /// RMS distance of the found centres from `grid_to_image`, pixels.
    pub grid_rms_px: f64,
    /// Background level, linear full-scale units.
    pub background: f64,
    /// Background noise σ from the MAD (0 below one code step).
    pub noise_sigma: f64,
    /// Foreground threshold, linear full-scale units.
    pub threshold: f64,
    /// The mark's flux over the median LED flux.
    pub mark_flux_ratio: f64,
}

impl LedDetections {
    /// LED (row, col), if found.
    pub fn get(&self, row: usize, col: usize) -> Option<&DetectedLed> {
        if row < self.rows && col < self.cols {
            self.leds[row * self.cols + col].as_ref()
        } else {
            None
        }
    }

    /// The found LEDs as (row, col, LED), row by row.
    pub fn found(&self) -> impl Iterator<Item = (usize, usize, &DetectedLed)> + '_ {
        self.leds
            .iter()
            .enumerate()
            .filter_map(|(i, led)| led.as_ref().map(|l| (i / self.cols, i % self.cols, l)))
    }

    pub fn found_count(&self) -> usize {
        self.leds.iter().filter(|l| l.is_some()).count()
    }

    /// Where LED (row, col) should appear according to `grid_to_image`.
    pub fn predicted(&self, row: usize, col: usize) -> Option<Point2<f64>> {
        self.grid_to_image.apply(&Point2::new(col as f64, row as f64))
    }

    /// The LEDs not found, as (row, col, predicted position), row by row.
    pub fn missing(&self) -> Vec<(usize, usize, Option<Point2<f64>>)> {
        (0..self.rows * self.cols)
            .filter(|&i| self.leds[i].is_none())
            .map(|i| {
                let (row, col) = (i / self.cols, i % self.cols);
                (row, col, self.predicted(row, col))
            })
            .collect()
    }

    /// The LEDs not found although predicted inside the frame (occluded, lost in a
    /// reflection, cut by the border, or rejected): (row, col, predicted position).
    pub fn missing_in_view(&self) -> Vec<(usize, usize, Point2<f64>)> {
        let (w, h) = (f64::from(self.width), f64::from(self.height));
        self.missing()
            .into_iter()
            .filter_map(|(row, col, p)| {
                let p = p?;
                let inside = (-0.5..=w - 0.5).contains(&p.x) && (-0.5..=h - 0.5).contains(&p.y);
                inside.then_some((row, col, p))
            })
            .collect()
    }
}

/// Why a frame yields no numbered LEDs.
#[derive(Debug, thiserror::Error)]
pub enum DetectError {
    #[error("the frame is empty ({width}×{height})")]
    EmptyFrame { width: u32, height: u32 },
    #[error("invalid detection parameters: {reason}")]
    InvalidParams { reason: String },
    #[error(
        "too few LED-like blobs: {found} found, at least {needed} needed ({rejected} other blobs rejected)"
    )]
    TooFewBlobs {
        found: usize,
        needed: usize,
        rejected: usize,
    },
    #[error("no LED grid: {reason}")]
    NoGrid { reason: String },
    #[error(
        "orientation mark not found: no corner of the found grid ({corners} corners) has a flux below \
         {limit:.2} of the median LED (dimmest corner: {dimmest_ratio:.2})"
    )]
    MarkNotFound {
        corners: usize,
        dimmest_ratio: f64,
        limit: f64,
    },
    #[error("ambiguous grid numbering: {reason}")]
    AmbiguousNumbering { reason: String },
}

/// Finds the LEDs of `target` in `frame` (taken in darkness) and numbers them on its grid.
pub fn detect_leds(
    frame: &RgbImage,
    target: &LedTarget,
    params: &DetectParams,
) -> Result<LedDetections, DetectError> {
    if let Some(reason) = params.problem() {
        return Err(DetectError::InvalidParams { reason });
    }
    let (width, height) = frame.dimensions();
    if width == 0 || height == 0 {
        return Err(DetectError::EmptyFrame { width, height });
    }
    let image = LinearFrame::new(frame, &params.linearization);
    let (background, noise_sigma) = robust_level(&image.values);
    let threshold = background + (params.threshold_sigmas * noise_sigma).max(params.min_contrast);
    let (labels, components) = label_components(&image, threshold);

    let mut rejected = Vec::new();
    let blobs = filter_blobs(&image, components, params, &mut rejected);
    let spots: Vec<DetectedLed> = blobs
        .iter()
        .map(|b| measure_spot(&image, &labels, b, background, params))
        .collect();
    if spots.len() < params.min_leds {
        return Err(DetectError::TooFewBlobs {
            found: spots.len(),
            needed: params.min_leds,
            rejected: rejected.len(),
        });
    }

    let centres: Vec<Point2<f64>> = spots.iter().map(|s| s.centre).collect();
    let fluxes: Vec<f64> = spots.iter().map(|s| s.flux).collect();
    let numbering = number_grid(&centres, &fluxes, target, params)?;

    let mut leds = vec![None; target.rows * target.cols];
    let mut on_grid = vec![false; spots.len()];
    for (slot, spot) in numbering.slots.iter().enumerate() {
        if let Some(k) = *spot {
            leds[slot] = Some(spots[k]);
            on_grid[k] = true;
        }
    }
    for (k, blob) in blobs.iter().enumerate() {
        if !on_grid[k] {
            rejected.push(RejectedBlob {
                position: blob.mean,
                area_px: blob.area(),
                reason: RejectReason::OffGrid,
            });
        }
    }
    Ok(LedDetections {
        rows: target.rows,
        cols: target.cols,
        width,
        height,
        leds,
        rejected,
        grid_to_image: numbering.grid_to_image,
        grid_rms_px: numbering.rms_px,
        background,
        noise_sigma,
        threshold,
        mark_flux_ratio: numbering.mark_flux_ratio,
    })
}

// ---------------------------------------------------------------------------------------
// Pixels, background, components.

/// A frame as linear signal (mean of the channels), row-major.
struct LinearFrame {
    width: usize,
    height: usize,
    values: Vec<f32>,
    /// Some channel at code 255.
    saturated: Vec<bool>,
}

impl LinearFrame {
    fn new(frame: &RgbImage, linearization: &CodeLinearization) -> LinearFrame {
        LinearFrame {
            width: frame.width() as usize,
            height: frame.height() as usize,
            values: frame.pixels().map(|p| linearization.pixel(p.0) as f32).collect(),
            saturated: frame.pixels().map(|p| p.0.contains(&(CODE_MAX as u8))).collect(),
        }
    }

    fn at(&self, x: usize, y: usize) -> f64 {
        f64::from(self.values[y * self.width + x])
    }
}

/// The median and the MAD-based σ of `values` (subsampled beyond [`BACKGROUND_SAMPLES`]).
fn robust_level(values: &[f32]) -> (f64, f64) {
    let stride = values.len().div_ceil(BACKGROUND_SAMPLES).max(1);
    let mut sample: Vec<f32> = values.iter().step_by(stride).copied().collect();
    let median = median_in_place(&mut sample);
    for v in &mut sample {
        *v = (*v - median).abs();
    }
    let mad = median_in_place(&mut sample);
    (f64::from(median), MAD_TO_SIGMA * f64::from(mad))
}

/// The lower median; reorders `values`. `values` must not be empty.
fn median_in_place(values: &mut [f32]) -> f32 {
    let mid = (values.len() - 1) / 2;
    *values.select_nth_unstable_by(mid, f32::total_cmp).1
}

/// Labels the 8-connected components of the pixels above `threshold`: per pixel 0
/// (background) or 1 + the component's index, and each component's pixel indices.
fn label_components(image: &LinearFrame, threshold: f64) -> (Vec<u32>, Vec<Vec<usize>>) {
    let (w, h) = (image.width, image.height);
    let threshold = threshold as f32;
    let mut labels = vec![0u32; w * h];
    let mut components = Vec::new();
    let mut stack = Vec::new();
    for start in 0..w * h {
        if labels[start] != 0 || image.values[start] <= threshold {
            continue;
        }
        let label = components.len() as u32 + 1;
        let mut pixels = Vec::new();
        labels[start] = label;
        stack.push(start);
        while let Some(i) = stack.pop() {
            pixels.push(i);
            let (x, y) = (i % w, i / w);
            for ny in y.saturating_sub(1)..=(y + 1).min(h - 1) {
                for nx in x.saturating_sub(1)..=(x + 1).min(w - 1) {
                    let n = ny * w + nx;
                    if labels[n] == 0 && image.values[n] > threshold {
                        labels[n] = label;
                        stack.push(n);
                    }
                }
            }
        }
        components.push(pixels);
    }
    (labels, components)
}

// ---------------------------------------------------------------------------------------
// Blob shape.

/// A connected component and the shape of its foreground pixels.
struct Blob {
    label: u32,
    pixels: Vec<usize>,
    /// Inclusive bounding box.
    x_range: (usize, usize),
    y_range: (usize, usize),
    /// Mean pixel position.
    mean: Point2<f64>,
    /// Ratio of the principal standard deviations of the pixel squares.
    elongation: f64,
    /// Area over that of the moment ellipse of the pixel squares, 4π·√det Σ.
    fill: f64,
}

impl Blob {
    fn new(label: u32, pixels: Vec<usize>, width: usize) -> Blob {
        let n = pixels.len() as f64;
        let (mut x_range, mut y_range) = ((usize::MAX, 0), (usize::MAX, 0));
        let mut sum = Vector2::zeros();
        for &i in &pixels {
            let (x, y) = (i % width, i / width);
            x_range = (x_range.0.min(x), x_range.1.max(x));
            y_range = (y_range.0.min(y), y_range.1.max(y));
            sum += Vector2::new(x as f64, y as f64);
        }
        let mean = sum / n;
        // Covariance of the union of pixel squares: of the centres, plus 1/12 per axis.
        let mut cov = Matrix2::identity() / 12.0;
        for &i in &pixels {
            let d = Vector2::new((i % width) as f64, (i / width) as f64) - mean;
            cov += d * d.transpose() / n;
        }
        let eigen = cov.symmetric_eigen();
        let (lo, hi) = (eigen.eigenvalues.min(), eigen.eigenvalues.max());
        Blob {
            label,
            pixels,
            x_range,
            y_range,
            mean: Point2::from(mean),
            elongation: (hi / lo).sqrt(),
            fill: n / (4.0 * std::f64::consts::PI * cov.determinant().sqrt()),
        }
    }

    fn area(&self) -> usize {
        self.pixels.len()
    }

    fn touches_border(&self, width: usize, height: usize) -> bool {
        self.x_range.0 == 0
            || self.y_range.0 == 0
            || self.x_range.1 + 1 == width
            || self.y_range.1 + 1 == height
    }
}

/// The components that pass the shape tests; the others go to `rejected`.
fn filter_blobs(
    image: &LinearFrame,
    components: Vec<Vec<usize>>,
    params: &DetectParams,
    rejected: &mut Vec<RejectedBlob>,
) -> Vec<Blob> {
    let mut reject = |blob: &Blob, reason| {
        rejected.push(RejectedBlob {
            position: blob.mean,
            area_px: blob.area(),
            reason,
        })
    };
    let mut kept = Vec::new();
    for (k, pixels) in components.into_iter().enumerate() {
        let blob = Blob::new(k as u32 + 1, pixels, image.width);
        let reason = if blob.touches_border(image.width, image.height) {
            Some(RejectReason::TouchesBorder)
        } else if blob.area() < params.min_area_px {
            Some(RejectReason::TooSmall {
                area_px: blob.area(),
                min_px: params.min_area_px as f64,
            })
        } else if blob.elongation > params.max_elongation {
            Some(RejectReason::Elongated {
                elongation: blob.elongation,
                max: params.max_elongation,
            })
        } else if blob.fill < params.min_fill {
            Some(RejectReason::NotCompact {
                fill: blob.fill,
                min: params.min_fill,
            })
        } else {
            None
        };
        match reason {
            Some(reason) => reject(&blob, reason),
            None => kept.push(blob),
        }
    }
    if kept.is_empty() {
        return kept;
    }
    let mut areas: Vec<f32> = kept.iter().map(|b| b.area() as f32).collect();
    let typical = f64::from(median_in_place(&mut areas));
    let (min_px, max_px) = (typical / params.area_ratio_max, typical * params.area_ratio_max);
    let mut out = Vec::with_capacity(kept.len());
    for blob in kept {
        let area = blob.area() as f64;
        if area < min_px {
            reject(
                &blob,
                RejectReason::TooSmall {
                    area_px: blob.area(),
                    min_px,
                },
            );
        } else if area > max_px {
            reject(
                &blob,
                RejectReason::TooLarge {
                    area_px: blob.area(),
                    max_px,
                },
            );
        } else {
            out.push(blob);
        }
    }
    out
}

// ---------------------------------------------------------------------------------------
// Sub-pixel centre.

/// A blob measured as a candidate LED: centre, flux and peak over its window.
fn measure_spot(
    image: &LinearFrame,
    labels: &[u32],
    blob: &Blob,
    background: f64,
    params: &DetectParams,
) -> DetectedLed {
    let m = params.window_margin_px as usize;
    let x0 = blob.x_range.0.saturating_sub(m);
    let x1 = (blob.x_range.1 + m).min(image.width - 1);
    let y0 = blob.y_range.0.saturating_sub(m);
    let y1 = (blob.y_range.1 + m).min(image.height - 1);
    // (x, y, background-subtracted value) of the window's pixels that are not another blob's.
    let mut samples = Vec::with_capacity((x1 - x0 + 1) * (y1 - y0 + 1));
    for y in y0..=y1 {
        for x in x0..=x1 {
            let label = labels[y * image.width + x];
            if label == 0 || label == blob.label {
                samples.push((x as f64, y as f64, image.at(x, y) - background));
            }
        }
    }
    let (flux, sx, sy) = samples.iter().fold((0.0, 0.0, 0.0), |(f, sx, sy), &(x, y, v)| {
        (f + v, sx + v * x, sy + v * y)
    });
    let peak = blob
        .pixels
        .iter()
        .map(|&i| f64::from(image.values[i]) - background)
        .fold(f64::MIN, f64::max);
    let centroid = if flux > 0.0 {
        Point2::new(sx / flux, sy / flux)
    } else {
        blob.mean
    };
    let (centre, method) = match params.centre {
        CentreMethod::Centroid => (centroid, CentreMethod::Centroid),
        CentreMethod::GaussianFit => match fit_gaussian(&samples, centroid, peak) {
            Some(c) => (c, CentreMethod::GaussianFit),
            None => (centroid, CentreMethod::Centroid),
        },
    };
    DetectedLed {
        centre,
        method,
        flux,
        peak,
        area_px: blob.area(),
        elongation: blob.elongation,
        saturated: blob.pixels.iter().any(|&i| image.saturated[i]),
    }
}

/// Parameters of the Gaussian spot model: offset, amplitude, centre (x, y), and the
/// inverse covariance (a, b, c) of `exp(−(a·dx² + 2b·dx·dy + c·dy²)/2)`.
type GaussParams = SVector<f64, 7>;

/// The pixel-integrated Gaussian model and its gradient at a pixel centre (x, y).
fn gaussian_model(p: &GaussParams, x: f64, y: f64) -> (f64, GaussParams) {
    let (amplitude, cx, cy, a, b, c) = (p[1], p[2], p[3], p[4], p[5], p[6]);
    let mut value = 0.0;
    let mut grad = GaussParams::zeros();
    let n = GAUSS_SUBSAMPLES;
    let weight = 1.0 / (n * n) as f64;
    for j in 0..n {
        for i in 0..n {
            let dx = x + (i as f64 + 0.5) / n as f64 - 0.5 - cx;
            let dy = y + (j as f64 + 0.5) / n as f64 - 0.5 - cy;
            let e = (-0.5 * (a * dx * dx + 2.0 * b * dx * dy + c * dy * dy)).exp() * weight;
            value += e;
            grad[2] += amplitude * e * (a * dx + b * dy);
            grad[3] += amplitude * e * (b * dx + c * dy);
            grad[4] -= amplitude * e * 0.5 * dx * dx;
            grad[5] -= amplitude * e * dx * dy;
            grad[6] -= amplitude * e * 0.5 * dy * dy;
        }
    }
    grad[0] = 1.0;
    grad[1] = value;
    (p[0] + amplitude * value, grad)
}

/// Levenberg–Marquardt fit of [`gaussian_model`] to (x, y, value) samples, started at the
/// centroid and the samples' second moments; `None` if it fails or leaves the window.
fn fit_gaussian(samples: &[(f64, f64, f64)], centroid: Point2<f64>, peak: f64) -> Option<Point2<f64>> {
    if samples.len() < 8 || peak <= 0.0 {
        return None;
    }
    let mut cov = Matrix2::zeros();
    let mut total = 0.0;
    for &(x, y, v) in samples {
        let w = v.max(0.0);
        let d = Vector2::new(x - centroid.x, y - centroid.y);
        cov += d * d.transpose() * w;
        total += w;
    }
    // The model integrates over pixels itself: remove the pixel's own variance.
    let cov = cov / total - Matrix2::identity() / 12.0;
    let cov = Matrix2::new(
        cov[(0, 0)].max(0.05),
        cov[(0, 1)],
        cov[(1, 0)],
        cov[(1, 1)].max(0.05),
    );
    let inverse = cov.try_inverse().filter(|m| m.determinant() > 0.0)?;
    let mut p = GaussParams::from_column_slice(&[
        0.0,
        peak,
        centroid.x,
        centroid.y,
        inverse[(0, 0)],
        inverse[(0, 1)],
        inverse[(1, 1)],
    ]);
    let cost = |p: &GaussParams| -> f64 {
        samples
            .iter()
            .map(|&(x, y, v)| (gaussian_model(p, x, y).0 - v).powi(2))
            .sum()
    };
    let mut current = cost(&p);
    let mut lambda = 1e-3;
    for _ in 0..100 {
        let mut jtj = SMatrix::<f64, 7, 7>::zeros();
        let mut jtr = GaussParams::zeros();
        for &(x, y, v) in samples {
            let (model, grad) = gaussian_model(&p, x, y);
            jtj += grad * grad.transpose();
            jtr += grad * (v - model);
        }
        let mut damped = jtj;
        for k in 0..7 {
            damped[(k, k)] += lambda * jtj[(k, k)].max(1e-12);
        }
        let step = damped.cholesky()?.solve(&jtr);
        let trial = p + step;
        let valid = trial[4] > 0.0 && trial[6] > 0.0 && trial[4] * trial[6] > trial[5] * trial[5];
        let trial_cost = if valid { cost(&trial) } else { f64::INFINITY };
        if trial_cost < current {
            p = trial;
            current = trial_cost;
            lambda = (lambda / 3.0).max(1e-9);
            if step[2].abs().max(step[3].abs()) < 1e-7 {
                break;
            }
        } else {
            lambda *= 4.0;
            if lambda > 1e8 {
                break;
            }
        }
    }
    let centre = Point2::new(p[2], p[3]);
    ((centre - centroid).norm() < 1.5 && p[1] > 0.0).then_some(centre)
}

// ---------------------------------------------------------------------------------------
// Grid numbering.

/// Integer lattice coordinates in the basis found by growing.
type Cell = (i64, i64);

/// LEDs numbered on the board: per board slot (row·cols + col) the spot index.
struct Numbering {
    slots: Vec<Option<usize>>,
    grid_to_image: Homography,
    rms_px: f64,
    mark_flux_ratio: f64,
}

/// Numbers the spot `centres` on the board's grid (see the module documentation).
fn number_grid(
    centres: &[Point2<f64>],
    fluxes: &[f64],
    target: &LedTarget,
    params: &DetectParams,
) -> Result<Numbering, DetectError> {
    let lattice = best_lattice(centres, params)?;
    if lattice.len() < params.min_leds {
        return Err(DetectError::NoGrid {
            reason: format!(
                "the largest grid found holds {} of {} LED-like blobs, at least {} needed",
                lattice.len(),
                centres.len(),
                params.min_leds
            ),
        });
    }

    // The mark: the one hull corner clearly dimmer than the median LED.
    let mut member_flux: Vec<f32> = lattice.values().map(|&k| fluxes[k] as f32).collect();
    let median_flux = f64::from(median_in_place(&mut member_flux));
    let cells: Vec<Cell> = lattice.keys().copied().collect();
    let hull = integer_hull(&cells);
    if hull.len() < 3 {
        return Err(DetectError::AmbiguousNumbering {
            reason: format!("all {} LEDs lie on one grid line", lattice.len()),
        });
    }
    let limit = target.mark.relative_emission.sqrt();
    let ratio = |cell: &Cell| fluxes[lattice[cell]] / median_flux;
    let dim: Vec<usize> = (0..hull.len()).filter(|&k| ratio(&hull[k]) < limit).collect();
    let mark_index = match dim.as_slice() {
        [k] => *k,
        [] => {
            return Err(DetectError::MarkNotFound {
                corners: hull.len(),
                dimmest_ratio: hull.iter().map(ratio).fold(f64::INFINITY, f64::min),
                limit,
            });
        }
        several => {
            let ratios: Vec<String> = several
                .iter()
                .map(|&k| format!("{:.2}", ratio(&hull[k])))
                .collect();
            return Err(DetectError::AmbiguousNumbering {
                reason: format!(
                    "{} grid corners are dimmer than {limit:.2} of the median LED ({})",
                    several.len(),
                    ratios.join(", ")
                ),
            });
        }
    };
    let mark = hull[mark_index];
    let mark_flux_ratio = ratio(&mark);

    // The hull edges leaving the mark run along the board's rows and columns.
    let n = hull.len();
    let prev = hull[(mark_index + n - 1) % n];
    let next = hull[(mark_index + 1) % n];
    let u = primitive((prev.0 - mark.0, prev.1 - mark.1));
    let v = primitive((next.0 - mark.0, next.1 - mark.1));
    let det = u.0 * v.1 - u.1 * v.0;
    if det.abs() != 1 {
        return Err(DetectError::AmbiguousNumbering {
            reason: format!(
                "the grid edges at the mark, {u:?} and {v:?} in lattice steps, do not span the grid \
                 (an LED-like blob beyond the board's edge?)"
            ),
        });
    }
    let lattice_h = fit_lattice(&lattice, centres).ok_or_else(|| DetectError::NoGrid {
        reason: "the grid's image is degenerate".into(),
    })?;
    let image_of = |c: Cell| lattice_h.apply(&Point2::new(c.0 as f64, c.1 as f64));
    let (Some(m_px), Some(u_px), Some(v_px)) = (
        image_of(mark),
        image_of((mark.0 + u.0, mark.1 + u.1)),
        image_of((mark.0 + v.0, mark.1 + v.1)),
    ) else {
        return Err(DetectError::NoGrid {
            reason: "the grid's image passes through infinity".into(),
        });
    };
    // Moving away from the mark, columns change by `col_sign` per step along `col_step`.
    let (mark_row, mark_col) = (target.mark.row, target.mark.col);
    let col_sign: i64 = if mark_col == 0 { 1 } else { -1 };
    let row_sign: i64 = if mark_row == 0 { 1 } else { -1 };
    // Board +x and +y appear with a negative cross product: choose the assignment that
    // gives sign(col_sign · row_sign · (col_px × row_px)) < 0.
    let cross = (u_px - m_px).perp(&(v_px - m_px));
    let u_is_col = (col_sign * row_sign) as f64 * cross < 0.0;
    let (col_step, row_step) = if u_is_col { (u, v) } else { (v, u) };
    // Lattice offset d = a·col_step + b·row_step, solved exactly (det ±1).
    let det = col_step.0 * row_step.1 - col_step.1 * row_step.0;

    let mut slots = vec![None; target.rows * target.cols];
    let mut outside = Vec::new();
    for (&cell, &k) in &lattice {
        let d = (cell.0 - mark.0, cell.1 - mark.1);
        let a = (d.0 * row_step.1 - d.1 * row_step.0) * det;
        let b = (col_step.0 * d.1 - col_step.1 * d.0) * det;
        let col = mark_col as i64 + col_sign * a;
        let row = mark_row as i64 + row_sign * b;
        if (0..target.cols as i64).contains(&col) && (0..target.rows as i64).contains(&row) {
            slots[row as usize * target.cols + col as usize] = Some(k);
        } else {
            outside.push((row, col));
        }
    }
    if !outside.is_empty() {
        return Err(DetectError::AmbiguousNumbering {
            reason: format!(
                "{} LED-like blobs number outside the {}×{} board, e.g. (row, col) = {:?}",
                outside.len(),
                target.rows,
                target.cols,
                outside[0]
            ),
        });
    }
    let pairs: Vec<(Point2<f64>, Point2<f64>)> = slots
        .iter()
        .enumerate()
        .filter_map(|(slot, k)| {
            let (row, col) = (slot / target.cols, slot % target.cols);
            k.map(|k| (Point2::new(col as f64, row as f64), centres[k]))
        })
        .collect();
    let grid_to_image = Homography::fit(&pairs).ok_or_else(|| DetectError::NoGrid {
        reason: "the numbered LEDs do not fix a homography".into(),
    })?;
    let rms_px = (pairs
        .iter()
        .map(|(g, p)| {
            grid_to_image
                .apply(g)
                .map_or(f64::INFINITY, |q| (q - p).norm_squared())
        })
        .sum::<f64>()
        / pairs.len() as f64)
        .sqrt();
    Ok(Numbering {
        slots,
        grid_to_image,
        rms_px,
        mark_flux_ratio,
    })
}

/// The largest lattice grown from up to [`LATTICE_SEEDS`] seeds near the median centre,
/// refined with a homography.
fn best_lattice(
    centres: &[Point2<f64>],
    params: &DetectParams,
) -> Result<BTreeMap<Cell, usize>, DetectError> {
    let median = |coord: fn(&Point2<f64>) -> f64| {
        let mut v: Vec<f32> = centres.iter().map(|p| coord(p) as f32).collect();
        f64::from(median_in_place(&mut v))
    };
    let middle = Point2::new(median(|p| p.x), median(|p| p.y));
    let mut seeds: Vec<usize> = (0..centres.len()).collect();
    seeds.sort_by(|&a, &b| {
        (centres[a] - middle)
            .norm_squared()
            .total_cmp(&(centres[b] - middle).norm_squared())
    });
    let mut best: BTreeMap<Cell, usize> = BTreeMap::new();
    for &seed in seeds.iter().take(LATTICE_SEEDS) {
        let Some(basis) = seed_basis(centres, seed) else {
            continue;
        };
        let mut lattice = grow_lattice(centres, seed, basis, params.grid_tolerance);
        refine_lattice(centres, &mut lattice, params.grid_tolerance);
        if lattice.len() > best.len() {
            best = lattice;
        }
        // Nearly every blob is on the grid: no other seed can do much better.
        if best.len() * 10 >= centres.len() * 9 {
            break;
        }
    }
    if best.is_empty() {
        return Err(DetectError::NoGrid {
            reason: format!("no blob among {} has two non-parallel neighbours", centres.len()),
        });
    }
    Ok(best)
}

/// A local lattice basis at `seed`: the shortest neighbour vector, and the shortest one at
/// least 30° off its line (in a lattice, the two successive minima form a basis).
fn seed_basis(centres: &[Point2<f64>], seed: usize) -> Option<[Vector2<f64>; 2]> {
    let mut offsets: Vec<Vector2<f64>> = centres
        .iter()
        .enumerate()
        .filter(|&(k, _)| k != seed)
        .map(|(_, p)| p - centres[seed])
        .filter(|d| d.norm_squared() > 0.0)
        .collect();
    offsets.sort_by(|a, b| a.norm_squared().total_cmp(&b.norm_squared()));
    let a = *offsets.first()?;
    let b = *offsets
        .iter()
        .find(|d| a.perp(d).abs() > 0.5 * a.norm() * d.norm())?;
    Some([a, b])
}

/// Grows a lattice breadth-first from `seed`: each neighbour cell is predicted by
/// continuing the step that led to the current cell (or by the inherited basis) and takes
/// the nearest blob if it lies within `tolerance` of the shorter local step.
fn grow_lattice(
    centres: &[Point2<f64>],
    seed: usize,
    basis: [Vector2<f64>; 2],
    tolerance: f64,
) -> BTreeMap<Cell, usize> {
    let mut cells: BTreeMap<Cell, (usize, [Vector2<f64>; 2])> = BTreeMap::new();
    let mut owned = vec![false; centres.len()];
    let mut queue = VecDeque::new();
    cells.insert((0, 0), (seed, basis));
    owned[seed] = true;
    queue.push_back((0, 0));
    while let Some(cell) = queue.pop_front() {
        let (k, basis) = cells[&cell];
        let here = centres[k];
        for (axis, sign) in [(0, 1), (0, -1), (1, 1), (1, -1)] {
            let step_cell = if axis == 0 { (sign, 0) } else { (0, sign) };
            let to = (cell.0 + step_cell.0, cell.1 + step_cell.1);
            if cells.contains_key(&to) {
                continue;
            }
            let from = (cell.0 - step_cell.0, cell.1 - step_cell.1);
            let step = match cells.get(&from) {
                Some(&(j, _)) => here - centres[j],
                None => basis[axis] * sign as f64,
            };
            let predicted = here + step;
            let reach = tolerance * basis[0].norm().min(basis[1].norm());
            let Some(nearest) = nearest_centre(centres, &predicted) else {
                continue;
            };
            if owned[nearest] || (centres[nearest] - predicted).norm() > reach {
                continue;
            }
            let mut new_basis = basis;
            new_basis[axis] = (centres[nearest] - here) * sign as f64;
            owned[nearest] = true;
            cells.insert(to, (nearest, new_basis));
            queue.push_back(to);
        }
    }
    cells.into_iter().map(|(cell, (k, _))| (cell, k)).collect()
}

fn nearest_centre(centres: &[Point2<f64>], p: &Point2<f64>) -> Option<usize> {
    (0..centres.len()).min_by(|&a, &b| {
        (centres[a] - p)
            .norm_squared()
            .total_cmp(&(centres[b] - p).norm_squared())
    })
}

/// The homography from lattice cells to the image, fitted to all members.
fn fit_lattice(lattice: &BTreeMap<Cell, usize>, centres: &[Point2<f64>]) -> Option<Homography> {
    let pairs: Vec<_> = lattice
        .iter()
        .map(|(c, &k)| (Point2::new(c.0 as f64, c.1 as f64), centres[k]))
        .collect();
    Homography::fit(&pairs)
}

/// Fits a lattice-to-image homography, drops members far from it and adds blobs that lie
/// near a free cell, until nothing changes (at most a few rounds).
fn refine_lattice(centres: &[Point2<f64>], lattice: &mut BTreeMap<Cell, usize>, tolerance: f64) {
    for _ in 0..4 {
        let Some(h) = fit_lattice(lattice, centres) else {
            return;
        };
        let Some(inverse) = h.inverse() else {
            return;
        };
        // The shorter image step at a cell: the scale of the tolerance.
        let reach = |cell: Cell| -> Option<f64> {
            let at = |i: i64, j: i64| h.apply(&Point2::new(i as f64, j as f64));
            let here = at(cell.0, cell.1)?;
            let a = (at(cell.0 + 1, cell.1)? - here).norm();
            let b = (at(cell.0, cell.1 + 1)? - here).norm();
            Some(tolerance * a.min(b))
        };
        let mut changed = false;
        let far: Vec<Cell> = lattice
            .iter()
            .filter(|&(&cell, &k)| {
                let predicted = h.apply(&Point2::new(cell.0 as f64, cell.1 as f64));
                match (predicted, reach(cell)) {
                    (Some(p), Some(r)) => (p - centres[k]).norm() > r,
                    _ => true,
                }
            })
            .map(|(&cell, _)| cell)
            .collect();
        for cell in far {
            lattice.remove(&cell);
            changed = true;
        }
        let owned: Vec<bool> = {
            let mut owned = vec![false; centres.len()];
            for &k in lattice.values() {
                owned[k] = true;
            }
            owned
        };
        // Each free blob claims the cell it falls nearest to, nearest blob first.
        let mut claims: Vec<(f64, Cell, usize)> = (0..centres.len())
            .filter(|&k| !owned[k])
            .filter_map(|k| {
                let q = inverse.apply(&centres[k])?;
                let cell = (q.x.round() as i64, q.y.round() as i64);
                let d = (h.apply(&Point2::new(cell.0 as f64, cell.1 as f64))? - centres[k]).norm();
                (d <= reach(cell)? && adjacent_to(lattice, cell)).then_some((d, cell, k))
            })
            .collect();
        claims.sort_by(|a, b| a.0.total_cmp(&b.0));
        for (_, cell, k) in claims {
            if let std::collections::btree_map::Entry::Vacant(e) = lattice.entry(cell) {
                e.insert(k);
                changed = true;
            }
        }
        if !changed {
            return;
        }
    }
}

/// Whether `cell` is free and has a member among its eight neighbours.
fn adjacent_to(lattice: &BTreeMap<Cell, usize>, cell: Cell) -> bool {
    !lattice.contains_key(&cell)
        && (-1..=1).any(|di| (-1..=1).any(|dj| lattice.contains_key(&(cell.0 + di, cell.1 + dj))))
}

/// The integer vector divided by the gcd of its components.
fn primitive(d: Cell) -> Cell {
    let g = gcd(d.0.unsigned_abs(), d.1.unsigned_abs()).max(1) as i64;
    (d.0 / g, d.1 / g)
}

fn gcd(mut a: u64, mut b: u64) -> u64 {
    while b != 0 {
        (a, b) = (b, a % b);
    }
    a
}

/// The vertices of the convex hull of integer points, counter-clockwise, without points
/// on its edges (exact arithmetic).
fn integer_hull(points: &[Cell]) -> Vec<Cell> {
    let mut p = points.to_vec();
    p.sort_unstable();
    p.dedup();
    if p.len() < 3 {
        return p;
    }
    let cross = |o: Cell, a: Cell, b: Cell| (a.0 - o.0) * (b.1 - o.1) - (a.1 - o.1) * (b.0 - o.0);
    let mut hull: Vec<Cell> = Vec::with_capacity(2 * p.len());
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &Cell>> = if pass == 0 {
            Box::new(p.iter())
        } else {
            Box::new(p.iter().rev())
        };
        for &q in iter {
            while hull.len() >= start + 2 && cross(hull[hull.len() - 2], hull[hull.len() - 1], q) <= 0 {
                hull.pop();
            }
            hull.push(q);
        }
        hull.pop();
    }
    hull
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::Rgb;
    use nalgebra::Rotation2;

    fn target() -> LedTarget {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("calibration/led-target-11x11.toml");
        LedTarget::load(&path).unwrap()
    }

    /// A frame of `spots` (centre, radius px, radiance), box-filtered by supersampling,
    /// on a black level of 0.002, gamma 2.2 encoded.
    fn draw(width: u32, height: u32, spots: &[(Point2<f64>, f64, f64)]) -> RgbImage {
        let mut linear = vec![0.002f64; (width * height) as usize];
        let s = 8;
        for &(c, r, radiance) in spots {
            let (x0, x1) = (
                (c.x - r - 1.0).floor().max(0.0) as u32,
                (c.x + r + 1.0).ceil() as u32,
            );
            let (y0, y1) = (
                (c.y - r - 1.0).floor().max(0.0) as u32,
                (c.y + r + 1.0).ceil() as u32,
            );
            for y in y0..=y1.min(height - 1) {
                for x in x0..=x1.min(width - 1) {
                    let mut covered = 0;
                    for j in 0..s {
                        for i in 0..s {
                            let px = f64::from(x) - 0.5 + (f64::from(i) + 0.5) / f64::from(s);
                            let py = f64::from(y) - 0.5 + (f64::from(j) + 0.5) / f64::from(s);
                            if (Point2::new(px, py) - c).norm() <= r {
                                covered += 1;
                            }
                        }
                    }
                    linear[(y * width + x) as usize] += radiance * f64::from(covered) / f64::from(s * s);
                }
            }
        }
        RgbImage::from_fn(width, height, |x, y| {
            let v = linear[(y * width + x) as usize].clamp(0.0, 1.0);
            let code = (255.0 * v.powf(1.0 / 2.2)).round() as u8;
            Rgb([code; 3])
        })
    }

    /// The board as an affine image: centre, column step and row step in pixels.
    fn board_spots(
        t: &LedTarget,
        centre: Point2<f64>,
        col_step: Vector2<f64>,
        row_step: Vector2<f64>,
    ) -> Vec<(usize, usize, Point2<f64>)> {
        t.leds()
            .map(|l| {
                let (c, r) = (l.col as f64 - 5.0, l.row as f64 - 5.0);
                (l.row, l.col, centre + col_step * c + row_step * r)
            })
            .collect()
    }

    fn spots_with_mark(t: &LedTarget, at: &[(usize, usize, Point2<f64>)]) -> Vec<(Point2<f64>, f64, f64)> {
        at.iter()
            .map(|&(r, c, p)| (p, 2.5, 0.5 * t.relative_emission(r, c)))
            .collect()
    }

    #[test]
    fn detect_components_are_8_connected() {
        let mut img = RgbImage::new(6, 5);
        for (x, y) in [(1, 1), (2, 2), (4, 1), (4, 3)] {
            img.put_pixel(x, y, Rgb([200; 3]));
        }
        let frame = LinearFrame::new(&img, &CodeLinearization::identity());
        let (labels, components) = label_components(&frame, 0.5);
        let mut sizes: Vec<usize> = components.iter().map(Vec::len).collect();
        sizes.sort_unstable();
        // (1,1)–(2,2) are diagonal neighbours; (4,1) and (4,3) are two apart.
        assert_eq!(sizes, [1, 1, 2]);
        assert_eq!(labels[6 + 1], labels[2 * 6 + 2]);
        assert_ne!(labels[6 + 4], labels[3 * 6 + 4]);
    }

    #[test]
    fn detect_background_is_robust_to_a_few_bright_pixels() {
        let mut values = vec![0.01f32; 1000];
        for (k, v) in values.iter_mut().enumerate() {
            *v += 0.001 * ((k % 7) as f32 - 3.0);
        }
        values[..40].fill(0.9);
        let (bg, sigma) = robust_level(&values);
        assert!((bg - 0.01).abs() < 1.5e-3, "{bg}");
        assert!(sigma > 0.0 && sigma < 0.005, "{sigma}");
    }

    #[test]
    fn detect_integer_hull_drops_edge_points() {
        let grid: Vec<Cell> = (0..5).flat_map(|i| (0..3).map(move |j| (i, j))).collect();
        let mut hull = integer_hull(&grid);
        hull.sort_unstable();
        assert_eq!(hull, [(0, 0), (0, 2), (4, 0), (4, 2)]);
        assert_eq!(primitive((4, -6)), (2, -3));
        assert_eq!(primitive((0, -3)), (0, -1));
    }

    #[test]
    fn detect_centroid_of_a_synthetic_disk_is_sub_pixel() {
        let truth = Point2::new(20.37, 15.81);
        let img = draw(40, 30, &[(truth, 3.0, 0.5)]);
        let frame = LinearFrame::new(&img, &CodeLinearization::gamma(2.2));
        let (bg, _) = robust_level(&frame.values);
        let (labels, components) = label_components(&frame, bg + 0.01);
        assert_eq!(components.len(), 1);
        let blob = Blob::new(1, components[0].clone(), frame.width);
        for centre in [CentreMethod::Centroid, CentreMethod::GaussianFit] {
            let params = DetectParams {
                centre,
                ..DetectParams::default()
            };
            let spot = measure_spot(&frame, &labels, &blob, bg, &params);
            assert_eq!(spot.method, centre);
            let err = (spot.centre - truth).norm();
            assert!(err < 0.03, "{centre:?}: {err} px");
            // Flux ≈ radiance × area (gamma 2.2 encoding, 8-bit rounding).
            let flux = 0.5 * std::f64::consts::PI * 9.0;
            assert!((spot.flux / flux - 1.0).abs() < 0.03, "{}", spot.flux);
        }
    }

    #[test]
    fn detect_numbers_an_affine_board_in_every_quarter_turn() {
        let t = target();
        for quarter in 0..4 {
            for shear in [0.0, 0.6] {
                let angle = f64::from(quarter) * std::f64::consts::FRAC_PI_2 + 0.2;
                let rot = Rotation2::new(angle);
                // Board +x to the right, +y up in the image: the view from the front.
                let col_step = rot * Vector2::new(14.0, 0.0);
                let row_step = rot * Vector2::new(shear * 14.0, -9.0);
                let at = board_spots(&t, Point2::new(160.0, 150.0), col_step, row_step);
                let img = draw(320, 300, &spots_with_mark(&t, &at));
                let d = detect_leds(&img, &t, &DetectParams::default()).unwrap();
                assert_eq!(d.found_count(), 121, "quarter {quarter} shear {shear}");
                for (row, col, p) in &at {
                    let found = d.get(*row, *col).unwrap();
                    assert!((found.centre - p).norm() < 0.1, "({row}, {col})");
                }
                assert!((d.mark_flux_ratio - 0.35).abs() < 0.05, "{}", d.mark_flux_ratio);
            }
        }
    }

    #[test]
    fn detect_rejects_strays_and_reports_why() {
        let t = target();
        let at = board_spots(
            &t,
            Point2::new(100.0, 100.0),
            Vector2::new(14.0, 0.0),
            Vector2::new(0.0, -14.0),
        );
        let mut spots = spots_with_mark(&t, &at);
        // A big reflection, a hot pixel, and an LED-like spot between grid positions.
        spots.push((Point2::new(240.0, 40.0), 12.0, 0.8));
        spots.push((Point2::new(107.0, 93.0), 0.3, 1.0));
        spots.push((Point2::new(107.0, 107.0), 2.5, 0.5));
        let mut img = draw(280, 220, &spots);
        // A thin streak.
        for x in 200..240 {
            img.put_pixel(x, 200, Rgb([230; 3]));
        }
        let d = detect_leds(&img, &t, &DetectParams::default()).unwrap();
        assert_eq!(d.found_count(), 121);
        let reasons: Vec<_> = d.rejected.iter().map(|r| r.reason).collect();
        assert!(
            reasons.iter().any(|r| matches!(r, RejectReason::TooLarge { .. })),
            "{reasons:?}"
        );
        assert!(
            reasons
                .iter()
                .any(|r| matches!(r, RejectReason::Elongated { .. })),
            "{reasons:?}"
        );
        assert!(
            reasons.iter().any(|r| matches!(r, RejectReason::OffGrid)),
            "{reasons:?}"
        );
        assert_eq!(d.rejected.len(), 4, "{reasons:?}");
    }

    #[test]
    fn detect_errors_name_what_failed() {
        let t = target();
        let dark = draw(100, 80, &[]);
        let err = detect_leds(&dark, &t, &DetectParams::default()).unwrap_err();
        assert!(matches!(err, DetectError::TooFewBlobs { found: 0, .. }), "{err}");
        // Every LED equally bright: no mark.
        let at = board_spots(
            &t,
            Point2::new(100.0, 100.0),
            Vector2::new(14.0, 0.0),
            Vector2::new(0.0, -14.0),
        );
        let uniform: Vec<_> = at.iter().map(|&(_, _, p)| (p, 2.5, 0.5)).collect();
        let err = detect_leds(&draw(200, 200, &uniform), &t, &DetectParams::default()).unwrap_err();
        assert!(
            matches!(err, DetectError::MarkNotFound { corners: 4, .. }),
            "{err}"
        );
        assert!(err.to_string().contains("orientation mark not found"), "{err}");
        // Two dim corners.
        let mut two = spots_with_mark(&t, &at);
        two[10].2 = two[0].2;
        let err = detect_leds(&draw(200, 200, &two), &t, &DetectParams::default()).unwrap_err();
        assert!(matches!(err, DetectError::AmbiguousNumbering { .. }), "{err}");
        // A decreasing linearisation is refused.
        let params = DetectParams {
            linearization: CodeLinearization::from_fn(|_, code| -f64::from(code)),
            ..DetectParams::default()
        };
        let err = detect_leds(&dark, &t, &params).unwrap_err();
        assert!(matches!(err, DetectError::InvalidParams { .. }), "{err}");
    }
}
