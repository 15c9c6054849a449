//! The radial profile r(z) of a cloud in the via's frame: inlier selection, the
//! Z-axis boundary lock, the waist from the dense cloud, and the profile models
//! fitted to it (the NURBS template, the cylinder and the double cone).

use serde::Serialize;

use super::axis::Cylindrical;
use super::ends;
use super::linalg::{self, golden_section};
use super::ReconstructError;
use crate::geometry::TgvParams;

/// A gap along the axis up to this share of the cloud's extent is bridged
/// (`z_lock`); a longer one ends the via there, and `coverage::check_lock`
/// refuses the cloud when many points lie beyond.
pub const BRIDGED_GAP_SHARE: f64 = 0.12;
/// No gap longer than this is bridged, µm: 12 % of the paper's via, so that a
/// band of 10 % of its height unseen is bridged.
pub const MAX_BRIDGED_GAP: f64 = 60.0;

/// Residuals within max(4 σ, this) of the robust profile are inliers, µm.
const INLIER_FLOOR: f64 = 0.05;

/// The Z-axis boundary lock: the via's ends along its axis, in the via frame.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct ZLock {
    pub z_min: f64,
    pub z_max: f64,
    pub z_center: f64,
    pub height: f64,
    /// How far the bottom and the top end would lie without a ring of
    /// points at them, where the points do not show whether there is one
    /// (`ends::EndFit`), µm; 0 where they do, or where nothing was fitted.
    pub end_ambiguity: [f64; 2],
    /// The bottom's and the top's own spread along the axis, as fitted
    /// (`ends::EndFit`), µm: 0 for a cut end, the noise along the axis else.
    pub end_spread: [f64; 2],
}

impl ZLock {
    pub(crate) fn new(z_min: f64, z_max: f64) -> Self {
        Self {
            z_min,
            z_max,
            z_center: 0.5 * (z_max + z_min),
            height: z_max - z_min,
            end_ambiguity: [0.0; 2],
            end_spread: [0.0; 2],
        }
    }
}

/// One height bin of the profile: mean height, mean radius, point count.
#[derive(Debug, Clone, Copy)]
pub struct ProfileBin {
    pub z: f64,
    pub rho: f64,
    pub count: usize,
}

/// Linear interpolation through `(h, value)` nodes sorted by h, extended
/// linearly beyond the end nodes (the flanks keep their slope to the ends).
fn interpolate(nodes: &[(f64, f64)], h: f64) -> f64 {
    let i = nodes.partition_point(|n| n.0 < h).clamp(1, nodes.len() - 1);
    let ((h0, v0), (h1, v1)) = (nodes[i - 1], nodes[i]);
    if h1 == h0 {
        v0
    } else {
        v0 + (v1 - v0) * (h - h0) / (h1 - h0)
    }
}

/// Inlier mask and the noise σ, from residuals to a median profile in 2 µm bins.
pub fn select_inliers(points: &[Cylindrical]) -> Result<(Vec<bool>, f64), ReconstructError> {
    // The profile and the noise scale are robust statistics: every 4th point
    // estimates them as well as all of them would (the mask covers all points).
    let sample: Vec<Cylindrical> = points.iter().step_by(4).copied().collect();
    let mut hs: Vec<f64> = sample.iter().map(|p| p.h).collect();
    let n = hs.len();
    let lo = *hs.select_nth_unstable_by(n / 200, f64::total_cmp).1;
    let hi = *hs.select_nth_unstable_by(n - 1 - n / 200, f64::total_cmp).1;
    let bins = (((hi - lo) / 2.0).ceil() as usize).clamp(4, 10_000);
    let width = (hi - lo) / bins as f64;
    let mut buckets: Vec<(Vec<f64>, Vec<f64>)> = vec![(Vec::new(), Vec::new()); bins];
    for p in &sample {
        let k = ((p.h - lo) / width).floor();
        if k >= 0.0 && (k as usize) < bins {
            buckets[k as usize].0.push(p.h);
            buckets[k as usize].1.push(p.rho);
        }
    }
    let nodes: Vec<(f64, f64)> = buckets
        .iter_mut()
        .filter(|(h, _)| h.len() >= 10)
        .map(|(h, r)| (linalg::median(h), linalg::median(r)))
        .collect();
    if nodes.len() < 4 {
        return Err(ReconstructError::NoVia("too few points along the axis to trace a profile".into()));
    }
    let within: Vec<f64> =
        sample.iter().filter(|p| p.h >= lo && p.h <= hi).map(|p| p.rho - interpolate(&nodes, p.h)).collect();
    let sigma = linalg::mad_sigma(&within, 0.0);
    let limit = (4.0 * sigma).max(INLIER_FLOOR);
    let mask: Vec<bool> = crate::parallel::map(points, |p| (p.rho - interpolate(&nodes, p.h)).abs() <= limit);
    let n = points.len();
    let inliers = mask.iter().filter(|&&m| m).count();
    let mean_radius = nodes.iter().map(|n| n.1).sum::<f64>() / nodes.len() as f64;
    if (inliers as f64) < 0.5 * n as f64 || sigma > 0.25 * mean_radius {
        return Err(ReconstructError::NoVia(format!(
            "only {:.0} % of the points lie near a surface of revolution (noise σ ≈ {sigma:.3} µm for a radius of {mean_radius:.3} µm)",
            100.0 * inliers as f64 / n as f64
        )));
    }
    Ok((mask, sigma))
}

/// The Z-lock from the inliers' heights, robust to stray points beyond the ends.
///
/// The dense run of heights (1 µm bins holding ≥ 5 % of the median bin count,
/// gaps up to 10 % of the extent or 15 µm bridged) trims strays. At
/// each end the surface, blurred by noise σ, leaks λσ/√(2π) points past the true
/// end (λ: points per µm there), so the height with that many points beyond it
/// is the first guess; with σ = 0 it is the extreme point itself. With noise the
/// end is then fitted, allowing for a ring of points at it (`ends`).
pub fn z_lock(heights: &mut [f64], sigma: f64) -> Result<ZLock, ReconstructError> {
    // Far strays would only make the histogram huge: keep 50 % beyond the
    // central 99 % of heights, which no via end lies past.
    let n = heights.len();
    let q_lo = *heights.select_nth_unstable_by(n / 200, f64::total_cmp).1;
    let q_hi = *heights.select_nth_unstable_by(n - 1 - n / 200, f64::total_cmp).1;
    let spread = q_hi - q_lo;
    let (lo_limit, hi_limit) = (q_lo - 0.5 * spread, q_hi + 0.5 * spread);
    let kept = || heights.iter().copied().filter(move |h| (lo_limit..=hi_limit).contains(h));
    let first = kept().fold(f64::INFINITY, f64::min);
    let last = kept().fold(f64::NEG_INFINITY, f64::max);
    let bins = ((last - first).ceil() as usize).max(1);
    let mut counts = vec![0usize; bins];
    for h in kept() {
        counts[((h - first) as usize).min(bins - 1)] += 1;
    }
    let mut occupied: Vec<usize> = counts.iter().copied().filter(|&c| c > 0).collect();
    let occupied_len = occupied.len();
    let typical = *occupied.select_nth_unstable(occupied_len / 2).1;
    let dense: Vec<usize> = (0..bins).filter(|&k| counts[k] as f64 >= 0.05 * typical as f64).collect();
    // A gap inside the via is not an end: the run bridges gaps up to
    // BRIDGED_GAP_SHARE of its extent (Model 2 then bridges them along the
    // parametric fit), at least 15 µm, so that layered scans count as dense,
    // and at most MAX_BRIDGED_GAP.
    let max_gap = (BRIDGED_GAP_SHARE * spread).clamp(15.0, MAX_BRIDGED_GAP);
    // The run of dense bins without a gap over 15 µm that holds the most points.
    let (mut best, mut start, mut total, mut best_total) = ((dense[0], dense[0]), dense[0], 0usize, 0usize);
    for (i, &k) in dense.iter().enumerate() {
        if i > 0 && (k - dense[i - 1]) as f64 > max_gap {
            start = k;
            total = 0;
        }
        total += counts[k];
        if total > best_total {
            best_total = total;
            best = (start, k);
        }
    }
    // Each end's fit reads the points well past it: its blur, and the strays'
    // density there.
    let margin = ends::reach_beyond(sigma);
    let run_lo = first + best.0 as f64 - margin;
    let run_hi = first + best.1 as f64 + 1.0 + margin;
    // Only the ends are needed in order: sort the points within reach of them.
    let reach = 4.0 * margin + 23.0;
    let end = |from: f64, to: f64| {
        let mut v: Vec<f64> = heights.iter().copied().filter(|h| *h >= from && *h <= to).collect();
        v.sort_unstable_by(f64::total_cmp);
        v
    };
    let low = end(run_lo, (run_lo + reach).min(run_hi));
    let high = end((run_hi - reach).max(run_lo), run_hi);
    lock_ends(&low, &high, (run_lo, run_hi), sigma, None)
}

/// The ends from the heights near each (`low`, `high`: sorted, each from
/// `bounds`' end of it, past the blurred end, to 23 µm or more inside it), at
/// wall noise `sigma`; with `spreads`, each end's spread along the axis is
/// held at it rather than fitted.
pub fn lock_ends(
    low: &[f64],
    high: &[f64],
    (from, to): (f64, f64),
    sigma: f64,
    spreads: Option<[f64; 2]>,
) -> Result<ZLock, ReconstructError> {
    if low.len() < 10 || high.len() < 10 || high[high.len() - 1] - low[0] <= 0.0 {
        return Err(ReconstructError::NoVia("the points do not extend along the axis".into()));
    }
    let [spread_lo, spread_hi] = spreads.map_or([None; 2], |s| s.map(Some));
    let bottom = ends::fit_lower_end(low, from, half_density(low, sigma), sigma, spread_lo);
    let mirrored: Vec<f64> = high.iter().rev().map(|h| -h).collect();
    let top = ends::fit_lower_end(&mirrored, -to, half_density(&mirrored, sigma), sigma, spread_hi);
    Ok(ZLock {
        end_ambiguity: [bottom.ambiguity, top.ambiguity],
        end_spread: [bottom.spread, top.spread],
        ..ZLock::new(bottom.z, -top.z)
    })
}

/// The first guess of the lower end of `sorted` (ascending, reaching well
/// inside the via): where the density first reaches half the flank's (the
/// middle of a blurred end, the start of a sharp one). Strays beyond the end
/// are too sparse to reach it, and a ring at the end reaches it there.
fn half_density(sorted: &[f64], sigma: f64) -> f64 {
    let n = sorted.len();
    // The flank's density, from the inner half of the points.
    let (a, b) = (sorted[n / 2], sorted[n - 1 - n / 8]);
    let flank = if b > a { (n - 1 - n / 8 - n / 2) as f64 / (b - a) } else { return sorted[0] };
    let width = sigma.max(4.0 / flank);
    let first = (0..n).find(|&i| {
        let inside = sorted[i..].partition_point(|&h| h < sorted[i] + width);
        inside as f64 / width >= 0.5 * flank
    });
    first.map_or(sorted[0], |i| sorted[i] + 0.5 * width.min(sigma))
}

/// The binned profile's local line at `z` (from the bottom end), as (radius,
/// slope dr/dz): a fit to the bins within ±5 µm, widened until it holds 4,
/// leaving out bins within `guard` of the ends, and extrapolated to z if z lies
/// in the guard.
pub fn profile_line(bins: &[ProfileBin], lock: &ZLock, guard: f64, z: f64) -> (f64, f64) {
    // A via shorter than two guards keeps its middle (no clamp with lo > hi).
    let (lo, hi) = (guard.min(0.5 * lock.height), (lock.height - guard).max(0.5 * lock.height));
    let mut half = 5.0;
    loop {
        let (a, b) = ((z - half).clamp(lo, hi), (z + half).clamp(lo, hi));
        let window = bins.iter().filter(|bin| bin.z >= a && bin.z <= b);
        if window.clone().count() >= 4 || half > lock.height {
            return linalg::least_squares(window.map(|bin| ([1.0, bin.z - z], bin.rho, bin.count as f64)))
                .map_or((f64::NAN, 0.0), |c| (c[0], c[1]));
        }
        half *= 2.0;
    }
}

/// Slope dr/dz of the binned profile at `z`, away from the 2σ + 0.5 µm at
/// each end where noise along the axis bends the binned profile.
pub fn profile_slope(bins: &[ProfileBin], lock: &ZLock, sigma: f64, z: f64) -> f64 {
    profile_line(bins, lock, 2.0 * sigma + 0.5, z).1
}

/// The radius of a circle whose points, blurred by noise σ, have the mean
/// distance `mean_rho` from the axis. Noise across the radius (around the
/// axis) adds σ²/2r to every distance on average (0.01 µm at σ = 0.5 µm on
/// the paper's waist); noise along the radius adds nothing. Which a scan has,
/// its points cannot show: so half of σ²/2r is taken off, the middle of the
/// two, and the uncertainty carries the other half as a rectangular term
/// (`uncertainty`, "noise around the axis").
pub fn unblurred_radius(mean_rho: f64, sigma: f64) -> f64 {
    if mean_rho <= 0.0 {
        return mean_rho;
    }
    mean_rho - noise_around_axis_half_width(mean_rho, sigma)
}

/// Half the mean distance that noise σ around the axis would add at radius r, µm.
pub fn noise_around_axis_half_width(r: f64, sigma: f64) -> f64 {
    sigma * sigma / (4.0 * r)
}

/// Mean height and radius in bins of `width` µm between the locked ends, the
/// radius corrected for noise σ (`unblurred_radius`).
pub fn profile_bins(points: &[Cylindrical], lock: &ZLock, width: f64, sigma: f64) -> Vec<ProfileBin> {
    let bins = ((lock.height / width).ceil() as usize).max(1);
    let mut acc = vec![(0.0, 0.0, 0usize); bins];
    for p in points {
        let z = p.h - lock.z_min;
        if (0.0..=lock.height).contains(&z) {
            let k = ((z / width) as usize).min(bins - 1);
            acc[k].0 += z;
            acc[k].1 += p.rho;
            acc[k].2 += 1;
        }
    }
    acc.into_iter()
        .filter(|a| a.2 > 0)
        .map(|(z, r, c)| ProfileBin { z: z / c as f64, rho: unblurred_radius(r / c as f64, sigma), count: c })
        .collect()
}

/// `bins` with each radius replaced by a straight line's through the bins
/// within `reach` of it (weighted by their counts), at its height: the noise
/// averages out, a slope stays unbiased at the ends, and a curvature r'' moves
/// a radius by only r''·reach²/6.
pub fn smoothed(bins: &[ProfileBin], reach: f64) -> Vec<ProfileBin> {
    let mut from = 0;
    bins.iter()
        .map(|bin| {
            while bins[from].z < bin.z - reach {
                from += 1;
            }
            let window = bins[from..].iter().take_while(|b| b.z <= bin.z + reach);
            let rows = window.map(|b| ([1.0, b.z - bin.z], b.rho, b.count as f64));
            let rho = linalg::least_squares(rows).map_or(bin.rho, |[at, _]| at);
            ProfileBin { rho, ..*bin }
        })
        .collect()
}

/// π ∫ r² dz along `nodes` (z, r), sorted by z, as frustums between them.
pub fn frustum_volume(nodes: &[(f64, f64)]) -> f64 {
    let third_pi = std::f64::consts::PI / 3.0;
    nodes
        .windows(2)
        .map(|w| third_pi * (w[1].0 - w[0].0) * (w[0].1.powi(2) + w[0].1 * w[1].1 + w[1].1.powi(2)))
        .sum()
}

/// The volume inside the binned profile over the locked height, the end bins
/// held to the ends.
pub fn profile_volume(bins: &[ProfileBin], lock: &ZLock) -> f64 {
    let mut nodes = Vec::with_capacity(bins.len() + 2);
    nodes.push((0.0, bins[0].rho));
    nodes.extend(bins.iter().map(|b| (b.z, b.rho)));
    nodes.push((lock.height, bins[bins.len() - 1].rho));
    frustum_volume(&nodes)
}

/// Minimises `sse` over [lo, hi]: a coarse scan, then golden section around
/// the best sample (the SSE of these fits need not be unimodal globally).
fn scan_then_golden(sse: impl Fn(f64) -> f64, lo: f64, hi: f64) -> f64 {
    let steps = 48;
    let step = (hi - lo) / steps as f64;
    let best =
        (0..=steps).map(|i| lo + i as f64 * step).min_by(|a, b| sse(*a).total_cmp(&sse(*b))).unwrap_or(lo);
    golden_section(&sse, (best - step).max(lo), (best + step).min(hi), 1e-9 * (hi - lo).max(1.0))
}

/// The waist's fit reaches this share of H to each side of the narrowest bin.
pub const WAIST_WINDOW: f64 = 0.15;

/// Waist (z, r) from the dense cloud: the minimum of a piecewise-quadratic fit
/// r = a + b₁m + c₁m² + b₂p + c₂p², m = min(z−z₀, 0), p = max(z−z₀, 0), over
/// ±15 % of H around the narrowest bin. The hinge lets the two flanks meet at an
/// angle, as the template's parabolas do; a smooth waist fits with b₁ = b₂.
pub fn waist_from_cloud(bins: &[ProfileBin], lock: &ZLock) -> (f64, f64) {
    waist_within(bins, lock, WAIST_WINDOW)
}

/// The waist as [`waist_from_cloud`] finds it, over ±`share` of H: a flank
/// that is no parabola moves it with the window, which the uncertainty's
/// waist-model term reads.
pub fn waist_within(bins: &[ProfileBin], lock: &ZLock, share: f64) -> (f64, f64) {
    let narrowest = bins.iter().min_by(|a, b| a.rho.total_cmp(&b.rho)).expect("bins not empty");
    let half = share * lock.height;
    let (lo, hi) = ((narrowest.z - half).max(0.0), (narrowest.z + half).min(lock.height));
    let window: Vec<ProfileBin> = bins.iter().copied().filter(|b| b.z >= lo && b.z <= hi).collect();
    let fit = |z0: f64| {
        let rows = window.iter().map(|b| {
            let (m, p) = ((b.z - z0).min(0.0), (b.z - z0).max(0.0));
            ([1.0, m, m * m, p, p * p], b.rho, b.count as f64)
        });
        linalg::least_squares(rows)
    };
    let sse = |z0: f64| match fit(z0) {
        Some(c) => window
            .iter()
            .map(|b| {
                let (m, p) = ((b.z - z0).min(0.0), (b.z - z0).max(0.0));
                b.count as f64 * (b.rho - (c[0] + c[1] * m + c[2] * m * m + c[3] * p + c[4] * p * p)).powi(2)
            })
            .sum(),
        None => f64::INFINITY,
    };
    let z0 = scan_then_golden(sse, lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo));
    let radius = fit(z0).map_or(narrowest.rho, |c| c[0]);
    (z0, radius)
}

/// r(z) of the template with unit weights, z in [0, H]: explicit, since z is
/// linear in the NURBS parameter on each segment.
pub fn template_radius(p: &TgvParams, z: f64) -> f64 {
    let zw = p.z_waist();
    let (t, r0, r1, r2) = if z <= zw {
        (z / zw, p.d_bottom / 2.0, p.w_lower, p.d_waist / 2.0)
    } else {
        ((z - zw) / (p.height - zw), p.d_waist / 2.0, p.w_upper, p.d_top / 2.0)
    };
    (1.0 - t).powi(2) * r0 + 2.0 * t * (1.0 - t) * r1 + t * t * r2
}

/// Fits the seven template parameters: H from the Z-lock, then for each waist
/// height the five radii are linear least squares (variable projection), and
/// the waist height minimises the residual.
pub fn fit_template(bins: &[ProfileBin], lock: &ZLock, waist_guess: f64) -> Option<TgvParams> {
    let h = lock.height;
    let basis = |zw: f64, z: f64| -> [f64; 5] {
        if z <= zw {
            let t = z / zw;
            [(1.0 - t).powi(2), 2.0 * t * (1.0 - t), t * t, 0.0, 0.0]
        } else {
            let t = (z - zw) / (h - zw);
            [0.0, 0.0, (1.0 - t).powi(2), 2.0 * t * (1.0 - t), t * t]
        }
    };
    let fit = |zw: f64| linalg::least_squares(bins.iter().map(|b| (basis(zw, b.z), b.rho, b.count as f64)));
    let sse = |zw: f64| match fit(zw) {
        Some(c) => bins
            .iter()
            .map(|b| {
                let phi = basis(zw, b.z);
                let r: f64 = (0..5).map(|i| phi[i] * c[i]).sum();
                b.count as f64 * (b.rho - r).powi(2)
            })
            .sum(),
        None => f64::INFINITY,
    };
    let (lo, hi) = ((waist_guess - 0.1 * h).max(0.02 * h), (waist_guess + 0.1 * h).min(0.98 * h));
    let zw = scan_then_golden(sse, lo, hi);
    let [r0, wl, rw, wu, rt] = fit(zw)?;
    Some(TgvParams {
        d_top: 2.0 * rt,
        d_waist: 2.0 * rw,
        d_bottom: 2.0 * r0,
        height: h,
        waist_ratio: zw / h,
        w_lower: wl,
        w_upper: wu,
    })
}

/// Two straight flanks meeting at the waist, µm (z above the bottom end).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DoubleCone {
    pub r_bottom: f64,
    pub r_waist: f64,
    pub z_waist: f64,
    pub r_top: f64,
    /// The total height.
    pub height: f64,
}

impl DoubleCone {
    /// The two frusta's volume, µm³.
    pub fn volume(&self) -> f64 {
        let frustum =
            |r1: f64, r2: f64, h: f64| std::f64::consts::PI * h / 3.0 * (r1 * r1 + r1 * r2 + r2 * r2);
        frustum(self.r_bottom, self.r_waist, self.z_waist)
            + frustum(self.r_waist, self.r_top, self.height - self.z_waist)
    }
}

/// The double-cone baseline, fitted to the binned profile by least squares
/// with the waist height found by a scan and golden-section search.
pub fn fit_double_cone(bins: &[ProfileBin], lock: &ZLock) -> Option<DoubleCone> {
    let h = lock.height;
    let fit = |z0: f64| {
        linalg::least_squares(
            bins.iter().map(|b| ([1.0, (b.z - z0).min(0.0), (b.z - z0).max(0.0)], b.rho, b.count as f64)),
        )
    };
    let sse = |z0: f64| match fit(z0) {
        Some(c) => bins
            .iter()
            .map(|b| {
                b.count as f64
                    * (b.rho - c[0] - c[1] * (b.z - z0).min(0.0) - c[2] * (b.z - z0).max(0.0)).powi(2)
            })
            .sum(),
        None => f64::INFINITY,
    };
    let z0 = scan_then_golden(sse, 0.05 * h, 0.95 * h);
    let [a, b1, b2] = fit(z0)?;
    Some(DoubleCone { r_bottom: a - b1 * z0, r_waist: a, z_waist: z0, r_top: a + b2 * (h - z0), height: h })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn z_lock_without_noise_is_within_half_a_spacing_and_ignores_far_strays() {
        let mut hs: Vec<f64> = (0..=46_000).map(|i| i as f64 * 0.01).collect();
        hs.extend([-40.0, 500.0, 530.0]);
        let lock = z_lock(&mut hs, 0.0).unwrap();
        // Within half a spacing (0.01 µm) of the extreme points, which carry it as their ambiguity.
        assert!((lock.z_min + 0.005).abs() < 1e-6 && (lock.z_max - 460.005).abs() < 1e-6, "{lock:?}");
        assert!(lock.end_ambiguity.iter().all(|a| (a - 0.005).abs() < 1e-6), "{lock:?}");
    }

    #[test]
    fn z_lock_with_noise_lands_near_the_true_ends() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let noise = Normal::new(0.0, 0.5).unwrap();
        let mut hs: Vec<f64> =
            (0..300_000).map(|i| i as f64 * 460.0 / 299_999.0 + noise.sample(&mut rng)).collect();
        let lock = z_lock(&mut hs, 0.5).unwrap();
        // Each end within its ring-or-not ambiguity and its noise.
        let [bottom, top] = lock.end_ambiguity;
        assert!(lock.z_min.abs() < bottom + 0.1 && (lock.z_max - 460.0).abs() < top + 0.1, "{lock:?}");
    }

    #[test]
    fn template_fit_recovers_exact_parameters_from_exact_bins() {
        let truth = TgvParams { waist_ratio: 0.42, d_top: 40.0, ..Default::default() };
        let bins: Vec<ProfileBin> = (0..920)
            .map(|i| {
                let z = (i as f64 + 0.5) * 0.5;
                ProfileBin { z, rho: template_radius(&truth, z), count: 100 }
            })
            .collect();
        let lock = ZLock::new(0.0, 460.0);
        let fit = fit_template(&bins, &lock, 200.0).unwrap();
        for (a, b) in [
            (fit.d_top, truth.d_top),
            (fit.d_waist, truth.d_waist),
            (fit.d_bottom, truth.d_bottom),
            (fit.w_lower, truth.w_lower),
            (fit.w_upper, truth.w_upper),
        ] {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
        assert!((fit.waist_ratio - 0.42).abs() < 1e-8);
        let (zw, rw) = waist_from_cloud(&bins, &lock);
        assert!((zw - 0.42 * 460.0).abs() < 1e-4 && (rw - truth.d_waist / 2.0).abs() < 1e-6, "{zw} {rw}");
    }
}
