//! A quadratic fitted to a search's noisy costs, and where it is lowest.
//!
//! Why: one render's noise is as large as the differences that tell the
//! truth from its neighbours (BENCHMARKS, "Fresh seeds"), so the lowest cost
//! of a search is its luckiest draw, and CMA-ES's mean wanders by its step.
//! A least-squares quadratic over a few hundred points near the end of the
//! search averages every one of their noises: its minimum locates the
//! expected cost's minimum more precisely than any one point.

use ndarray::{Array1, Array2};

use crate::math::symmetric_eigen;

/// The minimum is looked for within this many standard deviations of the
/// points along each axis: a quadratic is trusted where it was fitted.
const TRUST: f64 = 1.5;
/// Curvatures below this fraction of the largest are flat: the minimum does
/// not move along them (a flat direction's minimum is where the noise put it).
const FLAT: f64 = 1e-3;

/// The quadratic's coefficients per point: 1, each coordinate, each product
/// of two (i ≤ j).
fn features(z: &[f64]) -> Vec<f64> {
    let n = z.len();
    let mut f = Vec::with_capacity(1 + n + n * (n + 1) / 2);
    f.push(1.0);
    f.extend_from_slice(z);
    for i in 0..n {
        for j in i..n {
            f.push(z[i] * z[j]);
        }
    }
    f
}

/// How many points a quadratic in `n` dimensions has coefficients.
pub fn coefficients(n: usize) -> usize {
    1 + n + n * (n + 1) / 2
}

/// The minimum of the least-squares quadratic through `points` and their
/// `costs`, within [`TRUST`] standard deviations of the points' centroid per
/// axis, and within the box [-1, 1]^n. None when there are fewer than twice
/// as many points as coefficients, when a coordinate does not vary, or when
/// the fit has no positive curvature at all.
pub fn quadratic_minimum(points: &[Vec<f64>], costs: &[f64]) -> Option<Vec<f64>> {
    let n = points.first()?.len();
    let m = points.len();
    if m < 2 * coefficients(n) || costs.len() != m {
        return None;
    }
    // Standardised coordinates, so that the normal equations are well scaled.
    let centre: Vec<f64> = (0..n).map(|i| points.iter().map(|p| p[i]).sum::<f64>() / m as f64).collect();
    let spread: Vec<f64> = (0..n)
        .map(|i| (points.iter().map(|p| (p[i] - centre[i]).powi(2)).sum::<f64>() / m as f64).sqrt())
        .collect();
    if spread.iter().any(|&s| s <= 1e-12) {
        return None;
    }
    let k = coefficients(n);
    let mut normal = Array2::<f64>::zeros((k, k));
    let mut rhs = Array1::<f64>::zeros(k);
    for (p, &c) in points.iter().zip(costs) {
        let z: Vec<f64> = (0..n).map(|i| (p[i] - centre[i]) / spread[i]).collect();
        let f = Array1::from(features(&z));
        for a in 0..k {
            rhs[a] += f[a] * c;
            for b in 0..k {
                normal[[a, b]] += f[a] * f[b];
            }
        }
    }
    let beta = pseudo_solve(&normal, &rhs);
    // f(z) = β₀ + gᵀz + ½ zᵀHz.
    let g = Array1::from(beta.as_slice().expect("contiguous")[1..=n].to_vec());
    let mut h = Array2::<f64>::zeros((n, n));
    let mut idx = 1 + n;
    for i in 0..n {
        for j in i..n {
            if i == j {
                h[[i, i]] = 2.0 * beta[idx];
            } else {
                (h[[i, j]], h[[j, i]]) = (beta[idx], beta[idx]);
            }
            idx += 1;
        }
    }
    let (curvatures, axes) = symmetric_eigen(&h);
    let largest = curvatures.iter().copied().fold(0.0, f64::max);
    if largest <= 0.0 {
        return None;
    }
    // Newton's step along the curved axes; none along flat or concave ones.
    let along = axes.t().dot(&g);
    let steps =
        Array1::from_iter(
            curvatures.iter().zip(&along).map(|(&l, &a)| if l > FLAT * largest { -a / l } else { 0.0 }),
        );
    let mut z = axes.dot(&steps);
    let reach = z.iter().fold(0.0_f64, |r, v| r.max(v.abs()));
    if reach > TRUST {
        z *= TRUST / reach;
    }
    Some((0..n).map(|i| (centre[i] + spread[i] * z[i]).clamp(-1.0, 1.0)).collect())
}

/// x = A⁺ b for a symmetric positive semi-definite A, its near-null
/// directions dropped.
fn pseudo_solve(a: &Array2<f64>, b: &Array1<f64>) -> Array1<f64> {
    let (values, vectors) = symmetric_eigen(a);
    let largest = values.iter().copied().fold(0.0, f64::max);
    let projected = vectors.t().dot(b);
    let scaled =
        Array1::from_iter(
            values.iter().zip(&projected).map(|(&v, &p)| if v > 1e-12 * largest { p / v } else { 0.0 }),
        );
    vectors.dot(&scaled)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    #[test]
    fn an_exact_quadratic_is_recovered_to_its_minimum() {
        let centre = [0.2, -0.3, 0.1];
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let points: Vec<Vec<f64>> =
            (0..40).map(|_| (0..3).map(|_| rng.random_range(-0.5..0.5)).collect()).collect();
        // An ellipsoid with a cross term.
        let f = |x: &[f64]| {
            let d: Vec<f64> = x.iter().zip(&centre).map(|(a, c)| a - c).collect();
            d[0] * d[0] + 4.0 * d[1] * d[1] + 0.5 * d[2] * d[2] + d[0] * d[1] + 1.0
        };
        let costs: Vec<f64> = points.iter().map(|p| f(p)).collect();
        let found = quadratic_minimum(&points, &costs).unwrap();
        for (a, b) in found.iter().zip(&centre) {
            assert!((a - b).abs() < 1e-9, "{found:?}");
        }
    }

    #[test]
    fn a_flat_direction_stays_where_the_points_are() {
        // The cost does not depend on x₁: its minimum there is the points' centroid.
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let points: Vec<Vec<f64>> =
            (0..30).map(|_| vec![rng.random_range(-0.5..0.5), rng.random_range(0.2..0.6)]).collect();
        let costs: Vec<f64> = points.iter().map(|p| (p[0] - 0.1).powi(2)).collect();
        let found = quadratic_minimum(&points, &costs).unwrap();
        let centroid = points.iter().map(|p| p[1]).sum::<f64>() / points.len() as f64;
        assert!((found[0] - 0.1).abs() < 1e-9 && (found[1] - centroid).abs() < 1e-9, "{found:?}");
    }

    #[test]
    fn the_minimum_stays_within_the_points_spread() {
        // A slope and no curvature but a faint one: the model's minimum lies
        // far outside, where it was never fitted.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let points: Vec<Vec<f64>> = (0..30).map(|_| vec![rng.random_range(-0.1..0.1)]).collect();
        let costs: Vec<f64> = points.iter().map(|p| p[0] + 0.01 * p[0] * p[0]).collect();
        let found = quadratic_minimum(&points, &costs).unwrap();
        let sd = (points.iter().map(|p| p[0] * p[0]).sum::<f64>() / 30.0).sqrt();
        assert!(found[0] < 0.0 && found[0].abs() <= TRUST * sd + 0.02, "{found:?}, sd {sd}");
    }

    #[test]
    fn too_few_points_or_no_curvature_give_none() {
        let points = vec![vec![0.0, 0.1], vec![0.2, 0.3]];
        assert_eq!(quadratic_minimum(&points, &[1.0, 2.0]), None);
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let points: Vec<Vec<f64>> = (0..30).map(|_| vec![rng.sample::<f64, _>(StandardNormal)]).collect();
        let concave: Vec<f64> = points.iter().map(|p| -p[0] * p[0]).collect();
        assert_eq!(quadratic_minimum(&points, &concave), None);
    }
}
