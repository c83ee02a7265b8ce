//! The processing pipeline after a capture, as the daemon, `paintdome run` and
//! `paintdome demo` all run it: typed stages over one session directory
//! ([`SessionLayout`]), each reading what the stage before wrote, so each can be rerun
//! alone.
//!
//! | stage | reads | writes |
//! |---|---|---|
//! | `verify` | `session.toml`, `journal.log`, `frames/` | nothing |
//! | `hdr` | frames, `calibration/` | `calibration/radiometric.toml` (if absent: learnt from the session's standards, paper §4.2), `HDR/` |
//! | `fit` | `HDR/`, `calibration/geometric.toml` | `fit/` (the paint, χ, report, plot; §5.1) |
//! | `btf` | `HDR/`, `fit/paint.toml` | `btf/paint.btf` (§5.2) |
//! | `preview` | `fit/paint.toml`, `btf/paint.btf` | `preview/` (§6) |

use crate::btf::BtfError;
use crate::capture::session::{self, SessionError};
use crate::fit::FitError;
use crate::radiometry::RadiometryError;
use crate::render::RenderError;

pub use crate::capture::session::{STAGE_STATES_FILE, SessionLayout};

/// A stage of the pipeline, by name.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum StageName {
    Verify,
    Hdr,
    Fit,
    Btf,
    Preview,
}

impl StageName {
    /// Every stage, in the pipeline's order.
    pub const ALL: [StageName; 5] = [
        StageName::Verify,
        StageName::Hdr,
        StageName::Fit,
        StageName::Btf,
        StageName::Preview,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            StageName::Verify => "verify",
            StageName::Hdr => "hdr",
            StageName::Fit => "fit",
            StageName::Btf => "btf",
            StageName::Preview => "preview",
        }
    }
}

impl std::fmt::Display for StageName {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A name that is not a stage.
#[derive(Debug, thiserror::Error)]
#[error("no stage {0:?}; stages are verify, hdr, fit, btf, preview")]
pub struct UnknownStage(pub String);

impl std::str::FromStr for StageName {
    type Err = UnknownStage;
    fn from_str(s: &str) -> Result<StageName, UnknownStage> {
        StageName::ALL
            .into_iter()
            .find(|n| n.as_str() == s)
            .ok_or_else(|| UnknownStage(s.to_string()))
    }
}

/// What a stage that ran reports.
#[derive(Clone, Debug, PartialEq)]
pub struct StageReport {
    /// One line for a person.
    pub summary: String,
    /// What makes the result doubtful though the stage finished (a radiometric
    /// calibration that did not converge, groups left unbalanced, …).
    pub warnings: Vec<String>,
}

impl StageReport {
    fn new(summary: String) -> StageReport {
        StageReport {
            summary,
            warnings: Vec::new(),
        }
    }
}

/// Why a stage failed.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    #[error("{missing} missing, {corrupt} corrupt, {extra} extra, {duplicates} duplicate frames")]
    Unverified {
        missing: usize,
        corrupt: usize,
        extra: usize,
        duplicates: usize,
    },
    #[error(transparent)]
    Session(#[from] SessionError),
    #[error(transparent)]
    Radiometry(#[from] RadiometryError),
    #[error(transparent)]
    Fit(#[from] FitError),
    #[error(transparent)]
    Btf(#[from] BtfError),
    #[error(transparent)]
    Render(#[from] RenderError),
}

/// A stage: its name and how it runs on a session.
pub struct Stage {
    pub name: StageName,
    pub run: fn(&SessionLayout) -> Result<StageReport, StageError>,
}

/// The pipeline after capture, in order.
pub const STAGES: [Stage; 5] = [
    Stage {
        name: StageName::Verify,
        run: verify,
    },
    Stage {
        name: StageName::Hdr,
        run: hdr,
    },
    Stage {
        name: StageName::Fit,
        run: |s| Ok(StageReport::new(crate::fit::fit_stage(s.root())?)),
    },
    Stage {
        name: StageName::Btf,
        run: |s| Ok(StageReport::new(crate::btf::compress_stage(s.root())?)),
    },
    Stage {
        name: StageName::Preview,
        run: |s| Ok(StageReport::new(crate::render::preview_stage(s.root())?)),
    },
];

/// The stage of `name`.
pub fn stage(name: StageName) -> &'static Stage {
    STAGES
        .iter()
        .find(|s| s.name == name)
        .expect("every stage name has a stage")
}

/// Every frame of the plan is on disk and intact, or recorded as a gap.
fn verify(s: &SessionLayout) -> Result<StageReport, StageError> {
    let r = session::verify(s.root())?;
    if r.corrupt.is_empty() && r.missing.is_empty() && r.extra.is_empty() && r.duplicates.is_empty() {
        let mut report = StageReport::new(format!("{} frames intact, {} gaps", r.frames_ok, r.gaps.len()));
        if !r.gaps.is_empty() {
            report
                .warnings
                .push(format!("{} frames are gaps (cameras skipped)", r.gaps.len()));
        }
        Ok(report)
    } else {
        Err(StageError::Unverified {
            missing: r.missing.len(),
            corrupt: r.corrupt.len(),
            extra: r.extra.len(),
            duplicates: r.duplicates.len(),
        })
    }
}

/// HDR merge and white balance. Without a radiometric calibration in the session, one is
/// first learnt from the session's own frames: every frame shows the four standards in
/// every exposure loop.
fn hdr(s: &SessionLayout) -> Result<StageReport, StageError> {
    let mut summary = String::new();
    let mut warnings = Vec::new();
    if !s.radiometric_calibration().is_file() {
        summary = format!("{}; ", crate::radiometry::calibrate_stage(s.root())?);
        let learnt = crate::radiometry::RadiometricCalibration::load(&s.radiometric_calibration())?;
        if !learnt.fit.converged {
            warnings.push(format!(
                "the radiometric calibration learnt from the session did not converge ({} rounds, last change {:.2} standard errors)",
                learnt.fit.iterations, learnt.fit.last_change_standard_errors
            ));
        }
    }
    summary += &crate::radiometry::hdr_stage(s.root())?;
    Ok(StageReport { summary, warnings })
}

/// What [`run`] tells its caller as it goes.
pub enum StageEvent<'a> {
    Started(StageName),
    Finished {
        name: StageName,
        seconds: f64,
        result: &'a Result<StageReport, StageError>,
    },
}

/// Runs `stages` (in the pipeline's order, whatever order they are given in) on the
/// session, stopping at the first that fails; `on_event` hears each start and end.
/// Returns whether every stage succeeded.
pub fn run(layout: &SessionLayout, stages: &[StageName], mut on_event: impl FnMut(StageEvent<'_>)) -> bool {
    for stage in STAGES.iter().filter(|s| stages.contains(&s.name)) {
        on_event(StageEvent::Started(stage.name));
        let t = std::time::Instant::now();
        let result = (stage.run)(layout);
        let failed = result.is_err();
        on_event(StageEvent::Finished {
            name: stage.name,
            seconds: t.elapsed().as_secs_f64(),
            result: &result,
        });
        if failed {
            return false;
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stage_names_parse_and_print_in_order() {
        for (i, n) in StageName::ALL.iter().enumerate() {
            assert_eq!(n.as_str().parse::<StageName>().unwrap(), *n);
            assert_eq!(STAGES[i].name, *n);
            assert_eq!(stage(*n).name, *n);
        }
        let e = "thermal".parse::<StageName>().unwrap_err().to_string();
        assert!(e.contains("thermal") && e.contains("verify, hdr"), "{e}");
    }

    #[test]
    fn verify_fails_on_a_directory_without_a_session() {
        let tmp = tempfile::tempdir().unwrap();
        let layout = SessionLayout::new(tmp.path());
        let mut events = Vec::new();
        let ok = run(&layout, &StageName::ALL, |e| {
            events.push(match e {
                StageEvent::Started(n) => format!("start {n}"),
                StageEvent::Finished { name, result, .. } => format!("{name} {}", result.is_ok()),
            })
        });
        assert!(!ok);
        assert_eq!(
            events,
            ["start verify", "verify false"],
            "stops at the first failure"
        );
    }
}
