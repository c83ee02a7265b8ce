//! The fitting process of §5.1.2: SR1 quasi-Newton steps from several starting points,
//! in three stages: (1) k_d and the glitter lobes on the diffuse/glitter set, (2) the
//! gloss lobe on the gloss set with the rest fixed, (3) alternate, each round starting
//! from the last.
//!
//! The optimiser is argmin's `SR1TrustRegion` with the `Steihaug` CG subproblem, over
//! `Vec<f64>` parameters (the backend that builds with the pinned argmin-math). Bounds
//! come from the reparametrisation and the penalty of eq. 8 ([`super::objective`]); a
//! step into the penalty has a negative actual reduction, so the trust region rejects it
//! and shrinks. B₀ is the identity; the gradient is analytic ([`StepObjective::value_and_gradient`]).

use argmin::core::{CostFunction, Error, Executor, Gradient, Hessian, State};
use argmin::solver::quasinewton::SR1TrustRegion;
use argmin::solver::trustregion::Steihaug;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::FitError;
use super::objective::{SetGeometry, Step, StepObjective};
use super::samples::SampleSet;
use crate::model::{CookTorranceLobe, Paint};

/// Tunables of the fit.
#[derive(Clone, Debug, PartialEq)]
pub struct OptimiseOptions {
    /// Starting points of steps 1 and 2 in the first round.
    pub starts: usize,
    /// Rounds of steps 1 and 2 (the first is multi-start, the others start from the last).
    pub rounds: usize,
    /// SR1 iterations per run.
    pub max_iters: u64,
    /// Stop when ‖∇E‖ falls below this.
    pub tol_grad: f64,
    /// Seeds the starting points.
    pub seed: u64,
}

impl Default for OptimiseOptions {
    fn default() -> Self {
        OptimiseOptions {
            starts: 4,
            rounds: 3,
            max_iters: 100,
            tol_grad: 1e-7,
            seed: 1,
        }
    }
}

/// One SR1 run.
#[derive(Clone, Debug, PartialEq)]
pub struct RunRecord {
    pub round: usize,
    pub step: &'static str,
    pub start: usize,
    pub iterations: u64,
    pub evaluations: usize,
    /// Smoothed objective at the end (eq. 7 / N, + eq. 8).
    pub cost: f64,
    pub seconds: f64,
}

/// The objective for argmin. SR1TrustRegion asks for the gradient and then the cost at
/// each trial point: the gradient pass computes both, and the cost is served from it.
struct Problem<'a, 'b> {
    objective: &'b StepObjective<'a>,
    last: std::sync::Mutex<Option<(Vec<f64>, f64)>>,
}

impl CostFunction for Problem<'_, '_> {
    type Param = Vec<f64>;
    type Output = f64;
    fn cost(&self, x: &Vec<f64>) -> Result<f64, Error> {
        if let Ok(last) = self.last.lock()
            && let Some((at, value)) = last.as_ref()
            && at == x
        {
            return Ok(*value);
        }
        Ok(self.objective.value(x))
    }
}

impl Gradient for Problem<'_, '_> {
    type Param = Vec<f64>;
    type Gradient = Vec<f64>;
    fn gradient(&self, x: &Vec<f64>) -> Result<Vec<f64>, Error> {
        let (value, grad) = self.objective.value_and_gradient(x);
        if let Ok(mut last) = self.last.lock() {
            *last = Some((x.clone(), value));
        }
        Ok(grad)
    }
}

impl Hessian for Problem<'_, '_> {
    type Param = Vec<f64>;
    type Hessian = Vec<Vec<f64>>;
    /// B₀ = I, SR1's starting matrix (the solver updates it from gradients).
    fn hessian(&self, x: &Vec<f64>) -> Result<Vec<Vec<f64>>, Error> {
        Ok(identity(x.len()))
    }
}

fn identity(n: usize) -> Vec<Vec<f64>> {
    (0..n)
        .map(|i| (0..n).map(|j| f64::from(u8::from(i == j))).collect())
        .collect()
}

/// Minimises `objective` from `x0` with SR1; returns the best point, its cost and the
/// iterations.
fn sr1(
    objective: &StepObjective<'_>,
    x0: Vec<f64>,
    opts: &OptimiseOptions,
) -> Result<(Vec<f64>, f64, u64), FitError> {
    let n = x0.len();
    let solver = SR1TrustRegion::new(Steihaug::new().with_max_iters(2 * n as u64 + 5))
        .with_radius(1.0)
        .with_tolerance_grad(opts.tol_grad)
        .map_err(|e| FitError::Optimiser(e.to_string()))?;
    let result = Executor::new(
        Problem {
            objective,
            last: Default::default(),
        },
        solver,
    )
    .configure(|s| s.param(x0.clone()).hessian(identity(n)).max_iters(opts.max_iters))
    .run()
    .map_err(|e| FitError::Optimiser(e.to_string()))?;
    let state = result.state();
    let x = state.get_best_param().cloned().unwrap_or(x0);
    Ok((x, state.get_best_cost(), state.get_iter()))
}

fn log_uniform(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    (lo.ln() + rng.random::<f64>() * (hi.ln() - lo.ln())).exp()
}

/// Starting points of step 1: start 0 spreads the glitter roughnesses geometrically from
/// 1.0 to 0.1; the others draw them log-uniformly in [0.05, 1.5].
fn diffuse_starts(base: &Paint, level: f64, n: usize, rng: &mut ChaCha8Rng) -> Vec<Paint> {
    let g = base.lobes.len().saturating_sub(1);
    (0..n)
        .map(|s| {
            let mut p = base.clone();
            if s == 0 {
                p.k_d = level;
                for j in 0..g {
                    let t = if g > 1 { j as f64 / (g - 1) as f64 } else { 0.5 };
                    p.lobes[j] = CookTorranceLobe {
                        k_s: 0.1,
                        m: (1.0f64.ln() + t * (0.1f64.ln() - 1.0f64.ln())).exp(),
                        f0: 0.2,
                    };
                }
            } else {
                p.k_d = level * (0.2 + 0.8 * rng.random::<f64>());
                let mut ms: Vec<f64> = (0..g).map(|_| log_uniform(rng, 0.05, 1.5)).collect();
                ms.sort_by(|a, b| b.total_cmp(a));
                for (j, m) in ms.into_iter().enumerate() {
                    p.lobes[j] = CookTorranceLobe {
                        k_s: log_uniform(rng, 0.02, 0.4),
                        m,
                        f0: 0.05 + 0.7 * rng.random::<f64>(),
                    };
                }
            }
            p
        })
        .collect()
}

/// Starting points of step 2: m from 0.005 (start 0) or log-uniform in [5·10⁻⁴, 0.05].
fn gloss_starts(base: &Paint, n: usize, rng: &mut ChaCha8Rng) -> Vec<Paint> {
    (0..n)
        .map(|s| {
            let mut p = base.clone();
            let lobe = if s == 0 {
                CookTorranceLobe {
                    k_s: 0.1,
                    m: 0.005,
                    f0: 0.1,
                }
            } else {
                CookTorranceLobe {
                    k_s: log_uniform(rng, 0.01, 1.0),
                    m: log_uniform(rng, 5e-4, 0.05),
                    f0: 0.02 + 0.3 * rng.random::<f64>(),
                }
            };
            if let Some(l) = p.lobes.last_mut() {
                *l = lobe;
            }
            p
        })
        .collect()
}

/// Runs one step from each start; returns the best paint.
fn run_step(
    set: &SetGeometry,
    starts: Vec<Paint>,
    step: Step,
    round: usize,
    opts: &OptimiseOptions,
    log: &mut Vec<RunRecord>,
) -> Result<Paint, FitError> {
    let mut best: Option<(f64, Paint)> = None;
    for (i, start) in starts.into_iter().enumerate() {
        let t = std::time::Instant::now();
        let objective = StepObjective::new(set, &start, step);
        let (x, cost, iterations) = sr1(&objective, step.params(&start), opts)?;
        log.push(RunRecord {
            round,
            step: match step {
                Step::DiffuseGlitter => "diffuse+glitter",
                Step::Gloss => "gloss",
            },
            start: i,
            iterations,
            evaluations: objective.evaluations.load(std::sync::atomic::Ordering::Relaxed),
            cost,
            seconds: t.elapsed().as_secs_f64(),
        });
        if best.as_ref().is_none_or(|(c, _)| cost < *c) {
            best = Some((cost, step.apply(&start, &x)));
        }
    }
    best.map(|b| b.1)
        .ok_or_else(|| FitError::Optimiser("no starting points".into()))
}

/// The three-step fit of `lobes` lobes (the last the gloss) to the two sets.
pub fn fit(
    diffuse: &SampleSet,
    gloss: &SampleSet,
    template: &Paint,
    opts: &OptimiseOptions,
) -> Result<(Paint, Vec<RunRecord>), FitError> {
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let mut log = Vec::new();
    let (diffuse_geometry, gloss_geometry) = (SetGeometry::new(diffuse), SetGeometry::new(gloss));
    // The darker data of set 1 is mostly diffuse: its 10th percentile × π starts k_d.
    let mut psi: Vec<f64> = diffuse.samples.iter().map(|s| s.psi).collect();
    psi.sort_by(f64::total_cmp);
    let level = psi.get(psi.len() / 10).copied().unwrap_or(0.01).max(1e-4) * std::f64::consts::PI;
    let mut paint = template.clone();
    if let Some(l) = paint.lobes.last_mut() {
        l.k_s = 0.0;
    }
    for round in 0..opts.rounds.max(1) {
        let n = if round == 0 { opts.starts.max(1) } else { 1 };
        let starts = if round == 0 {
            diffuse_starts(&paint, level, n, &mut rng)
        } else {
            vec![paint.clone()]
        };
        paint = run_step(
            &diffuse_geometry,
            starts,
            Step::DiffuseGlitter,
            round,
            opts,
            &mut log,
        )?;
        let starts = if round == 0 {
            gloss_starts(&paint, n, &mut rng)
        } else {
            vec![paint.clone()]
        };
        paint = run_step(&gloss_geometry, starts, Step::Gloss, round, opts, &mut log)?;
    }
    Ok((paint, log))
}
