//! The bench's coverage section (issue 47): does ±U (k = 2) hold the truth
//! about 95 % of the time on clouds the reconstruction was not tuned to?
//! Clouds come from [`crate::clouds`], a generator that shares no code with
//! the fit, over the noise's direction and size, tilt and offset, outliers,
//! blind wedges, unseen bands and asymmetric vias; each condition draws its
//! vias' shapes anew. Reported: the coverage per CD and condition, pooled per
//! CD, and the height's bias per noise direction against its U.

use std::path::Path;

use anyhow::{Context, Result};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tgv_twin::reconstruct::{reconstruct, ReconstructOptions};
use tgv_twin::report::figure::GroupedBars;

use super::clouds::{cloud, Hourglass, NoiseDirection, Scan};
use super::{leak, Figure, Target};

/// Clouds per condition (by default).
pub const CLOUDS: usize = 20;

/// The CDs scored, in `Hourglass::truth`'s order.
const CDS: [&str; 5] = ["d_top", "d_waist", "d_bottom", "height", "volume"];

/// One condition of the bench: a name, how its clouds are scanned, and
/// whether its vias are asymmetric.
struct Condition {
    name: &'static str,
    /// Its label in the figure.
    short: &'static str,
    scan: Scan,
    asymmetric: bool,
}

fn conditions() -> Vec<Condition> {
    use NoiseDirection::{Axial, Isotropic, Radial};
    let noisy = |noise, direction| Scan { noise, direction, ..Scan::default() };
    let c = |(name, short), scan, asymmetric| Condition { name, short, scan, asymmetric };
    vec![
        c(("clean", "clean"), Scan::default(), false),
        c(("radial 0.2 µm", "rad 0.2"), noisy(0.2, Radial), false),
        c(("radial 0.5 µm", "rad 0.5"), noisy(0.5, Radial), false),
        c(("radial 1 µm", "rad 1"), noisy(1.0, Radial), false),
        c(("axial 0.5 µm", "ax 0.5"), noisy(0.5, Axial), false),
        c(("axial 1 µm", "ax 1"), noisy(1.0, Axial), false),
        c(("isotropic 0.5 µm", "iso 0.5"), noisy(0.5, Isotropic), false),
        c(("isotropic 1 µm", "iso 1"), noisy(1.0, Isotropic), false),
        c(
            ("tilt 3°, offset, radial 0.3 µm", "tilt 3°"),
            Scan { tilt_deg: 3.0, offset: 50.0, ..noisy(0.3, Radial) },
            false,
        ),
        c(("outliers 2 %, radial 0.3 µm", "outliers"), Scan { outliers: 0.02, ..noisy(0.3, Radial) }, false),
        c(("wedge 90°, radial 0.3 µm", "wedge 90°"), Scan { wedge_deg: 90.0, ..noisy(0.3, Radial) }, false),
        c(
            ("wedge 120°, radial 0.3 µm", "wedge 120°"),
            Scan { wedge_deg: 120.0, ..noisy(0.3, Radial) },
            false,
        ),
        c(("band 10 % unseen, radial 0.3 µm", "band 10 %"), Scan { band: 0.10, ..noisy(0.3, Radial) }, false),
        c(("asymmetric, radial 0.5 µm", "asymmetric"), noisy(0.5, Radial), true),
        c(
            ("hard: tilt 2°, 1 % outliers, wedge 60°, radial 0.5 µm", "hard"),
            Scan { tilt_deg: 2.0, offset: 20.0, outliers: 0.01, wedge_deg: 60.0, ..noisy(0.5, Radial) },
            true,
        ),
    ]
}

/// Per CD of one cloud: the error (found − truth) and U; None where the
/// reconstruction refused the cloud.
type Scored = Option<[(f64, f64); 5]>;

fn score(via: &Hourglass, scan: &Scan, seed: u64) -> Result<Scored> {
    let points = cloud(via, scan, seed);
    let opts = ReconstructOptions { skip_model1: true, ..Default::default() };
    let r = match reconstruct(&points, &opts) {
        Ok(r) => r,
        Err(e) => {
            tracing::warn!(seed, "coverage: refused: {e}");
            return Ok(None);
        }
    };
    let (c, u) = (r.model2_cds, r.uncertainty.context("no uncertainty")?.expanded);
    let found = [c.d_top, c.d_waist, c.d_bottom, c.height, c.volume];
    let expanded = [u.d_top, u.d_waist, u.d_bottom, u.height, u.volume];
    let truth = via.truth();
    Ok(Some([0, 1, 2, 3, 4].map(|k| (found[k] - truth[k], expanded[k]))))
}

/// The `clouds` clouds of the `i`-th condition, each via drawn anew.
fn score_condition(condition: &Condition, i: u64, clouds: usize) -> Result<Vec<Scored>> {
    let mut rng = ChaCha8Rng::seed_from_u64(4700 + i);
    let vias: Vec<Hourglass> = (0..clouds).map(|_| Hourglass::draw(&mut rng, condition.asymmetric)).collect();
    vias.iter().enumerate().map(|(k, via)| score(via, &condition.scan, 47_000 + 100 * i + k as u64)).collect()
}

/// The section: `clouds` clouds per condition (each reconstruction on all cores).
pub fn bench_coverage(dir: &Path, clouds: usize) -> Result<Vec<Figure>> {
    anyhow::ensure!(clouds >= 1, "--coverage-clouds must be at least 1");
    let conditions = conditions();
    let mut figures = Vec::new();
    let mut pooled = [(0usize, 0usize); 5];
    let mut worst_ratio: Vec<Vec<f64>> = vec![Vec::new(); 5];
    // The height's (error, U) per noise direction, over the noisy conditions.
    let mut heights: Vec<(&str, Vec<(f64, f64)>)> = Vec::new();
    for (i, condition) in conditions.iter().enumerate() {
        let scored = score_condition(condition, i as u64, clouds)?;
        let done: Vec<&[(f64, f64); 5]> = scored.iter().flatten().collect();
        let refused = clouds - done.len();
        if condition.scan.noise > 0.0 {
            let direction = condition.scan.direction.name();
            match heights.iter_mut().find(|(d, _)| *d == direction) {
                Some((_, v)) => v.extend(done.iter().map(|s| s[3])),
                None => heights.push((direction, done.iter().map(|s| s[3]).collect())),
            }
        }
        for (k, cd) in CDS.iter().enumerate() {
            let inside = done.iter().filter(|s| s[k].0.abs() <= s[k].1).count();
            pooled[k].0 += inside;
            pooled[k].1 += done.len();
            let mut ratios: Vec<f64> = done.iter().map(|s| s[k].0.abs() / s[k].1).collect();
            ratios.sort_unstable_by(f64::total_cmp);
            worst_ratio[k]
                .push(ratios.get((0.95 * ratios.len() as f64) as usize).copied().unwrap_or(f64::NAN));
            let bias = done.iter().map(|s| s[k].0).sum::<f64>() / done.len() as f64;
            let mean_u = done.iter().map(|s| s[k].1).sum::<f64>() / done.len() as f64;
            tracing::info!(condition = condition.name, cd, inside, of = done.len(), bias, mean_u, "coverage");
            figures.push(Figure::new(
                leak(format!("{}: {cd} within ±U (bias {bias:+.4}, mean U {mean_u:.4})", condition.name)),
                100.0 * inside as f64 / done.len().max(1) as f64,
                "%",
                Target::AtLeast(80.0),
            ));
        }
        if refused > 0 {
            figures.push(Figure::new(
                leak(format!("{}: clouds refused", condition.name)),
                refused as f64,
                "",
                Target::None,
            ));
        }
    }
    for (k, cd) in CDS.iter().enumerate() {
        figures.push(Figure::new(
            leak(format!("pooled over {} conditions: {cd} within ±U", conditions.len())),
            100.0 * pooled[k].0 as f64 / pooled[k].1.max(1) as f64,
            "%",
            Target::AtLeast(90.0),
        ));
    }
    for (direction, v) in &heights {
        let n = v.len().max(1) as f64;
        let (bias, mean_u) = (v.iter().map(|e| e.0).sum::<f64>() / n, v.iter().map(|e| e.1).sum::<f64>() / n);
        figures.push(Figure::new(
            leak(format!(
                "height's bias under {direction} noise over its mean U ({bias:+.4} / {mean_u:.4} µm)"
            )),
            bias.abs() / mean_u,
            "×",
            Target::AtMost(1.0),
        ));
    }
    GroupedBars {
        title: format!("|error| / U at the 95th percentile of {clouds} clouds (≤ 1: U holds)"),
        y_label: "|error| / U, 95th percentile (log)".into(),
        groups: conditions.iter().map(|c| c.short.to_string()).collect(),
        series: CDS.iter().zip(&worst_ratio).map(|(cd, r)| (cd.to_string(), r.clone())).collect(),
        threshold: Some(("U".into(), 1.0)),
        range: (0.01, 100.0),
    }
    .write_png(&dir.join("coverage.png"), (1500, 700))?;
    Ok(figures)
}
