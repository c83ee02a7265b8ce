//! Data against model in the manner of the paper's Fig. 8, as a PNG without text (no
//! fonts needed): two panels, the in-plane samples (half vector within 2° of the plane of
//! incidence) on the left and the out-of-plane ones on the right; x is log₁₀ θ_h from
//! 0.01° to 90°, y is log₁₀ of the BRDF intensity from 10⁻³ to 10⁴ sr⁻¹; data Ψ blue,
//! model M̄ red. Grey lines mark the decades (and θ_h = 1°, 10°).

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

/// Writes the plot of both sets against `paint`.
pub fn plot_fit(path: &Path, sets: &SampleSets, paint: &Paint) -> Result<(), FitError> {
    let err = plot_err(path);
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
    let (w, h) = (1200u32, 600u32);
    let mut buffer = vec![0u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buffer, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
        let panels = root.split_evenly((1, 2));
        for (area, pts) in panels.iter().zip(&points) {
            let mut chart = ChartBuilder::on(area)
                .margin(20)
                .build_cartesian_2d(X_RANGE.0..X_RANGE.1, Y_RANGE.0..Y_RANGE.1)
                .map_err(|e| err(e.to_string()))?;
            let grey = RGBColor(200, 200, 200);
            for y in (Y_RANGE.0 as i32)..=(Y_RANGE.1 as i32) {
                let y = f64::from(y);
                chart
                    .draw_series(LineSeries::new([(X_RANGE.0, y), (X_RANGE.1, y)], grey))
                    .map_err(|e| err(e.to_string()))?;
            }
            for x in [-2.0, -1.0, 0.0, 1.0] {
                chart
                    .draw_series(LineSeries::new([(x, Y_RANGE.0), (x, Y_RANGE.1)], grey))
                    .map_err(|e| err(e.to_string()))?;
            }
            chart
                .draw_series(pts.iter().map(|(d, _)| Circle::new(*d, 2, BLUE.filled())))
                .map_err(|e| err(e.to_string()))?;
            chart
                .draw_series(pts.iter().map(|(_, m)| Circle::new(*m, 1, RED.filled())))
                .map_err(|e| err(e.to_string()))?;
        }
        root.present().map_err(|e| err(e.to_string()))?;
    }
    let img = image::RgbImage::from_raw(w, h, buffer).ok_or_else(|| err("plot buffer size".into()))?;
    img.save(path).map_err(|e| err(e.to_string()))
}
