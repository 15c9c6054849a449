//! Model 1: Poisson surface reconstruction of the via, trimmed to its Z-locked
//! range and closed with caps.
//!
//! Normals come from the file or from PCA (`normals`), oriented away from the
//! fitted axis (out of the hole). They are splatted onto a regular grid of cells
//! ≤ 1 µm and ∇²χ = ∇·V is solved there (`poisson`). The surface χ = iso is intersected with the slab
//! z_min ≤ z ≤ z_max as an implicit CSG `min`, which removes the Poisson
//! surface's extra upper and lower closures and caps the ends in one pass of
//! marching tetrahedra: the mesh comes out closed and consistently oriented.

use serde::{Deserialize, Serialize};

use super::axis::ViaFrame;
use super::linalg::{self, V3};
use super::normals::{given_normals, pca_normals};
use super::poisson::{self, marching_tetrahedra, solve_poisson, splat_divergence, Grid};
use super::profile_fit::{self, ZLock};
use super::{CriticalDimensions, ReconstructError};
use crate::mesh::Mesh;

/// Depth mirrored across each end plane, µm.
const MIRROR: f64 = 20.0;

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Model1Options {
    /// Grid cell size, µm (≤ 1 µm resolves the waist).
    pub cell: f64,
    /// Neighbours for the PCA normals: the least a point's voxel block (of
    /// `cell`-sized voxels) must hold, else its k nearest are taken.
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

/// The points and normals with the last MIRROR µm mirrored across each end plane.
///
/// An open tube's indicator closes up beyond its ends and drags the surface
/// inwards near them. Mirroring the points near each end plane (normals
/// mirrored too) makes the field symmetric there, as a Neumann boundary
/// would: the trimmed surface then meets the end planes square.
fn with_mirrored_ends(local: &[V3], mut normals: Vec<V3>, lock: &ZLock) -> (Vec<V3>, Vec<V3>) {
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
    // Sized once: grown by pushes, these vectors of MB would be copied.
    let mut points = Vec::with_capacity(local.len() + mirrored.len());
    points.extend_from_slice(local);
    normals.reserve_exact(mirrored.len());
    for (p, n) in mirrored {
        points.push(p);
        normals.push(n);
    }
    (points, normals)
}

/// The iso-value of χ at the samples and χ's mean gradient there.
///
/// Normals point out of the hole, so χ grows outwards; inside is χ < iso.
/// The gradient scales χ − iso to µm, so that the CSG min against the slab's
/// plane distances compares like with like.
fn iso_and_gradient(
    grid: &Grid,
    chi: &[poisson::Field],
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
    let centre_inside = grid.sample(chi, [0.0, 0.0, lock.z_center]).is_some_and(|c| c < iso);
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
        None => pca_normals(local, opts.normal_neighbours, opts.cell)?,
    };
    let (points, normals) = with_mirrored_ends(local, normals, lock);
    let r_max = local.iter().map(|p| linalg::radius(p[0], p[1])).fold(0.0, f64::max);
    let pad = 6.0 * opts.cell;
    let n_xy = poisson::fft_friendly(((2.0 * (r_max + pad)) / opts.cell).ceil() as usize + 1);
    let n_z = poisson::fft_friendly(((lock.height + 2.0 * (pad + MIRROR)) / opts.cell).ceil() as usize + 1);
    if n_xy * n_xy * n_z > 60_000_000 {
        return Err(ReconstructError::Degenerate(format!(
            "Model 1 grid of {n_xy} × {n_xy} × {n_z} nodes is too large: use a larger cell"
        )));
    }
    let half = 0.5 * (n_xy - 1) as f64 * opts.cell;
    let grid =
        Grid { origin: [-half, -half, lock.z_min - MIRROR - pad], cell: opts.cell, n: [n_xy, n_xy, n_z] };

    let divergence = splat_divergence(&grid, &points, &normals);
    let mut chi = solve_poisson(&grid, divergence);

    let (iso, g) = iso_and_gradient(&grid, &chi, local, lock)?;
    // The implicit CSG: inside the surface and between the end planes.
    // Made in χ's memory, which is not needed after.
    let slab = |k: usize| {
        let z = grid.node(0, 0, k)[2];
        (z - lock.z_min).min(lock.z_max - z)
    };
    let slabs: Vec<f64> = (0..grid.n[2]).map(slab).collect();
    for column in chi.chunks_mut(grid.n[2]) {
        for (v, s) in column.iter_mut().zip(&slabs) {
            *v = ((iso - f64::from(*v)) / g).min(*s) as poisson::Field;
        }
    }
    let f = chi;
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
