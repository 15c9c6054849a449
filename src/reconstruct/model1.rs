//! Model 1: Poisson surface reconstruction of the via, trimmed to its Z-locked
//! range and closed with caps.
//!
//! Normals come from local PCA over k nearest neighbours, oriented away from the
//! fitted axis (out of the hole). They are splatted onto a regular grid of cells
//! ≤ 1 µm; ∇²χ = ∇·V is solved exactly with Dirichlet boundaries by a 3D
//! discrete sine transform (the via's box is small enough for a dense grid, so
//! no octree is needed). The surface χ = iso is intersected with the slab
//! z_min ≤ z ≤ z_max as an implicit CSG `min`, which removes the Poisson
//! surface's extra upper and lower closures and caps the ends in one pass of
//! marching tetrahedra: the mesh comes out closed and consistently oriented.

use std::collections::HashMap;
use std::num::NonZero;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rustfft::{num_complex::Complex, FftPlanner};
use serde::{Deserialize, Serialize};

use super::axis::ViaFrame;
use super::linalg::{self, V3};
use super::profile_fit::{self, ZLock};
use super::{CriticalDimensions, ReconstructError};
use crate::mesh::Mesh;

/// Depth mirrored across each end plane, µm.
const MIRROR: f64 = 20.0;

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Model1Options {
    /// Grid cell size, µm (≤ 1 µm resolves the waist).
    pub cell: f64,
    /// Neighbours for the PCA normals.
    pub normal_neighbours: usize,
}

impl Default for Model1Options {
    fn default() -> Self {
        Self { cell: 0.9, normal_neighbours: 12 }
    }
}

pub struct Model1 {
    /// Closed triangle mesh in the via frame.
    pub mesh: Mesh,
    pub grid: [usize; 3],
    pub cell: f64,
    /// Where the normals came from: the file's, or PCA.
    pub normals: NormalSource,
}

/// Where Model 1's normals came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum NormalSource {
    /// The cloud file's (PLY `nx`, `ny`, `nz`), oriented away from the axis.
    File,
    /// PCA of each point's nearest neighbours.
    Pca,
}

/// The file's normals, unit length and pointing away from the axis (a
/// scanner's may point either way), or None where one cannot serve (zero
/// length): then every normal is estimated instead.
fn given_normals(local: &[V3], normals: &[V3]) -> Option<Vec<V3>> {
    normals
        .iter()
        .zip(local)
        .map(|(n, p)| {
            let length = linalg::norm(*n);
            (length > 1e-12).then(|| {
                let unit = linalg::scale(*n, 1.0 / length);
                if unit[0] * p[0] + unit[1] * p[1] < 0.0 {
                    linalg::scale(unit, -1.0)
                } else {
                    unit
                }
            })
        })
        .collect()
}

/// A dense node grid: `origin` + (i, j, k)·cell, z fastest in memory.
struct Grid {
    origin: V3,
    cell: f64,
    n: [usize; 3],
}

impl Grid {
    fn index(&self, i: usize, j: usize, k: usize) -> usize {
        (i * self.n[1] + j) * self.n[2] + k
    }

    fn len(&self) -> usize {
        self.n[0] * self.n[1] * self.n[2]
    }

    fn node(&self, i: usize, j: usize, k: usize) -> V3 {
        [
            self.origin[0] + i as f64 * self.cell,
            self.origin[1] + j as f64 * self.cell,
            self.origin[2] + k as f64 * self.cell,
        ]
    }

    /// The cell holding `p` and the trilinear weights of its 8 corners.
    fn trilinear(&self, p: V3) -> Option<([usize; 3], [f64; 3])> {
        let mut base = [0; 3];
        let mut frac = [0.0; 3];
        for a in 0..3 {
            let x = (p[a] - self.origin[a]) / self.cell;
            if !(x >= 0.0 && x < (self.n[a] - 1) as f64) {
                return None;
            }
            base[a] = x as usize;
            frac[a] = x - base[a] as f64;
        }
        Some((base, frac))
    }

    fn corners(&self, base: [usize; 3], frac: [f64; 3]) -> impl Iterator<Item = (usize, f64)> + '_ {
        (0..8).map(move |c| {
            let (dx, dy, dz) = (c & 1, (c >> 1) & 1, (c >> 2) & 1);
            let w = [dx, dy, dz]
                .iter()
                .zip(frac)
                .map(|(&d, f)| if d == 1 { f } else { 1.0 - f })
                .product::<f64>();
            (self.index(base[0] + dx, base[1] + dy, base[2] + dz), w)
        })
    }

    fn sample(&self, field: &[f64], p: V3) -> Option<f64> {
        let (base, frac) = self.trilinear(p)?;
        Some(self.corners(base, frac).map(|(i, w)| w * field[i]).sum())
    }
}

/// Unit normals by PCA of each point's neighbours, pointing away from the axis.
fn pca_normals(local: &[V3], k: usize) -> Result<Vec<V3>, ReconstructError> {
    let k = NonZero::new(k.max(3)).expect("k ≥ 3");
    let tree: ImmutableKdTree<f64, 3> = ImmutableKdTree::new_from_slice(local)
        .map_err(|e| ReconstructError::Degenerate(format!("k-d tree: {e:?}")))?;
    let mut normals = Vec::with_capacity(local.len());
    // Chunks bound the memory of the batch results.
    for chunk in local.chunks(65_536) {
        let found = tree.query_batch(chunk).nearest_n::<SquaredEuclidean<f64>>(k).execute();
        for (p, hits) in chunk.iter().zip(&found) {
            let n = hits.len() as f64;
            let mut c = [0.0; 3];
            for h in hits {
                c = linalg::add(c, linalg::scale(local[h.item as usize], 1.0 / n));
            }
            let mut cov = [[0.0; 3]; 3];
            for h in hits {
                let d = linalg::sub(local[h.item as usize], c);
                for i in 0..3 {
                    for j in i..3 {
                        cov[i][j] += d[i] * d[j];
                    }
                }
            }
            cov[1][0] = cov[0][1];
            cov[2][0] = cov[0][2];
            cov[2][1] = cov[1][2];
            let (_, vectors) = linalg::symmetric_eigen(cov);
            let mut normal = vectors[0];
            if normal[0] * p[0] + normal[1] * p[1] < 0.0 {
                normal = linalg::scale(normal, -1.0);
            }
            normals.push(normal);
        }
    }
    Ok(normals)
}

/// In-place DST-I along one axis of the grid's interior block `dims`.
fn dst_axis(data: &mut [f64], dims: [usize; 3], axis: usize, planner: &mut FftPlanner<f64>) {
    let n = dims[axis];
    let m = 2 * (n + 1);
    let fft = planner.plan_fft_forward(m);
    let stride = match axis {
        0 => dims[1] * dims[2],
        1 => dims[2],
        _ => 1,
    };
    let mut buf = vec![Complex::new(0.0, 0.0); m];
    let mut scratch = vec![Complex::new(0.0, 0.0); fft.get_inplace_scratch_len()];
    let (others_a, others_b) = match axis {
        0 => (dims[1], dims[2]),
        1 => (dims[0], dims[2]),
        _ => (dims[0], dims[1]),
    };
    for a in 0..others_a {
        for b in 0..others_b {
            let start = match axis {
                0 => a * dims[2] + b,
                1 => a * dims[1] * dims[2] + b,
                _ => (a * dims[1] + b) * dims[2],
            };
            buf.iter_mut().for_each(|c| *c = Complex::new(0.0, 0.0));
            for t in 0..n {
                let v = data[start + t * stride];
                buf[t + 1].re = v;
                buf[m - 1 - t].re = -v;
            }
            fft.process_with_scratch(&mut buf, &mut scratch);
            for t in 0..n {
                data[start + t * stride] = -0.5 * buf[t + 1].im;
            }
        }
    }
}

/// Solves ∇²χ = rhs on the interior nodes with χ = 0 on the boundary.
fn solve_poisson(grid: &Grid, rhs: &[f64]) -> Vec<f64> {
    let dims = [grid.n[0] - 2, grid.n[1] - 2, grid.n[2] - 2];
    let mut inner = vec![0.0; dims[0] * dims[1] * dims[2]];
    let at = |i: usize, j: usize, k: usize| (i * dims[1] + j) * dims[2] + k;
    for i in 0..dims[0] {
        for j in 0..dims[1] {
            for k in 0..dims[2] {
                inner[at(i, j, k)] = rhs[grid.index(i + 1, j + 1, k + 1)];
            }
        }
    }
    let mut planner = FftPlanner::new();
    for axis in 0..3 {
        dst_axis(&mut inner, dims, axis, &mut planner);
    }
    // Eigenvalues of the 7-point Laplacian for sine mode q on n interior nodes.
    let h2 = grid.cell * grid.cell;
    let eig = |q: usize, n: usize| {
        -4.0 / h2 * (std::f64::consts::PI * (q + 1) as f64 / (2.0 * (n + 1) as f64)).sin().powi(2)
    };
    let (ex, ey, ez): (Vec<f64>, Vec<f64>, Vec<f64>) = (
        (0..dims[0]).map(|q| eig(q, dims[0])).collect(),
        (0..dims[1]).map(|q| eig(q, dims[1])).collect(),
        (0..dims[2]).map(|q| eig(q, dims[2])).collect(),
    );
    // The inverse DST-I is the DST-I scaled by 2/(n+1) per axis.
    let norm: f64 = dims.iter().map(|&n| 2.0 / (n + 1) as f64).product();
    for i in 0..dims[0] {
        for j in 0..dims[1] {
            for k in 0..dims[2] {
                inner[at(i, j, k)] *= norm / (ex[i] + ey[j] + ez[k]);
            }
        }
    }
    for axis in 0..3 {
        dst_axis(&mut inner, dims, axis, &mut planner);
    }
    let mut chi = vec![0.0; grid.len()];
    for i in 0..dims[0] {
        for j in 0..dims[1] {
            for k in 0..dims[2] {
                chi[grid.index(i + 1, j + 1, k + 1)] = inner[at(i, j, k)];
            }
        }
    }
    chi
}

/// Marching tetrahedra (six Kuhn tetrahedra per cube, all sharing the cube's
/// 0–7 diagonal, so neighbouring cubes split shared faces alike): the closed
/// surface f = 0 around f > 0, triangles facing out.
fn marching_tetrahedra(grid: &Grid, f: &[f64]) -> Mesh {
    const TETS: [[usize; 4]; 6] =
        [[0, 1, 3, 7], [0, 1, 5, 7], [0, 2, 3, 7], [0, 2, 6, 7], [0, 4, 5, 7], [0, 4, 6, 7]];
    let mut mesh = Mesh::default();
    let mut edge_vertex: HashMap<(usize, usize), u32> = HashMap::new();
    let [nx, ny, nz] = grid.n;
    for i in 0..nx - 1 {
        for j in 0..ny - 1 {
            for k in 0..nz - 1 {
                let corner = |c: usize| grid.index(i + (c & 1), j + ((c >> 1) & 1), k + ((c >> 2) & 1));
                let ids: [usize; 8] = std::array::from_fn(corner);
                let inside = ids.iter().filter(|&&g| f[g] > 0.0).count();
                if inside == 0 || inside == 8 {
                    continue;
                }
                for tet in TETS {
                    let g = tet.map(|c| ids[c]);
                    let (ins, outs): (Vec<usize>, Vec<usize>) = g.iter().partition(|&&n| f[n] > 0.0);
                    if ins.is_empty() || outs.is_empty() {
                        continue;
                    }
                    let pos = |n: usize| {
                        let kk = n % nz;
                        let jj = (n / nz) % ny;
                        grid.node(n / (ny * nz), jj, kk)
                    };
                    let mut vertex = |a: usize, b: usize| -> u32 {
                        let key = (a.min(b), a.max(b));
                        *edge_vertex.entry(key).or_insert_with(|| {
                            let t = f[a] / (f[a] - f[b]);
                            let (pa, pb) = (pos(a), pos(b));
                            mesh.vertices.push(linalg::add(pa, linalg::scale(linalg::sub(pb, pa), t)));
                            (mesh.vertices.len() - 1) as u32
                        })
                    };
                    let polygon: Vec<u32> = match (ins.len(), outs.len()) {
                        (1, 3) => outs.iter().map(|&o| vertex(ins[0], o)).collect(),
                        (3, 1) => ins.iter().map(|&i| vertex(i, outs[0])).collect(),
                        _ => vec![
                            vertex(ins[0], outs[0]),
                            vertex(ins[0], outs[1]),
                            vertex(ins[1], outs[1]),
                            vertex(ins[1], outs[0]),
                        ],
                    };
                    let centroid = |ns: &[usize]| {
                        ns.iter().fold([0.0; 3], |acc, &n| {
                            linalg::add(acc, linalg::scale(pos(n), 1.0 / ns.len() as f64))
                        })
                    };
                    let outward = linalg::sub(centroid(&outs), centroid(&ins));
                    for t in 1..polygon.len() - 1 {
                        let tri = [polygon[0], polygon[t], polygon[t + 1]];
                        let [a, b, c] = tri.map(|v| mesh.vertices[v as usize]);
                        let normal = linalg::cross(linalg::sub(b, a), linalg::sub(c, a));
                        mesh.faces.push(if linalg::dot(normal, outward) >= 0.0 {
                            tri.to_vec()
                        } else {
                            vec![tri[0], tri[2], tri[1]]
                        });
                    }
                }
            }
        }
    }
    mesh
}

/// The points and normals with the last MIRROR µm mirrored across each end plane.
///
/// An open tube's indicator closes up beyond its ends and drags the surface
/// inwards near them. Mirroring the points near each end plane (normals
/// mirrored too) makes the field symmetric there, as a Neumann boundary
/// would: the trimmed surface then meets the end planes square.
fn with_mirrored_ends(local: &[V3], mut normals: Vec<V3>, lock: &ZLock) -> (Vec<V3>, Vec<V3>) {
    let mut points = local.to_vec();
    let mirrored: Vec<(V3, V3)> = local
        .iter()
        .zip(&normals)
        .filter_map(|(p, n)| {
            let flip = |plane: f64| ([p[0], p[1], 2.0 * plane - p[2]], [n[0], n[1], -n[2]]);
            if p[2] < lock.z_min + MIRROR {
                Some(flip(lock.z_min))
            } else if p[2] > lock.z_max - MIRROR {
                Some(flip(lock.z_max))
            } else {
                None
            }
        })
        .collect();
    for (p, n) in mirrored {
        points.push(p);
        normals.push(n);
    }
    (points, normals)
}

/// The normals splatted trilinearly onto the grid as a vector field, and
/// that field's divergence by central differences: the Poisson equation's
/// right-hand side.
fn splat_divergence(grid: &Grid, points: &[V3], normals: &[V3]) -> Vec<f64> {
    let mut field = vec![[0.0f64; 3]; grid.len()];
    for (p, n) in points.iter().zip(normals) {
        if let Some((base, frac)) = grid.trilinear(*p) {
            for (i, w) in grid.corners(base, frac) {
                for a in 0..3 {
                    field[i][a] += w * n[a];
                }
            }
        }
    }
    let mut divergence = vec![0.0; grid.len()];
    for i in 1..grid.n[0] - 1 {
        for j in 1..grid.n[1] - 1 {
            for k in 1..grid.n[2] - 1 {
                let d = field[grid.index(i + 1, j, k)][0] - field[grid.index(i - 1, j, k)][0]
                    + field[grid.index(i, j + 1, k)][1]
                    - field[grid.index(i, j - 1, k)][1]
                    + field[grid.index(i, j, k + 1)][2]
                    - field[grid.index(i, j, k - 1)][2];
                divergence[grid.index(i, j, k)] = d / (2.0 * grid.cell);
            }
        }
    }
    divergence
}

/// The iso-value of χ at the samples and χ's mean gradient there.
///
/// Normals point out of the hole, so χ grows outwards; inside is χ < iso.
/// The gradient scales χ − iso to µm, so that the CSG min against the slab's
/// plane distances compares like with like.
fn iso_and_gradient(
    grid: &Grid,
    chi: &[f64],
    local: &[V3],
    lock: &ZLock,
) -> Result<(f64, f64), ReconstructError> {
    let samples: Vec<f64> = local.iter().step_by(7).filter_map(|p| grid.sample(chi, *p)).collect();
    let iso = samples.iter().sum::<f64>() / samples.len() as f64;
    let gradient = local
        .iter()
        .step_by(97)
        .filter_map(|p| {
            let e = 0.5 * grid.cell;
            let ax = |a: usize| {
                let (mut lo, mut hi) = (*p, *p);
                lo[a] -= e;
                hi[a] += e;
                Some((grid.sample(chi, hi)? - grid.sample(chi, lo)?) / (2.0 * e))
            };
            Some(linalg::norm([ax(0)?, ax(1)?, ax(2)?]))
        })
        .collect::<Vec<f64>>();
    let g = gradient.iter().sum::<f64>() / gradient.len().max(1) as f64;
    let centre_inside = grid.sample(chi, [0.0, 0.0, lock.z_center]).map_or(false, |c| c < iso);
    if !(g > 0.0) || !centre_inside {
        return Err(ReconstructError::NoVia("the Poisson indicator has no inside along the axis".into()));
    }
    Ok((iso, g))
}

/// Fits Model 1 to the inliers `local` (via frame), with their normals from
/// the file where given (`given`, via frame), else by PCA.
pub fn fit(
    local: &[V3],
    given: Option<&[V3]>,
    lock: &ZLock,
    opts: &Model1Options,
) -> Result<Model1, ReconstructError> {
    if !(opts.cell.is_finite() && opts.cell > 0.0) {
        return Err(ReconstructError::Degenerate(format!(
            "Model 1 cell size {} must be positive",
            opts.cell
        )));
    }
    let from_file = given.and_then(|n| given_normals(local, n));
    if given.is_some() && from_file.is_none() {
        tracing::warn!(
            "the file's normals include a zero vector: Model 1 estimates every normal by PCA instead"
        );
    }
    let source = if from_file.is_some() { NormalSource::File } else { NormalSource::Pca };
    let normals = match from_file {
        Some(n) => n,
        None => pca_normals(local, opts.normal_neighbours)?,
    };
    let (points, normals) = with_mirrored_ends(local, normals, lock);
    let r_max = local.iter().map(|p| p[0].hypot(p[1])).fold(0.0, f64::max);
    let pad = 6.0 * opts.cell;
    let n_xy = ((2.0 * (r_max + pad)) / opts.cell).ceil() as usize + 1;
    let n_z = ((lock.height + 2.0 * (pad + MIRROR)) / opts.cell).ceil() as usize + 1;
    if n_xy * n_xy * n_z > 60_000_000 {
        return Err(ReconstructError::Degenerate(format!(
            "Model 1 grid of {n_xy} × {n_xy} × {n_z} nodes is too large: use a larger cell"
        )));
    }
    let half = 0.5 * (n_xy - 1) as f64 * opts.cell;
    let grid =
        Grid { origin: [-half, -half, lock.z_min - MIRROR - pad], cell: opts.cell, n: [n_xy, n_xy, n_z] };

    let divergence = splat_divergence(&grid, &points, &normals);
    let chi = solve_poisson(&grid, &divergence);
    drop(divergence);

    let (iso, g) = iso_and_gradient(&grid, &chi, local, lock)?;
    let mut f = vec![0.0; grid.len()];
    for i in 0..grid.n[0] {
        for j in 0..grid.n[1] {
            for k in 0..grid.n[2] {
                let idx = grid.index(i, j, k);
                let z = grid.node(i, j, k)[2];
                f[idx] = ((iso - chi[idx]) / g).min(z - lock.z_min).min(lock.z_max - z);
            }
        }
    }
    let mesh = marching_tetrahedra(&grid, &f);
    Ok(Model1 { mesh, grid: grid.n, cell: opts.cell, normals: source })
}

impl Model1 {
    /// CDs of the trimmed Poisson surface: its lateral vertices (those over a
    /// cell from the caps) binned by cell; the end diameters by extrapolating
    /// the profile to the end planes, the waist by the hinge fit used for clouds.
    pub fn critical_dimensions(&self, lock: &ZLock) -> CriticalDimensions {
        let frame = ViaFrame {
            origin: [0.0; 3],
            axis: [0.0, 0.0, 1.0],
            x_dir: [1.0, 0.0, 0.0],
            y_dir: [0.0, 1.0, 0.0],
        };
        let lateral: Vec<_> = self
            .mesh
            .vertices
            .iter()
            .filter(|v| v[2] > lock.z_min + self.cell && v[2] < lock.z_max - self.cell)
            .map(|v| frame.cylindrical(*v))
            .collect();
        let bins = profile_fit::profile_bins(&lateral, lock, self.cell, 0.0);
        let (z_waist, r_waist) = profile_fit::waist_from_cloud(&bins, lock);
        let end = |z: f64| 2.0 * profile_fit::profile_line(&bins, lock, self.cell, z).0;
        CriticalDimensions {
            d_top: end(lock.height),
            d_waist: 2.0 * r_waist,
            d_bottom: end(0.0),
            height: lock.height,
            z_waist,
            waist_ratio: z_waist / lock.height,
            volume: self.mesh.volume(),
        }
    }
}
