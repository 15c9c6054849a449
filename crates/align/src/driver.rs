//! The methods alignment runs by itself, and what each supports: CMA-ES and
//! random search through the ask/tell loop, Levenberg–Marquardt on the
//! features. PPO and trained policies are `rl`'s; [`Method`] names them all.

use std::str::FromStr;

use serde::Serialize;

use super::analysis::STEP;
use super::journal::Journal;
use super::optimizer::{Optimizer, RandomSearch, RestartingCmaEs};
use super::refine::{refine, Limits};
use super::search::{run_search, SearchResult, View};
use super::{AlignError, Objective};
use tgv_render::Renderer;

/// CMA-ES's initial step size in action units (the box is [-1, 1]).
pub const CMA_SIGMA: f64 = 0.4;

/// How the parameters are searched.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    CmaEs,
    Random,
    /// Levenberg–Marquardt from the scene's defaults on the reward's
    /// whitened features, at the search's setting ([`crate::refine`]).
    Lm,
    Ppo,
    /// A policy trained with `train --conditioned`, rolled on the target.
    Policy,
}

/// The methods alignment runs by itself, without a trained policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BlackBox {
    CmaEs,
    Random,
    Lm,
}

/// The methods that search a capture set: the ask/tell optimisers, which
/// need only a distance per point (LM's features and PPO's observation are
/// of one image).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointSearch {
    CmaEs,
    Random,
}

impl Method {
    /// Alignment's own method, or None for the learned ones (PPO, a policy).
    pub fn black_box(self) -> Option<BlackBox> {
        match self {
            Method::CmaEs => Some(BlackBox::CmaEs),
            Method::Random => Some(BlackBox::Random),
            Method::Lm => Some(BlackBox::Lm),
            Method::Ppo | Method::Policy => None,
        }
    }

    /// Its search of a capture set, or None where it aligns one micrograph only.
    pub fn joint(self) -> Option<JointSearch> {
        match self {
            Method::CmaEs => Some(JointSearch::CmaEs),
            Method::Random => Some(JointSearch::Random),
            Method::Lm | Method::Ppo | Method::Policy => None,
        }
    }

    /// Whether it needs PPO on libtorch (the `rl` feature).
    pub fn needs_rl(self) -> bool {
        self.black_box().is_none()
    }

    /// The fewest renders it can use with `n` free parameters: LM's first
    /// iteration linearises by finite differences first.
    pub fn min_budget(self, n: usize) -> usize {
        match self {
            Method::Lm => super::refine::fresh_iteration_renders(n),
            _ => 1,
        }
    }

    pub const ALL: [Method; 5] = [Method::CmaEs, Method::Random, Method::Lm, Method::Ppo, Method::Policy];

    pub fn name(self) -> &'static str {
        match self {
            Method::CmaEs => "cma-es",
            Method::Random => "random",
            Method::Lm => "lm",
            Method::Ppo => "ppo",
            Method::Policy => "policy",
        }
    }
}

impl FromStr for Method {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL.into_iter().find(|m| m.name() == s).ok_or_else(|| {
            let known: Vec<&str> = Self::ALL.iter().map(|m| m.name()).collect();
            format!("unknown method {s:?}: one of {}", known.join(", "))
        })
    }
}

/// Runs `method` for `budget` renders from the scene's defaults; hands the renderer back.
pub fn search(
    method: BlackBox,
    renderer: Renderer,
    objective: &Objective,
    budget: usize,
    seed: u64,
    journal: Option<&mut Journal>,
) -> Result<(SearchResult, Renderer), AlignError> {
    let joint = match method {
        BlackBox::Random => JointSearch::Random,
        BlackBox::CmaEs => JointSearch::CmaEs,
        BlackBox::Lm => return lm_search(renderer, objective, budget),
    };
    let found = search_views(joint, &[View::only(&renderer, objective)], budget, seed, journal)?;
    Ok((found, renderer))
}

/// Runs `method` over a capture set's `views` for `budget` renders in all
/// (each point costs one per view), from the first view's scene's defaults.
/// With a `journal`, a stopped search resumes ([`run_search`]).
pub fn search_views(
    method: JointSearch,
    views: &[View],
    budget: usize,
    seed: u64,
    journal: Option<&mut Journal>,
) -> Result<SearchResult, AlignError> {
    let scene = views.first().expect("a search needs a view").renderer.scene();
    // Every method starts where PPO does: at the scene's defaults.
    let start = scene.action_from_physical(&scene.defaults())?;
    let cma = RestartingCmaEs::new(&start, CMA_SIGMA, seed);
    // Random search's batches are as large as CMA-ES's population.
    let mut optimizer: Box<dyn Optimizer> = match method {
        JointSearch::Random => Box::new(RandomSearch::new(scene.action_dim(), cma.population(), seed)),
        JointSearch::CmaEs => Box::new(cma),
    };
    Ok(run_search(optimizer.as_mut(), views, budget, journal)?)
}

/// Levenberg–Marquardt from the scene's defaults for `budget` renders, its
/// last accepted points then re-scored at the verification seeds as a
/// search's last new bests are ([`super::search::verify`]). On `combined`,
/// where CMA-ES ends in a valley beside the truth's, LM's descent from the
/// defaults reaches lower (the diary, "Levenberg–Marquardt from the defaults").
fn lm_search(
    renderer: Renderer,
    objective: &Objective,
    budget: usize,
) -> Result<(SearchResult, Renderer), AlignError> {
    let start = renderer.scene().defaults();
    let (renders, candidates) = super::search::split_for_verification(budget, 1);
    let refined = refine(&renderer, objective, &start, Limits::renders(renders, STEP))?;
    // Every iteration that lowered the distance at its seed is a new best.
    let improvements = refined
        .iterations
        .iter()
        .filter(|i| i.damping.is_some())
        .map(|i| (i.renders, i.distance, i.params.clone()))
        .collect();
    let mut found = SearchResult {
        method: "Levenberg–Marquardt".into(),
        reward: objective.reward(),
        renders: refined.renders,
        best_kl: refined.best_distance,
        best_params: refined.best_params,
        best_image: refined.best_image,
        // From the start's own render (the first of its finite differences).
        best_so_far: std::iter::once((1, refined.start_distance))
            .chain(refined.iterations.iter().map(|i| (i.renders, i.distance)))
            .collect(),
        improvements,
        verification: Vec::new(),
        per_capture: Vec::new(),
        replayed: 0,
        interrupted: refined.interrupted,
    };
    if candidates > 0 && !found.interrupted {
        super::search::verify(&[View::only(&renderer, objective)], &mut found, candidates)?;
    }
    Ok((found, renderer))
}
