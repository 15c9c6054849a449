//! Where a surface ends along the axis: the Z-lock's end heights.
//!
//! The heights near an end are a Poisson process: a flank (its level and
//! slope fitted, since the area per µm changes along a via) blurred by the
//! end's own spread s along the axis, plus m ≥ 0 points at the end (a ring:
//! the paper's clouds put 360 there; a real scan may add the substrate's face
//! around the rim), plus the strays' density beyond it. z₀ is the
//! maximum-likelihood end on counts binned finely, each bin's expectation
//! integrated exactly.
//!
//! s is the wall's noise σ where the points agree (isotropic noise), else it
//! is fitted: a cut end under a noisy wall has none, and noise along the axis
//! blurs the end more than the wall. Borrowing the wall's σ put cut ends
//! about 1.2 σ inside (issue 47).
//!
//! To first order a ring of m points at z₀ looks like a flank starting m/λ
//! lower: where m/λ is below s the two cannot be told apart. The end is
//! therefore also fitted as a flank alone, and where the likelihood ratio
//! does not show a ring the end is the middle of the two fits and half their
//! distance is its ambiguity, which the uncertainty carries
//! (`uncertainty`, "end model").

use super::linalg::{self, golden_section, normal_cdf, normal_pdf};

/// Below this noise σ (µm) the end is its extreme point: nothing to fit.
const MIN_SIGMA: f64 = 1e-3;
/// Fewer points than this per µm of flank carry too little to fit.
const MIN_DENSITY: f64 = 3.0;
/// The end's own spread along the axis is fitted from this, µm (a cut end,
/// whose points stop at it) ...
const MIN_SPREAD: f64 = 0.01;
/// ... up to `SPREAD_OVER_WALL` × the wall's noise σ, or `MIN_MAX_SPREAD` µm:
/// noise along the axis can blur the ends while the wall stays sharp.
const SPREAD_OVER_WALL: f64 = 3.0;
const MIN_MAX_SPREAD: f64 = 2.0;
/// The spreads tried on the first pass, before the best is refined.
const SPREAD_STEPS: usize = 14;
/// The fit's window reaches `REACH` × the largest spread past the guess, and
/// as far inside, where the flank's level and slope are fitted with the end
/// (the area density changes along the via).
const REACH: f64 = 6.0;
/// Bins per largest spread of the fitted counts; each bin's expectation is
/// integrated exactly, so a spread below a bin is still resolved.
const BINS_PER_SPREAD: f64 = 100.0;
/// A ring at the end is evident when 2 ln(likelihood ratio) of the fits
/// with and without it exceeds this. Without a ring that happens with
/// probability 0.7 % (half a χ² of one degree of freedom); the paper's
/// 360-point rings give 12–24 at σ = 0.5 µm and ≥ 48 below, clouds without
/// rings ≤ 2 (4 seeds each, λ = 740 points/µm).
const RING_EVIDENCE: f64 = 6.0;

/// How far past an end (µm) the points must reach for its fit, at wall noise σ.
pub fn reach_beyond(sigma: f64) -> f64 {
    REACH * max_spread(sigma) + 1.0
}

fn max_spread(sigma: f64) -> f64 {
    (SPREAD_OVER_WALL * sigma).max(MIN_MAX_SPREAD)
}

/// A fitted end (µm); how far the fit without a ring lies from it where
/// the counts do not show whether there is one (0 where they do); and the
/// end's own spread along the axis that the fit found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EndFit {
    pub z: f64,
    pub ambiguity: f64,
    pub spread: f64,
}

/// The heights near an end, binned, and the strays' density there (per µm),
/// which the fit holds fixed.
struct EndCounts {
    edges: Vec<f64>,
    counts: Vec<f64>,
    background: f64,
    /// The end is sought within `search` + 4 spreads of `guess`.
    guess: f64,
    search: f64,
}

/// ∫Φ and ∫∫Φ in the blur's units: the blurred flank's level and slope terms.
fn flank_integrals(u: f64) -> (f64, f64) {
    let (cdf, pdf) = (normal_cdf(u), normal_pdf(u));
    (u * cdf + pdf, 0.5 * ((u * u + 1.0) * cdf + u * pdf))
}

/// Newton steps on the linear intensities (flank level, flank slope, ring).
const NEWTON_STEPS: usize = 12;

impl EndCounts {
    /// −log L for an end at `z0` of spread `s`: the flank λ(t) = L + K (t − z0)
    /// beyond it, blurred by `s`, plus (`with_ring`) m points at it, plus the
    /// strays. L, K and m ≥ 0 enter the expected counts linearly, so for each
    /// (z0, s) their maximum likelihood is found by Newton's method (the
    /// Poisson likelihood is concave in them).
    fn neg_log_likelihood(&self, z0: f64, s: f64, with_ring: bool) -> f64 {
        let at = |t: f64| {
            let u = (t - z0) / s;
            let (g1, g2) = flank_integrals(u);
            [s * g1, s * s * g2, normal_cdf(u), t]
        };
        let ends: Vec<[f64; 4]> = self.edges.iter().map(|&t| at(t)).collect();
        // Per bin: the counts per unit level, slope and ring, and the strays'.
        // Each is an increasing function's rise over the bin: ≥ 0, which rounding
        // deep in the tail would not keep.
        let terms: Vec<[f64; 4]> =
            ends.windows(2).map(|w| [0, 1, 2, 3].map(|k| (w[1][k] - w[0][k]).max(0.0))).collect();
        let total: f64 = self.counts.iter().sum();
        let span = self.edges[self.edges.len() - 1] - self.edges[0];
        let mut theta = [total / span, 0.0, 0.0];
        let expected = |theta: &[f64; 3]| -> Vec<f64> {
            terms
                .iter()
                .map(|x| theta[0] * x[0] + theta[1] * x[1] + theta[2] * x[2] + self.background * x[3])
                .collect()
        };
        let nll = |e: &[f64]| -> f64 {
            // An intensity is nowhere negative, and nowhere zero where a point lies.
            if e.iter().zip(&self.counts).any(|(&e, &c)| e < 0.0 || (e == 0.0 && c > 0.0)) {
                return f64::INFINITY;
            }
            e.iter().zip(&self.counts).map(|(&e, &c)| e - if c > 0.0 { c * e.ln() } else { 0.0 }).sum()
        };
        let mut e = expected(&theta);
        let mut value = nll(&e);
        // The flank alone first; with a ring, from there.
        for dims in if with_ring { &[2, 3][..] } else { &[2][..] } {
            let dims = *dims;
            for _ in 0..NEWTON_STEPS {
                let (mut grad, mut hess) = ([0.0; 3], [[0.0; 3]; 3]);
                for ((x, &ei), &c) in terms.iter().zip(&e).zip(&self.counts) {
                    // An empty bin adds its expectation's gradient and nothing to the curvature.
                    let (ratio, curvature) = if c > 0.0 { (c / ei, c / (ei * ei)) } else { (0.0, 0.0) };
                    for j in 0..dims {
                        grad[j] += x[j] * (1.0 - ratio);
                        for k in 0..dims {
                            hess[j][k] += curvature * x[j] * x[k];
                        }
                    }
                }
                let step = match dims {
                    2 => linalg::solve(
                        [[hess[0][0], hess[0][1]], [hess[1][0], hess[1][1]]],
                        [grad[0], grad[1]],
                    )
                    .map(|s| [s[0], s[1], 0.0]),
                    _ => linalg::solve(hess, grad),
                };
                let Some(step) = step else { break };
                // Halve the step until the likelihood rises; the ring stays ≥ 0.
                let mut scale = 1.0;
                let mut moved = false;
                for _ in 0..20 {
                    let mut next = theta;
                    for j in 0..dims {
                        next[j] -= scale * step[j];
                    }
                    next[2] = next[2].max(0.0);
                    let e_next = expected(&next);
                    let v = nll(&e_next);
                    if v < value {
                        (theta, e, moved) = (next, e_next, value - v > 1e-9);
                        value = v;
                        break;
                    }
                    scale *= 0.5;
                }
                if !moved {
                    break;
                }
            }
        }
        value
    }

    /// The end at spread `s`: its z and −log L. It is sought within 4 s and
    /// `search` of the guess (the quantile guess lies within about 1.3 σ of a
    /// ringed end, and 3 s of an end blurred along the axis), where −log L
    /// has one minimum.
    fn best_z(&self, s: f64, with_ring: bool) -> (f64, f64) {
        let reach = 4.0 * s + self.search;
        let (lo, hi) = ((self.guess - reach).max(self.edges[0]), self.guess + reach);
        let z = golden_section(|z0| self.neg_log_likelihood(z0, s, with_ring), lo, hi, 2e-4);
        (z, self.neg_log_likelihood(z, s, with_ring))
    }

    /// The spread (and its end and −log L) that fits best, searched on a log
    /// grid from `MIN_SPREAD` to `top`, then refined between its neighbours.
    fn best_spread(&self, with_ring: bool, top: f64) -> (f64, f64, f64) {
        let ratio = (top / MIN_SPREAD).powf(1.0 / (SPREAD_STEPS - 1) as f64);
        let grid: Vec<f64> = (0..SPREAD_STEPS).map(|k| MIN_SPREAD * ratio.powi(k as i32)).collect();
        let fits: Vec<(f64, f64)> = grid.iter().map(|&s| self.best_z(s, with_ring)).collect();
        let k = (0..grid.len()).min_by(|&a, &b| fits[a].1.total_cmp(&fits[b].1)).expect("a grid");
        let (lo, hi) = (grid[k.saturating_sub(1)].ln(), grid[(k + 1).min(grid.len() - 1)].ln());
        let ln_s = golden_section(|ln_s| self.best_z(ln_s.exp(), with_ring).1, lo, hi, 0.02);
        let s = ln_s.exp();
        let (z, nll) = self.best_z(s, with_ring);
        if nll <= fits[k].1 {
            (s, z, nll)
        } else {
            (grid[k], fits[k].0, fits[k].1)
        }
    }
}

/// The two models' fits, each as (spread, z, −log L): with a ring at the end
/// and without.
#[derive(Debug, Clone, Copy)]
struct Fits {
    ring: (f64, f64, f64),
    flank: (f64, f64, f64),
}

impl Fits {
    fn best_nll(&self) -> f64 {
        self.ring.2.min(self.flank.2)
    }
}

impl EndCounts {
    /// The heights of `sorted` (none below `from`) within `reach` of `guess`,
    /// in bins of `width`, with the strays' density; None where the flank holds
    /// too few points to fit.
    fn gather(sorted: &[f64], from: f64, guess: f64, reach: f64, width: f64, search: f64) -> Option<Self> {
        let count =
            |a: f64, b: f64| (sorted.partition_point(|&h| h < b) - sorted.partition_point(|&h| h < a)) as f64;
        let (lo, hi) = ((guess - reach).max(from), guess + reach);
        // Strays beyond the end: what lies in the outer third of the window below.
        let stray_to = guess - 2.0 * reach / 3.0;
        let background = if stray_to > lo + 0.5 { count(lo, stray_to) / (stray_to - lo) } else { 0.0 };
        if count(guess, hi) / (hi - guess) < MIN_DENSITY {
            return None;
        }
        let bins = ((hi - lo) / width).ceil() as usize;
        let width = (hi - lo) / bins as f64;
        let edges: Vec<f64> = (0..=bins).map(|j| lo + j as f64 * width).collect();
        let mut counts = vec![0.0; bins];
        let first = sorted.partition_point(|&h| h < lo);
        for &h in sorted[first..].iter().take_while(|&&h| h < hi) {
            counts[(((h - lo) / width) as usize).min(bins - 1)] += 1.0;
        }
        Some(Self { edges, counts, background, guess, search })
    }

    /// Both models at spread `s`.
    fn fit_at(&self, s: f64) -> Fits {
        let at = |with_ring| {
            let (z, nll) = self.best_z(s, with_ring);
            (s, z, nll)
        };
        Fits { ring: at(true), flank: at(false) }
    }

    /// Both models, each at the spread up to `top` that fits it best.
    fn fit_free(&self, top: f64) -> Fits {
        Fits { ring: self.best_spread(true, top), flank: self.best_spread(false, top) }
    }
}

/// The mean spacing 1/λ of `sorted`'s heights over the 5 µm above `from` (0 if none).
fn mean_spacing(sorted: &[f64], from: f64) -> f64 {
    let near = sorted.partition_point(|&h| h < from + 5.0) - sorted.partition_point(|&h| h < from);
    if near > 0 {
        5.0 / near as f64
    } else {
        0.0
    }
}

/// The end's own spread is taken as the wall's noise σ (isotropic noise, the
/// paper's clouds) unless a free spread fits better by this much in 2 ln L:
/// a cut end, or noise along the axis.
const SPREAD_EVIDENCE: f64 = 6.0;
/// A spread below this many bins is refitted in bins this much finer.
const SHARP_BINS: f64 = 3.0;
const FINE: f64 = 10.0;

/// The lower end of the heights `sorted` (ascending, none below `from`, the
/// ones near that end), from the quantile `guess` and the wall's noise
/// `sigma`. The end's own spread along the axis is the wall's σ where the
/// points agree (isotropic noise), else fitted: a cut end has none, however
/// noisy the wall, and noise along the axis blurs the end more than the
/// wall. A spread sharper than the bins is refitted in finer ones. `spread`
/// given, it is held (the bootstrap's replicates hold the original's). For
/// the upper end pass the negated heights.
pub fn fit_lower_end(sorted: &[f64], from: f64, guess: f64, sigma: f64, spread: Option<f64>) -> EndFit {
    let at_guess = EndFit { z: guess, ambiguity: 0.0, spread: 0.0 };
    if sigma < MIN_SIGMA {
        // No noise: the end is at the extreme point if a ring sits there, and
        // one mean spacing 1/λ beyond it if the wall is sampled at random.
        let spacing = mean_spacing(sorted, guess);
        return EndFit { z: guess - 0.5 * spacing, ambiguity: 0.5 * spacing, spread: 0.0 };
    }
    let top = max_spread(sigma);
    let width = top / BINS_PER_SPREAD;
    let search = 2.0 * sigma + 0.05;
    let fits = match spread {
        // A replicate's window reaches as far as its held spread needs.
        Some(s) => {
            let reach = REACH * s.max(sigma).max(10.0 * width);
            let Some(end) = EndCounts::gather(sorted, from, guess, reach, width, search) else {
                return at_guess;
            };
            end.fit_at(s.max(MIN_SPREAD))
        }
        None => {
            let Some(end) = EndCounts::gather(sorted, from, guess, REACH * top, width, search) else {
                return at_guess;
            };
            let (at_wall, free) = (end.fit_at(sigma), end.fit_free(top));
            if 2.0 * (at_wall.best_nll() - free.best_nll()) > SPREAD_EVIDENCE {
                free
            } else {
                at_wall
            }
        }
    };
    let s = fits.ring.0;
    let spacing = mean_spacing(sorted, fits.ring.1);
    let sharp = s < SHARP_BINS * width;
    let fits = if sharp {
        // A cut end: its z again within a few coarse bins, in bins FINE × finer,
        // and finer than the points' spacing, lest a few neighbours in one bin
        // read as a ring.
        let fine = (width / FINE).min(0.1 * spacing);
        let reach = 20.0 * width;
        match EndCounts::gather(sorted, from, fits.ring.1, reach, fine, 2.0 * width) {
            Some(end) => end.fit_at(s.min(fine).max(MIN_SPREAD / FINE)),
            None => fits,
        }
    } else {
        fits
    };
    let ((s, ring_z, ring_nll), (_, flank_z, flank_nll)) = (fits.ring, fits.flank);
    if 2.0 * (flank_nll - ring_nll) > RING_EVIDENCE {
        return EndFit { z: ring_z, ambiguity: 0.0, spread: s };
    }
    if sharp && s < spacing {
        // A cut end and no ring: the likelihood puts the end at its first
        // point. A wall sampled at random stops on average one spacing 1/λ
        // short of its end (the gaps are exponential; 0.003 µm of height at
        // 250,000 points), a grid of rows from the end stops at it: as
        // without noise, the middle, and half a spacing is the ambiguity.
        let first = sorted[sorted.partition_point(|&h| h < flank_z - 3.0 * (s + spacing))..]
            .first()
            .copied()
            .unwrap_or(flank_z);
        return EndFit { z: first - 0.5 * spacing, ambiguity: 0.5 * spacing, spread: s };
    }
    // The counts cannot tell: the middle of the two, half their distance apart.
    EndFit { z: 0.5 * (ring_z + flank_z), ambiguity: 0.5 * (ring_z - flank_z).abs(), spread: s }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    /// A uniform flank from 0 with λ points per µm plus `ring` points at 0, blurred by σ.
    fn end(lambda: f64, ring: usize, sigma: f64, seed: u64) -> Vec<f64> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let noise = Normal::new(0.0, sigma).unwrap();
        let flank = (0..(lambda * 30.0) as usize).map(|i| i as f64 / lambda);
        let mut hs: Vec<f64> =
            flank.chain(std::iter::repeat_n(0.0, ring)).map(|h| h + noise.sample(&mut rng)).collect();
        hs.sort_unstable_by(f64::total_cmp);
        hs
    }

    #[test]
    fn the_end_is_found_with_a_ring_at_it_and_near_it_without() {
        // With its spread free, a ring within a spread of the end looks like
        // the flank starting lower: where the counts cannot tell, the fit's
        // ambiguity reaches the true end (0), which is what U adds.
        for (ring, sigma) in [(0, 0.1), (0, 0.5), (360, 0.1), (360, 0.5), (2000, 0.3)] {
            for seed in 0..8 {
                let hs = end(950.0, ring, sigma, seed);
                // A guess off by 1.3 σ, as the quantile is beside a ring.
                let fit = fit_lower_end(&hs, f64::NEG_INFINITY, -1.3 * sigma, sigma, None);
                assert!(
                    fit.z.abs() <= fit.ambiguity + 0.4 * sigma,
                    "ring {ring}, σ {sigma}, seed {seed}: {fit:?}"
                );
                assert!(
                    (fit.spread / sigma - 1.0).abs() < 0.4,
                    "ring {ring}, σ {sigma}, seed {seed}: {fit:?}"
                );
            }
        }
    }

    #[test]
    fn without_noise_the_end_lies_within_half_a_spacing_of_the_extreme_point() {
        // 3 points in 5 µm: a ring at 0, or the first of a random wall 1.67 µm past its end.
        let fit = fit_lower_end(&[0.0, 0.1, 0.2], 0.0, 0.0, 0.0, None);
        assert_eq!(fit, EndFit { z: -2.5 / 3.0, ambiguity: 2.5 / 3.0, spread: 0.0 });
    }

    #[test]
    fn a_large_ring_is_evident() {
        // 2,000 points at the end: the counts show it, and no ambiguity is added.
        for seed in 0..4 {
            let fit = fit_lower_end(&end(740.0, 2000, 0.3, seed), f64::NEG_INFINITY, -0.4, 0.3, None);
            assert_eq!(fit.ambiguity, 0.0, "seed {seed}: {fit:?}");
            assert!(fit.z.abs() < 0.2 * 0.3, "seed {seed}: {fit:?}");
        }
    }

    /// Heights of a flank from 0 (λ points per µm) blurred along the axis by
    /// `spread` alone, with `strays` per µm scattered over [-20, 0].
    fn cut_end(lambda: f64, spread: f64, strays: f64, seed: u64) -> Vec<f64> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let noise = Normal::new(0.0, spread.max(1e-12)).unwrap();
        let flank = (0..(lambda * 40.0) as usize).map(|i| i as f64 / lambda + noise.sample(&mut rng));
        let stray = (0..(strays * 20.0) as usize).map(|i| -20.0 + i as f64 / strays);
        let mut hs: Vec<f64> = flank.chain(stray).collect();
        hs.sort_unstable_by(f64::total_cmp);
        hs
    }

    #[test]
    fn a_cut_end_under_a_noisy_wall_is_found_where_its_points_stop() {
        // Noise across the wall only (σ 0.5 µm): the end has no spread of its
        // own, and borrowing the wall's put it 0.6 µm inside (issue 47).
        for seed in 0..4 {
            let hs = cut_end(540.0, 0.0, 0.0, seed);
            let fit = fit_lower_end(&hs, f64::NEG_INFINITY, 0.2, 0.5, None);
            // Within a bin of the fit (0.02 µm).
            assert!(fit.z.abs() < 0.02, "seed {seed}: {fit:?}");
            assert!(fit.spread < 0.05, "seed {seed}: {fit:?}");
        }
    }

    #[test]
    fn an_end_blurred_along_the_axis_more_than_the_wall_is_found_at_its_middle() {
        for (spread, strays) in [(0.5, 0.0), (1.0, 0.0), (1.0, 5.0)] {
            for seed in 0..4 {
                // The wall's σ (0.05) knows nothing of the axial blur; the guess
                // is the extreme quantile, 2–3 spreads out.
                let hs = cut_end(540.0, spread, strays, seed);
                let fit = fit_lower_end(&hs, -20.0, -2.5 * spread, 0.05, None);
                let close = fit.z.abs() <= fit.ambiguity + 0.1 * spread;
                assert!(close, "spread {spread}, strays {strays}, seed {seed}: {fit:?}");
                assert!((fit.spread / spread - 1.0).abs() < 0.25, "spread {spread}, seed {seed}: {fit:?}");
            }
        }
    }

    #[test]
    fn a_cut_end_sampled_at_random_lies_within_its_ambiguity() {
        // A wall sampled at random stops on average 1/λ short of its end; the
        // fit's first point alone put clean clouds' heights 0.005 µm short,
        // twice their U (issue 47).
        use rand::Rng;
        let lambda = 700.0;
        let seeds = 24;
        let mut mean = 0.0;
        for seed in 0..seeds {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let mut hs: Vec<f64> =
                (0..(lambda * 40.0) as usize).map(|_| rng.random_range(0.0..40.0)).collect();
            hs.sort_unstable_by(f64::total_cmp);
            let fit = fit_lower_end(&hs, f64::NEG_INFINITY, hs[0], 0.3, None);
            assert!((fit.ambiguity * lambda - 0.5).abs() < 0.1, "seed {seed}: {fit:?}");
            mean += fit.z / seeds as f64;
        }
        // Half a spacing off on average, as much as its ambiguity.
        assert!(
            (mean * lambda - 0.5).abs() < 0.3,
            "the end is {mean} µm off on average (1/λ = {})",
            1.0 / lambda
        );
    }

    #[test]
    fn a_held_spread_gives_the_same_end() {
        let hs = end(740.0, 0, 0.3, 1);
        let free = fit_lower_end(&hs, f64::NEG_INFINITY, 0.0, 0.3, None);
        let held = fit_lower_end(&hs, f64::NEG_INFINITY, 0.0, 0.3, Some(free.spread));
        // The replicate's window is narrower: the same end within its ambiguity.
        assert!((free.z - held.z).abs() < free.ambiguity.max(held.ambiguity) + 0.02, "{free:?} {held:?}");
    }
}
