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
//! volume, so that the 44 inner rings need no refit (their own noise is the
//! "Model 2's vertices" term). The axis and the inlier mask stay as fitted;
//! the axis's own uncertainty is the "axis and tilt" term.
//!
//! Without noise the bootstrap sees almost no spread, yet the method is not
//! exact: each u is at least `RESOLUTION` (a surface known to it everywhere,
//! for the volume), above the errors measured on noise-free clouds.
//! `BENCHMARKS.md` checks that the truth falls within ±2u in about 95 % of
//! noisy clouds.

use rand::{Rng, SeedableRng};
use serde::Serialize;

use super::axis::{AxisSpread, Cylindrical};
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

/// How a term of the budget is known (GUM's types).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
pub enum TermKind {
    /// From the spread of the data themselves (type A).
    A,
    /// From a model of the method and what the data show (type B).
    B,
    /// What the data cannot estimate: the value taken, stated (type B by assumption).
    #[serde(rename = "assumption")]
    Assumption,
}

/// One named term of the uncertainty budget: its standard uncertainty per CD.
#[derive(Debug, Clone, Serialize)]
pub struct BudgetTerm {
    pub name: &'static str,
    pub kind: TermKind,
    pub u: StandardUncertainty,
    /// How it is found, in one line.
    pub how: String,
}

/// The uncertainty of Model 2's CDs and how it was found.
#[derive(Debug, Clone, Serialize)]
pub struct Uncertainty {
    /// Standard uncertainties u: the root sum of squares of the budget's terms.
    pub u: StandardUncertainty,
    /// Expanded uncertainties U = k u.
    pub expanded: StandardUncertainty,
    pub coverage_factor: f64,
    pub replicates: usize,
    pub method: &'static str,
    /// The terms u is made of (docs/uncertainty.md).
    pub budget: Vec<BudgetTerm>,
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

/// The points near one end, sorted by height: their heights and via-frame
/// positions side by side, so that a replicate reads them in order rather
/// than gathering them from the whole cloud (a cache miss each).
struct EndPoints {
    h: Vec<f64>,
    local: Vec<V3>,
}

/// The original bins (as `profile_bins` makes them) with their spread, and
/// the points near each end.
struct Sample {
    bins: Vec<BinSpread>,
    low: EndPoints,
    high: EndPoints,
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
    let near = |keep: &dyn Fn(f64) -> bool| -> EndPoints {
        let mut near: Vec<usize> = (0..f.inliers.len()).filter(|&i| keep(f.inliers[i].h)).collect();
        near.sort_unstable_by(|&a, &b| f.inliers[a].h.total_cmp(&f.inliers[b].h));
        EndPoints {
            h: near.iter().map(|&i| f.inliers[i].h).collect(),
            local: near.iter().map(|&i| f.local[i]).collect(),
        }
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
    // Each end's points are sorted by height: counting how often each is
    // drawn gives the redrawn points sorted too, with no sort per replicate.
    let mut redraw = |from: &EndPoints| -> Vec<usize> {
        let n = from.h.len();
        let mut drawn = vec![0u32; n];
        for _ in 0..n {
            drawn[rng.random_range(0..n)] += 1;
        }
        let mut redrawn = Vec::with_capacity(n);
        for (i, &times) in drawn.iter().enumerate() {
            redrawn.extend(std::iter::repeat_n(i, times as usize));
        }
        redrawn
    };
    let (low, high) = (redraw(&s.low), redraw(&s.high));
    let heights =
        |end: &EndPoints, drawn: &[usize]| -> Vec<f64> { drawn.iter().map(|&i| end.h[i]).collect() };
    // Each end's spread is held at the original's: refitted per replicate it
    // would cost 20 × the replicate, and the end moves little with it.
    let lock = profile_fit::lock_ends(
        &heights(&s.low, &low),
        &heights(&s.high, &high),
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
    let local: Vec<V3> =
        low.iter().map(|&i| s.low.local[i]).chain(high.iter().map(|&i| s.high.local[i])).collect();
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

/// The replicates' CDs, `replicates` of them, on all cores; deterministic. A
/// replicate the method cannot measure (its redrawn end too sparse for a ring)
/// is left out, with a warning; if half of them fail, the first error stands.
pub(super) fn bootstrap(f: &Fitted, replicates: usize) -> Result<Vec<CriticalDimensions>, ReconstructError> {
    let s = sample(f);
    let seeds: Vec<u64> = (0..replicates as u64).collect();
    let (done, failed): (Vec<_>, Vec<_>) =
        crate::parallel::map(&seeds, |&seed| replicate(f, &s, seed)).into_iter().partition(Result::is_ok);
    if 2 * failed.len() >= replicates.max(1) {
        return Err(failed.into_iter().next().and_then(Result::err).expect("a failed replicate"));
    }
    if let Some(Err(e)) = failed.first() {
        tracing::warn!("{} of {replicates} bootstrap replicates left out: {e}", failed.len());
    }
    Ok(done.into_iter().map(Result::unwrap).collect())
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

/// What the budget's type B terms read, beside the replicates.
pub(super) struct BudgetInputs<'a> {
    /// The lateral area, µm² (the volume's share of the resolution).
    pub area: f64,
    pub lock: &'a ZLock,
    pub ends: &'a EndSensitivity,
    /// The wall's noise σ, µm.
    pub sigma: f64,
    /// Model 2's CDs.
    pub cds: &'a CriticalDimensions,
    /// The waist (z, r) found with the hinge's window halved.
    pub narrow_waist: (f64, f64),
    /// What bridging a gap with the template may miss (`bridged_gap`).
    pub bridge: BridgedGap,
    /// How well the slabs fixed the axis, and Model 2 that an axis error moves.
    pub axis: AxisSpread,
    pub model2: &'a model2::Model2,
}

/// The rings bridged across a gap take the template's radius; how far off it
/// may be there is read where it can be checked: the template's mean misfit
/// to the profile over windows as long as the gap, beside it.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct BridgedGap {
    pub rings: usize,
    /// The largest mean misfit of those windows, µm.
    pub misfit: f64,
    /// The volume's standard uncertainty, µm³: the misfit over the bridged
    /// rings' share of the wall, all moved together.
    pub volume: f64,
}

/// Windows checked on each side of a gap.
const BRIDGE_WINDOWS: usize = 3;

impl BridgedGap {
    /// The gap of `model2`'s bridged rings, checked against `bins` (heights
    /// above the bottom end) and the `template`'s radius at such a height.
    pub fn of(
        model2: &model2::Model2,
        bins: &[ProfileBin],
        lock: &ZLock,
        template: &dyn Fn(f64) -> f64,
    ) -> Self {
        let (Some(&first), Some(&last)) = (model2.bridged.first(), model2.bridged.last()) else {
            return Self::default();
        };
        let z = |k: usize| model2.ring_z[k] - lock.z_min;
        let spacing = lock.height / (model2.ring_z.len() - 1) as f64;
        let (from, to) = (z(first) - 0.5 * spacing, z(last) + 0.5 * spacing);
        let length = to - from;
        let misfit_over = |a: f64, b: f64| {
            let inside: Vec<f64> = bins
                .iter()
                .filter(|bin| (a..b).contains(&bin.z))
                .map(|bin| bin.rho - template(bin.z))
                .collect();
            (inside.len() >= 4).then(|| (inside.iter().sum::<f64>() / inside.len() as f64).abs())
        };
        let windows = (1..=BRIDGE_WINDOWS).flat_map(|j| {
            let j = j as f64;
            [(from - j * length, from - (j - 1.0) * length), (to + (j - 1.0) * length, to + j * length)]
        });
        let misfit = windows
            .filter(|(a, b)| *a >= 0.0 && *b <= lock.height)
            .filter_map(|(a, b)| misfit_over(a, b))
            .fold(0.0, f64::max);
        let volume = model2.bridged.iter().map(|&k| model2.volume_per_radius(k) * misfit).sum();
        Self { rings: model2.bridged.len(), misfit, volume }
    }
}

impl StandardUncertainty {
    fn map2(self, other: Self, f: impl Fn(f64, f64) -> f64) -> Self {
        Self {
            d_top: f(self.d_top, other.d_top),
            d_waist: f(self.d_waist, other.d_waist),
            d_bottom: f(self.d_bottom, other.d_bottom),
            height: f(self.height, other.height),
            z_waist: f(self.z_waist, other.z_waist),
            volume: f(self.volume, other.volume),
        }
    }

    fn scaled(self, k: f64) -> Self {
        self.map2(self, |a, _| k * a)
    }
}

/// The budget of Model 2's CDs (docs/uncertainty.md) and their combined and
/// expanded uncertainties.
pub(super) fn summarise(replicates: &[CriticalDimensions], inputs: &BudgetInputs) -> Uncertainty {
    let budget = vec![
        point_noise(replicates),
        BudgetTerm {
            name: "Model 2's vertices",
            kind: TermKind::A,
            u: StandardUncertainty { volume: inputs.model2.vertex_volume_uncertainty(), ..Default::default() },
            how: "each ring's mean radius from its neighbours' spread (the bootstrap moves the volume with the profile only)"
                .into(),
        },
        BudgetTerm {
            name: "bridged gap",
            kind: TermKind::B,
            u: StandardUncertainty { volume: inputs.bridge.volume, ..Default::default() },
            how: format!(
                "{} rings across a gap take the template's radius: its largest mean misfit, {:.4} µm, over windows as long beside it",
                inputs.bridge.rings, inputs.bridge.misfit
            ),
        },
        method_resolution(inputs.area),
        end_model(inputs.lock, inputs.ends),
        end_blur(inputs.lock, inputs.ends, inputs.sigma),
        noise_around_axis(inputs.cds, inputs.sigma, inputs.lock.height),
        waist_model(inputs.cds, inputs.narrow_waist),
        axis_and_tilt(inputs.model2, &inputs.axis),
    ];
    let u = budget.iter().fold(StandardUncertainty::default(), |u, term| u.map2(term.u, f64::hypot));
    let k = COVERAGE_FACTOR;
    Uncertainty {
        u,
        expanded: u.scaled(k),
        coverage_factor: k,
        replicates: replicates.len(),
        method: "GUM budget: bootstrap over points (type A) and named type B terms",
        budget,
    }
}

/// The replicates' standard deviations (type A).
fn point_noise(replicates: &[CriticalDimensions]) -> BudgetTerm {
    let sd = |get: fn(&CriticalDimensions) -> f64| {
        let n = replicates.len() as f64;
        let mean = replicates.iter().map(get).sum::<f64>() / n;
        (replicates.iter().map(|c| (get(c) - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0)).sqrt()
    };
    BudgetTerm {
        name: "point noise",
        kind: TermKind::A,
        u: StandardUncertainty {
            d_top: sd(|c| c.d_top),
            d_waist: sd(|c| c.d_waist),
            d_bottom: sd(|c| c.d_bottom),
            height: sd(|c| c.height),
            z_waist: sd(|c| c.z_waist),
            volume: sd(|c| c.volume),
        },
        how: format!("bootstrap over the points, {} replicates", replicates.len()),
    }
}

/// What noise-free clouds leave, where the bootstrap sees no spread.
fn method_resolution(area: f64) -> BudgetTerm {
    let r = RESOLUTION;
    BudgetTerm {
        name: "method resolution",
        kind: TermKind::B,
        u: StandardUncertainty { d_top: r, d_waist: r, d_bottom: r, height: r, z_waist: r, volume: r * area },
        how: format!("the largest error on noise-free clouds, {r} µm (over the lateral area for the volume)"),
    }
}

/// A ring of points at each end or none, where the counts do not tell.
fn end_model(lock: &ZLock, ends: &EndSensitivity) -> BudgetTerm {
    let [bottom, top] = lock.end_ambiguity;
    BudgetTerm {
        name: "end model",
        kind: TermKind::B,
        u: StandardUncertainty {
            d_top: (ends.diameter[1] * top).abs(),
            d_bottom: (ends.diameter[0] * bottom).abs(),
            height: bottom.hypot(top),
            z_waist: bottom,
            volume: (ends.area[0] * bottom).hypot(ends.area[1] * top),
            ..Default::default()
        },
        how: format!("a ring of points at each end or none: ±{bottom:.4} and ±{top:.4} µm where the points do not tell"),
    }
}

/// An end blurred along the axis more than the wall draws its ring partly from inside.
fn end_blur(lock: &ZLock, ends: &EndSensitivity, sigma: f64) -> BudgetTerm {
    let blur = lock.end_spread.map(|s| (s - sigma).max(0.0));
    BudgetTerm {
        name: "end blur along the axis",
        kind: TermKind::B,
        u: StandardUncertainty {
            d_top: 0.5 * (ends.diameter[1] * blur[1]).abs(),
            d_bottom: 0.5 * (ends.diameter[0] * blur[0]).abs(),
            ..Default::default()
        },
        how: format!(
            "ends blurred along the axis {:.3} and {:.3} µm beyond the wall's noise: half the end's slope times that",
            blur[0], blur[1]
        ),
    }
}

/// Noise around the axis adds between 0 and 2a to each mean distance (a =
/// σ²/4r): a has been taken off (`unblurred_radius`), ±a remains, rectangular.
fn noise_around_axis(cds: &CriticalDimensions, sigma: f64, height: f64) -> BudgetTerm {
    let rectangular = 1.0 / 3f64.sqrt();
    let around =
        |d: f64| 2.0 * super::profile_fit::noise_around_axis_half_width(0.5 * d, sigma) * rectangular;
    BudgetTerm {
        name: "noise around the axis",
        kind: TermKind::Assumption,
        u: StandardUncertainty {
            d_top: around(cds.d_top),
            d_waist: around(cds.d_waist),
            d_bottom: around(cds.d_bottom),
            // ∫ 2π r · σ²/4r dz = π σ² H / 2.
            volume: std::f64::consts::PI * sigma * sigma / 2.0 * height * rectangular,
            ..Default::default()
        },
        how: format!("noise σ = {sigma:.3} µm from along the radius to isotropic: half of σ²/2r taken off, the rest rectangular"),
    }
}

/// An axis off by d moves a mean distance by −direction · d, where direction
/// is the mean direction of the points it rests on: nothing for a ring seen
/// all round, to first order where a wedge is blind. The axis's offset and
/// slope are known from the slabs' centres (`AxisSpread`).
fn axis_and_tilt(model2: &model2::Model2, axis: &AxisSpread) -> BudgetTerm {
    let (ua, ub) = (axis.offset_u(), axis.slope_u());
    let g = model2.volume_axis_sensitivity(axis.mean_height);
    let volume = (0..2).map(|c| (g[0][c] * ua).powi(2) + (g[1][c] * ub).powi(2)).sum::<f64>().sqrt();
    let end = |k: usize| {
        let [x, y] = model2.ring_direction[k];
        2.0 * x.hypot(y) * ua.hypot((model2.ring_z[k] - axis.mean_height) * ub)
    };
    BudgetTerm {
        name: "axis and tilt",
        kind: TermKind::A,
        u: StandardUncertainty { d_bottom: end(0), d_top: end(model2.ring_z.len() - 1), volume, ..Default::default() },
        how: format!(
            "the axis from {} slabs' centres (scatter {:.4} µm): offset ±{:.5} µm, slope ±{:.2e}, through each ring's mean direction",
            axis.slabs, axis.centre_scatter, ua, ub
        ),
    }
}

/// The hinge fit's waist against the same fit over half the window.
fn waist_model(cds: &CriticalDimensions, (z_narrow, r_narrow): (f64, f64)) -> BudgetTerm {
    BudgetTerm {
        name: "waist model",
        kind: TermKind::B,
        u: StandardUncertainty {
            d_waist: 2.0 * (0.5 * cds.d_waist - r_narrow).abs(),
            z_waist: (cds.z_waist - z_narrow).abs(),
            ..Default::default()
        },
        how: format!(
            "the hinge fit's waist over ±{:.1} % of H against ±{:.1} %",
            100.0 * super::profile_fit::WAIST_WINDOW,
            50.0 * super::profile_fit::WAIST_WINDOW
        ),
    }
}

/// Model 2's uncertainty: a bootstrap of `replicates` over the points, beside
/// the budget's type-B terms (the waist with a narrower window, the bridged
/// gap, the axis).
pub(super) fn of_model2(
    r: &super::Reconstruction,
    fitted: &Fitted,
    replicates: usize,
    (narrow_waist, bridge, axis): ((f64, f64), BridgedGap, AxisSpread),
) -> Result<Uncertainty, ReconstructError> {
    let mut replicates = bootstrap(fitted, replicates)?;
    // Each replicate is read as the via was: a V-shape's waist is its narrow end.
    replicates.iter_mut().for_each(|c| drop(super::single_taper(c, fitted.sigma)));
    let ends = EndSensitivity::of(&r.model2);
    let inputs = BudgetInputs {
        area: r.model2.lateral_area(),
        lock: fitted.lock,
        ends: &ends,
        sigma: fitted.sigma,
        cds: &r.model2_cds,
        narrow_waist,
        bridge,
        axis,
        model2: &r.model2,
    };
    Ok(summarise(&replicates, &inputs))
}
