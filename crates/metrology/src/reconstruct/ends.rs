//! Where a noisy surface ends along the axis: the Z-lock's end heights.
//!
//! Noise σ blurs the end: a surface sampled at λ points per µm of height
//! leaks λσ/√(2π) points past it, and the quantile with that many points
//! beyond is unbiased for such a uniform sampling. Scans are not always
//! uniform: the paper's synthetic clouds put a ring of 360 points exactly at
//! each end (the slicing track and the top-ring repair), and a real scan adds
//! the substrate's face around the rim. Half of such a ring leaks past the
//! end, and the quantile then lands 0.6–1.3 σ outside it (0.28 µm at σ =
//! 0.5 µm, 0.13 µm at σ = 0.1). So the end is fitted instead: heights near it
//! are a Poisson process of intensity λ·Φ((h − z₀)/σ) (the uniform flank)
//! plus m·φ((h − z₀)/σ)/σ (a ring of m points at the end, m ≥ 0), and z₀ is
//! its maximum-likelihood value on counts in bins of σ/8.
//!
//! To first order a ring of m points at z₀ looks like a flank starting m/λ
//! lower: where m/λ is below σ the two cannot be told apart, and the fit
//! takes the middle. Measured over 20 clouds at σ = 0.5 µm (`BENCHMARKS.md`):
//! with the ring, −0.01 ± 0.07 µm (the quantile: −0.31 ± 0.02); without it,
//! +0.07 ± 0.09 µm (the quantile: −0.01 ± 0.02). Choosing between the two
//! models by a likelihood-ratio test gave a bimodal estimate (± 0.14 µm with
//! the ring). The bootstrap's u carries this spread, but not the bias: so the
//! end is also fitted as a flank alone, and where the likelihood ratio does
//! not show a ring the distance between the two fits is the end's ambiguity,
//! which the uncertainty adds (`uncertainty::summarise`).

use super::linalg::{golden_section, normal_cdf, normal_pdf};

/// Below this noise σ (µm) the end is its extreme point: nothing to fit.
const MIN_SIGMA: f64 = 1e-3;
/// Fewer points than this leaking past the end carry too little to fit.
const MIN_LEAK: f64 = 3.0;
/// The flank's density is counted over this length past the blur, µm.
const FLANK_WINDOW: f64 = 3.0;
/// Bins per σ of the fitted counts.
const BINS_PER_SIGMA: f64 = 8.0;
/// A ring at the end is evident when 2 ln(likelihood ratio) of the fits
/// with and without it exceeds this. Without a ring that happens with
/// probability 0.7 % (half a χ² of one degree of freedom); the paper's
/// 360-point rings give 12–24 at σ = 0.5 µm and ≥ 48 below, clouds without
/// rings ≤ 2 (4 seeds each, λ = 740 points/µm).
const RING_EVIDENCE: f64 = 6.0;

/// A fitted end (µm) and how far the fit without a ring lies from it where
/// the counts do not show whether there is one (0 where they do).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EndFit {
    pub z: f64,
    pub ambiguity: f64,
}

/// The lower end of the heights `sorted` (ascending, the ones near that end),
/// from the quantile `guess` and the noise `sigma`. For the upper end pass the
/// negated heights.
pub fn fit_lower_end(sorted: &[f64], guess: f64, sigma: f64) -> EndFit {
    // The flank's density just past the blur: the area density changes along
    // the via, and 2 % off over the fitted window would pass for a ring.
    let flank_from = guess + 5.0 * sigma;
    let in_flank = sorted.partition_point(|&h| h < flank_from + FLANK_WINDOW)
        - sorted.partition_point(|&h| h < flank_from);
    let lambda = in_flank as f64 / FLANK_WINDOW;
    if sigma < MIN_SIGMA || lambda * sigma < MIN_LEAK {
        return EndFit { z: guess, ambiguity: 0.0 };
    }
    let (from, to) = (guess - 6.0 * sigma, guess + 8.0 * sigma);
    let width = sigma / BINS_PER_SIGMA;
    let bins = ((to - from) / width).ceil() as usize;
    let mut counts = vec![0.0; bins];
    let first = sorted.partition_point(|&h| h < from);
    for &h in sorted[first..].iter().take_while(|&&h| h < to) {
        counts[(((h - from) / width) as usize).min(bins - 1)] += 1.0;
    }
    let centres: Vec<f64> = (0..bins).map(|j| from + (j as f64 + 0.5) * width).collect();
    // −log L at z0, with the ring's size fitted or without a ring.
    let neg_log_likelihood = |z0: f64, with_ring: bool| {
        let flank: Vec<f64> =
            centres.iter().map(|&t| width * lambda * normal_cdf((t - z0) / sigma)).collect();
        let ring: Vec<f64> = centres.iter().map(|&t| width * normal_pdf((t - z0) / sigma) / sigma).collect();
        let m = if with_ring { ring_size(&counts, &flank, &ring) } else { 0.0 };
        counts
            .iter()
            .zip(flank.iter().zip(&ring))
            .map(|(&c, (&f, &g))| {
                let e = (f + m * g).max(1e-300);
                e - c * e.ln()
            })
            .sum::<f64>()
    };
    let best = |with_ring: bool| {
        let z = golden_section(
            |z0| neg_log_likelihood(z0, with_ring),
            guess - 3.0 * sigma,
            guess + 3.0 * sigma,
            1e-3 * sigma,
        );
        (z, neg_log_likelihood(z, with_ring))
    };
    let ((z, ring_nll), (flank_z, flank_nll)) = (best(true), best(false));
    let ring_seen = 2.0 * (flank_nll - ring_nll) > RING_EVIDENCE;
    EndFit { z, ambiguity: if ring_seen { 0.0 } else { (z - flank_z).abs() } }
}

/// The ring's size m ≥ 0 that maximises the likelihood for the given flank
/// and ring shapes per bin: the root of the score Σ c·g/(f + m g) − Σ g,
/// which falls with m, by bisection.
fn ring_size(counts: &[f64], flank: &[f64], ring: &[f64]) -> f64 {
    let total: f64 = ring.iter().sum();
    let score = |m: f64| {
        counts
            .iter()
            .zip(flank.iter().zip(ring))
            .map(|(&c, (&f, &g))| c * g / (f + m * g).max(1e-300))
            .sum::<f64>()
            - total
    };
    if score(0.0) <= 0.0 {
        return 0.0;
    }
    let (mut lo, mut hi) = (0.0, counts.iter().sum::<f64>().max(1.0));
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if score(mid) > 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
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
        // Without a ring the fit takes part of the flank's blur for one and
        // lands inside the end (the module's note): by at most 0.3 σ.
        for (ring, sigma, tolerance) in
            [(0, 0.1, 0.3), (0, 0.5, 0.3), (360, 0.1, 0.1), (360, 0.5, 0.1), (2000, 0.3, 0.1)]
        {
            let mean: f64 = (0..8)
                .map(|seed| {
                    let hs = end(950.0, ring, sigma, seed);
                    // A guess off by 1.3 σ, as the quantile is beside a ring.
                    fit_lower_end(&hs, -1.3 * sigma, sigma).z
                })
                .sum::<f64>()
                / 8.0;
            assert!(mean.abs() < tolerance * sigma, "ring {ring}, σ {sigma}: end at {mean}");
        }
    }

    #[test]
    fn without_noise_the_guess_stands() {
        assert_eq!(fit_lower_end(&[0.0, 0.1, 0.2], 0.0, 0.0), EndFit { z: 0.0, ambiguity: 0.0 });
    }

    #[test]
    fn an_end_without_a_ring_carries_the_distance_to_the_flank_alone() {
        for sigma in [0.1, 0.25, 0.5] {
            for seed in 0..4 {
                let with_ring = fit_lower_end(&end(740.0, 360, sigma, seed), -1.3 * sigma, sigma);
                assert_eq!(with_ring.ambiguity, 0.0, "σ {sigma}, seed {seed}: the ring is evident");
                let without = fit_lower_end(&end(740.0, 0, sigma, seed), 0.0, sigma);
                // The flank alone lands on the true end (0), within its own
                // noise (0.1 σ): the ambiguity reaches there.
                assert!(
                    without.z.abs() <= without.ambiguity + 0.15 * sigma,
                    "σ {sigma}, seed {seed}: {without:?}"
                );
            }
        }
    }
}
