//! Model 1's surface normals: the file's where it has them, else PCA over
//! each point's neighbourhood; either way pointing away from the axis (out of
//! the hole).
//!
//! PCA runs on voxels rather than on each point's k nearest neighbours: the
//! points' second moments are summed per voxel in one pass, and each voxel's
//! normal is that of its 3 × 3 × 3 block. At the paper's density a block holds
//! some 60 points where a k-d tree's 12 nearest neighbours cost ten times as
//! much to find (the benchmarks diary (docs/notebook), "Model 1"). Where a block holds fewer than the
//! asked-for neighbours (a sparse cloud, or a cell much finer than the
//! spacing), those points fall back to the k nearest neighbours.

use std::num::NonZero;

use kiddo::{ImmutableKdTree, SquaredEuclidean};

use super::linalg::{self, V3};
use super::ReconstructError;

/// Voxel grids above this many voxels are not allocated: every point then
/// takes the k-d tree path.
const MAX_VOXELS: usize = 64_000_000;

/// The file's normals, unit length and pointing away from the axis (a
/// scanner's may point either way), or None where one cannot serve (zero
/// length): then every normal is estimated instead.
pub(super) fn given_normals(local: &[V3], normals: &[V3]) -> Option<Vec<V3>> {
    normals
        .iter()
        .zip(local)
        .map(|(n, p)| (linalg::norm(*n) > 1e-12).then(|| outward(linalg::normalize(*n), *p)))
        .collect()
}

/// `normal` or its opposite, whichever points away from the axis at `p`.
fn outward(normal: V3, p: V3) -> V3 {
    if normal[0] * p[0] + normal[1] * p[1] < 0.0 {
        linalg::scale(normal, -1.0)
    } else {
        normal
    }
}

/// Count, sum and sum of outer products of a set of points: enough for
/// their covariance.
#[derive(Clone, Copy, Default)]
struct Moments {
    count: usize,
    sum: V3,
    /// xx, xy, xz, yy, yz, zz.
    outer: [f64; 6],
}

impl Moments {
    fn add(&mut self, p: V3) {
        self.count += 1;
        self.sum = linalg::add(self.sum, p);
        let [x, y, z] = p;
        for (o, v) in self.outer.iter_mut().zip([x * x, x * y, x * z, y * y, y * z, z * z]) {
            *o += v;
        }
    }

    fn merge(&mut self, other: &Moments) {
        self.count += other.count;
        self.sum = linalg::add(self.sum, other.sum);
        for (o, v) in self.outer.iter_mut().zip(other.outer) {
            *o += v;
        }
    }

    /// The direction of least variance (unoriented).
    fn normal(&self) -> V3 {
        let n = self.count as f64;
        let c = linalg::scale(self.sum, 1.0 / n);
        let o = self.outer.map(|v| v / n);
        let cov = [
            [o[0] - c[0] * c[0], o[1] - c[0] * c[1], o[2] - c[0] * c[2]],
            [o[1] - c[0] * c[1], o[3] - c[1] * c[1], o[4] - c[1] * c[2]],
            [o[2] - c[0] * c[2], o[4] - c[1] * c[2], o[5] - c[2] * c[2]],
        ];
        crate::math::least_variance_direction(cov)
    }
}

/// Unit normals by PCA, pointing away from the axis: over each point's
/// voxel block (voxels of `voxel` µm) where it holds at least `k` points,
/// else over its `k` nearest neighbours.
pub(super) fn pca_normals(local: &[V3], k: usize, voxel: f64) -> Result<Vec<V3>, ReconstructError> {
    let k = k.max(3);
    let mut normals: Vec<Option<V3>> =
        voxel_normals(local, k, voxel).unwrap_or_else(|| vec![None; local.len()]);
    let sparse: Vec<usize> = (0..local.len()).filter(|&i| normals[i].is_none()).collect();
    if !sparse.is_empty() {
        tracing::debug!("{} of {} points take their normal from the k-d tree", sparse.len(), local.len());
        for (i, n) in sparse.iter().zip(nearest_neighbour_normals(local, &sparse, k)?) {
            normals[*i] = Some(n);
        }
    }
    Ok(normals.into_iter().zip(local).map(|(n, p)| outward(n.expect("every normal set"), *p)).collect())
}

/// Each point's voxel-block normal, None where its block holds fewer than
/// `k` points; None for all when the voxel grid would be too large.
fn voxel_normals(local: &[V3], k: usize, voxel: f64) -> Option<Vec<Option<V3>>> {
    let lo = local.iter().fold([f64::INFINITY; 3], |m, p| std::array::from_fn(|a| m[a].min(p[a])));
    let hi = local.iter().fold([f64::NEG_INFINITY; 3], |m, p| std::array::from_fn(|a| m[a].max(p[a])));
    let dims: [usize; 3] = std::array::from_fn(|a| ((hi[a] - lo[a]) / voxel) as usize + 1);
    if !(voxel > 0.0) || dims.iter().try_fold(1usize, |n, &d| n.checked_mul(d))? > MAX_VOXELS {
        return None;
    }
    let cell_of = |p: &V3| -> [usize; 3] {
        std::array::from_fn(|a| (((p[a] - lo[a]) / voxel) as usize).min(dims[a] - 1))
    };
    let index = |c: [usize; 3]| (c[0] * dims[1] + c[1]) * dims[2] + c[2];
    // Occupied voxels get a slot, numbered from 1; coordinates relative to
    // `lo` keep the moments' cancellation small. The table is mostly empty
    // (the wall is a thin shell in its box): zeroed memory is only touched,
    // and faulted in, where the wall is.
    const EMPTY: u32 = 0;
    let mut slot = vec![EMPTY; dims[0] * dims[1] * dims[2]];
    let mut cells: Vec<[usize; 3]> = Vec::new();
    let point_slot: Vec<u32> = local
        .iter()
        .map(|p| {
            let c = cell_of(p);
            let s = &mut slot[index(c)];
            if *s == EMPTY {
                cells.push(c);
                *s = cells.len() as u32;
            }
            *s - 1
        })
        .collect();
    // Summed in a second pass, into a table sized once by the first.
    let mut moments = vec![Moments::default(); cells.len()];
    for (p, &s) in local.iter().zip(&point_slot) {
        moments[s as usize].add(linalg::sub(*p, lo));
    }
    let block_normal = |c: &[usize; 3]| -> Option<V3> {
        let mut block = Moments::default();
        let range = |a: usize| c[a].saturating_sub(1)..=(c[a] + 1).min(dims[a] - 1);
        for i in range(0) {
            for j in range(1) {
                for l in range(2) {
                    let s = slot[index([i, j, l])];
                    if s != EMPTY {
                        block.merge(&moments[s as usize - 1]);
                    }
                }
            }
        }
        (block.count >= k).then(|| block.normal())
    };
    let per_voxel: Vec<Option<V3>> = crate::parallel::map(&cells, block_normal);
    Some(point_slot.iter().map(|&s| per_voxel[s as usize]).collect())
}

/// Unoriented PCA normals of the points `which` over their `k` nearest
/// neighbours in `local`.
fn nearest_neighbour_normals(local: &[V3], which: &[usize], k: usize) -> Result<Vec<V3>, ReconstructError> {
    let k = NonZero::new(k).expect("k ≥ 3");
    let tree: ImmutableKdTree<f64, 3> = ImmutableKdTree::new_from_slice(local)
        .map_err(|e| ReconstructError::Degenerate(format!("k-d tree: {e:?}")))?;
    let mut normals = Vec::with_capacity(which.len());
    // Chunks bound the memory of the batch results.
    for chunk in which.chunks(65_536) {
        let queries: Vec<V3> = chunk.iter().map(|&i| local[i]).collect();
        let found = tree.query_batch(&queries).nearest_n::<SquaredEuclidean<f64>>(k).execute();
        for hits in &found {
            let mut m = Moments::default();
            hits.iter().for_each(|h| m.add(local[h.item as usize]));
            normals.push(m.normal());
        }
    }
    Ok(normals)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Points on a cylinder of radius `r`, `per_ring` around, rings `dz` apart.
    fn cylinder(r: f64, per_ring: usize, dz: f64, rings: usize) -> Vec<V3> {
        (0..rings)
            .flat_map(|k| {
                (0..per_ring).map(move |i| {
                    let t = std::f64::consts::TAU * (i as f64 + 0.37 * k as f64) / per_ring as f64;
                    [r * t.cos(), r * t.sin(), k as f64 * dz]
                })
            })
            .collect()
    }

    fn worst_radial_error(points: &[V3], normals: &[V3]) -> f64 {
        points
            .iter()
            .zip(normals)
            .map(|(p, n)| {
                let radial = linalg::normalize([p[0], p[1], 0.0]);
                linalg::dot(*n, radial).clamp(-1.0, 1.0).acos().to_degrees()
            })
            .fold(0.0, f64::max)
    }

    #[test]
    fn voxel_normals_on_a_dense_cylinder_point_out_of_it() {
        let points = cylinder(12.6, 400, 0.2, 100);
        let normals = pca_normals(&points, 12, 0.9).unwrap();
        assert!(voxel_normals(&points, 12, 0.9).unwrap().iter().all(Option::is_some));
        let worst = worst_radial_error(&points, &normals);
        assert!(worst < 3.0, "worst {worst}°");
    }

    #[test]
    fn a_sparse_cloud_falls_back_to_nearest_neighbours() {
        // 2 µm apart: a 0.9 µm voxel block holds a handful of points at most.
        let points = cylinder(20.0, 60, 2.0, 30);
        assert!(voxel_normals(&points, 12, 0.9).unwrap().iter().all(Option::is_none));
        let normals = pca_normals(&points, 12, 0.9).unwrap();
        let worst = worst_radial_error(&points, &normals);
        assert!(worst < 3.0, "worst {worst}°");
    }

    #[test]
    fn given_normals_are_turned_outwards_and_zero_ones_refused() {
        let points = [[1.0, 0.0, 0.0], [0.0, 2.0, 5.0]];
        let turned = given_normals(&points, &[[-2.0, 0.0, 0.0], [0.0, 1.0, 0.0]]).unwrap();
        assert_eq!(turned, vec![[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]);
        assert!(given_normals(&points, &[[1.0, 0.0, 0.0], [0.0; 3]]).is_none());
    }
}
