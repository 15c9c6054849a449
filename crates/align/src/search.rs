//! The one loop that renders for an optimiser: each asked batch is rendered
//! on the worker pool and scored by the objective's distance to the target,
//! each render at a seed of its own; the last renders of the budget re-score
//! the last new bests at other seeds ([`verify`]).

use std::path::PathBuf;

use serde::Serialize;

use super::objective::{score, Objective, Reward};
use super::optimizer::{boxed_cost, Optimizer};
use tgv_render::{unless_stopped, ParamError, Physical, RenderJob, Renderer, TwinError};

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
/// the benchmarks diary (docs/notebook), "Fresh seeds"). Far from the bench's target seeds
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
    let bar = tgv_runtime::progress::bar(budget as u64, "renders");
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
        let Some(scored) = unless_stopped(score_points(renderer, objective, &params, &seeds))? else {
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
    score_points(renderer, objective, &vec![params.clone(); VERIFY_SEEDS.len()], &VERIFY_SEEDS)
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
fn score_points(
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
    Ok(score(renderer, objective, jobs)?
        .into_iter()
        .map(|s| Point { distance: s.distance, image: s.rendered.path })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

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
