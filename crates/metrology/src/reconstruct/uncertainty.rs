//! Standard uncertainties of Model 2's critical dimensions, by a bootstrap
//! over the points.
//!
//! Each replicate draws points with replacement and repeats what the CDs rest
//! on: the Z-lock's ends (height), Model 2's two end rings (d_top, d_bottom),
//! and the binned profile with the waist from the dense cloud (d_waist,
//! z_waist). To keep a replicate at a few ms, the ends and their rings are
//! redrawn from the points within `END_REACH` of each end, and each 0.5 µm
//! bin's mean height and radius are drawn from their own standard errors (the
//! bootstrap's distribution of a mean of hundreds of points). The replicate's
//! volume is Model 2's volume moved by the change in the binned profile's
//! volume, so that the 44 inner rings need no refit. The axis and the inlier
//! mask stay as fitted: at these point counts the tilt is known to thousandths
//! of a degree, which moves no CD.
//!
//! Without noise the bootstrap sees almost no spread, yet the method is not
//! exact: each u is at least `RESOLUTION` (a surface known to it everywhere,
//! for the volume), above the errors measured on noise-free clouds.
//! `BENCHMARKS.md` checks that the truth falls within ±2u in about 95 % of
//! noisy clouds.

use rand::{Rng, SeedableRng};
use serde::Serialize;

use super::axis::Cylindrical;
use super::linalg::V3;
use super::model2::{self, Model2Options};
use super::profile_fit::{self, ProfileBin, ZLock};
use super::{CriticalDimensions, ReconstructError};

/// The expanded uncertainty's coverage factor: U = k u, about 95 %.
pub const COVERAGE_FACTOR: f64 = 2.0;

/// Standard uncertainties (µm, µm³), one per critical dimension.
#[derive(Debug, Clone, Copy, Default, Serialize, serde::Deserialize)]
pub struct StandardUncertainty {
    pub d_top: f64,
    pub d_waist: f64,
    pub d_bottom: f64,
    pub height: f64,
    pub z_waist: f64,
    pub volume: f64,
}

/// The uncertainty of Model 2's CDs and how it was found.
#[derive(Debug, Clone, Serialize)]
pub struct Uncertainty {
    /// Standard uncertainties u.
    pub u: StandardUncertainty,
    /// Expanded uncertainties U = k u.
    pub expanded: StandardUncertainty,
    pub coverage_factor: f64,
    pub replicates: usize,
    pub method: &'static str,
}

/// The points within this height of an end are redrawn for its Z-lock and
/// its ring: the Z-lock looks 23 µm + 16 σ in, a ring's neighbours a few µm.
const END_REACH: f64 = 40.0;
/// The smallest standard uncertainty of a length, µm: noise-free clouds of the
/// paper's density give errors up to 0.6 nm (`BENCHMARKS.md`).
pub const RESOLUTION: f64 = 1e-3;

/// What a replicate repeats, as the original reconstruction had it.
pub(super) struct Fitted<'a> {
    /// The inliers in the via frame, and the same points as (h, ρ).
    pub local: &'a [V3],
    pub inliers: &'a [Cylindrical],
    pub sigma: f64,
    pub lock: &'a ZLock,
    pub model2_volume: f64,
    pub model2: &'a Model2Options,
}

/// A profile bin's means and their standard errors, heights in the via frame.
#[derive(Clone, Copy, Default)]
struct BinSpread {
    h: f64,
    rho: f64,
    se_h: f64,
    se_rho: f64,
    count: usize,
}

/// The original bins (as `profile_bins` makes them) with their spread, and
/// the points near each end, sorted by height.
struct Sample {
    bins: Vec<BinSpread>,
    low: Vec<usize>,
    high: Vec<usize>,
    /// Where `low` starts and `high` stops.
    bounds: (f64, f64),
    volume: f64,
}

fn sample(f: &Fitted) -> Sample {
    let lock = f.lock;
    let original = profile_fit::profile_bins(f.inliers, lock, 0.5, f.sigma);
    let n_bins = ((lock.height / 0.5).ceil() as usize).max(1);
    let mut sums = vec![[0.0f64; 5]; n_bins];
    for c in f.inliers {
        let z = c.h - lock.z_min;
        if (0.0..=lock.height).contains(&z) {
            let s = &mut sums[((z / 0.5) as usize).min(n_bins - 1)];
            *s = [s[0] + 1.0, s[1] + c.h, s[2] + c.h * c.h, s[3] + c.rho, s[4] + c.rho * c.rho];
        }
    }
    let se = |n: f64, sum: f64, squares: f64| ((squares / n - (sum / n).powi(2)).max(0.0) / n).sqrt();
    let spread: Vec<(f64, f64)> =
        sums.iter().filter(|s| s[0] > 0.0).map(|s| (se(s[0], s[1], s[2]), se(s[0], s[3], s[4]))).collect();
    let bins = original
        .iter()
        .zip(spread)
        .map(|(b, (se_h, se_rho))| BinSpread {
            h: b.z + lock.z_min,
            rho: b.rho,
            se_h,
            se_rho,
            count: b.count,
        })
        .collect();
    let near = |keep: &dyn Fn(f64) -> bool| -> Vec<usize> {
        let mut near: Vec<usize> = (0..f.inliers.len()).filter(|&i| keep(f.inliers[i].h)).collect();
        near.sort_unstable_by(|&a, &b| f.inliers[a].h.total_cmp(&f.inliers[b].h));
        near
    };
    // As far past each end as the Z-lock's own fit reads.
    let beyond = super::ends::reach_beyond(f.sigma);
    let bounds = (lock.z_min - beyond, lock.z_max + beyond);
    Sample {
        bins,
        low: near(&|h| h > bounds.0 && h < lock.z_min + END_REACH),
        high: near(&|h| h < bounds.1 && h > lock.z_max - END_REACH),
        bounds,
        volume: profile_fit::profile_volume(&original, lock),
    }
}

/// One replicate's CDs, drawn by `seed`.
fn replicate(f: &Fitted, s: &Sample, seed: u64) -> Result<CriticalDimensions, ReconstructError> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    // `from` is sorted by height: counting how often each point is drawn
    // gives the redrawn points sorted too, with no sort per replicate.
    let mut redraw = |from: &[usize]| -> Vec<usize> {
        let mut drawn = vec![0u32; from.len()];
        for _ in 0..from.len() {
            drawn[rng.random_range(0..from.len())] += 1;
        }
        from.iter().zip(&drawn).flat_map(|(&i, &n)| std::iter::repeat_n(i, n as usize)).collect()
    };
    let ends: Vec<usize> = [redraw(&s.low), redraw(&s.high)].concat();
    let sorted_heights = |idx: &[usize]| -> Vec<f64> { idx.iter().map(|&i| f.inliers[i].h).collect() };
    // Each end's spread is held at the original's: refitted per replicate it
    // would cost 20 × the replicate, and the end moves little with it.
    let lock = profile_fit::lock_ends(
        &sorted_heights(&ends[..s.low.len()]),
        &sorted_heights(&ends[s.low.len()..]),
        s.bounds,
        f.sigma,
        Some(f.lock.end_spread),
    )?;
    let normal = rand_distr::StandardNormal;
    let bins: Vec<ProfileBin> = s
        .bins
        .iter()
        .map(|b| {
            let (dh, dr): (f64, f64) = (rng.sample(normal), rng.sample(normal));
            ProfileBin { z: b.h + b.se_h * dh - lock.z_min, rho: b.rho + b.se_rho * dr, count: b.count }
        })
        .filter(|b| (0.0..=lock.height).contains(&b.z))
        .collect();
    let (z_waist, r_waist) = profile_fit::waist_from_cloud(&bins, &lock);
    let local: Vec<V3> = ends.iter().map(|&i| f.local[i]).collect();
    let (d_bottom, d_top) =
        model2::end_ring_diameters(&local, f.local.len(), &bins, &lock, f.sigma, f.model2)?;
    Ok(CriticalDimensions {
        d_top,
        d_waist: 2.0 * r_waist,
        d_bottom,
        height: lock.height,
        z_waist,
        waist_ratio: z_waist / lock.height,
        volume: f.model2_volume + profile_fit::profile_volume(&bins, &lock) - s.volume,
    })
}

/// The replicates' CDs, `replicates` of them, on all cores; deterministic.
pub(super) fn bootstrap(f: &Fitted, replicates: usize) -> Result<Vec<CriticalDimensions>, ReconstructError> {
    let s = sample(f);
    let seeds: Vec<u64> = (0..replicates as u64).collect();
    crate::parallel::map(&seeds, |&seed| replicate(f, &s, seed)).into_iter().collect()
}

/// How Model 2's CDs move with each end of the Z-lock, per µm it moves
/// outwards, bottom then top: for the ends' ambiguity (`ZLock::end_ambiguity`).
pub(super) struct EndSensitivity {
    /// d_bottom's and d_top's change, from the end rings and their neighbours.
    pub diameter: [f64; 2],
    /// The cross-sections at the ends, µm²: the volume's change.
    pub area: [f64; 2],
}

impl EndSensitivity {
    pub fn of(model2: &super::Model2) -> Self {
        let last = model2.ring_z.len() - 1;
        let slope = |a: usize, b: usize| {
            (model2.ring_diameter(b) - model2.ring_diameter(a)) / (model2.ring_z[b] - model2.ring_z[a])
        };
        let area = |k: usize| std::f64::consts::PI * (0.5 * model2.ring_diameter(k)).powi(2);
        // Outwards is down at the bottom, up at the top.
        Self { diameter: [-slope(0, 1), slope(last - 1, last)], area: [area(0), area(last)] }
    }
}

/// The standard deviations of the replicates' CDs, each at least the
/// method's `RESOLUTION` (for the volume: over the lateral `area`, µm²),
/// with the ends' ambiguity added where `lock` has one (a type B term: a
/// bias the bootstrap cannot see, taken as one standard uncertainty).
pub(super) fn summarise(
    replicates: &[CriticalDimensions],
    area: f64,
    lock: &ZLock,
    ends: &EndSensitivity,
) -> Uncertainty {
    let sd = |get: fn(&CriticalDimensions) -> f64, floor: f64| {
        let n = replicates.len() as f64;
        let mean = replicates.iter().map(get).sum::<f64>() / n;
        let sd =
            (replicates.iter().map(|c| (get(c) - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0)).sqrt();
        sd.max(floor)
    };
    let [bottom, top] = lock.end_ambiguity;
    let with = |u: f64, terms: &[f64]| terms.iter().fold(u, |u, t| u.hypot(*t));
    let u = StandardUncertainty {
        d_top: with(sd(|c| c.d_top, RESOLUTION), &[ends.diameter[1] * top]),
        d_waist: sd(|c| c.d_waist, RESOLUTION),
        d_bottom: with(sd(|c| c.d_bottom, RESOLUTION), &[ends.diameter[0] * bottom]),
        height: with(sd(|c| c.height, RESOLUTION), &[bottom, top]),
        z_waist: with(sd(|c| c.z_waist, RESOLUTION), &[bottom]),
        volume: with(sd(|c| c.volume, RESOLUTION * area), &[ends.area[0] * bottom, ends.area[1] * top]),
    };
    let k = COVERAGE_FACTOR;
    let expanded = StandardUncertainty {
        d_top: k * u.d_top,
        d_waist: k * u.d_waist,
        d_bottom: k * u.d_bottom,
        height: k * u.height,
        z_waist: k * u.z_waist,
        volume: k * u.volume,
    };
    Uncertainty {
        u,
        expanded,
        coverage_factor: k,
        replicates: replicates.len(),
        method: if bottom.max(top) >= RESOLUTION {
            "bootstrap over points, with the ends' ring model (type B)"
        } else {
            "bootstrap over points"
        },
    }
}
