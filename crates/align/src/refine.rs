//! Multi-fidelity alignment's second stage: a search's best, refined at a
//! costlier render setting where the view identifies more parameters
//! (the benchmarks diary (docs/notebook), "What a top view identifies": 6 of 10 at 256 × 192 and
//! 64 spp under the regions reward, 1 at the search's 128 × 96 and 16 spp).
//!
//! Near the target an objective's distance is ½‖φ(u) − φ_t‖² in its whitened
//! features (see `twin::objective`), so the refinement is Levenberg–Marquardt
//! on φ: it linearises φ by finite differences around the best point
//! (2n + 2 renders, [`FiniteDifferences`]), takes the damped Gauss–Newton
//! step δ = −(JᵀJ + μI)⁻¹Jᵀr for a few dampings μ at once (one render each,
//! rendered in parallel), and keeps the best candidate if it lowers the
//! distance. Every candidate rendered updates J by Broyden's rank-1 secant
//! update, so the next iteration costs its candidates only; when a step from
//! an updated J fails, the next linearises afresh, and when one from a fresh J
//! fails too, the refinement has converged at this setting's noise. The
//! damping is isotropic, in units of JᵀJ's largest eigenvalue:
//! the directions the view barely sees move little instead of being thrown
//! to the box's faces by a near-singular solve, and a search cannot tell
//! those directions either. Every candidate is rendered with the finite
//! differences' Cycles seed, so that two points differ by their parameters
//! and not by their noise; each fresh linearisation takes the next pair of
//! seeds and re-scores the best point there, so that the steps answer to
//! the expected distance rather than to one seed's noise, which a single
//! seed lets the refinement settle on (the benchmarks diary (docs/notebook), "The objective around
//! the truth": 0.0509 on its seed, 0.0598 at others).

use std::path::PathBuf;

use ndarray::{Array1, Array2};
use serde::Serialize;

use crate::jacobian::FiniteDifferences;
use crate::{Objective, ObjectiveError};
use tgv_metrology::math::symmetric_eigen;
use tgv_render::{load_rgb, unless_stopped, Physical, RenderJob, Renderer, TwinError};

/// The dampings tried at once, × JᵀJ's largest eigenvalue: from nearly
/// Gauss–Newton (directions down to 1 % of the best-seen one's singular
/// value move freely) to nearly a gradient step.
pub const DAMPINGS: [f64; 4] = [1e-4, 1e-3, 1e-2, 1e-1];
/// When no candidate lowers the distance, the same linearisation is tried
/// again with the dampings × this (shorter steps, 4 renders), this many times.
pub const MORE_DAMPING: f64 = 1e4;
pub const RETRIES: usize = 1;
/// The largest move of one parameter in one iteration, as a fraction of its
/// range: the linearisation holds over a few finite-difference steps, not
/// across the box.
pub const MAX_MOVE: f64 = 0.25;
/// A candidate updates the Jacobian when it moved at least this fraction of
/// the finite-difference step: shorter secants are mostly the renders' noise.
pub const SECANT_MIN_MOVE: f64 = 0.2;

/// One iteration: where it ended.
#[derive(Debug, Clone, Serialize)]
pub struct Iteration {
    /// Renders of the refinement so far.
    pub renders: usize,
    /// The best distance after it.
    pub distance: f64,
    /// The best point after it.
    pub params: Physical,
    /// The damping of the accepted step; none when no candidate was better.
    pub damping: Option<f64>,
    /// Every candidate tried: (damping, distance).
    pub candidates: Vec<(f64, f64)>,
    /// The accepted step's largest move, as a fraction of a range.
    pub largest_move: f64,
    /// Whether it linearised afresh by finite differences (2n + 2 renders)
    /// rather than by Broyden's updates.
    pub finite_differences: bool,
    /// The Cycles seed of its candidates and linearisation (the best point is
    /// re-scored at each fresh linearisation's seed, so `distance` can rise).
    pub seed: u64,
}

/// How far a refinement may go: `iterations` of Levenberg–Marquardt with
/// finite-difference steps of `step` (a fraction of each range), and no
/// iteration that would take it past `renders` renders; `held`, a
/// parameter (by its index in the scene) that it holds where it starts.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    pub iterations: usize,
    pub renders: usize,
    pub step: f64,
    pub held: Option<usize>,
}

impl Limits {
    /// `iterations` of `step`, however many renders they take (`align --refine`).
    pub fn iterations(iterations: usize, step: f64) -> Self {
        Self { iterations, renders: usize::MAX, step, held: None }
    }

    /// As many iterations of `step` as `renders` renders allow (`align --method lm`).
    pub fn renders(renders: usize, step: f64) -> Self {
        Self { iterations: usize::MAX, renders, step, held: None }
    }

    /// These limits with parameter `index` held at its start (a profile,
    /// `sensitivity --profile-budget`): its column of J is zero, so no step moves it.
    pub fn holding(self, index: usize) -> Self {
        Self { held: Some(index), ..self }
    }

    /// A progress bar over what bounds the refinement: its renders, else its iterations.
    fn bar(&self) -> indicatif::ProgressBar {
        match self.renders {
            usize::MAX => tgv_runtime::progress::bar(self.iterations as u64, "iterations"),
            renders => tgv_runtime::progress::bar(renders as u64, "renders"),
        }
    }

    /// Where `result` stands on [`Limits::bar`].
    fn progress(&self, result: &Refinement) -> u64 {
        match self.renders {
            usize::MAX => result.iterations.len() as u64,
            _ => result.renders as u64,
        }
    }
}

/// What a refinement found.
#[derive(Debug, Clone, Serialize)]
pub struct Refinement {
    pub resolution: (u32, u32),
    pub samples: u32,
    pub renders: usize,
    /// Where it started (a search's best) and that point's distance at this
    /// setting: beside `best_params`, what the refinement changed.
    pub start_params: Physical,
    pub start_distance: f64,
    pub best_distance: f64,
    pub best_params: Physical,
    /// A copy of the best render, in the renderer's folder.
    pub best_image: PathBuf,
    pub iterations: Vec<Iteration>,
    /// Whether it stopped because no step lowered the distance (rather than
    /// after the iterations or renders it was given).
    pub converged: bool,
    /// Whether a stop request ended it: the iteration in flight is lost, the
    /// best point so far kept.
    pub interrupted: bool,
}

/// Refines `start` on `renderer` within `limits`, Levenberg–Marquardt
/// iterations of [`DAMPINGS`] renders each: the first iteration, and every
/// one after a Broyden-updated Jacobian failed, first linearises by finite
/// differences (2n + 2 renders more; [`Linearisation`]). A stop request
/// ends it in the iteration in flight, with the best point so far (`interrupted`).
///
/// Long on purpose: one Levenberg–Marquardt iteration (linearise, try the
/// dampings, accept or update Broyden's Jacobian) reads best as one loop,
/// where split it would hand the same six pieces of state back and forth.
pub fn refine(
    renderer: &Renderer,
    objective: &Objective,
    start: &Physical,
    limits: Limits,
) -> Result<Refinement, TwinError> {
    let step = limits.step;
    let spec = renderer.scene();
    let scoring = |source: ObjectiveError| source.at(renderer.out_dir().join("fd000.png"));
    let best_image = renderer.out_dir().join("best-refined.png");
    let mut u = spec.fractions_from_physical(start)?;
    let mut result = Refinement {
        resolution: renderer.size(),
        samples: spec.render.samples,
        renders: 0,
        start_params: start.clone(),
        start_distance: f64::NAN,
        best_distance: f64::INFINITY,
        best_params: start.clone(),
        best_image: best_image.clone(),
        iterations: Vec::new(),
        converged: false,
        interrupted: false,
    };
    let mut linear: Option<Linearisation> = None;
    let mut next_seed = 0;
    let (updated_cost, fresh_cost) = (DAMPINGS.len(), fresh_iteration_renders(u.len()));
    let bar = limits.bar();
    'iterations: while result.iterations.len() < limits.iterations && !tgv_runtime::interrupt::requested() {
        let cost = if linear.is_some() { updated_cost } else { fresh_cost };
        if result.renders + cost > limits.renders {
            break;
        }
        let mut lin = match linear.take() {
            Some(lin) => lin,
            None => {
                let at = spec.physical_from_fractions(&u)?;
                let Some(fd) = unless_stopped(FiniteDifferences::around(renderer, &at, step, next_seed))?
                else {
                    break 'iterations;
                };
                next_seed += 2;
                result.renders += fd.renders();
                let (phi, mut jacobian) = fd.linearise(objective).map_err(scoring)?;
                if let Some(i) = limits.held {
                    jacobian.column_mut(i).fill(0.0);
                }
                // The current best, scored at this linearisation's seed, so
                // that every comparison within it is at one seed.
                result.best_distance = objective.distance(fd.base()).map_err(scoring)?;
                if result.iterations.is_empty() {
                    // The start, rendered at this setting: the bar every step must clear.
                    result.start_distance = result.best_distance;
                    fd.base().save(&best_image).map_err(|e| TwinError::Io {
                        path: best_image.clone(),
                        source: std::io::Error::other(e),
                    })?;
                }
                Linearisation { phi: Array1::from(phi), jacobian, fresh: true, seed: fd.seed }
            }
        };
        let target = Array1::from(objective.whitened_target());
        let mut tried = Vec::new();
        let mut accepted = None;
        // A fresh linearisation earns a retry with more damping; an updated one is refreshed instead.
        let tries = if lin.fresh { RETRIES + 1 } else { 1 };
        for retry in 0..tries {
            let dampings = DAMPINGS.map(|d| d * MORE_DAMPING.powi(retry as i32));
            let mut candidates = damped_steps(&lin.jacobian, &(&lin.phi - &target), &u, &dampings);
            // Exactly where it started, whatever the eigensolver's rounding.
            if let Some(i) = limits.held {
                candidates.iter_mut().for_each(|c| c[i] = u[i]);
            }
            let jobs = candidates
                .iter()
                .enumerate()
                .map(|(k, c)| {
                    Ok(RenderJob::new(spec.physical_from_fractions(c)?, format!("refine{k}.png"), lin.seed))
                })
                .collect::<Result<Vec<_>, TwinError>>()?;
            let Some(rendered) = unless_stopped(renderer.render(jobs))? else {
                break 'iterations;
            };
            result.renders += rendered.len();
            let mut scored = Vec::new();
            for r in &rendered {
                let image = load_rgb(&r.path)?;
                let distance = objective.distance(&image).map_err(scoring)?;
                let phi = objective.whitened(&image).map_err(scoring)?;
                scored.push((distance, Array1::from(phi)));
            }
            for (c, (_, phi)) in candidates.iter().zip(&scored) {
                lin.secant_update(&u, c, phi, step * SECANT_MIN_MOVE);
            }
            tried.extend(dampings.iter().copied().zip(scored.iter().map(|s| s.0)));
            let (k, best) = scored
                .iter()
                .enumerate()
                .min_by(|a, b| a.1 .0.total_cmp(&b.1 .0))
                .map(|(k, s)| (k, s.0))
                .expect("one candidate per damping");
            if best < result.best_distance {
                std::fs::copy(&rendered[k].path, &best_image)
                    .map_err(|source| TwinError::Io { path: best_image.clone(), source })?;
                let largest_move =
                    candidates[k].iter().zip(&u).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
                u = candidates[k].clone();
                lin.phi = scored.swap_remove(k).1;
                result.best_distance = best;
                result.best_params = spec.physical_from_fractions(&u)?;
                accepted = Some((dampings[k], largest_move));
                break;
            }
        }
        result.iterations.push(Iteration {
            renders: result.renders,
            distance: result.best_distance,
            params: result.best_params.clone(),
            damping: accepted.map(|a| a.0),
            candidates: tried,
            largest_move: accepted.map_or(0.0, |a| a.1),
            finite_differences: lin.fresh,
            seed: lin.seed,
        });
        tracing::info!(
            distance = result.best_distance,
            renders = result.renders,
            accepted = accepted.is_some(),
            damping = accepted.map_or(f64::NAN, |a| a.0),
            finite_differences = lin.fresh,
            "refinement step"
        );
        bar.set_position(limits.progress(&result));
        bar.set_message(format!("Levenberg–Marquardt: distance {:.4}", result.best_distance));
        match (accepted, lin.fresh) {
            // Nothing better even on a fresh linearisation: converged at this setting's noise.
            (None, true) => {
                result.converged = true;
                break;
            }
            // The updated Jacobian led nowhere: linearise afresh where it stands.
            (None, false) => linear = None,
            (Some(_), _) => linear = Some(Linearisation { fresh: false, ..lin }),
        }
    }
    bar.finish_and_clear();
    // Between iterations as well as within one (the loop's own check).
    result.interrupted = tgv_runtime::interrupt::requested();
    Ok(result)
}

/// The most renders an iteration that linearises afresh takes with `n`
/// parameters: 2n + 2 finite differences, then its candidates and their
/// retries. No refinement iterates with fewer renders left.
pub fn fresh_iteration_renders(n: usize) -> usize {
    2 * n + 2 + (RETRIES + 1) * DAMPINGS.len()
}

/// φ and J = ∂φ/∂u at the current best point u: by finite differences when `fresh`, else carried on by
/// Broyden's rank-1 updates from every candidate rendered since, so that the
/// iterations after the first cost their candidates' renders only. Every
/// render it rests on has Cycles seed `seed`.
struct Linearisation {
    phi: Array1<f64>,
    jacobian: Array2<f64>,
    fresh: bool,
    seed: u64,
}

impl Linearisation {
    /// Broyden's update from the point `to`, rendered, whose features are
    /// `phi_to`: J += (Δφ − J Δu) Δuᵀ / ‖Δu‖², the least change to J that
    /// makes it agree with the secant. Moves shorter than `min_move` (largest
    /// coordinate) are skipped: there the secant is mostly noise.
    fn secant_update(&mut self, from: &[f64], to: &[f64], phi_to: &Array1<f64>, min_move: f64) {
        let du = Array1::from_iter(to.iter().zip(from).map(|(a, b)| a - b));
        if du.iter().fold(0.0f64, |m, d| m.max(d.abs())) < min_move {
            return;
        }
        let miss = phi_to - &self.phi - self.jacobian.dot(&du);
        let scale = 1.0 / du.dot(&du);
        for (mut row, m) in self.jacobian.rows_mut().into_iter().zip(&miss) {
            row.scaled_add(m * scale, &du);
        }
    }
}

/// The distance at `params` as the refinement scores a point: rendered with
/// seed 0, the first linearisation's.
pub fn distance_at(renderer: &Renderer, objective: &Objective, params: &Physical) -> Result<f64, TwinError> {
    let rendered = renderer.render(vec![RenderJob::new(params.clone(), "at0.png", 0)])?.remove(0);
    let scoring = |source: ObjectiveError| source.at(&rendered.path);
    objective.distance(&load_rgb(&rendered.path)?).map_err(scoring)
}

/// The points u + δ(μ) for each damping μ of `dampings`, with
/// δ = −(JᵀJ + μ λ_max I)⁻¹ Jᵀr scaled down to [`MAX_MOVE`] and the point
/// clipped to the box.
fn damped_steps(
    jacobian: &Array2<f64>,
    residual: &Array1<f64>,
    u: &[f64],
    dampings: &[f64],
) -> Vec<Vec<f64>> {
    let gradient = jacobian.t().dot(residual);
    let (values, vectors) = symmetric_eigen(&jacobian.t().dot(jacobian));
    let top = values.iter().copied().fold(f64::MIN_POSITIVE, f64::max);
    dampings
        .iter()
        .map(|&mu| {
            let mut delta = Array1::<f64>::zeros(u.len());
            for (k, &l) in values.iter().enumerate() {
                let v = vectors.column(k);
                delta.scaled_add(-v.dot(&gradient) / (l.max(0.0) + mu * top), &v);
            }
            let largest = delta.iter().fold(0.0f64, |m, d| m.max(d.abs()));
            let scale = if largest > MAX_MOVE { MAX_MOVE / largest } else { 1.0 };
            u.iter().zip(&delta).map(|(x, d)| (x + scale * d).clamp(0.0, 1.0)).collect()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{arr1, arr2};

    /// Gauss–Newton on a linear φ(u) = J u: the least-damped step lands on
    /// the minimum along the seen directions and leaves the unseen one alone.
    #[test]
    fn the_least_damped_step_solves_a_linear_model_and_keeps_unseen_directions() {
        // φ sees u0 strongly, u1 weakly, u2 not at all.
        let jacobian = arr2(&[[10.0, 0.0, 0.0], [0.0, 3.0, 0.0], [0.0, 0.0, 0.0]]);
        let (u, truth) = ([0.5, 0.5, 0.5], [0.6, 0.42, 0.9]);
        let residual = arr1(&[10.0 * (u[0] - truth[0]), 3.0 * (u[1] - truth[1]), 0.0]);
        let steps = damped_steps(&jacobian, &residual, &u, &DAMPINGS);
        let gauss_newton = &steps[0];
        assert!((gauss_newton[0] - 0.6).abs() < 1e-3, "{gauss_newton:?}");
        assert!((gauss_newton[1] - 0.42).abs() < 1e-3, "{gauss_newton:?}");
        assert_eq!(gauss_newton[2], 0.5, "a direction the view does not see must not move");
        // More damping, shorter steps along the weak direction.
        let moved = |s: &Vec<f64>| (s[1] - u[1]).abs();
        assert!(steps.windows(2).all(|w| moved(&w[1]) <= moved(&w[0])), "{steps:?}");
    }

    /// After Broyden's update J agrees with the secant it was given, keeps
    /// its action across it, and ignores a move too short to trust.
    #[test]
    fn a_secant_update_matches_the_secant_and_leaves_other_directions() {
        let mut lin = Linearisation {
            phi: arr1(&[0.0, 0.0]),
            jacobian: arr2(&[[1.0, 0.0], [0.0, 1.0]]),
            fresh: true,
            seed: 0,
        };
        // The truth is φ = [[2, 0], [1, 1]] u; the move is along u0.
        lin.secant_update(&[0.5, 0.5], &[0.6, 0.5], &arr1(&[0.2, 0.1]), 0.01);
        assert!((lin.jacobian[[0, 0]] - 2.0).abs() < 1e-12 && (lin.jacobian[[1, 0]] - 1.0).abs() < 1e-12);
        assert_eq!(
            lin.jacobian.column(1),
            arr1(&[0.0, 1.0]),
            "a direction the move did not take keeps its slope"
        );
        let before = lin.jacobian.clone();
        lin.secant_update(&[0.5, 0.5], &[0.5, 0.505], &arr1(&[9.0, 9.0]), 0.01);
        assert_eq!(lin.jacobian, before, "a move below the minimum must not update");
    }

    #[test]
    fn a_step_is_cut_to_the_largest_move_and_kept_in_the_box() {
        let jacobian = arr2(&[[1.0, 0.0], [0.0, 1.0]]);
        // The minimum is far outside the box along u0.
        let residual = arr1(&[-2.0, 0.1]);
        let steps = damped_steps(&jacobian, &residual, &[0.9, 0.5], &DAMPINGS);
        let s = &steps[0];
        assert_eq!(s[0], 1.0, "clipped to the box: {s:?}");
        // Scaled as a whole: u1 moves by MAX_MOVE × 0.1 / 2.
        assert!((s[1] - (0.5 - MAX_MOVE * 0.05)).abs() < 1e-6, "{s:?}");
    }
}
