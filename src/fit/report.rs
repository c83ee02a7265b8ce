//! The fit report, `SESSION/fit/report.toml`: error per set, the SR1 runs (iterations,
//! evaluations, time) and the fitted parameters.

use std::path::Path;

use serde::Serialize;

use super::objective::{mean_log_error, model_means};
use super::optimise::{OptimiseOptions, RunRecord};
use super::samples::{SampleSet, SampleSets};
use crate::model::{CookTorranceLobe, Paint};

/// The errors of one set.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SetReport {
    pub samples: usize,
    pub frames: usize,
    /// Eq. 7 without the penalty, divided by N.
    pub mean_abs_log_error: f64,
    /// √(mean log²(Ψ/M̄)).
    pub log_rms: f64,
}

impl SetReport {
    pub fn of(set: &SampleSet, paint: &Paint) -> SetReport {
        let m = model_means(set, paint);
        let n = set.samples.len().max(1) as f64;
        let ss: f64 = set
            .samples
            .iter()
            .zip(&m)
            .map(|(s, m)| (s.psi / m).ln().powi(2))
            .sum();
        SetReport {
            samples: set.samples.len(),
            frames: set.frames.len(),
            mean_abs_log_error: mean_log_error(set, paint),
            log_rms: (ss / n).sqrt(),
        }
    }
}

/// One SR1 run, for the file.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RunReport {
    pub round: usize,
    pub step: String,
    pub start: usize,
    pub iterations: u64,
    pub evaluations: usize,
    pub cost: f64,
    pub seconds: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FitReport {
    pub calibration: String,
    pub seed: u64,
    pub starts: usize,
    pub rounds: usize,
    pub extraction_seconds: f64,
    pub fit_seconds: f64,
    pub diffuse_set: SetReport,
    pub gloss_set: SetReport,
    /// Gloss candidates that failed the highlight check.
    pub gloss_rejected: usize,
    pub k_d: f64,
    pub lobes: Vec<CookTorranceLobe>,
    pub runs: Vec<RunReport>,
}

impl FitReport {
    pub fn new(
        paint: &Paint,
        sets: &SampleSets,
        runs: &[RunRecord],
        calibration: &Path,
        extraction_seconds: f64,
        fit_seconds: f64,
        opts: &OptimiseOptions,
    ) -> FitReport {
        FitReport {
            calibration: calibration.display().to_string(),
            seed: opts.seed,
            starts: opts.starts,
            rounds: opts.rounds,
            extraction_seconds,
            fit_seconds,
            diffuse_set: SetReport::of(&sets.diffuse, paint),
            gloss_set: SetReport::of(&sets.gloss, paint),
            gloss_rejected: sets.gloss_rejected.len(),
            k_d: paint.k_d,
            lobes: paint.lobes.clone(),
            runs: runs
                .iter()
                .map(|r| RunReport {
                    round: r.round,
                    step: r.step.into(),
                    start: r.start,
                    iterations: r.iterations,
                    evaluations: r.evaluations,
                    cost: r.cost,
                    seconds: r.seconds,
                })
                .collect(),
        }
    }

    /// SR1 iterations over all runs.
    pub fn iterations(&self) -> u64 {
        self.runs.iter().map(|r| r.iterations).sum()
    }

    /// One line: errors per set, iterations, time.
    pub fn summary(&self) -> String {
        format!(
            "fit: {} diffuse/glitter samples ({} frames, mean |log| {:.4}), {} gloss samples ({} frames, mean |log| {:.4}); {} SR1 iterations; extraction {:.1} s, fit {:.1} s; k_d = {:.5}",
            self.diffuse_set.samples,
            self.diffuse_set.frames,
            self.diffuse_set.mean_abs_log_error,
            self.gloss_set.samples,
            self.gloss_set.frames,
            self.gloss_set.mean_abs_log_error,
            self.iterations(),
            self.extraction_seconds,
            self.fit_seconds,
            self.k_d
        )
    }

    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a fit report serialises to TOML")
    }
}

/// Writes the sample sets for an external reference fit: `DIR/samples.json` (per set its
/// sample count and L, K, layout) and per set `DIR/<set>.f32`, little-endian f32 records
/// of `[Ψ, ω_o (3), then L × (ω_i (3), w)]` with that set's L.
pub fn export_samples(dir: &Path, sets: &SampleSets, lobes: usize) -> Result<(), super::FitError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| super::FitError::Io { path, source }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let mut header_sets = serde_json::Map::new();
    for (name, set) in [("diffuse", &sets.diffuse), ("gloss", &sets.gloss)] {
        let l = set.samples.first().map_or(0, |s| s.probes.len());
        let mut bytes = Vec::with_capacity(set.samples.len() * (4 + 4 * l) * 4);
        for s in &set.samples {
            let mut push = |v: f32| bytes.extend_from_slice(&v.to_le_bytes());
            push(s.psi as f32);
            for c in 0..3 {
                push(s.omega_o[c] as f32);
            }
            for k in 0..l {
                let q = s.probes.get(k).copied().unwrap_or(super::samples::Probe {
                    omega_i: [0.0, 0.0, 1.0],
                    weight: 0.0,
                });
                for c in 0..3 {
                    push(q.omega_i[c]);
                }
                push(q.weight);
            }
        }
        let path = dir.join(format!("{name}.f32"));
        std::fs::write(&path, bytes).map_err(io(&path))?;
        header_sets.insert(
            name.into(),
            serde_json::json!({ "samples": set.samples.len(), "flash_points": l }),
        );
    }
    let header = serde_json::json!({
        "format": "paintdome fit samples 2",
        "lobes": lobes,
        "record": "psi, omega_o[3], flash_points x (omega_i[3], weight)",
        "sets": header_sets,
        "epsilon": super::objective::EPSILON,
        "delta": super::objective::DELTA,
    });
    let path = dir.join("samples.json");
    std::fs::write(&path, serde_json::to_string_pretty(&header).expect("json")).map_err(io(&path))
}
