//! The few dense linear-algebra pieces reconstruction needs: 3-vectors,
//! small least squares, golden-section search. The eigensolver, median and
//! MAD are the crate's shared ones (`crate::math`), re-exported here.

pub use crate::math::{mad_sigma, median, symmetric_eigen3 as symmetric_eigen};

pub type V3 = [f64; 3];

/// The distance of (x, y) from the origin. Not `f64::hypot`: these are µm,
/// far from overflow, and hypot's care costs ten times as much in the loops
/// over every point.
pub fn radius(x: f64, y: f64) -> f64 {
    (x * x + y * y).sqrt()
}

pub fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

pub fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

pub fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub fn cross(a: V3, b: V3) -> V3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

pub fn norm(a: V3) -> f64 {
    dot(a, a).sqrt()
}

pub fn normalize(a: V3) -> V3 {
    scale(a, 1.0 / norm(a))
}

/// Solves the n × n system `a x = b` by Gaussian elimination with partial
/// pivoting; `None` when it is singular.
pub fn solve<const N: usize>(mut a: [[f64; N]; N], mut b: [f64; N]) -> Option<[f64; N]> {
    for col in 0..N {
        let pivot = (col..N).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        if a[pivot][col].abs() < 1e-300 {
            return None;
        }
        a.swap(col, pivot);
        b.swap(col, pivot);
        for row in col + 1..N {
            let f = a[row][col] / a[col][col];
            let pivot_row = a[col];
            for (x, p) in a[row][col..].iter_mut().zip(&pivot_row[col..]) {
                *x -= f * p;
            }
            b[row] -= f * b[col];
        }
    }
    let mut x = [0.0; N];
    for row in (0..N).rev() {
        let s: f64 = (row + 1..N).map(|k| a[row][k] * x[k]).sum();
        x[row] = (b[row] - s) / a[row][row];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// Weighted linear least squares: rows of the design `phi` with targets `y`
/// and weights `w`, through the normal equations (N is small here).
pub fn least_squares<const N: usize>(rows: impl Iterator<Item = ([f64; N], f64, f64)>) -> Option<[f64; N]> {
    let mut ata = [[0.0; N]; N];
    let mut atb = [0.0; N];
    for (phi, y, w) in rows {
        for i in 0..N {
            atb[i] += w * phi[i] * y;
            for j in 0..N {
                ata[i][j] += w * phi[i] * phi[j];
            }
        }
    }
    solve(ata, atb)
}

/// Minimises a unimodal function on [lo, hi] by golden-section search.
pub fn golden_section(f: impl Fn(f64) -> f64, mut lo: f64, mut hi: f64, tol: f64) -> f64 {
    let g = (5f64.sqrt() - 1.0) / 2.0;
    let mut x1 = hi - g * (hi - lo);
    let mut x2 = lo + g * (hi - lo);
    let (mut f1, mut f2) = (f(x1), f(x2));
    while hi - lo > tol {
        if f1 <= f2 {
            hi = x2;
            x2 = x1;
            f2 = f1;
            x1 = hi - g * (hi - lo);
            f1 = f(x1);
        } else {
            lo = x1;
            x1 = x2;
            f1 = f2;
            x2 = lo + g * (hi - lo);
            f2 = f(x2);
        }
    }
    0.5 * (lo + hi)
}

/// The standard normal density.
pub fn normal_pdf(x: f64) -> f64 {
    (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt()
}

/// The standard normal CDF, Φ(x), to a relative 1.2e-7 in both tails (the
/// Chebyshev fit of erfc in Numerical Recipes' `erfcc`): an end's fit divides
/// by Φ far in its tail, where an absolute 1e-7 would be all of it.
pub fn normal_cdf(x: f64) -> f64 {
    let z = x.abs() / std::f64::consts::SQRT_2;
    let t = 1.0 / (1.0 + 0.5 * z);
    let poly = -z * z - 1.265_512_23
        + t * (1.000_023_68
            + t * (0.374_091_96
                + t * (0.096_784_18
                    + t * (-0.186_288_06
                        + t * (0.278_868_07
                            + t * (-1.135_203_98
                                + t * (1.488_515_87 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let erfc = t * poly.exp();
    if x >= 0.0 {
        1.0 - 0.5 * erfc
    } else {
        0.5 * erfc
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eigen_of_a_rotated_diagonal_matrix() {
        // R diag(1, 4, 9) Rᵀ for a rotation about (1, 1, 1).
        let axis = normalize([1.0, 1.0, 1.0]);
        let (s, c) = 0.7f64.sin_cos();
        let k = [[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]];
        let mut r = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                let kk: f64 = (0..3).map(|m| k[i][m] * k[m][j]).sum();
                r[i][j] = if i == j { 1.0 } else { 0.0 } + s * k[i][j] + (1.0 - c) * kk;
            }
        }
        let d = [1.0, 4.0, 9.0];
        let mut m = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = (0..3).map(|t| r[i][t] * d[t] * r[j][t]).sum();
            }
        }
        let (values, vectors) = symmetric_eigen(m);
        for t in 0..3 {
            assert!((values[t] - d[t]).abs() < 1e-12);
            let col = [r[0][t], r[1][t], r[2][t]];
            assert!((dot(col, vectors[t]).abs() - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn least_squares_recovers_a_quadratic() {
        let rows = (0..20).map(|i| {
            let x = i as f64 * 0.3;
            ([1.0, x, x * x], 2.0 - 0.5 * x + 0.25 * x * x, 1.0)
        });
        let c = least_squares(rows).unwrap();
        assert!((c[0] - 2.0).abs() < 1e-10 && (c[1] + 0.5).abs() < 1e-10 && (c[2] - 0.25).abs() < 1e-10);
    }

    #[test]
    fn golden_section_finds_a_minimum() {
        let x = golden_section(|x| (x - 1.234).powi(2), -5.0, 5.0, 1e-10);
        assert!((x - 1.234).abs() < 1e-8);
    }
}
