//! Model 2, the paper's main model: a cylindrical template of 64 vertices
//! around × 45 vertical segments, Z-locked to the via's ends, each vertex moved
//! radially onto the cloud by a robust fit over its k nearest neighbours.
//!
//! Vertices keep their (θ, z) and move only along their radius, so they cannot
//! collapse onto the same points; each radius is a trimmed mean of the
//! neighbours' radii, each first moved to the vertex's height along the dense
//! profile's slope: it neither copies one point's noise nor, at the Z-locked
//! ends where neighbours are one-sided, picks up the flank's slope.

use std::f64::consts::TAU;
use std::num::NonZero;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use serde::{Deserialize, Serialize};

use super::linalg::{self, V3};
use super::profile_fit::{self, ProfileBin, ZLock};
use super::ReconstructError;
use crate::mesh::Mesh;

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Model2Options {
    /// Vertices around each ring (the paper: 64).
    pub around: usize,
    /// Vertical segments between the locked ends (the paper: 45, so 46 rings).
    pub segments: usize,
    /// Nearest cloud points per vertex.
    pub neighbours: usize,
    /// Laplacian smoothing passes over the vertex radii (0: none).
    pub smooth_iterations: usize,
}

impl Default for Model2Options {
    fn default() -> Self {
        Self { around: 64, segments: 45, neighbours: 48, smooth_iterations: 0 }
    }
}

pub struct Model2 {
    /// In the via frame: the rings sit exactly at the Z-lock's z_min .. z_max.
    pub mesh: Mesh,
    /// radii[k][j]: ring k (bottom to top), vertex j (counter-clockwise from +x).
    pub radii: Vec<Vec<f64>>,
    pub ring_z: Vec<f64>,
}

impl Model2 {
    /// Mean diameter of ring k.
    pub fn ring_diameter(&self, k: usize) -> f64 {
        2.0 * self.radii[k].iter().sum::<f64>() / self.radii[k].len() as f64
    }

    /// Volume of the smooth surface through the vertices, µm³: the triangulated
    /// mesh's divergence-theorem volume scaled by 2π / (n sin(2π/n)), the ratio
    /// of a circle's area to that of its inscribed n-gon (0.16 % for n = 64).
    pub fn volume(&self) -> f64 {
        let n = self.radii[0].len() as f64;
        self.mesh.volume() * TAU / (n * (TAU / n).sin())
    }
}

/// The radius at height `z` by linear interpolation of the profile bins (z in the frame).
fn guess_radius(bins: &[ProfileBin], lock: &ZLock, z: f64) -> f64 {
    let z = z - lock.z_min;
    let i = bins.partition_point(|b| b.z < z);
    match i {
        0 => bins[0].rho,
        i if i == bins.len() => bins[bins.len() - 1].rho,
        i => {
            let (a, b) = (bins[i - 1], bins[i]);
            a.rho + (b.rho - a.rho) * (z - a.z) / (b.z - a.z).max(1e-12)
        }
    }
}

/// Robust radius at height `z` from neighbours given as (h, ρ): each moved to
/// height z along the profile's local `slope`, then a trimmed mean. The slope
/// comes from the dense profile, not from the few neighbours, whose heights
/// carry the noise (a local regression would flatten it, and bias the Z-locked
/// end rings, whose neighbours all lie on one side).
fn vertex_radius(neighbours: &[(f64, f64)], z: f64, slope: f64, scratch: &mut Vec<f64>) -> f64 {
    scratch.clear();
    scratch.extend(neighbours.iter().map(|&(h, rho)| rho - slope * (h - z)));
    let med = linalg::median(scratch);
    let limit = (3.5 * linalg::mad_sigma(scratch, med)).max(1e-9);
    let (sum, count) =
        scratch.iter().filter(|r| (*r - med).abs() <= limit).fold((0.0, 0usize), |(s, c), r| (s + r, c + 1));
    if count == 0 {
        med
    } else {
        sum / count as f64
    }
}

/// The points that can be some vertex's neighbours, per ring: those within
/// 1.5 expected neighbourhood radii of the ring's height. When such bands
/// would overlap (rings closer than that), one band holds every point.
fn ring_bands(local: &[V3], ring_z: &[f64], lock: &ZLock, bins: &[ProfileBin], k: usize) -> Vec<Vec<u32>> {
    let mean_radius = bins.iter().map(|b| b.rho).sum::<f64>() / bins.len() as f64;
    let areal_density = local.len() as f64 / (TAU * mean_radius * lock.height);
    let reach = 1.5 * (k as f64 / (std::f64::consts::PI * areal_density)).sqrt();
    let spacing = ring_z[1] - ring_z[0];
    if 2.0 * reach >= spacing {
        return vec![(0..local.len() as u32).collect()];
    }
    let mut bands = vec![Vec::new(); ring_z.len()];
    for (i, p) in local.iter().enumerate() {
        let ring = ((p[2] - lock.z_min) / spacing).round();
        if ring >= 0.0 && (ring as usize) < ring_z.len() && (p[2] - ring_z[ring as usize]).abs() <= reach {
            bands[ring as usize].push(i as u32);
        }
    }
    bands
}

/// A k-d tree over `band` (f32: the tree only selects neighbours, whose radii
/// are then taken from `local` in f64).
fn band_tree(local: &[V3], band: &[u32]) -> Result<ImmutableKdTree<f32, 3>, ReconstructError> {
    let points: Vec<[f32; 3]> = band.iter().map(|&i| local[i as usize].map(|c| c as f32)).collect();
    ImmutableKdTree::new_from_slice(&points)
        .map_err(|e| ReconstructError::Degenerate(format!("k-d tree: {e:?}")))
}

/// Fits Model 2 to the inliers `local` (via frame).
/// The rings' heights: equal steps between the Z-lock's ends.
fn ring_heights(lock: &ZLock, segments: usize) -> Vec<f64> {
    (0..=segments)
        .map(|k| {
            // The ends are the Z-lock's values exactly, not a sum that rounds.
            if k == segments {
                lock.z_max
            } else {
                lock.z_min + lock.height * k as f64 / segments as f64
            }
        })
        .collect()
}

/// Laplacian smoothing of the vertex radii, around and along the via.
fn smooth(radii: &mut [Vec<f64>], iterations: usize) {
    for _ in 0..iterations {
        let old = radii.to_vec();
        let rings = old.len();
        for k in 0..rings {
            let around = old[k].len();
            for j in 0..around {
                let beside = 0.5 * (old[k][(j + 1) % around] + old[k][(j + around - 1) % around]);
                // Along z the ends have one neighbour; the lock keeps their height.
                let along = match k {
                    0 => old[1][j],
                    k if k == rings - 1 => old[k - 1][j],
                    k => 0.5 * (old[k - 1][j] + old[k + 1][j]),
                };
                radii[k][j] = 0.5 * old[k][j] + 0.25 * (beside + along);
            }
        }
    }
}

pub fn fit(
    local: &[V3],
    bins: &[ProfileBin],
    lock: &ZLock,
    sigma: f64,
    opts: &Model2Options,
) -> Result<Model2, ReconstructError> {
    if opts.around < 3 || opts.segments < 1 || opts.neighbours < 1 {
        return Err(ReconstructError::Degenerate(format!(
            "Model 2 needs ≥ 3 vertices around, ≥ 1 segment and ≥ 1 neighbour (got {}, {}, {})",
            opts.around, opts.segments, opts.neighbours
        )));
    }
    let ring_z = ring_heights(lock, opts.segments);
    let angles: Vec<f64> = (0..opts.around).map(|j| TAU * j as f64 / opts.around as f64).collect();
    let slopes: Vec<f64> =
        ring_z.iter().map(|&z| profile_fit::profile_slope(bins, lock, sigma, z - lock.z_min)).collect();
    let k = NonZero::new(opts.neighbours).expect("checked ≥ 1");
    // Ring `ring`'s vertex radii from the tree over `band`.
    let fit_ring = |ring: usize, tree: &ImmutableKdTree<f32, 3>, band: &[u32]| -> Vec<f64> {
        let z = ring_z[ring];
        let r = guess_radius(bins, lock, z);
        let (mut neighbours, mut scratch) = (Vec::with_capacity(k.get()), Vec::with_capacity(k.get()));
        angles
            .iter()
            .map(|t| {
                let query = [(r * t.cos()) as f32, (r * t.sin()) as f32, z as f32];
                neighbours.clear();
                neighbours.extend(
                    tree.query(&query).nearest_n::<SquaredEuclidean<f32>>(k).execute().iter().map(|hit| {
                        let p = local[band[hit.item as usize] as usize];
                        (p[2], p[0].hypot(p[1]))
                    }),
                );
                vertex_radius(&neighbours, z, slopes[ring], &mut scratch)
            })
            .collect()
    };
    let bands = ring_bands(local, &ring_z, lock, bins, opts.neighbours);
    if let Some(small) = bands.iter().find(|b| b.len() < opts.neighbours) {
        return Err(ReconstructError::TooFewPoints(small.len()));
    }
    let mut radii: Vec<Vec<f64>> = if bands.len() == ring_z.len() {
        // Small trees, one per ring, built and queried on all cores.
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).min(ring_z.len());
        let chunk = ring_z.len().div_ceil(threads);
        std::thread::scope(|scope| {
            let handles: Vec<_> = (0..ring_z.len())
                .collect::<Vec<_>>()
                .chunks(chunk)
                .map(|rings| {
                    let (rings, bands, fit_ring) = (rings.to_vec(), &bands, &fit_ring);
                    scope.spawn(move || -> Result<Vec<Vec<f64>>, ReconstructError> {
                        rings
                            .iter()
                            .map(|&ring| Ok(fit_ring(ring, &band_tree(local, &bands[ring])?, &bands[ring])))
                            .collect()
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("ring worker panicked"))
                .collect::<Result<Vec<_>, _>>()
        })?
        .into_iter()
        .flatten()
        .collect()
    } else {
        let tree = band_tree(local, &bands[0])?;
        (0..ring_z.len()).map(|ring| fit_ring(ring, &tree, &bands[0])).collect()
    };
    smooth(&mut radii, opts.smooth_iterations);
    let rings: Vec<Vec<V3>> = radii
        .iter()
        .zip(&ring_z)
        .map(|(ring, &z)| ring.iter().zip(&angles).map(|(r, t)| [r * t.cos(), r * t.sin(), z]).collect())
        .collect();
    Ok(Model2 { mesh: Mesh::capped_tube(&rings), radii, ring_z })
}
