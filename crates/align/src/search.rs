//! The one loop that renders for an optimiser: each asked batch is rendered
//! on the worker pool and scored by the objective's distance to the target,
//! each render at a seed of its own; the last renders of the budget re-score
//! the last new bests at other seeds ([`verify`]). A capture set is searched
//! the same way: each point is rendered once per capture ([`View`]), the
//! captures in parallel, and its distance is the sum of theirs.

use std::path::PathBuf;

use serde::Serialize;

use super::journal::{Batch, Journal};
use super::objective::{score, Objective, Reward, Scored};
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
    /// The best point's distance in each capture (they sum to `best_kl`).
    pub per_capture: Vec<CaptureDistance>,
    /// Renders a journal replayed: the stopped search's, not made again.
    pub replayed: usize,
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
    /// Each capture's mean at the seeds.
    pub per_capture: Vec<f64>,
    pub params: Physical,
}

/// One capture's share of a point's distance.
#[derive(Debug, Clone, Serialize)]
pub struct CaptureDistance {
    pub capture: String,
    pub distance: f64,
}

/// One capture as a search renders it: its renderer (at the search's size
/// and samples), its objective against the capture's micrograph, and the
/// parameters its microscope set, which override the searched point's. A
/// single micrograph is the one view [`View::only`].
#[derive(Clone, Copy)]
pub struct View<'a> {
    pub name: &'a str,
    pub renderer: &'a Renderer,
    pub objective: &'a Objective,
    pub set: &'a Physical,
}

/// Nothing set: a single micrograph's view.
static NOTHING_SET: Physical = Physical::new();

impl<'a> View<'a> {
    /// The view of a single micrograph.
    pub fn only(renderer: &'a Renderer, objective: &'a Objective) -> Self {
        Self { name: "target", renderer, objective, set: &NOTHING_SET }
    }

    /// The parameters this capture is rendered at for the searched `point`.
    pub fn params_at(&self, point: &Physical) -> Physical {
        Self::params_of(self.set, point)
    }

    /// `point` with what a capture `set` overriding it.
    pub fn params_of(set: &Physical, point: &Physical) -> Physical {
        let mut p = point.clone();
        p.extend(set.iter().map(|(k, v)| (k.clone(), *v)));
        p
    }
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

/// Runs `optimizer` for `budget` renders over `views` (a point costs one
/// render per view), scoring each point by the sum of the views' distances
/// to their targets (`best_kl`: the KL for the paper's histogram). Each
/// point has a seed of its own; the last renders of the budget re-score the
/// last new bests at [`VERIFY_SEEDS`] and keep the lowest mean, since a best
/// of many noisy renders is partly its noise's. A stop request ends it with
/// the renders made (`interrupted`). The first view's scene declares the
/// parameters searched.
///
/// With a `journal`, each scored batch is appended to it, and the batches it
/// already holds are replayed into the optimiser without rendering (a
/// stopped search resumes; [`Journal`]).
pub fn run_search(
    optimizer: &mut dyn Optimizer,
    views: &[View],
    budget: usize,
    mut journal: Option<&mut Journal>,
) -> Result<SearchResult, TwinError> {
    assert!(!views.is_empty(), "a search needs a view");
    let (renderer, per_point) = (views[0].renderer, views.len());
    let scene = renderer.scene();
    let bar = tgv_runtime::progress::bar(budget as u64, "renders");
    let mut result = SearchResult {
        method: optimizer.name().into(),
        reward: views[0].objective.reward(),
        renders: 0,
        best_kl: f64::INFINITY,
        best_params: Physical::new(),
        best_image: renderer.out_dir().join(format!("best-{}.png", optimizer.name().replace(' ', "-"))),
        best_so_far: Vec::new(),
        improvements: Vec::new(),
        verification: Vec::new(),
        per_capture: Vec::new(),
        replayed: 0,
        interrupted: false,
    };
    let (searched, candidates) = split_for_verification(budget, per_point);
    // Whole points only: each costs one render per view.
    while result.renders + per_point <= searched {
        let mut batch = optimizer.ask();
        // The last batch is cut to the budget; an optimizer that needs the
        // whole batch told gets the cut points at infinite cost.
        let asked = batch.len();
        batch.truncate((searched - result.renders) / per_point);
        let params: Vec<Physical> =
            batch.iter().map(|a| scene.physical_from_action(a)).collect::<Result<_, ParamError>>()?;
        let first = result.renders / per_point;
        let seeds: Vec<u64> = (0..batch.len()).map(|k| SEARCH_SEEDS + (first + k) as u64).collect();
        // A stop loses the batch in flight; the best so far stays.
        let Some(scored) = replayed_or_scored(views, journal.as_deref_mut(), (&batch, &params), &seeds)?
        else {
            result.interrupted = true;
            break;
        };
        let mut costs = Vec::with_capacity(asked);
        for (k, ((a, p), s)) in batch.iter().zip(&params).zip(scored).enumerate() {
            if s.distance < result.best_kl {
                result.improvements.push((result.renders + (k + 1) * per_point, s.distance, p.clone()));
                (result.best_kl, result.best_params) = (s.distance, p.clone());
                result.per_capture = capture_distances(views, &s.per_capture);
                // A replayed best's render is the one the stopped search copied.
                if let Some(image) = &s.image {
                    std::fs::copy(image, &result.best_image)
                        .map_err(|source| TwinError::Io { path: result.best_image.clone(), source })?;
                }
            }
            costs.push(boxed_cost(a, |_| s.distance));
        }
        result.renders += batch.len() * per_point;
        costs.resize(asked, f64::INFINITY);
        optimizer.tell(&costs);
        result.best_so_far.push((result.renders, result.best_kl));
        bar.set_position(result.renders as u64);
        bar.set_message(format!("{}: best KL {:.4}", optimizer.name(), result.best_kl));
    }
    bar.finish_and_clear();
    result.replayed = journal.map_or(0, |j| j.replayed());
    if candidates > 0 && !result.interrupted {
        verify(views, &mut result, candidates)?;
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

/// A batch's points from the journal where it holds them, else rendered,
/// scored and recorded there; None when a stop request cut the renders.
fn replayed_or_scored(
    views: &[View],
    journal: Option<&mut Journal>,
    (batch, params): (&[Vec<f64>], &[Physical]),
    seeds: &[u64],
) -> Result<Option<Vec<Point>>, TwinError> {
    let Some(journal) = journal else { return unless_stopped(score_points(views, params, seeds)) };
    if let Some(recorded) = journal.replay(batch) {
        return Ok(Some(recorded.per_capture.into_iter().map(Point::replayed).collect()));
    }
    let Some(scored) = unless_stopped(score_points(views, params, seeds))? else { return Ok(None) };
    let per_capture = scored.iter().map(|p| p.per_capture.clone()).collect();
    journal
        .record(&Batch { points: batch.to_vec(), per_capture })
        .map_err(|e| TwinError::Io { path: e.path.clone(), source: std::io::Error::other(e.problem) })?;
    Ok(Some(scored))
}

/// A budget of renders split into the search's and the verification's: how
/// many renders search, and how many of the last new bests are re-scored
/// (each at the [`VERIFY_SEEDS`], in each of `views` captures).
pub fn split_for_verification(budget: usize, views: usize) -> (usize, usize) {
    let per_candidate = VERIFY_SEEDS.len() * views;
    let candidates = (budget / VERIFY_SHARE / per_candidate).min(CANDIDATES);
    (budget - candidates * per_candidate, candidates)
}

fn capture_distances(views: &[View], distances: &[f64]) -> Vec<CaptureDistance> {
    views
        .iter()
        .zip(distances)
        .map(|(v, &d)| CaptureDistance { capture: v.name.into(), distance: d })
        .collect()
}

/// Re-scores the last `candidates` new bests of `result` at [`VERIFY_SEEDS`]
/// and makes the lowest mean its best: the best render's distance, one draw
/// of its noise picked as the lowest of many, is optimistic, and the more so
/// the noisier the point. A stop request makes the choice among those
/// re-scored so far (`interrupted`).
pub fn verify(views: &[View], result: &mut SearchResult, candidates: usize) -> Result<(), TwinError> {
    let picked: Vec<(f64, Physical)> =
        result.improvements.iter().rev().take(candidates).map(|(_, d, p)| (*d, p.clone())).collect();
    let mut best: Option<f64> = None;
    for (search_distance, params) in picked {
        // Stopped, the choice is among the candidates re-scored so far.
        let Some(points) = unless_stopped(score_at_verify_seeds(views, &params))? else {
            result.interrupted = true;
            break;
        };
        let mean = mean_distance(&points);
        result.renders += points.len() * views.len();
        let per_capture: Vec<f64> = (0..views.len())
            .map(|c| points.iter().map(|p| p.per_capture[c]).sum::<f64>() / points.len() as f64)
            .collect();
        if best.is_none_or(|b| mean < b) {
            if let Some(image) = &points[0].image {
                std::fs::copy(image, &result.best_image)
                    .map_err(|source| TwinError::Io { path: result.best_image.clone(), source })?;
            }
            (best, result.best_params) = (Some(mean), params.clone());
            result.per_capture = capture_distances(views, &per_capture);
        }
        let distances = points.iter().map(|p| p.distance).collect();
        result.verification.push(Verified { search_distance, distances, mean, per_capture, params });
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
fn score_at_verify_seeds(views: &[View], params: &Physical) -> Result<Vec<Point>, TwinError> {
    score_points(views, &vec![params.clone(); VERIFY_SEEDS.len()], &VERIFY_SEEDS)
}

fn mean_distance(points: &[Point]) -> f64 {
    points.iter().map(|p| p.distance).sum::<f64>() / points.len() as f64
}

/// The objective's distance at `params` as a search's verification scores
/// its candidates (the mean at [`VERIFY_SEEDS`], the search's samples): set beside a search's verified best, it tells
/// a search that missed the truth (the truth scores lower) from an objective
/// that prefers another scene.
pub fn distance_at(views: &[View], params: &Physical) -> Result<f64, TwinError> {
    Ok(mean_distance(&score_at_verify_seeds(views, params)?))
}

/// One point of a search, scored in every capture.
struct Point {
    /// The sum of `per_capture`.
    distance: f64,
    per_capture: Vec<f64>,
    /// The first capture's render (None where replayed from a journal).
    image: Option<PathBuf>,
}

impl Point {
    fn replayed(per_capture: Vec<f64>) -> Self {
        Self { distance: per_capture.iter().sum(), per_capture, image: None }
    }
}

/// Renders and scores a batch in every view, each point at its seed (the
/// same in each view), the views' batches in parallel.
fn score_points(views: &[View], params: &[Physical], seeds: &[u64]) -> Result<Vec<Point>, TwinError> {
    let in_view = |v: &View| {
        let jobs = params
            .iter()
            .zip(seeds)
            .enumerate()
            .map(|(i, (p, &seed))| RenderJob::new(v.params_at(p), format!("search{i}.png"), seed))
            .collect();
        score(v.renderer, v.objective, jobs)
    };
    let scored: Vec<Vec<Scored>> = match views {
        [one] => vec![in_view(one)?],
        _ => std::thread::scope(|s| {
            let handles: Vec<_> = views.iter().map(|v| s.spawn(move || in_view(v))).collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("a view's scoring does not panic"))
                .collect::<Vec<_>>()
        })
        .into_iter()
        .collect::<Result<_, _>>()?,
    };
    Ok((0..params.len())
        .map(|i| {
            let per_capture: Vec<f64> = scored.iter().map(|v| v[i].distance).collect();
            Point {
                distance: per_capture.iter().sum(),
                per_capture,
                image: Some(scored[0][i].rendered.path.clone()),
            }
        })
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
            per_capture: Vec::new(),
            replayed: 0,
            interrupted: false,
        };
        assert_eq!(result.best_within(5), None);
        assert_eq!(result.best_within(59), Some(&point(1.0)));
        assert_eq!(result.best_within(84), Some(&point(2.0)));
        assert_eq!(result.best_within(100), Some(&point(1.0)));
    }
}
