//! Finite differences of an objective's whitened features φ with respect to
//! the parameters in fractions of their ranges: the Jacobian that both the
//! identifiability analysis (`tgv-twin sensitivity`) and the refinement of a
//! search's best ([`crate::refine`]) rest on. One set of renders serves every
//! reward: the base twice (Cycles seeds s and s + 1: the noise floor), then
//! u ∓ step in each parameter with seed s (common random numbers, so that the
//! differences carry the parameter and not the noise).

use ndarray::Array2;

use super::objective::{Objective, ObjectiveError};
use tgv_render::{load_rgb, Physical, RenderJob, Renderer, TwinError};

/// The renders around one point, and where each was made.
pub struct FiniteDifferences {
    /// Each render's parameters as fractions of the ranges, in [`design`]'s order.
    pub points: Vec<Vec<f64>>,
    /// The base's and every difference's Cycles seed (the base's second render has the next).
    pub seed: u64,
    pub images: Vec<image::RgbImage>,
}

/// The parameter fractions of each finite-difference render and its seed:
/// the base twice (seeds `seed` and `seed` + 1), then u ∓ step in each
/// parameter with `seed`, clipped to [0, 1].
fn design(base: &[f64], step: f64, seed: u64) -> Vec<(Vec<f64>, u64)> {
    let mut points = vec![(base.to_vec(), seed), (base.to_vec(), seed + 1)];
    for i in 0..base.len() {
        for sign in [-1.0, 1.0] {
            let mut u = base.to_vec();
            u[i] = (u[i] + sign * step).clamp(0.0, 1.0);
            points.push((u, seed));
        }
    }
    points
}

impl FiniteDifferences {
    /// Renders the 2n + 2 points around `at` (`step` a fraction of each
    /// range), with Cycles seeds `seed` and `seed` + 1 ([`design`]).
    pub fn around(renderer: &Renderer, at: &Physical, step: f64, seed: u64) -> Result<Self, TwinError> {
        let spec = renderer.scene();
        let base = spec.fractions_from_physical(at)?;
        let design = design(&base, step, seed);
        let jobs = design
            .iter()
            .enumerate()
            .map(|(k, (u, seed))| {
                Ok(RenderJob::new(spec.physical_from_fractions(u)?, format!("fd{k:03}.png"), *seed))
            })
            .collect::<Result<Vec<_>, TwinError>>()?;
        let bar = tgv_runtime::progress::bar(jobs.len() as u64, "renders");
        bar.set_message("finite differences");
        let rendered = renderer.render(jobs)?;
        bar.finish_and_clear();
        let images = rendered.iter().map(|r| load_rgb(&r.path)).collect::<Result<_, _>>()?;
        Ok(Self { points: design.into_iter().map(|(u, _)| u).collect(), seed, images })
    }

    /// The number of renders made.
    pub fn renders(&self) -> usize {
        self.images.len()
    }

    /// The base point's render at [`Self::seed`].
    pub fn base(&self) -> &image::RgbImage {
        &self.images[0]
    }

    /// The base's render with the other seed: its distance to the base is the noise floor.
    pub fn base_other_seed(&self) -> &image::RgbImage {
        &self.images[1]
    }

    /// φ at the base and J = ∂φ/∂u (features × parameters), by
    /// central differences (one-sided where the step met the box).
    pub fn linearise(&self, objective: &Objective) -> Result<(Vec<f64>, Array2<f64>), ObjectiveError> {
        let mut phi: Vec<Vec<f64>> =
            self.images.iter().map(|i| objective.whitened(i)).collect::<Result<_, _>>()?;
        let n = self.points[0].len();
        let mut jacobian = Array2::zeros((phi[0].len(), n));
        for i in 0..n {
            let (minus, plus) = (2 + 2 * i, 3 + 2 * i);
            let du = self.points[plus][i] - self.points[minus][i];
            for (r, (p, m)) in phi[plus].iter().zip(&phi[minus]).enumerate() {
                jacobian[[r, i]] = (p - m) / du;
            }
        }
        Ok((phi.swap_remove(0), jacobian))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The base twice at two seeds (the noise floor), every difference at the
    /// base's seed (common random numbers), clipped to the box.
    #[test]
    fn the_design_pairs_the_base_seeds_and_shares_one_with_the_differences() {
        let points = design(&[0.5, 0.98], 0.05, 6);
        let seeds: Vec<u64> = points.iter().map(|p| p.1).collect();
        assert_eq!(seeds, [6, 7, 6, 6, 6, 6]);
        assert_eq!(points[0].0, points[1].0);
        assert_eq!(points[2].0, [0.45, 0.98]);
        assert_eq!(points[5].0, [0.5, 1.0], "clipped to the box");
    }
}
