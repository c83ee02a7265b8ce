//! Data against model in the manner of the paper's Fig. 8, as a PNG: two panels, the
//! in-plane samples (half vector within 2° of the plane of incidence) on the left and the
//! out-of-plane ones on the right; x is θ_h in degrees on a log axis from 0.01° to 90°,
//! y the BRDF intensity in sr⁻¹ on a log axis from 10⁻³ to 10⁴; data Ψ blue, model M̄ (eq. 1)
//! red, with a legend; the paint's name is the title. Text is set in a subset of DejaVu
//! Sans shipped beside this file (`fonts/`, Latin-1 and Greek), so no system font is
//! needed.

use std::path::Path;

use plotters::prelude::*;

use super::FitError;
use super::objective::model_means;
use super::samples::{Sample, SampleSets};
use crate::model::Paint;

/// A sample's (x, y) as data and as model.
type DataModel = ((f64, f64), (f64, f64));

const X_RANGE: (f64, f64) = (-2.0, 1.96);
const Y_RANGE: (f64, f64) = (-3.0, 4.0);

/// Angle of the half vector out of the plane of incidence (normal, ω_i), degrees.
fn out_of_plane_deg(s: &Sample) -> f64 {
    let h = (s.omega_i + s.omega_o).normalize();
    let perp = nalgebra::Vector3::z().cross(&s.omega_i);
    if perp.norm() < 1e-9 {
        return 0.0;
    }
    h.dot(&perp.normalize())
        .clamp(-1.0, 1.0)
        .asin()
        .to_degrees()
        .abs()
}

fn plot_err(path: &Path) -> impl Fn(String) -> FitError + '_ {
    move |message| FitError::Plot {
        path: path.to_path_buf(),
        message,
    }
}

/// The font family the plot registers its shipped font under.
const FONT: &str = "paintdome-sans";

/// Registers the shipped font with plotters, once.
fn register_font() -> Result<(), String> {
    static REGISTERED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font(
            FONT,
            FontStyle::Normal,
            include_bytes!("fonts/DejaVuSans-subset.ttf"),
        )
        .is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err("the plot's font does not load".into())
    }
}

/// Plot size, pixels.
pub const PLOT_SIZE: (u32, u32) = (1400, 700);

/// A decade's tick label: 10⁻³ … 10⁴.
fn power_of_ten(e: i32) -> String {
    const SUP: [char; 10] = ['⁰', '¹', '²', '³', '⁴', '⁵', '⁶', '⁷', '⁸', '⁹'];
    let digits: String = e
        .unsigned_abs()
        .to_string()
        .chars()
        .map(|c| SUP[c as usize - '0' as usize])
        .collect();
    format!("10{}{digits}", if e < 0 { "⁻" } else { "" })
}

/// A θ_h tick label: 0.01°, 0.1°, 1°, 10°.
fn degrees(e: i32) -> String {
    if e >= 0 {
        format!("{}°", 10i64.pow(e.unsigned_abs()))
    } else {
        format!("{:.*}°", e.unsigned_abs() as usize, 10f64.powi(e))
    }
}

/// log₁₀ of 2·10ⁿ … 9·10ⁿ over the decades of `range`: the minor grid lines.
fn minor_ticks(range: (f64, f64)) -> Vec<f64> {
    ((range.0.floor() as i32)..=(range.1.ceil() as i32))
        .flat_map(|e| (2..10).map(move |k| f64::from(e) + f64::from(k).log10()))
        .filter(|v| *v > range.0 && *v < range.1)
        .collect()
}

/// Writes the plot of both sets against `paint`.
pub fn plot_fit(path: &Path, sets: &SampleSets, paint: &Paint) -> Result<(), FitError> {
    let err = plot_err(path);
    register_font().map_err(&err)?;
    let mut points: [Vec<DataModel>; 2] = [Vec::new(), Vec::new()];
    for set in [&sets.diffuse, &sets.gloss] {
        let m = model_means(set, paint);
        for (s, m) in set.samples.iter().zip(m) {
            let th = s.theta_h_deg().max(1e-2);
            if s.psi <= 0.0 || m <= 0.0 {
                continue;
            }
            let panel = usize::from(out_of_plane_deg(s) >= 2.0);
            points[panel].push(((th.log10(), s.psi.log10()), (th.log10(), m.log10())));
        }
    }
    let (w, h) = PLOT_SIZE;
    let mut buffer = vec![0u8; (w * h * 3) as usize];
    {
        let e = |x: DrawingAreaErrorKind<_>| err(x.to_string());
        let root = BitMapBackend::with_buffer(&mut buffer, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(e)?;
        let root = root
            .titled(&format!("{}: data against model", paint.name), (FONT, 26))
            .map_err(e)?;
        let panels = root.split_evenly((1, 2));
        let titles = ["in-plane (h within 2° of the plane of incidence)", "out-of-plane"];
        // Ticks at the decades only: plotters picks them from the ranges (steps of 1).
        let decade = |v: f64| ((v - v.round()).abs() < 1e-6).then(|| v.round() as i32);
        let x_labels = |v: &f64| decade(*v).map_or(String::new(), degrees);
        let y_labels = |v: &f64| decade(*v).map_or(String::new(), power_of_ten);
        for ((area, pts), title) in panels.iter().zip(&points).zip(titles) {
            let mut chart = ChartBuilder::on(area)
                .margin(16)
                .caption(format!("{title}, {} samples", pts.len()), (FONT, 18))
                .x_label_area_size(48)
                .y_label_area_size(70)
                .build_cartesian_2d(X_RANGE.0..X_RANGE.1, Y_RANGE.0..Y_RANGE.1)
                .map_err(e)?;
            // Minor grid lines at 2…9 × each decade, under the decades' lines.
            let minor = RGBColor(235, 235, 235);
            for x in minor_ticks(X_RANGE) {
                chart
                    .draw_series(LineSeries::new([(x, Y_RANGE.0), (x, Y_RANGE.1)], minor))
                    .map_err(e)?;
            }
            for y in minor_ticks(Y_RANGE) {
                chart
                    .draw_series(LineSeries::new([(X_RANGE.0, y), (X_RANGE.1, y)], minor))
                    .map_err(e)?;
            }
            chart
                .configure_mesh()
                .x_labels(5)
                .y_labels(8)
                .max_light_lines(0)
                .bold_line_style(RGBColor(190, 190, 190))
                .x_label_formatter(&x_labels)
                .y_label_formatter(&y_labels)
                .x_desc("θ_h, half-vector angle (degrees, log scale)")
                .y_desc("BRDF intensity (sr⁻¹, log scale)")
                .label_style((FONT, 15))
                .axis_desc_style((FONT, 16))
                .draw()
                .map_err(e)?;
            chart
                .draw_series(pts.iter().map(|(d, _)| Circle::new(*d, 2, BLUE.filled())))
                .map_err(e)?
                .label("data Ψ")
                .legend(|(x, y)| Circle::new((x + 10, y), 4, BLUE.filled()));
            chart
                .draw_series(pts.iter().map(|(_, m)| Circle::new(*m, 1, RED.filled())))
                .map_err(e)?
                .label("model (eq. 1)")
                .legend(|(x, y)| Circle::new((x + 10, y), 4, RED.filled()));
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.9))
                .border_style(BLACK)
                .label_font((FONT, 15))
                .draw()
                .map_err(e)?;
        }
        root.present().map_err(e)?;
    }
    let img = image::RgbImage::from_raw(w, h, buffer).ok_or_else(|| err("plot buffer size".into()))?;
    img.save(path).map_err(|e| err(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fit::samples::{Probe, SampleSet};
    use crate::geometry::direction_from_spherical;

    /// Samples of a preset along the plane of incidence and off it, data = model ± 10 %.
    fn sets(paint: &Paint) -> SampleSets {
        let mut samples = Vec::new();
        for (k, theta_o) in (0..60).map(|k| (k, 0.5 + f64::from(k) * 1.2)) {
            for phi_o in [180.0, 120.0] {
                let wi = direction_from_spherical(35.0, 0.0).into_inner();
                let wo = direction_from_spherical(theta_o, phi_o).into_inner();
                let mut s = Sample {
                    camera: 0,
                    flash: 0,
                    pixel: [0.0; 2],
                    size_px: 1,
                    psi: 0.0,
                    rgb: [0.0; 3],
                    omega_i: wi,
                    omega_o: wo,
                    probes: vec![Probe {
                        omega_i: [wi.x as f32, wi.y as f32, wi.z as f32],
                        weight: 1.0,
                    }],
                    chi_angles_deg: [0.0; 2],
                };
                s.psi = paint.eval_intensity(&wi, &wo) * if k % 2 == 0 { 1.1 } else { 0.9 };
                samples.push(s);
            }
        }
        SampleSets {
            diffuse: SampleSet {
                samples,
                frames: Vec::new(),
            },
            ..Default::default()
        }
    }

    #[test]
    fn the_plot_has_its_size_and_text_in_the_title_and_axis_regions() {
        let paint = Paint::preset("silver-metallic").unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("fit.png");
        plot_fit(&path, &sets(&paint), &paint).unwrap();
        let img = image::open(&path).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), PLOT_SIZE);
        // Pixels that are neither white nor a grid grey, in a rectangle [x0, x1) × [y0, y1).
        let inked = |x0: u32, x1: u32, y0: u32, y1: u32| {
            (y0..y1)
                .flat_map(|y| (x0..x1).map(move |x| (x, y)))
                .filter(|&(x, y)| {
                    let p = img.get_pixel(x, y).0;
                    p.iter().any(|&c| c < 150)
                })
                .count()
        };
        let (w, h) = PLOT_SIZE;
        assert!(inked(w / 4, 3 * w / 4, 0, 36) > 200, "no title");
        // The left panel's y tick labels and description, and its x ones below the plot.
        assert!(inked(0, 90, 80, h - 60) > 300, "no y labels");
        assert!(inked(90, w / 2, h - 60, h) > 300, "no x labels");
        // And the right panel's.
        assert!(inked(w / 2, w / 2 + 90, 80, h - 60) > 300, "no right y labels");
        // Data points in blue and model points in red in the left panel's plot area.
        let coloured = |want: fn([u8; 3]) -> bool| img.pixels().filter(|p| want(p.0)).count();
        assert!(
            coloured(|p| p[2] > 200 && p[0] < 80 && p[1] < 80) > 100,
            "no data points"
        );
        assert!(
            coloured(|p| p[0] > 200 && p[1] < 80 && p[2] < 80) > 50,
            "no model points"
        );
    }
}
