//! Model 2, the paper's main model: a cylindrical template of 64 vertices
//! around × 45 vertical segments, Z-locked to the via's ends, each vertex moved
//! radially onto the cloud by a robust fit over its k nearest neighbours.
//!
//! Vertices keep their (θ, z) and move only along their radius, so they cannot
//! collapse onto the same points; each radius is a trimmed mean of the
//! neighbours' radii, each first moved to the vertex's height along the dense
//! profile's slope: it neither copies one point's noise nor, at the Z-locked
//! ends where neighbours are one-sided, picks up the flank's slope.
//!
//! The neighbours are the nearest in angle and height, not in space: the
//! search runs on the points projected onto the ring's cylinder. A ball in
//! space would prefer points inside the radius (per unit area, points at
//! radius ρ thin out as 1/ρ) and those near the guessed radius, and so move
//! every vertex inward by a share of σ²/2r under noise along the radius.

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
    /// Rings in a gap of the cloud, whose radii are the fitted profile's.
    pub bridged: Vec<usize>,
    /// The standard error of each ring's mean radius from its neighbours'
    /// spread, µm (0 for a bridged ring).
    pub ring_se: Vec<f64>,
    /// The mean direction from the axis (x, y) of the points each ring took:
    /// about 0 for a ring seen all round; towards the seen side where a
    /// wedge is blind, so that a shift d of the axis moves its mean radius by
    /// −direction · d (0 for a bridged ring).
    pub ring_direction: Vec<[f64; 2]>,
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

impl Model2 {
    /// The wall's area, µm²: the frustums through the rings' mean radii.
    pub fn lateral_area(&self) -> f64 {
        let r: Vec<f64> = (0..self.radii.len()).map(|k| self.ring_diameter(k) / 2.0).collect();
        (1..r.len())
            .map(|k| {
                std::f64::consts::PI
                    * (r[k] + r[k - 1])
                    * (self.ring_z[k] - self.ring_z[k - 1]).hypot(r[k] - r[k - 1])
            })
            .sum()
    }

    /// ∂V/∂r̄_k, µm²: how ring k's mean radius moves [`Model2::volume`], 2π r_k
    /// times the ring's share of the height (half a spacing at an end).
    pub fn volume_per_radius(&self, k: usize) -> f64 {
        let z = &self.ring_z;
        let below = if k > 0 { z[k] - z[k - 1] } else { 0.0 };
        let above = if k + 1 < z.len() { z[k + 1] - z[k] } else { 0.0 };
        std::f64::consts::PI * self.ring_diameter(k) * 0.5 * (below + above)
    }

    /// The standard uncertainty of [`Model2::volume`] from the rings' own
    /// spread, µm³: the rings are independent of each other.
    pub fn vertex_volume_uncertainty(&self) -> f64 {
        (0..self.ring_z.len())
            .map(|k| (self.volume_per_radius(k) * self.ring_se[k]).powi(2))
            .sum::<f64>()
            .sqrt()
    }

    /// How an error of the axis moves the volume: (∂V/∂a, ∂V/∂b) per
    /// coordinate for an axis off by a + b (z − `mean_height`), µm² and µm³.
    pub fn volume_axis_sensitivity(&self, mean_height: f64) -> [[f64; 2]; 2] {
        let mut g = [[0.0; 2]; 2];
        for k in 0..self.ring_z.len() {
            let weight = self.volume_per_radius(k);
            for (c, direction) in self.ring_direction[k].iter().enumerate() {
                g[0][c] -= weight * direction;
                g[1][c] -= weight * direction * (self.ring_z[k] - mean_height);
            }
        }
        g
    }

    /// The volume the straight segments between rings miss (or add) where
    /// the profile curves: the dense profile's volume less that of the same
    /// profile sampled at the rings' heights (+0.03 % for the paper's via).
    ///
    /// The profile is smoothed first (`profile_fit::smoothed`): sampled at
    /// the rings, each 0.5 µm bin's noise would enter the volume unaveraged,
    /// ±100 µm³ at σ = 0.3 µm, more than the curvature it corrects.
    pub fn between_rings_volume(&self, bins: &[ProfileBin], lock: &ZLock) -> f64 {
        let smooth = profile_fit::smoothed(bins, SMOOTHING_REACH);
        let at_rings: Vec<(f64, f64)> =
            self.ring_z.iter().map(|&z| (z - lock.z_min, guess_radius(&smooth, lock, z))).collect();
        profile_fit::profile_volume(&smooth, lock) - profile_fit::frustum_volume(&at_rings)
    }
}

/// The curvature between rings is read from the profile smoothed over this
/// reach, µm: a tenth of the paper's ring spacing to each side.
const SMOOTHING_REACH: f64 = 5.0;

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
/// end rings, whose neighbours all lie on one side). Also returns the kept
/// radii's variance about that mean (0 with fewer than two kept).
fn vertex_radius(neighbours: &[(f64, f64)], z: f64, slope: f64, scratch: &mut Vec<f64>) -> (f64, f64) {
    scratch.clear();
    scratch.extend(neighbours.iter().map(|&(h, rho)| rho - slope * (h - z)));
    let med = linalg::median(scratch);
    let limit = (3.5 * linalg::mad_sigma(scratch, med)).max(1e-9);
    let kept = || scratch.iter().filter(|r| (*r - med).abs() <= limit);
    let (sum, count) = kept().fold((0.0, 0usize), |(s, c), r| (s + r, c + 1));
    if count == 0 {
        return (med, 0.0);
    }
    let mean = sum / count as f64;
    let variance =
        if count > 1 { kept().map(|r| (r - mean).powi(2)).sum::<f64>() / (count - 1) as f64 } else { 0.0 };
    (mean, variance)
}

/// One ring's vertex radii, the standard error of their mean radius, and
/// the mean direction from the axis of the points they took.
struct Ring {
    radii: Vec<f64>,
    se: f64,
    direction: [f64; 2],
}

/// The standard error of a ring's mean radius: the ring's mean is a weighted
/// mean of its neighbours' radii, a point counted once per vertex that takes
/// it (neighbourhoods overlap around the ring), so its variance is the
/// points' variance `variance` times Σ wᵢ², wᵢ = (uses of i) / (all uses).
/// Rings lie further apart than a neighbourhood reaches, so rings are
/// independent of each other.
fn ring_standard_error(uses: &mut [u32], variance: f64) -> f64 {
    uses.sort_unstable();
    let total = uses.len() as f64;
    let sum_w2: f64 = uses.chunk_by(|a, b| a == b).map(|run| (run.len() as f64 / total).powi(2)).sum();
    (variance * sum_w2).sqrt()
}

/// The points that can be some vertex's neighbours, per ring: those within
/// 1.5 expected neighbourhood radii of the ring's height. When such bands
/// would overlap (rings closer than that), one band holds every point.
/// `cloud_points`: the points on the whole wall (`local` may hold only some).
fn ring_bands(
    local: &[V3],
    cloud_points: usize,
    ring_z: &[f64],
    lock: &ZLock,
    bins: &[ProfileBin],
    k: usize,
) -> Vec<Vec<u32>> {
    let mean_radius = bins.iter().map(|b| b.rho).sum::<f64>() / bins.len() as f64;
    let areal_density = cloud_points as f64 / (TAU * mean_radius * lock.height);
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

/// A k-d tree over `band` projected onto the cylinder of radius `radius`, so
/// that distances are in angle and height only (f32: the tree only selects
/// neighbours, whose radii are then taken from `local` in f64).
fn band_tree(local: &[V3], band: &[u32], radius: f64) -> Result<ImmutableKdTree<f32, 3>, ReconstructError> {
    let points: Vec<[f32; 3]> = band
        .iter()
        .map(|&i| {
            let p = local[i as usize];
            let scale = radius / linalg::radius(p[0], p[1]).max(1e-12);
            [(p[0] * scale) as f32, (p[1] * scale) as f32, p[2] as f32]
        })
        .collect();
    ImmutableKdTree::new_from_slice(&points)
        .map_err(|e| ReconstructError::Degenerate(format!("k-d tree: {e:?}")))
}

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

/// What every ring's fit shares: the rings' heights and profile slopes, the
/// vertices' angles, the neighbour count.
struct RingFit<'a> {
    local: &'a [V3],
    bins: &'a [ProfileBin],
    lock: &'a ZLock,
    ring_z: Vec<f64>,
    slopes: Vec<f64>,
    angles: Vec<f64>,
    k: NonZero<usize>,
    /// The wall's noise σ, µm.
    sigma: f64,
}

impl<'a> RingFit<'a> {
    fn new(
        local: &'a [V3],
        bins: &'a [ProfileBin],
        lock: &'a ZLock,
        sigma: f64,
        opts: &Model2Options,
    ) -> Result<Self, ReconstructError> {
        if opts.around < 3 || opts.segments < 1 || opts.neighbours < 1 {
            return Err(ReconstructError::Degenerate(format!(
                "Model 2 needs ≥ 3 vertices around, ≥ 1 segment and ≥ 1 neighbour (got {}, {}, {})",
                opts.around, opts.segments, opts.neighbours
            )));
        }
        let ring_z = ring_heights(lock, opts.segments);
        let slopes =
            ring_z.iter().map(|&z| profile_fit::profile_slope(bins, lock, sigma, z - lock.z_min)).collect();
        let angles = (0..opts.around).map(|j| TAU * j as f64 / opts.around as f64).collect();
        let k = NonZero::new(opts.neighbours).expect("checked ≥ 1");
        Ok(Self { local, bins, lock, ring_z, slopes, angles, k, sigma })
    }

    /// The points that can be each ring's vertices' neighbours (see `ring_bands`).
    fn all_bands(&self, cloud_points: usize) -> Vec<Vec<u32>> {
        ring_bands(self.local, cloud_points, &self.ring_z, self.lock, self.bins, self.k.get())
    }

    /// `bands`, once the bands of `rings` hold k points each.
    fn checked(&self, bands: Vec<Vec<u32>>, rings: &[usize]) -> Result<Vec<Vec<u32>>, ReconstructError> {
        let checked = |ring: &usize| if bands.len() == 1 { &bands[0] } else { &bands[*ring] };
        match rings.iter().map(checked).find(|b| b.len() < self.k.get()) {
            Some(small) => Err(ReconstructError::TooFewPoints(small.len())),
            None => Ok(bands),
        }
    }

    /// The radius of the cylinder that ring `ring`'s neighbours are sought
    /// on: the dense profile's there.
    fn search_radius(&self, ring: usize) -> f64 {
        guess_radius(self.bins, self.lock, self.ring_z[ring])
    }

    /// Ring `ring`'s vertex radii from the tree over `band`, projected onto
    /// the cylinder of radius `r`.
    fn ring(&self, ring: usize, tree: &ImmutableKdTree<f32, 3>, band: &[u32], r: f64) -> Ring {
        let z = self.ring_z[ring];
        let (mut neighbours, mut scratch) =
            (Vec::with_capacity(self.k.get()), Vec::with_capacity(self.k.get()));
        let mut uses = Vec::with_capacity(self.k.get() * self.angles.len());
        let (mut variance, mut direction) = (0.0, [0.0; 2]);
        let radii = self
            .angles
            .iter()
            .map(|t| {
                let query = [(r * t.cos()) as f32, (r * t.sin()) as f32, z as f32];
                neighbours.clear();
                for hit in tree.query(&query).nearest_n::<SquaredEuclidean<f32>>(self.k).execute() {
                    let p = self.local[band[hit.item as usize] as usize];
                    let rho = linalg::radius(p[0], p[1]);
                    neighbours.push((p[2], rho));
                    uses.push(hit.item);
                    direction = [direction[0] + p[0] / rho.max(1e-12), direction[1] + p[1] / rho.max(1e-12)];
                }
                let (radius, spread) = vertex_radius(&neighbours, z, self.slopes[ring], &mut scratch);
                variance += spread / self.angles.len() as f64;
                // As the profile's bins are: half of what noise around the axis adds, off.
                profile_fit::unblurred_radius(radius, self.sigma)
            })
            .collect();
        let count = uses.len().max(1) as f64;
        Ring { radii, se: ring_standard_error(&mut uses, variance), direction: direction.map(|d| d / count) }
    }

    /// Ring `ring`'s vertex radii, with its own tree when bands are per ring.
    fn ring_alone(&self, ring: usize, bands: &[Vec<u32>]) -> Result<Ring, ReconstructError> {
        let band = if bands.len() == self.ring_z.len() { &bands[ring] } else { &bands[0] };
        let r = self.search_radius(ring);
        Ok(self.ring(ring, &band_tree(self.local, band, r)?, band, r))
    }
}

/// The mean diameters of the bottom and the top ring alone, as `fit` would
/// give them from a wall of `cloud_points` points of which `local` holds
/// those near the ends: the bootstrap's replicates need only these.
pub fn end_ring_diameters(
    local: &[V3],
    cloud_points: usize,
    bins: &[ProfileBin],
    lock: &ZLock,
    sigma: f64,
    opts: &Model2Options,
) -> Result<(f64, f64), ReconstructError> {
    let fit = RingFit::new(local, bins, lock, sigma, opts)?;
    let bands = fit.checked(fit.all_bands(cloud_points), &[0, opts.segments])?;
    let diameter = |ring: Ring| 2.0 * ring.radii.iter().sum::<f64>() / ring.radii.len() as f64;
    Ok((diameter(fit.ring_alone(0, &bands)?), diameter(fit.ring_alone(opts.segments, &bands)?)))
}

/// Fits Model 2 to the inliers `local` (via frame). A ring in a gap of the
/// cloud (fewer points near its height than a vertex needs) is bridged: its
/// vertices take `bridge(h)`, the fitted profile's radius at its height h
/// above the bottom end, and its index is listed in `Model2::bridged`.
pub fn fit(
    local: &[V3],
    bins: &[ProfileBin],
    lock: &ZLock,
    sigma: f64,
    opts: &Model2Options,
    bridge: &(dyn Fn(f64) -> f64 + Sync),
) -> Result<Model2, ReconstructError> {
    let fit = RingFit::new(local, bins, lock, sigma, opts)?;
    let rings = fit.ring_z.len();
    let all_bands = fit.all_bands(local.len());
    let bridged: Vec<usize> = if all_bands.len() == rings {
        (1..rings - 1).filter(|&k| all_bands[k].len() < opts.neighbours).collect()
    } else {
        Vec::new()
    };
    // The end rings are where the Z-lock found points: never bridged, and
    // refused below if they lack points all the same.
    let fitted: Vec<usize> = (0..rings).filter(|k| !bridged.contains(k)).collect();
    let bands = fit.checked(all_bands, &fitted)?;
    // A bridged ring's radii are the template's: its spread is the template fit's, not counted here.
    let bridge_ring = |k: usize| Ring {
        radii: vec![bridge(fit.ring_z[k] - lock.z_min); fit.angles.len()],
        se: 0.0,
        direction: [0.0; 2],
    };
    let fitted_rings: Vec<Ring> = if bands.len() == rings {
        // Small trees, one per ring, built and queried on all cores.
        let ring_ids: Vec<usize> = (0..rings).collect();
        crate::parallel::map(&ring_ids, |&ring| {
            if bridged.contains(&ring) {
                Ok(bridge_ring(ring))
            } else {
                fit.ring_alone(ring, &bands)
            }
        })
        .into_iter()
        .collect::<Result<_, ReconstructError>>()?
    } else {
        // One tree for all rings, on the mean radius's cylinder.
        let r = bins.iter().map(|b| b.rho).sum::<f64>() / bins.len() as f64;
        let tree = band_tree(local, &bands[0], r)?;
        (0..rings).map(|ring| fit.ring(ring, &tree, &bands[0], r)).collect()
    };
    let ring_se = fitted_rings.iter().map(|r| r.se).collect();
    let ring_direction = fitted_rings.iter().map(|r| r.direction).collect();
    let mut radii: Vec<Vec<f64>> = fitted_rings.into_iter().map(|r| r.radii).collect();
    smooth(&mut radii, opts.smooth_iterations);
    let rings: Vec<Vec<V3>> = radii
        .iter()
        .zip(&fit.ring_z)
        .map(|(ring, &z)| ring.iter().zip(&fit.angles).map(|(r, t)| [r * t.cos(), r * t.sin(), z]).collect())
        .collect();
    Ok(Model2 {
        mesh: Mesh::capped_tube(&rings),
        radii,
        ring_z: fit.ring_z,
        bridged,
        ring_se,
        ring_direction,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_point_two_vertices_share_weighs_twice() {
        // Points 1 and 2 each once, point 7 twice: weights ¼, ¼, ½.
        let se = ring_standard_error(&mut [7, 1, 7, 2], 4.0);
        assert!((se - (4.0f64 * (1.0 / 16.0 + 1.0 / 16.0 + 0.25)).sqrt()).abs() < 1e-12, "{se}");
    }
}
