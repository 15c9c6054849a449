//! Reconstruction of a via from a point cloud: robust axis, Z-axis boundary
//! lock, Model 2 (the paper's Z-locked 64 × 45 template fitted by KNN), Model 1
//! (Poisson), the parametric NURBS fit, the cylinder and double-cone baselines,
//! and their critical dimensions. Everything is in µm, in the via's frame.

pub mod array;
mod axis;
pub mod coverage;
mod ends;
mod linalg;
pub mod model1;
pub mod model2;
mod normals;
mod poisson;
mod profile_fit;
pub mod uncertainty;

use std::time::Instant;

use serde::Serialize;

pub use axis::{Cylindrical, ViaFrame};
pub use model1::{Model1, Model1Options, NormalSource};
pub use model2::{Model2, Model2Options};
pub use profile_fit::{template_radius, ZLock};

use crate::geometry::TgvParams;
use coverage::Coverage;
use linalg::V3;
use uncertainty::Uncertainty;

/// Of the points, at least this share must lie on the one fitted via.
const MIN_INLIER_SHARE: f64 = 0.7;
/// A single via is larger than this in its largest extent, µm.
const MIN_EXTENT: f64 = 5.0;
/// No via is taller than this, µm: glass substrates are at most a few mm thick.
const MAX_VIA_HEIGHT: f64 = 20_000.0;
/// The parametric fit's RMS above max(5 σ, this share of the mean radius)
/// means the surface is not a via's shape.
const MAX_SHAPE_RMS_SHARE: f64 = 0.05;
/// A waist wider than this times the wider end is no via, but a bulge.
const MAX_BARREL: f64 = 1.5;
/// Points scattered by more than this share of the mean radius around the
/// fitted surface of revolution are not one via's wall.
const MAX_SCATTER_SHARE: f64 = 0.1;

/// Fewer points than this cannot fill Model 2's 2,944 vertices' neighbourhoods.
pub const MIN_POINTS: usize = 1_000;

#[derive(Debug, thiserror::Error)]
pub enum ReconstructError {
    #[error("too few points: {0} (at least {MIN_POINTS} are needed)")]
    TooFewPoints(usize),
    #[error("point {index} is not finite: {point:?}")]
    NotFinite { index: usize, point: V3 },
    #[error("degenerate cloud: {0}")]
    Degenerate(String),
    #[error("no via shape: {0}")]
    NoVia(String),
    #[error("wrong unit? {0}")]
    Units(String),
    #[error("coverage gap: {0}")]
    CoverageGap(String),
    #[error("not one via: {0}")]
    NotOneVia(String),
}

/// Critical dimensions of one model, µm and µm³. A cylinder has one diameter,
/// reported as top, waist and bottom alike.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct CriticalDimensions {
    pub d_top: f64,
    pub d_waist: f64,
    pub d_bottom: f64,
    pub height: f64,
    /// Waist height above the bottom end, and as a fraction of the height.
    pub z_waist: f64,
    pub waist_ratio: f64,
    pub volume: f64,
}

#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct ReconstructOptions {
    pub model2: Model2Options,
    pub model1: Model1Options,
    /// Skip Model 1 (Poisson), the slowest step.
    pub skip_model1: bool,
    /// Bootstrap replicates for the CDs' uncertainties (0: none).
    #[serde(default = "default_bootstrap")]
    pub bootstrap: usize,
}

/// Enough replicates for u to within about ±11 % (1/√(2·40)).
pub const DEFAULT_BOOTSTRAP: usize = 40;

fn default_bootstrap() -> usize {
    DEFAULT_BOOTSTRAP
}

impl Default for ReconstructOptions {
    fn default() -> Self {
        Self {
            model2: Model2Options::default(),
            model1: Model1Options::default(),
            skip_model1: false,
            bootstrap: DEFAULT_BOOTSTRAP,
        }
    }
}

/// Seconds spent in each step.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Timings {
    pub axis_and_inliers: f64,
    pub z_lock_and_profile: f64,
    /// Model 2 with its k-d tree and CDs.
    pub model2: f64,
    pub parametric_and_baselines: f64,
    /// The bootstrap of Model 2's CDs.
    pub uncertainty: f64,
    /// Model 1, which runs beside the bootstrap: the two overlap in time.
    pub model1: f64,
    pub total: f64,
}

/// Everything reconstruction found; meshes are in the via frame.
pub struct Reconstruction {
    pub frame: ViaFrame,
    pub axis_iterations: usize,
    pub lock: ZLock,
    pub noise_sigma: f64,
    pub points: usize,
    pub inliers: usize,
    pub model2: Model2,
    pub model2_cds: CriticalDimensions,
    /// Model 2's CDs' uncertainties (none with `bootstrap: 0`).
    pub uncertainty: Option<Uncertainty>,
    /// Waist diameter of the narrowest Model 2 ring, for comparison with the
    /// waist from the dense cloud.
    pub model2_narrowest_ring_diameter: f64,
    pub parametric: TgvParams,
    pub parametric_cds: CriticalDimensions,
    /// RMS of the inliers' radial residuals to the parametric fit, µm.
    pub parametric_rms: f64,
    pub cylinder_cds: CriticalDimensions,
    pub cylinder_rms: f64,
    pub double_cone_cds: CriticalDimensions,
    pub model1: Option<(Model1, CriticalDimensions)>,
    /// The binned data profile: (z above z_min, mean radius), 0.5 µm bins.
    pub profile: Vec<(f64, f64)>,
    /// Where the data are: the share of the height, the largest gaps.
    pub coverage: Coverage,
    /// What a reader must know before trusting the CDs (a gap interpolated
    /// over, a barrel): printed as warnings and kept in `report.json`.
    pub flags: Vec<String>,
    pub timings: Timings,
}

fn cds_of_params(p: &TgvParams, volume: f64) -> CriticalDimensions {
    CriticalDimensions {
        d_top: p.d_top,
        d_waist: p.d_waist,
        d_bottom: p.d_bottom,
        height: p.height,
        z_waist: p.z_waist(),
        waist_ratio: p.waist_ratio,
        volume,
    }
}

/// The comparison models beside Model 2: the parametric NURBS fit, the
/// cylinder and the double cone, each with its CDs.
struct Baselines {
    parametric: TgvParams,
    parametric_cds: CriticalDimensions,
    parametric_rms: f64,
    cylinder_cds: CriticalDimensions,
    cylinder_rms: f64,
    double_cone_cds: CriticalDimensions,
}

fn check_points(points: &[V3]) -> Result<(), ReconstructError> {
    if points.len() < MIN_POINTS {
        return Err(ReconstructError::TooFewPoints(points.len()));
    }
    if let Some(index) = points.iter().position(|p| !p.iter().all(|c| c.is_finite())) {
        return Err(ReconstructError::NotFinite { index, point: points[index] });
    }
    let extent: Vec<f64> = (0..3)
        .map(|a| {
            let (lo, hi) = points
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), p| (l.min(p[a]), h.max(p[a])));
            hi - lo
        })
        .collect();
    let largest = extent.iter().copied().fold(0.0, f64::max);
    if largest < MIN_EXTENT {
        let hint = if largest > 5e-3 { "millimetres (--units mm)" } else { "metres (--units m)" };
        return Err(ReconstructError::Units(format!(
            "the cloud spans only {:.4} × {:.4} × {:.4} µm, where a via is tens of µm wide and hundreds deep: \
             is the file in {hint}?",
            extent[0], extent[1], extent[2]
        )));
    }
    Ok(())
}

/// Refuses a cloud most of whose points are not on the fitted via: several
/// vias, or another surface with one via in it.
fn check_inlier_share(inliers: usize, points: usize) -> Result<(), ReconstructError> {
    let share = inliers as f64 / points as f64;
    if share >= MIN_INLIER_SHARE {
        return Ok(());
    }
    Err(ReconstructError::NotOneVia(format!(
        "only {:.1} % of the points ({inliers} of {points}) lie on the fitted via: the cloud holds several \
         vias or other surfaces besides one; reconstruct one via per cloud (arrays are not supported yet)",
        100.0 * share
    )))
}

/// Refuses a surface that is not via-shaped and flags what a reader of the
/// CDs must know: a barrel, gaps interpolated over.
fn check_shape(r: &mut Reconstruction, r_mean: f64) -> Result<Vec<String>, ReconstructError> {
    if r.noise_sigma > MAX_SCATTER_SHARE * r_mean {
        return Err(ReconstructError::NotOneVia(format!(
            "the points scatter by σ = {:.2} µm around the fitted surface of revolution, {:.0} % of its mean \
             radius {r_mean:.2} µm: not one round via (several vias side by side, or another shape)",
            r.noise_sigma,
            100.0 * r.noise_sigma / r_mean
        )));
    }
    let limit = (5.0 * r.noise_sigma).max(MAX_SHAPE_RMS_SHARE * r_mean);
    if r.parametric_rms > limit {
        return Err(ReconstructError::NoVia(format!(
            "the via template fits the profile with an RMS of {:.3} µm, more than {limit:.3} µm \
             (5 × the noise σ {:.3} µm, or 5 % of the mean radius {r_mean:.2} µm): not a via's surface",
            r.parametric_rms, r.noise_sigma
        )));
    }
    let c = r.model2_cds;
    let wider_end = c.d_top.max(c.d_bottom);
    if c.d_waist > MAX_BARREL * wider_end {
        return Err(ReconstructError::NoVia(format!(
            "the waist ({:.2} µm) is {:.1} × the wider end ({wider_end:.2} µm): a bulge or a closed \
             surface, not a through-hole",
            c.d_waist,
            c.d_waist / wider_end
        )));
    }
    let mut flags = Vec::new();
    if c.d_waist > wider_end {
        flags.push(format!(
            "barrel: the waist ({:.2} µm) is wider than both ends ({:.2}, {:.2} µm)",
            c.d_waist, c.d_top, c.d_bottom
        ));
    }
    flags.extend(single_taper(&mut r.model2_cds, r.noise_sigma));
    if let Some(gap) = r.coverage.largest_height_gap.filter(|g| g.length() > coverage::HEIGHT_GAP_FLAG) {
        flags.push(format!(
            "no points between h = {:.1} and {:.1} µm ({:.1} µm along the axis): Model 2 and the profile are interpolated there",
            gap.from,
            gap.to,
            gap.length()
        ));
        if (gap.from - 1.0..=gap.to + 1.0).contains(&c.z_waist) {
            flags.push(format!(
                "the waist (h = {:.1} µm) lies in that gap: d_waist is interpolated",
                c.z_waist
            ));
        }
    }
    if let (Some(&first), Some(&last)) = (r.model2.bridged.first(), r.model2.bridged.last()) {
        let h = |k: usize| r.model2.ring_z[k] - r.lock.z_min;
        flags.push(format!(
            "Model 2's rings {first}–{last} (h = {:.1}–{:.1} µm) lie in a gap without points: their radii are \
             the parametric NURBS fit's, extrapolated across the gap",
            h(first),
            h(last)
        ));
    }
    if r.coverage.largest_angle_gap_deg > coverage::ANGLE_GAP_FLAG {
        flags.push(format!(
            "no points in a {:.0}° sector from θ = {:.0}°: Model 2's vertices there rest on neighbours from its edges",
            r.coverage.largest_angle_gap_deg, r.coverage.angle_gap_from_deg
        ));
    }
    Ok(flags)
}

/// Model 2's CDs: its end rings' diameters, the waist from the dense cloud,
/// the volume through its vertices with the dense profile's curvature between
/// the rings.
fn model2_cds(
    model2: &Model2,
    bins: &[profile_fit::ProfileBin],
    lock: &ZLock,
    z_waist: f64,
    r_waist: f64,
) -> CriticalDimensions {
    let rings = model2.radii.len();
    CriticalDimensions {
        d_top: model2.ring_diameter(rings - 1),
        d_waist: 2.0 * r_waist,
        d_bottom: model2.ring_diameter(0),
        height: lock.height,
        z_waist,
        waist_ratio: z_waist / lock.height,
        volume: model2.volume() + model2.between_rings_volume(bins, lock),
    }
}

fn fit_baselines(
    inliers: &[Cylindrical],
    bins: &[profile_fit::ProfileBin],
    lock: &ZLock,
    z_waist: f64,
) -> Result<Baselines, ReconstructError> {
    let parametric = profile_fit::fit_template(bins, lock, z_waist)
        .ok_or_else(|| ReconstructError::NoVia("the template fit is singular".into()))?;
    let residual_rms = |radius: &dyn Fn(f64) -> f64| {
        let sum: f64 = inliers
            .iter()
            .filter(|c| c.h >= lock.z_min && c.h <= lock.z_max)
            .map(|c| (c.rho - radius(c.h - lock.z_min)).powi(2))
            .sum();
        (sum / inliers.len() as f64).sqrt()
    };
    let parametric_volume = crate::geometry::TgvProfile::new(parametric)
        .map_err(|e| ReconstructError::NoVia(format!("fitted template is invalid: {e}")))?
        .volume();
    let r_cyl = inliers.iter().map(|c| c.rho).sum::<f64>() / inliers.len() as f64;
    let cone = profile_fit::fit_double_cone(bins, lock)
        .ok_or_else(|| ReconstructError::NoVia("the double-cone fit is singular".into()))?;
    Ok(Baselines {
        parametric,
        parametric_cds: cds_of_params(&parametric, parametric_volume),
        parametric_rms: residual_rms(&|z| template_radius(&parametric, z)),
        cylinder_cds: CriticalDimensions {
            d_top: 2.0 * r_cyl,
            d_waist: 2.0 * r_cyl,
            d_bottom: 2.0 * r_cyl,
            height: lock.height,
            z_waist: 0.5 * lock.height,
            waist_ratio: 0.5,
            volume: std::f64::consts::PI * r_cyl * r_cyl * lock.height,
        },
        cylinder_rms: residual_rms(&|_| r_cyl),
        double_cone_cds: CriticalDimensions {
            d_top: 2.0 * cone.r_top,
            d_waist: 2.0 * cone.r_waist,
            d_bottom: 2.0 * cone.r_bottom,
            height: lock.height,
            z_waist: cone.z_waist,
            waist_ratio: cone.z_waist / lock.height,
            volume: cone.volume(),
        },
    })
}

/// A via narrowest at one of its ends (drilled from one side: V-shaped)
/// has no waist inside it: the waist fit around the narrowest bin would
/// report an inner "waist" wider than that end. Its narrow end is named the
/// waist, and the flag says so.
fn single_taper(cds: &mut CriticalDimensions, sigma: f64) -> Option<String> {
    let narrow_end = cds.d_bottom.min(cds.d_top);
    let tolerance = (2.0 * sigma).max(0.01);
    if cds.d_waist <= narrow_end + tolerance || cds.d_waist > cds.d_bottom.max(cds.d_top) {
        return None;
    }
    let at_bottom = cds.d_bottom <= cds.d_top;
    let inner = cds.d_waist;
    cds.d_waist = narrow_end;
    cds.z_waist = if at_bottom { 0.0 } else { cds.height };
    cds.waist_ratio = cds.z_waist / cds.height;
    Some(format!(
        "single taper (V-shaped): narrowest at the {} end ({narrow_end:.3} µm), which is reported as the waist \
         (the hourglass fit found {inner:.3} µm inside); the parametric template assumes an hourglass",
        if at_bottom { "bottom" } else { "top" }
    ))
}

/// The indices of the points whose `mask` is set, in order of height by
/// 1-µm slabs (a counting sort). Every later step walks the wall along its
/// axis, so its grids and tables are then read in order rather than at
/// random, as a scanner's file order may have it.
fn by_height(points: &[Cylindrical], mask: &[bool]) -> Vec<u32> {
    let kept = || points.iter().zip(mask).enumerate().filter(|(_, (_, m))| **m).map(|(i, (c, _))| (i, c.h));
    let (lo, hi) = kept().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), (_, h)| (lo.min(h), hi.max(h)));
    let slabs = ((hi - lo).max(0.0) as usize + 1).min(1 << 20);
    let slab = |h: f64| ((h - lo) as usize).min(slabs - 1);
    let mut start = vec![0usize; slabs + 1];
    kept().for_each(|(_, h)| start[slab(h) + 1] += 1);
    for k in 0..slabs {
        start[k + 1] += start[k];
    }
    let mut order = vec![0u32; start[slabs]];
    for (i, h) in kept() {
        let at = &mut start[slab(h)];
        order[*at] = i as u32;
        *at += 1;
    }
    order
}

/// Seconds since the last call, for the step timings.
fn stopwatch() -> impl FnMut() -> f64 {
    let mut last = Instant::now();
    move || {
        let now = Instant::now();
        let dt = (now - last).as_secs_f64();
        last = now;
        dt
    }
}

/// Reconstructs a via from `points` (world frame, µm).
pub fn reconstruct(points: &[V3], opts: &ReconstructOptions) -> Result<Reconstruction, ReconstructError> {
    reconstruct_with_normals(points, None, opts)
}

/// Reconstructs a via from `points` and, where the file gave them, their
/// `normals` (world frame), which Model 1 then uses instead of PCA's.
///
/// Long on purpose: it is the paper's pipeline in order (axis, Z-lock,
/// Model 2, Model 1, CDs and U), each stage timed and warned about in
/// place, so that the steps read top to bottom as the paper lists them.
pub fn reconstruct_with_normals(
    points: &[V3],
    normals: Option<&[V3]>,
    opts: &ReconstructOptions,
) -> Result<Reconstruction, ReconstructError> {
    let start = Instant::now();
    let mut timings = Timings::default();
    let mut lap = stopwatch();
    check_points(points)?;

    let fit = axis::fit_axis(points)?;
    let frame = fit.frame;
    let cylindrical: Vec<Cylindrical> = crate::parallel::map(points, |p| frame.cylindrical(*p));
    let (mask, noise_sigma) = profile_fit::select_inliers(&cylindrical)?;
    let order = by_height(&cylindrical, &mask);
    let inliers: Vec<Cylindrical> = order.iter().map(|&i| cylindrical[i as usize]).collect();
    drop(cylindrical);
    check_inlier_share(inliers.len(), points.len())?;
    timings.axis_and_inliers = lap();

    let mut heights: Vec<f64> = inliers.iter().map(|c| c.h).collect();
    check_height(&mut heights)?;
    let lock = profile_fit::z_lock(&mut heights, noise_sigma)?;
    if lock.height > MAX_VIA_HEIGHT {
        return Err(too_tall(lock.height));
    }
    coverage::check_lock(&inliers, &lock, noise_sigma)?;
    let bins = profile_fit::profile_bins(&inliers, &lock, 0.5, noise_sigma);
    let (z_waist, r_waist) = profile_fit::waist_from_cloud(&bins, &lock);
    let narrow_waist = profile_fit::waist_within(&bins, &lock, 0.5 * profile_fit::WAIST_WINDOW);
    timings.z_lock_and_profile = lap();

    // The inliers in the via frame, transformed again rather than kept for
    // every point: a pass over the cloud costs less than its copy's memory.
    let local: Vec<V3> = crate::parallel::map(&order, |&i| frame.to_local(points[i as usize]));
    let local_normals: Option<Vec<V3>> =
        normals.map(|n| order.iter().map(|&i| frame.direction_to_local(n[i as usize])).collect());
    // Model 1 needs only the frame and the Z-lock: it starts now and runs
    // beside Model 2 and the bootstrap, each on the cores the others leave idle.
    std::thread::scope(|scope| {
        let model1 = (!opts.skip_model1).then(|| {
            let (local, local_normals) = (&local, local_normals.as_deref());
            scope.spawn(move || {
                let started = Instant::now();
                let m1 = model1::fit(local, local_normals, &lock, &opts.model1)?;
                let cds = m1.critical_dimensions(&lock);
                Ok::<_, ReconstructError>(((m1, cds), started.elapsed().as_secs_f64()))
            })
        });
        let angles: Vec<f64> = crate::parallel::map(&local, |q| q[1].atan2(q[0]).to_degrees());
        let coverage = coverage::measure(&inliers, &angles, &lock);
        timings.z_lock_and_profile += lap();
        // The parametric fit first: Model 2 bridges a gap in the cloud along it.
        let b = fit_baselines(&inliers, &bins, &lock, z_waist)?;
        timings.parametric_and_baselines = lap();

        let bridge = |h: f64| template_radius(&b.parametric, h);
        let model2 = model2::fit(&local, &bins, &lock, noise_sigma, &opts.model2, &bridge)?;
        let model2_cds = model2_cds(&model2, &bins, &lock, z_waist, r_waist);
        let model2_narrowest_ring_diameter =
            (0..model2.radii.len()).map(|k| model2.ring_diameter(k)).fold(f64::INFINITY, f64::min);
        timings.model2 = lap();

        let r_mean = inliers.iter().map(|c| c.rho).sum::<f64>() / inliers.len() as f64;
        let mut r = Reconstruction {
            frame,
            axis_iterations: fit.iterations,
            lock,
            noise_sigma,
            points: points.len(),
            inliers: inliers.len(),
            model2,
            model2_cds,
            uncertainty: None,
            model2_narrowest_ring_diameter,
            parametric: b.parametric,
            parametric_cds: b.parametric_cds,
            parametric_rms: b.parametric_rms,
            cylinder_cds: b.cylinder_cds,
            cylinder_rms: b.cylinder_rms,
            double_cone_cds: b.double_cone_cds,
            model1: None,
            profile: bins.iter().map(|b| (b.z, b.rho)).collect(),
            coverage,
            flags: Vec::new(),
            timings,
        };
        // Refuse a cloud before the bootstrap (Model 1's thread is joined as the scope ends).
        r.flags = check_shape(&mut r, r_mean)?;
        for flag in &r.flags {
            tracing::warn!("{flag}");
        }
        if opts.bootstrap > 1 {
            let started = Instant::now();
            let fitted = uncertainty::Fitted {
                local: &local,
                inliers: &inliers,
                sigma: noise_sigma,
                lock: &lock,
                model2_volume: r.model2_cds.volume,
                model2: &opts.model2,
            };
            let bridged = uncertainty::BridgedGap::of(&r.model2, &bins, &lock, &bridge);
            r.uncertainty = Some(uncertainty::of_model2(
                &r,
                &fitted,
                opts.bootstrap,
                (narrow_waist, bridged, fit.spread),
            )?);
            r.timings.uncertainty = started.elapsed().as_secs_f64();
        }
        attach_model1(&mut r, model1.map(|h| h.join().expect("Model 1 panicked")).transpose());
        r.timings.total = start.elapsed().as_secs_f64();
        Ok(r)
    })
}

/// Refuses inliers that span more than a substrate is thick: a cloud in
/// another unit than the one read. Before the Z-lock, whose windows are sized
/// for µm (a cloud in nm is sparse there); the lock's height is checked again.
fn check_height(heights: &mut [f64]) -> Result<(), ReconstructError> {
    let n = heights.len();
    let q_lo = *heights.select_nth_unstable_by(n / 200, f64::total_cmp).1;
    let q_hi = *heights.select_nth_unstable_by(n - 1 - n / 200, f64::total_cmp).1;
    match q_hi - q_lo {
        h if h > MAX_VIA_HEIGHT => Err(too_tall(h)),
        _ => Ok(()),
    }
}

fn too_tall(height: f64) -> ReconstructError {
    ReconstructError::Units(format!(
        "the via would be {height:.0} µm tall, where glass substrates are at most a few mm thick: is the file \
         in µm or nm rather than the unit read (--units um, --units nm)?"
    ))
}

/// Model 1 and its CDs, with the seconds its fit took.
type Model1Fit = ((Model1, CriticalDimensions), f64);

/// Model 1 (with its seconds) into `r`. It is the paper's comparison, not what
/// the CDs rest on: where it cannot be built, Model 2 stands and a flag says why.
fn attach_model1(r: &mut Reconstruction, model1: Result<Option<Model1Fit>, ReconstructError>) {
    match model1 {
        Ok(Some((model1, seconds))) => {
            r.model1 = Some(model1);
            r.timings.model1 = seconds;
        }
        Ok(None) => {}
        Err(e) => {
            let flag = format!(
                "Model 1 (Poisson) is left out: {e}. Model 2 and its CDs do not rest on it (--skip-model1 skips it)"
            );
            tracing::warn!("{flag}");
            r.flags.push(flag);
        }
    }
}
