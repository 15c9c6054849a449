//! Black-box baselines for the optical alignment, to show what PPO buys at
//! the same render budget: uniform random search and CMA-ES (Hansen's
//! (μ/μ_w, λ) strategy with rank-one and rank-μ updates). Both search the
//! scene's action box [-1, 1]^n through ask/tell; [`run_search`] renders each
//! asked batch on the Blender worker pool and scores it by KL to the target.

use ndarray::{Array1, Array2};

use crate::math::symmetric_eigen;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::Serialize;

use std::path::PathBuf;

use crate::twin::{unless_stopped, Objective, ParamError, Physical, RenderJob, Renderer, Reward, TwinError};

/// An optimizer that proposes batches of points and learns from their costs.
pub trait Optimizer {
    fn name(&self) -> &'static str;
    /// The next batch of candidate actions (unclipped).
    fn ask(&mut self) -> Vec<Vec<f64>>;
    /// The costs of the batch `ask` returned, in its order.
    fn tell(&mut self, costs: &[f64]);
}

/// Actions uniform in [-1, 1]^n, `batch` at a time.
pub struct RandomSearch {
    dim: usize,
    batch: usize,
    rng: ChaCha8Rng,
}

impl RandomSearch {
    pub fn new(dim: usize, batch: usize, seed: u64) -> Self {
        Self { dim, batch, rng: ChaCha8Rng::seed_from_u64(seed) }
    }
}

impl Optimizer for RandomSearch {
    fn name(&self) -> &'static str {
        "random search"
    }

    fn ask(&mut self) -> Vec<Vec<f64>> {
        (0..self.batch).map(|_| (0..self.dim).map(|_| self.rng.random_range(-1.0..=1.0)).collect()).collect()
    }

    fn tell(&mut self, _costs: &[f64]) {}
}

/// CMA-ES with the default strategy parameters of Hansen's tutorial
/// (arXiv:1604.00772, table 1). Points outside the box are scored at their
/// projection onto it plus a quadratic penalty on the distance, so the
/// distribution is pushed back inside instead of piling up on a face.
pub struct CmaEs {
    n: usize,
    lambda: usize,
    weights: Array1<f64>,
    mu_eff: f64,
    c_sigma: f64,
    d_sigma: f64,
    c_c: f64,
    c_1: f64,
    c_mu: f64,
    chi_n: f64,
    mean: Array1<f64>,
    sigma: f64,
    cov: Array2<f64>,
    /// Eigenvectors (columns) and square roots of the eigenvalues of `cov`.
    basis: Array2<f64>,
    scales: Array1<f64>,
    p_sigma: Array1<f64>,
    p_c: Array1<f64>,
    generation: usize,
    /// The steps y = (x − mean)/σ of the batch in flight.
    steps: Vec<Array1<f64>>,
    rng: ChaCha8Rng,
}

/// CMA-ES restarted whenever it stagnates, alternately from the best point
/// any run has found (a local restart: step [`LOCAL_SIGMA`], the tutorial's
/// population) and from a point drawn uniformly in the box with twice the
/// last such restart's population (IPOP-CMA-ES, Auger and Hansen 2005, with
/// random restart points). Why both: one run can settle in a local minimum
/// within 200 renders and stay there for the rest of a 1,000-render budget
/// (tried: the noise-matched regions reward on the demo target, stuck at
/// 11 × the truth's distance), and on a noisy objective a run's best can be
/// a sample its own distribution then leaves: on the recovery bench's
/// target 0 (`vias-exposure` at 256 × 192, 16 spp) the best of 1,000 renders
/// was one of the first generation's, 17 % off, where the truth scores
/// 0.80 × it: the runs after it, from uniform points, never came back to its
/// basin (BENCHMARKS, "Local restarts"). Until it first stagnates it is plain
/// CMA-ES.
pub struct RestartingCmaEs {
    run: CmaEs,
    sigma: f64,
    seed: u64,
    restarts: u64,
    /// The current run's best cost, and its generations since it last improved.
    run_best: f64,
    stale: usize,
    /// The lowest cost told and its point, over every run (where a local restart starts).
    best: (f64, Vec<f64>),
    /// The batch in flight, to know the point of each cost told.
    asked: Vec<Vec<f64>>,
    /// The population of the last restart from a uniform point (the first run's before any).
    global_lambda: usize,
    rng: ChaCha8Rng,
}

/// Generations without a 0.1 % better point that count as stagnation.
const STALL_GENERATIONS: usize = 10;
/// A step size (σ times the largest axis) below which a run has converged.
const CONVERGED_STEP: f64 = 1e-3;
/// A local restart's step size: a quarter of the box, against the 0.4 of a
/// run from the defaults, since it starts at the best point seen.
const LOCAL_SIGMA: f64 = 0.25;

impl RestartingCmaEs {
    pub fn new(start: &[f64], sigma: f64, seed: u64) -> Self {
        let run = CmaEs::new(start, sigma, seed);
        Self {
            sigma,
            seed,
            restarts: 0,
            run_best: f64::INFINITY,
            stale: 0,
            best: (f64::INFINITY, run.mean.to_vec()),
            asked: Vec::new(),
            global_lambda: run.lambda,
            run,
            rng: ChaCha8Rng::seed_from_u64(seed.wrapping_add(0x5eed_0000)),
        }
    }

    /// λ of the first run (what random search is compared at).
    pub fn population(&self) -> usize {
        self.run.population()
    }

    /// How many times it has restarted.
    pub fn restarts(&self) -> u64 {
        self.restarts
    }
}

impl Optimizer for RestartingCmaEs {
    fn name(&self) -> &'static str {
        "CMA-ES"
    }

    fn ask(&mut self) -> Vec<Vec<f64>> {
        self.asked = self.run.ask();
        self.asked.clone()
    }

    fn tell(&mut self, costs: &[f64]) {
        self.run.tell(costs);
        let (i, best) = costs
            .iter()
            .copied()
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap_or((0, f64::INFINITY));
        if best < self.best.0 {
            self.best = (best, self.asked[i].clone());
        }
        // Before a run's first finite cost, any finite one is an improvement (∞ − ∞ is NaN).
        let improvement = if self.run_best.is_finite() {
            self.run_best - 1e-3 * self.run_best.abs()
        } else {
            f64::INFINITY
        };
        if best < improvement {
            (self.run_best, self.stale) = (best, 0);
        } else {
            self.stale += 1;
        }
        let step = self.run.sigma * self.run.scales.iter().copied().fold(0.0, f64::max);
        if self.stale >= STALL_GENERATIONS || step < CONVERGED_STEP {
            self.restarts += 1;
            let seed = self.seed + self.restarts;
            let local = self.restarts % 2 == 1;
            self.run = if local {
                let start: Vec<f64> = self.best.1.iter().map(|v| v.clamp(-1.0, 1.0)).collect();
                CmaEs::new(&start, LOCAL_SIGMA, seed)
            } else {
                let start: Vec<f64> = (0..self.run.n).map(|_| self.rng.random_range(-1.0..=1.0)).collect();
                self.global_lambda *= 2;
                CmaEs::with_population(&start, self.sigma, seed, self.global_lambda)
            };
            tracing::debug!(
                restarts = self.restarts,
                local,
                lambda = self.run.lambda,
                best = self.best.0,
                "CMA-ES stagnated: restarting"
            );
            (self.run_best, self.stale) = (f64::INFINITY, 0);
        }
    }
}

/// Penalty per squared unit of distance outside the box (KL is O(1)).
const BOX_PENALTY: f64 = 10.0;

/// The cost of a point: `f` at its projection onto the box [-1, 1]^n (where
/// it is rendered), plus the penalty on its distance outside.
pub fn boxed_cost(x: &[f64], f: impl FnOnce(&[f64]) -> f64) -> f64 {
    let clipped: Vec<f64> = x.iter().map(|v| v.clamp(-1.0, 1.0)).collect();
    let outside: f64 = x.iter().zip(&clipped).map(|(a, b)| (a - b) * (a - b)).sum();
    f(&clipped) + BOX_PENALTY * outside
}

impl CmaEs {
    /// With the tutorial's population, λ = 4 + ⌊3 ln n⌋.
    pub fn new(start: &[f64], sigma: f64, seed: u64) -> Self {
        let lambda = 4 + (3.0 * (start.len() as f64).ln()).floor() as usize;
        Self::with_population(start, sigma, seed, lambda)
    }

    pub fn with_population(start: &[f64], sigma: f64, seed: u64, lambda: usize) -> Self {
        let n = start.len();
        let nf = n as f64;
        let mu = lambda / 2;
        let raw: Vec<f64> = (1..=mu).map(|i| ((lambda as f64 + 1.0) / 2.0).ln() - (i as f64).ln()).collect();
        let total: f64 = raw.iter().sum();
        let weights = Array1::from(raw.iter().map(|w| w / total).collect::<Vec<_>>());
        let mu_eff = 1.0 / weights.iter().map(|w| w * w).sum::<f64>();
        let c_sigma = (mu_eff + 2.0) / (nf + mu_eff + 5.0);
        let c_1 = 2.0 / ((nf + 1.3).powi(2) + mu_eff);
        Self {
            n,
            lambda,
            mu_eff,
            c_sigma,
            d_sigma: 1.0 + 2.0 * (((mu_eff - 1.0) / (nf + 1.0)).sqrt() - 1.0).max(0.0) + c_sigma,
            c_c: (4.0 + mu_eff / nf) / (nf + 4.0 + 2.0 * mu_eff / nf),
            c_1,
            c_mu: (1.0 - c_1).min(2.0 * (mu_eff - 2.0 + 1.0 / mu_eff) / ((nf + 2.0).powi(2) + mu_eff)),
            chi_n: nf.sqrt() * (1.0 - 1.0 / (4.0 * nf) + 1.0 / (21.0 * nf * nf)),
            weights,
            mean: Array1::from(start.to_vec()),
            sigma,
            cov: Array2::eye(n),
            basis: Array2::eye(n),
            scales: Array1::ones(n),
            p_sigma: Array1::zeros(n),
            p_c: Array1::zeros(n),
            generation: 0,
            steps: Vec::new(),
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// λ, the points per generation.
    pub fn population(&self) -> usize {
        self.lambda
    }

    pub fn sigma(&self) -> f64 {
        self.sigma
    }
}

impl Optimizer for CmaEs {
    fn name(&self) -> &'static str {
        "CMA-ES"
    }

    fn ask(&mut self) -> Vec<Vec<f64>> {
        self.steps = (0..self.lambda)
            .map(|_| {
                let z: Array1<f64> = (0..self.n).map(|_| self.rng.sample::<f64, _>(StandardNormal)).collect();
                self.basis.dot(&(&self.scales * &z))
            })
            .collect();
        self.steps.iter().map(|y| (&self.mean + &(y * self.sigma)).to_vec()).collect()
    }

    fn tell(&mut self, costs: &[f64]) {
        assert_eq!(costs.len(), self.steps.len(), "tell() takes the costs of the last ask()");
        let mut order: Vec<usize> = (0..costs.len()).collect();
        order.sort_by(|&a, &b| costs[a].total_cmp(&costs[b]));
        let elite: Vec<&Array1<f64>> =
            order.iter().take(self.weights.len()).map(|&i| &self.steps[i]).collect();
        let mut y_w = Array1::zeros(self.n);
        for (w, y) in self.weights.iter().zip(&elite) {
            y_w.scaled_add(*w, *y);
        }
        self.mean.scaled_add(self.sigma, &y_w);

        // C^{-1/2} y_w = B D^{-1} Bᵀ y_w.
        let whitened = self.basis.dot(&(self.basis.t().dot(&y_w) / &self.scales));
        let cs = self.c_sigma;
        self.p_sigma = &self.p_sigma * (1.0 - cs) + &whitened * (cs * (2.0 - cs) * self.mu_eff).sqrt();
        self.generation += 1;
        let ps_norm = self.p_sigma.dot(&self.p_sigma).sqrt();
        let h_sigma = ps_norm / (1.0 - (1.0 - cs).powi(2 * self.generation as i32)).sqrt()
            < (1.4 + 2.0 / (self.n as f64 + 1.0)) * self.chi_n;
        let h = if h_sigma { 1.0 } else { 0.0 };
        let cc = self.c_c;
        self.p_c = &self.p_c * (1.0 - cc) + &y_w * (h * (cc * (2.0 - cc) * self.mu_eff).sqrt());

        let outer = |v: &Array1<f64>| {
            let col = v.view().insert_axis(ndarray::Axis(1));
            col.dot(&col.t())
        };
        let mut rank_mu = Array2::zeros((self.n, self.n));
        for (w, y) in self.weights.iter().zip(&elite) {
            rank_mu.scaled_add(*w, &outer(y));
        }
        let decay = 1.0 - self.c_1 - self.c_mu + (1.0 - h) * self.c_1 * cc * (2.0 - cc);
        self.cov = &self.cov * decay + outer(&self.p_c) * self.c_1 + rank_mu * self.c_mu;
        self.sigma *= ((cs / self.d_sigma) * (ps_norm / self.chi_n - 1.0)).exp();

        let (values, vectors) = symmetric_eigen(&self.cov);
        self.scales = values.mapv(|v| v.max(1e-20).sqrt());
        self.basis = vectors;
    }
}

/// What a search found, and the best KL so far after each batch.
#[derive(Debug, Clone, Serialize)]
pub struct SearchResult {
    pub method: String,
    /// The objective searched (`best_kl` is its distance).
    pub reward: Reward,
    pub renders: usize,
    pub best_kl: f64,
    pub best_params: Physical,
    /// A copy of the best render, in the renderer's folder.
    pub best_image: PathBuf,
    /// (renders so far, best KL so far), one point per batch.
    pub best_so_far: Vec<(usize, f64)>,
    /// (render, distance, parameters) of each new best, in order: the best
    /// at any smaller budget is the last one at or before it.
    pub improvements: Vec<(usize, f64, Physical)>,
    /// The last new bests re-scored at [`VERIFY_SEEDS`] (`best_kl` is then
    /// the chosen one's mean there); none at budgets under
    /// [`VERIFY_SHARE`] × [`VERIFY_SEEDS`]'s length.
    pub verification: Vec<Verified>,
    /// Whether a stop request ended it before its budget: the best is the
    /// best of the renders made (unverified if the stop came before the
    /// re-scoring).
    pub interrupted: bool,
}

/// A search's new best re-scored at [`VERIFY_SEEDS`].
#[derive(Debug, Clone, Serialize)]
pub struct Verified {
    /// Its one render's distance in the search.
    pub search_distance: f64,
    /// At each of the seeds.
    pub distances: Vec<f64>,
    pub mean: f64,
    pub params: Physical,
}

/// The seeds of the search's renders start here, one of its own each: with
/// one seed for every render, a search minimises the distance plus that
/// seed's frozen noise field, whose minimum is not the distance's (measured:
/// BENCHMARKS.md, "Fresh seeds"). Far from the bench's target seeds
/// (1000 + k, 1500 + k) and from [`VERIFY_SEEDS`].
const SEARCH_SEEDS: u64 = 100_000;
/// The seeds at which a search's last new bests, and [`distance_at`]'s
/// points, are re-scored: the same for each, so that they are compared
/// paired, and apart from the search's, so that none gains by its noise
/// having been picked.
pub const VERIFY_SEEDS: [u64; 4] = [900_000, 900_001, 900_002, 900_003];
/// How many of the last new bests are re-scored.
const CANDIDATES: usize = 4;
/// The re-scoring takes at most 1 / this of the budget (`CANDIDATES` × 4
/// seeds = 16 renders from a budget of 320; one candidate from 80).
const VERIFY_SHARE: usize = 20;

impl SearchResult {
    /// The best parameters found within the first `budget` renders: the last
    /// new best at or before it, or from the whole budget on the search's
    /// chosen best (re-scored at other seeds), which need not be its last new best.
    pub fn best_within(&self, budget: usize) -> Option<&Physical> {
        if budget >= self.renders && self.best_kl.is_finite() {
            return Some(&self.best_params);
        }
        self.improvements.iter().rev().find(|(n, _, _)| *n <= budget).map(|(_, _, p)| p)
    }
}

/// Runs `optimizer` for `budget` renders on `renderer`, scoring each render
/// by the objective's distance to its target (`best_kl`: the KL for the
/// paper's histogram). Each render has a seed of its own; the last renders of the budget re-score the
/// last new bests at [`VERIFY_SEEDS`] and keep the lowest mean, since a best
/// of many noisy renders is partly its noise's. A stop request ends it with
/// the renders made (`interrupted`).
pub fn run_search(
    optimizer: &mut dyn Optimizer,
    renderer: &Renderer,
    objective: &Objective,
    budget: usize,
) -> Result<SearchResult, TwinError> {
    let scene = renderer.scene();
    let bar = crate::progress::bar(budget as u64, "renders");
    let mut result = SearchResult {
        method: optimizer.name().into(),
        reward: objective.reward(),
        renders: 0,
        best_kl: f64::INFINITY,
        best_params: Physical::new(),
        best_image: renderer.out_dir().join(format!("best-{}.png", optimizer.name().replace(' ', "-"))),
        best_so_far: Vec::new(),
        improvements: Vec::new(),
        verification: Vec::new(),
        interrupted: false,
    };
    let (searched, candidates) = split_for_verification(budget);
    while result.renders < searched {
        let mut batch = optimizer.ask();
        // The last batch is cut to the budget; an optimizer that needs the
        // whole batch told gets the cut points at infinite cost.
        let asked = batch.len();
        batch.truncate(searched - result.renders);
        let params: Vec<Physical> =
            batch.iter().map(|a| scene.physical_from_action(a)).collect::<Result<_, ParamError>>()?;
        let seeds: Vec<u64> = (0..batch.len()).map(|k| SEARCH_SEEDS + (result.renders + k) as u64).collect();
        // A stop loses the batch in flight; the best so far stays.
        let Some(scored) = unless_stopped(score(renderer, objective, &params, &seeds))? else {
            result.interrupted = true;
            break;
        };
        let mut costs = Vec::with_capacity(asked);
        for (k, ((a, p), s)) in batch.iter().zip(&params).zip(scored).enumerate() {
            if s.distance < result.best_kl {
                result.improvements.push((result.renders + k + 1, s.distance, p.clone()));
                (result.best_kl, result.best_params) = (s.distance, p.clone());
                std::fs::copy(&s.image, &result.best_image)
                    .map_err(|source| TwinError::Io { path: result.best_image.clone(), source })?;
            }
            costs.push(boxed_cost(a, |_| s.distance));
        }
        result.renders += batch.len();
        costs.resize(asked, f64::INFINITY);
        optimizer.tell(&costs);
        result.best_so_far.push((result.renders, result.best_kl));
        bar.set_position(result.renders as u64);
        bar.set_message(format!("{}: best KL {:.4}", optimizer.name(), result.best_kl));
    }
    bar.finish_and_clear();
    if candidates > 0 && !result.interrupted {
        verify(renderer, objective, &mut result, candidates)?;
    }
    tracing::info!(
        method = %result.method,
        renders = result.renders,
        best_kl = result.best_kl,
        interrupted = result.interrupted,
        "search done"
    );
    Ok(result)
}

/// A budget of renders split into the search's and the verification's: how
/// many renders search, and how many of the last new bests are re-scored
/// (each at the [`VERIFY_SEEDS`]).
pub fn split_for_verification(budget: usize) -> (usize, usize) {
    let candidates = (budget / VERIFY_SHARE / VERIFY_SEEDS.len()).min(CANDIDATES);
    (budget - candidates * VERIFY_SEEDS.len(), candidates)
}

/// Re-scores the last `candidates` new bests of `result` at [`VERIFY_SEEDS`]
/// and makes the lowest mean its best: the best render's distance, one draw
/// of its noise picked as the lowest of many, is optimistic, and the more so
/// the noisier the point. A stop request makes the choice among those
/// re-scored so far (`interrupted`).
pub fn verify(
    renderer: &Renderer,
    objective: &Objective,
    result: &mut SearchResult,
    candidates: usize,
) -> Result<(), TwinError> {
    let picked: Vec<(f64, Physical)> =
        result.improvements.iter().rev().take(candidates).map(|(_, d, p)| (*d, p.clone())).collect();
    let mut best: Option<f64> = None;
    for (search_distance, params) in picked {
        // Stopped, the choice is among the candidates re-scored so far.
        let Some(points) = unless_stopped(score_at_verify_seeds(renderer, objective, &params))? else {
            result.interrupted = true;
            break;
        };
        let mean = mean_distance(&points);
        result.renders += points.len();
        if best.is_none_or(|b| mean < b) {
            std::fs::copy(&points[0].image, &result.best_image)
                .map_err(|source| TwinError::Io { path: result.best_image.clone(), source })?;
            (best, result.best_params) = (Some(mean), params.clone());
        }
        let distances = points.iter().map(|p| p.distance).collect();
        result.verification.push(Verified { search_distance, distances, mean, params });
    }
    // No finite distance, no new best: nothing was re-scored.
    let Some(mean) = best else { return Ok(()) };
    result.best_kl = mean;
    result.best_so_far.push((result.renders, result.best_kl));
    tracing::info!(
        candidates,
        best = result.best_kl,
        "the last new bests re-scored at the verification seeds"
    );
    Ok(())
}

/// One point rendered and scored at each of [`VERIFY_SEEDS`].
fn score_at_verify_seeds(
    renderer: &Renderer,
    objective: &Objective,
    params: &Physical,
) -> Result<Vec<Point>, TwinError> {
    score(renderer, objective, &vec![params.clone(); VERIFY_SEEDS.len()], &VERIFY_SEEDS)
}

fn mean_distance(points: &[Point]) -> f64 {
    points.iter().map(|p| p.distance).sum::<f64>() / points.len() as f64
}

/// The objective's distance at `params` as a search's verification scores
/// its candidates (the mean at [`VERIFY_SEEDS`], the search's samples): set beside a search's verified best, it tells
/// a search that missed the truth (the truth scores lower) from an objective
/// that prefers another scene.
pub fn distance_at(renderer: &Renderer, objective: &Objective, params: &Physical) -> Result<f64, TwinError> {
    Ok(mean_distance(&score_at_verify_seeds(renderer, objective, params)?))
}

/// One point of a search, scored.
struct Point {
    distance: f64,
    image: PathBuf,
}

/// Renders and scores a batch, each point at its seed.
fn score(
    renderer: &Renderer,
    objective: &Objective,
    params: &[Physical],
    seeds: &[u64],
) -> Result<Vec<Point>, TwinError> {
    let jobs = params
        .iter()
        .zip(seeds)
        .enumerate()
        .map(|(i, (p, &seed))| RenderJob::new(p.clone(), format!("search{i}.png"), seed))
        .collect();
    Ok(renderer
        .score(objective, jobs)?
        .into_iter()
        .map(|s| Point { distance: s.distance, image: s.rendered.path })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sphere(x: &[f64], centre: &[f64]) -> f64 {
        x.iter().zip(centre).map(|(a, c)| (a - c).powi(2)).sum()
    }

    /// The best of `f` that `opt` finds in `evaluations` (points outside the box boxed).
    fn minimise_by(opt: &mut dyn Optimizer, f: impl Fn(&[f64]) -> f64, evaluations: usize) -> f64 {
        let (mut best, mut done) = (f64::INFINITY, 0);
        while done < evaluations {
            let xs = opt.ask();
            let costs: Vec<f64> = xs.iter().map(|x| boxed_cost(x, &f)).collect();
            best = costs.iter().copied().fold(best, f64::min);
            done += xs.len();
            opt.tell(&costs);
        }
        best
    }

    fn minimise(opt: &mut dyn Optimizer, centre: &[f64], evaluations: usize) -> f64 {
        minimise_by(opt, |c| sphere(c, centre), evaluations)
    }

    #[test]
    fn cma_es_beats_random_search_on_a_shifted_sphere() {
        let centre = [0.3, -0.5, 0.7, 0.1, -0.2, 0.4, -0.8, 0.6, 0.0, -0.3];
        let cma = minimise(&mut CmaEs::new(&[0.0; 10], 0.5, 1), &centre, 1000);
        let random = minimise(&mut RandomSearch::new(10, 10, 1), &centre, 1000);
        assert!(cma < 1e-4, "CMA-ES reached {cma}");
        assert!(random > 100.0 * cma, "random {random} vs CMA-ES {cma}");
    }

    #[test]
    fn cma_es_finds_an_optimum_on_the_box_face() {
        // The minimum of the unclipped sphere lies outside; the boxed cost's is on the face.
        let centre = [1.5, 0.2, -0.4];
        let mut opt = CmaEs::new(&[0.0; 3], 0.5, 2);
        let best = minimise(&mut opt, &centre, 600);
        assert!((best - 0.25).abs() < 1e-3, "best {best}: the face optimum costs 0.25");
        assert!(opt.sigma() < 0.1, "sigma {} did not shrink", opt.sigma());
    }

    /// A wide well at the origin (floor 0.5) and a narrower, deeper one in a corner.
    fn wells(x: &[f64]) -> f64 {
        let local = 0.5 + x.iter().map(|v| v * v).sum::<f64>();
        local.min(4.0 * sphere(x, &[0.7, -0.7, 0.6]))
    }

    #[test]
    fn restarts_leave_a_local_minimum_that_holds_plain_cma_es() {
        let plain = minimise_by(&mut CmaEs::new(&[0.0; 3], 0.1, 3), wells, 1000);
        assert!(plain > 0.49, "plain CMA-ES left the local well: {plain}");
        let mut restarting = RestartingCmaEs::new(&[0.0; 3], 0.1, 3);
        let best = minimise_by(&mut restarting, wells, 20_000);
        assert!(
            best < 1e-3 && restarting.restarts() >= 1,
            "best {best} after {} restarts",
            restarting.restarts()
        );
    }

    #[test]
    fn a_run_that_keeps_improving_does_not_restart() {
        // Each generation beats the last on a sphere; a run stops only when it stagnates.
        let centre = [0.3, -0.5, 0.7, 0.1, -0.2, 0.4, -0.8, 0.6, 0.0, -0.3];
        let mut opt = RestartingCmaEs::new(&[0.0; 10], 0.4, 1);
        let evaluations = 60 * opt.population();
        let best = minimise(&mut opt, &centre, evaluations);
        assert_eq!(opt.restarts(), 0, "restarted while improving (best {best})");
        assert!(best < 1e-3, "best {best}");
    }

    #[test]
    fn restarts_alternate_between_the_best_point_so_far_and_a_uniform_one() {
        // One lucky point in the first generation, then nothing better: the run stagnates.
        let mut opt = RestartingCmaEs::new(&[0.0; 4], 0.4, 5);
        let first = opt.ask();
        let mut costs = vec![1.0; first.len()];
        costs[3] = 0.2;
        opt.tell(&costs);
        let flat = |opt: &mut RestartingCmaEs| {
            let n = opt.ask().len();
            opt.tell(&vec![1.0; n]);
        };
        for _ in 0..STALL_GENERATIONS {
            flat(&mut opt);
        }
        assert_eq!(opt.restarts(), 1);
        let lucky: Vec<f64> = first[3].iter().map(|v| v.clamp(-1.0, 1.0)).collect();
        assert_eq!(opt.run.mean.to_vec(), lucky, "a local restart starts at the best point");
        // The tutorial's population in 4 dimensions: 4 + ⌊3 ln 4⌋.
        assert_eq!((opt.run.sigma, opt.run.lambda), (LOCAL_SIGMA, 8));
        let lambda = opt.run.lambda;
        while opt.restarts() == 1 {
            flat(&mut opt);
        }
        assert_ne!(opt.run.mean.to_vec(), lucky, "the next restart is from a uniform point");
        assert_eq!((opt.run.sigma, opt.run.lambda), (0.4, 2 * lambda));
    }

    #[test]
    fn the_best_within_the_whole_budget_is_the_chosen_one_not_the_last_new_best() {
        let point = |v: f64| Physical::from([("sun_angle".to_string(), v)]);
        let result = SearchResult {
            method: "CMA-ES".into(),
            reward: Reward::Regions,
            renders: 100,
            // The re-scoring chose the first new best: its mean at other seeds was the lowest.
            best_kl: 0.9,
            best_params: point(1.0),
            best_image: PathBuf::new(),
            best_so_far: Vec::new(),
            improvements: vec![(10, 1.2, point(1.0)), (60, 0.8, point(2.0))],
            verification: Vec::new(),
            interrupted: false,
        };
        assert_eq!(result.best_within(5), None);
        assert_eq!(result.best_within(59), Some(&point(1.0)));
        assert_eq!(result.best_within(84), Some(&point(2.0)));
        assert_eq!(result.best_within(100), Some(&point(1.0)));
    }
}
