//! The small shared numerics: one symmetric eigensolver (cyclic Jacobi), the
//! median and the MAD, connected components of a grid. Reconstruction (axis and normal fits), CMA-ES and the
//! bench all use these. Jacobi rather than nalgebra: the matrices are 3 × 3 or
//! 10 × 10, and one in-place routine over a slice serves both without
//! allocating in Model 1's per-point normal fits.

use ndarray::{Array1, Array2};

/// Sweeps before giving up (Jacobi converges quadratically: 5–10 suffice).
const MAX_SWEEPS: usize = 100;

/// Diagonalises the symmetric row-major n × n matrix `a` in place by cyclic
/// Jacobi rotations, accumulating the rotations into `v` (start it at the
/// identity): afterwards `a`'s diagonal holds the eigenvalues and `v`'s
/// columns the matching unit eigenvectors.
pub fn jacobi(a: &mut [f64], v: &mut [f64], n: usize) {
    assert!(a.len() == n * n && v.len() == n * n, "n × n matrices");
    for _ in 0..MAX_SWEEPS {
        let (mut off, mut diag) = (0.0, 0.0);
        for i in 0..n {
            diag += a[i * n + i].powi(2);
            for j in i + 1..n {
                off += a[i * n + j].powi(2);
            }
        }
        if off <= 1e-30 * diag.max(1e-300) {
            break;
        }
        for p in 0..n {
            for q in p + 1..n {
                rotate(a, v, n, p, q);
            }
        }
    }
}

/// The Jacobi rotation that zeroes a[p][q].
fn rotate(a: &mut [f64], v: &mut [f64], n: usize, p: usize, q: usize) {
    let apq = a[p * n + q];
    if apq == 0.0 {
        return;
    }
    let theta = (a[q * n + q] - a[p * n + p]) / (2.0 * apq);
    let t = if theta == 0.0 { 1.0 } else { theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt()) };
    let c = 1.0 / (t * t + 1.0).sqrt();
    let s = t * c;
    for k in 0..n {
        let (akp, akq) = (a[k * n + p], a[k * n + q]);
        a[k * n + p] = c * akp - s * akq;
        a[k * n + q] = s * akp + c * akq;
    }
    for k in 0..n {
        let (apk, aqk) = (a[p * n + k], a[q * n + k]);
        a[p * n + k] = c * apk - s * aqk;
        a[q * n + k] = s * apk + c * aqk;
    }
    for k in 0..n {
        let (vkp, vkq) = (v[k * n + p], v[k * n + q]);
        v[k * n + p] = c * vkp - s * vkq;
        v[k * n + q] = s * vkp + c * vkq;
    }
}

/// Eigenvalues and eigenvectors (columns) of a symmetric matrix, unsorted.
pub fn symmetric_eigen(m: &Array2<f64>) -> (Array1<f64>, Array2<f64>) {
    let n = m.nrows();
    let mut a = m.as_standard_layout().into_owned();
    let mut v = Array2::eye(n);
    jacobi(a.as_slice_mut().expect("standard layout"), v.as_slice_mut().expect("standard layout"), n);
    (a.diag().to_owned(), v)
}

/// Eigenvalues, ascending, and the unit eigenvectors (as rows) of a
/// symmetric 3 × 3 matrix.
pub fn symmetric_eigen3(m: [[f64; 3]; 3]) -> ([f64; 3], [[f64; 3]; 3]) {
    let mut a: [f64; 9] = std::array::from_fn(|k| m[k / 3][k % 3]);
    let mut v = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    jacobi(&mut a, &mut v, 3);
    let mut order = [0, 1, 2];
    order.sort_by(|&i, &j| a[i * 3 + i].total_cmp(&a[j * 3 + j]));
    (order.map(|i| a[i * 3 + i]), order.map(|i| [v[i], v[3 + i], v[6 + i]]))
}

/// The unit eigenvector of a symmetric 3 × 3 matrix's smallest eigenvalue:
/// a PCA normal. In closed form (the eigenvalues by the trigonometric
/// solution of the characteristic cubic, the vector as the longest cross
/// product of two rows of m − λI), a tenth of Jacobi's cost per patch; Jacobi
/// where the two smallest eigenvalues nearly coincide (no plane to speak of),
/// where the cross products lose their digits.
pub fn least_variance_direction(m: [[f64; 3]; 3]) -> [f64; 3] {
    let off = m[0][1].powi(2) + m[0][2].powi(2) + m[1][2].powi(2);
    let q = (m[0][0] + m[1][1] + m[2][2]) / 3.0;
    let spread =
        (((m[0][0] - q).powi(2) + (m[1][1] - q).powi(2) + (m[2][2] - q).powi(2) + 2.0 * off) / 6.0).sqrt();
    if spread > 0.0 && off > 0.0 {
        // B = (m − qI) / spread has eigenvalues 2 cos(φ + 2πk/3), det B = 2 cos 3φ.
        let b = |i: usize, j: usize| (m[i][j] - if i == j { q } else { 0.0 }) / spread;
        let det = b(0, 0) * (b(1, 1) * b(2, 2) - b(1, 2) * b(2, 1))
            - b(0, 1) * (b(1, 0) * b(2, 2) - b(1, 2) * b(2, 0))
            + b(0, 2) * (b(1, 0) * b(2, 1) - b(1, 1) * b(2, 0));
        let phi = (0.5 * det).clamp(-1.0, 1.0).acos() / 3.0;
        let largest = q + 2.0 * spread * phi.cos();
        let smallest = q + 2.0 * spread * (phi + 2.0 * std::f64::consts::FRAC_PI_3).cos();
        let middle = 3.0 * q - largest - smallest;
        if middle - smallest > 1e-3 * (largest - smallest) {
            let row = |i: usize| -> [f64; 3] {
                std::array::from_fn(|j| m[i][j] - if i == j { smallest } else { 0.0 })
            };
            let cross = |a: [f64; 3], b: [f64; 3]| {
                [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
            };
            let (r0, r1, r2) = (row(0), row(1), row(2));
            let length = |v: &[f64; 3]| v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
            let best = [cross(r0, r1), cross(r0, r2), cross(r1, r2)]
                .into_iter()
                .max_by(|a, b| length(a).total_cmp(&length(b)))
                .expect("three candidates");
            let n = length(&best).sqrt();
            if n > 0.0 {
                return best.map(|c| c / n);
            }
        }
    }
    symmetric_eigen3(m).1[0]
}

/// Median of `values` (reordered in place; the upper middle of an even
/// count); NaN when empty.
pub fn median(values: &mut [f64]) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mid = values.len() / 2;
    *values.select_nth_unstable_by(mid, f64::total_cmp).1
}

/// Median absolute deviation from `centre`, scaled to σ for Gaussian data.
pub fn mad_sigma(values: &[f64], centre: f64) -> f64 {
    let mut dev: Vec<f64> = values.iter().map(|v| (v - centre).abs()).collect();
    1.482_6 * median(&mut dev)
}

/// The error function, to 1.2 × 10⁻⁷ (Numerical Recipes' erfc by Chebyshev
/// fitting): for Gaussian masses, where no crate of ours has one.
pub fn erf(x: f64) -> f64 {
    let t = 1.0 / (1.0 + 0.5 * x.abs());
    let poly = [
        -1.265_512_23,
        1.000_023_68,
        0.374_091_96,
        0.096_784_18,
        -0.186_288_06,
        0.278_868_07,
        -1.135_203_98,
        1.488_515_87,
        -0.822_152_23,
        0.170_872_77,
    ]
    .iter()
    .rev()
    .fold(0.0, |acc, c| acc * t + c);
    let erfc = t * (-x * x + poly).exp();
    if x >= 0.0 {
        1.0 - erfc
    } else {
        erfc - 1.0
    }
}

/// Connected components (8-neighbour) of the cells of a `size[0]` × `size[1]`
/// grid (row by row) holding ≥ `threshold` counts; labels from 1, 0 for the
/// cells below it. Model 2's vias in a panel's occupancy grid, and the vias
/// of a hole mask.
pub fn components(counts: &[u32], size: [usize; 2], threshold: u32) -> Vec<u32> {
    let mut label = vec![0u32; counts.len()];
    let mut next = 0;
    let mut stack = Vec::new();
    for start in 0..counts.len() {
        if counts[start] < threshold || label[start] != 0 {
            continue;
        }
        next += 1;
        label[start] = next;
        stack.push(start);
        while let Some(c) = stack.pop() {
            let (x, y) = ((c % size[0]) as i64, (c / size[0]) as i64);
            for (dx, dy) in [(-1, -1), (0, -1), (1, -1), (-1, 0), (1, 0), (-1, 1), (0, 1), (1, 1)] {
                let (nx, ny) = (x + dx, y + dy);
                if nx < 0 || ny < 0 || nx >= size[0] as i64 || ny >= size[1] as i64 {
                    continue;
                }
                let n = ny as usize * size[0] + nx as usize;
                if counts[n] >= threshold && label[n] == 0 {
                    label[n] = next;
                    stack.push(n);
                }
            }
        }
    }
    label
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn erf_matches_its_table() {
        for (x, want) in [(0.0, 0.0), (0.5, 0.520_499_877_8), (1.0, 0.842_700_792_9), (2.0, 0.995_322_265_0)]
        {
            assert!((erf(x) - want).abs() < 2e-7, "erf({x}) = {}", erf(x));
            assert!((erf(-x) + want).abs() < 2e-7);
        }
    }

    #[test]
    fn jacobi_rebuilds_a_10_by_10_matrix() {
        let n = 10;
        let m = Array2::from_shape_fn((n, n), |(i, j)| {
            1.0 / (1.0 + i as f64 + j as f64) + if i == j { 2.0 } else { 0.0 }
        });
        let (values, vectors) = symmetric_eigen(&m);
        let rebuilt = vectors.dot(&Array2::from_diag(&values)).dot(&vectors.t());
        assert!((&rebuilt - &m).iter().all(|d| d.abs() < 1e-12), "{rebuilt}");
    }

    #[test]
    fn least_variance_direction_matches_jacobi() {
        let dot = |a: [f64; 3], b: [f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
        let normalize = |a: [f64; 3]| a.map(|c| c / dot(a, a).sqrt());
        let mut rng = 0x2545_f491_4f6c_dd1du64;
        let mut uniform = || {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            (rng >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        for case in 0..3000 {
            // A thin patch (the normals' case), general matrices, and a
            // near-equal smallest pair (no unique direction: Jacobi's case).
            let d = match case % 3 {
                0 => [1.0, 0.6 + uniform(), 1e-4 * (1.0 + uniform())],
                1 => [uniform() + 2.0, uniform(), uniform() - 2.0],
                _ => [1.0, 1e-5, 1e-5 * (1.0 + 1e-9 * uniform())],
            };
            let axis = normalize([uniform(), uniform(), uniform()]);
            let angle = 3.0 * uniform();
            let k = [[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]];
            let r: [[f64; 3]; 3] = std::array::from_fn(|i| {
                std::array::from_fn(|j| {
                    let kk: f64 = (0..3).map(|t| k[i][t] * k[t][j]).sum();
                    f64::from(u8::from(i == j)) + angle.sin() * k[i][j] + (1.0 - angle.cos()) * kk
                })
            });
            let m: [[f64; 3]; 3] = std::array::from_fn(|i| {
                std::array::from_fn(|j| (0..3).map(|t| r[i][t] * d[t] * r[j][t]).sum())
            });
            let (_, vectors) = symmetric_eigen3(m);
            let got = least_variance_direction(m);
            assert!((dot(got, got) - 1.0).abs() < 1e-12, "case {case}: not unit");
            if case % 3 == 2 {
                assert!(dot(got, vectors[2]).abs() < 1e-6, "case {case}: not across the largest");
            } else {
                assert!(
                    1.0 - dot(got, vectors[0]).abs() < 1e-12,
                    "case {case}: {got:?} against {:?}",
                    vectors[0]
                );
            }
        }
        let diagonal = [[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 3.0]];
        assert_eq!(least_variance_direction(diagonal).map(f64::abs), [0.0, 1.0, 0.0]);
    }

    #[test]
    fn the_3_by_3_eigenvalues_come_sorted_with_unit_vectors() {
        let (values, vectors) = symmetric_eigen3([[4.0, 1.0, 0.5], [1.0, 3.0, 0.2], [0.5, 0.2, 1.0]]);
        assert!(values[0] <= values[1] && values[1] <= values[2]);
        assert!((values.iter().sum::<f64>() - 8.0).abs() < 1e-12);
        for v in vectors {
            assert!((v.iter().map(|x| x * x).sum::<f64>() - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn median_and_mad() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&mut [4.0, 1.0, 3.0, 2.0]), 3.0);
        assert!(median(&mut []).is_nan());
        assert!((mad_sigma(&[1.0, 2.0, 3.0, 4.0, 100.0], 3.0) - 1.482_6).abs() < 1e-12);
    }
}
