//! Whole arrays: a panel scan holds many vias. The points are split into one
//! cluster per via (dense cells of an occupancy grid across the panel,
//! connected), each cluster is reconstructed as one via on all cores, and the
//! array's statistics and pitch are measured from the vias' axes.

use serde::{Deserialize, Serialize};

use super::linalg::V3;
use super::uncertainty::StandardUncertainty;
use super::{
    reconstruct_with_normals, CriticalDimensions, ReconstructError, ReconstructOptions, Reconstruction,
    MIN_POINTS,
};

/// One row of the per-via table of `vias.csv` and `vias.json` (`generate --vias` reads them back).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ViaRow {
    pub id: usize,
    /// The via's folder under `--out`.
    pub folder: String,
    pub points: usize,
    /// The bottom end's centre (world µm; a refused via's: its points' centroid)
    /// and the axis's tilt from +z, degrees.
    pub centre: [f64; 3],
    pub tilt_deg: f64,
    pub d_top: f64,
    pub d_waist: f64,
    pub d_bottom: f64,
    pub height: f64,
    pub volume: f64,
    /// RMS of the parametric fit, and the noise σ, µm.
    pub rms_residual: f64,
    pub noise_sigma: f64,
    /// Expanded uncertainties U (k = 2) of the CDs (none: not bootstrapped).
    pub expanded_uncertainty: Option<StandardUncertainty>,
    pub flags: Vec<String>,
    /// Why the via was not measured (None: measured).
    pub refused: Option<String>,
}

/// Cells of the occupancy grid across the panel, µm: finer than the gap
/// between two vias' walls, coarser than the spacing of their points.
const CELL: f64 = 5.0;
/// A cell is part of a via when it holds this share of the 90th-percentile
/// cell count: sparse outliers between the vias never link two of them.
const DENSE_SHARE: f64 = 0.05;

/// The points of each via found in `points`, as indices, ordered by their
/// centre (rows of increasing y, then x). Clusters of fewer than
/// [`MIN_POINTS`] points (strays, a cut via at the scan's edge) are left out.
pub fn find_vias(points: &[V3]) -> Vec<Vec<u32>> {
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in points {
        for a in 0..2 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let size = [0, 1].map(|a| (((hi[a] - lo[a]) / CELL) as usize + 1).min(20_000));
    let cell_of = |p: &V3| {
        let c = [0, 1].map(|a| (((p[a] - lo[a]) / CELL) as usize).min(size[a] - 1));
        c[1] * size[0] + c[0]
    };
    let mut counts = vec![0u32; size[0] * size[1]];
    for p in points {
        counts[cell_of(p)] += 1;
    }
    let mut occupied: Vec<u32> = counts.iter().copied().filter(|&c| c > 0).collect();
    if occupied.is_empty() {
        return Vec::new();
    }
    let k = ((occupied.len() * 9) / 10).min(occupied.len() - 1);
    let p90 = *occupied.select_nth_unstable(k).1;
    let threshold = (DENSE_SHARE * p90 as f64).max(1.0) as u32;
    let label = crate::math::components(&counts, size, threshold);
    let clusters = label.iter().copied().max().map_or(0, |m| m as usize);
    let mut members: Vec<Vec<u32>> = vec![Vec::new(); clusters];
    for (i, p) in points.iter().enumerate() {
        if let Some(l) = near_label(&label, size, cell_of(p)) {
            members[l as usize - 1].push(i as u32);
        }
    }
    members.retain(|m| m.len() >= MIN_POINTS);
    let centre = |m: &Vec<u32>| {
        let n = m.len() as f64;
        let s = m.iter().fold([0.0; 2], |s, &i| [s[0] + points[i as usize][0], s[1] + points[i as usize][1]]);
        [s[0] / n, s[1] / n]
    };
    let mut keyed: Vec<([f64; 2], Vec<u32>)> = members.into_iter().map(|m| (centre(&m), m)).collect();
    // Rows first: a row is the vias within half a typical spacing in y.
    keyed.sort_by(|a, b| a.0[1].total_cmp(&b.0[1]));
    let row_gap = 2.0 * CELL;
    let mut row = 0;
    let mut rows = Vec::with_capacity(keyed.len());
    for (i, k) in keyed.iter().enumerate() {
        if i > 0 && k.0[1] - keyed[i - 1].0[1] > row_gap {
            row += 1;
        }
        rows.push(row);
    }
    let mut ordered: Vec<(usize, [f64; 2], Vec<u32>)> =
        keyed.into_iter().zip(rows).map(|((c, m), r)| (r, c, m)).collect();
    ordered.sort_by(|a, b| a.0.cmp(&b.0).then(a.1[0].total_cmp(&b.1[0])));
    ordered.into_iter().map(|(_, _, m)| m).collect()
}

/// The label of a cell or, for a sparse cell beside a via (noise), of its
/// labelled neighbour.
fn near_label(label: &[u32], size: [usize; 2], cell: usize) -> Option<u32> {
    if label[cell] != 0 {
        return Some(label[cell]);
    }
    let (x, y) = ((cell % size[0]) as i64, (cell / size[0]) as i64);
    (-1..=1)
        .flat_map(|dy| (-1..=1).map(move |dx| (x + dx, y + dy)))
        .filter(|&(nx, ny)| nx >= 0 && ny >= 0 && nx < size[0] as i64 && ny < size[1] as i64)
        .map(|(nx, ny)| label[ny as usize * size[0] + nx as usize])
        .find(|&l| l != 0)
}

/// Mean, standard deviation, minimum and maximum of one CD over the vias.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Spread {
    pub mean: f64,
    pub std: f64,
    pub min: f64,
    pub max: f64,
}

impl Spread {
    fn of(values: &[f64]) -> Self {
        let n = values.len().max(1) as f64;
        let mean = values.iter().sum::<f64>() / n;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
        Self {
            mean,
            std: var.sqrt(),
            min: values.iter().copied().fold(f64::INFINITY, f64::min),
            max: values.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        }
    }
}

/// The array's statistics over the vias that were measured.
#[derive(Debug, Clone, Serialize)]
pub struct ArrayStats {
    pub vias: usize,
    pub measured: usize,
    pub d_top: Spread,
    pub d_waist: Spread,
    pub d_bottom: Spread,
    pub height: Spread,
    pub volume: Spread,
    /// Centre-to-centre spacing of neighbouring axes (bottom centres), µm:
    /// along the rows (x) and across them (y).
    pub pitch_x: Option<Spread>,
    pub pitch_y: Option<Spread>,
}

/// Each via found in `points`, reconstructed (or refused, with its reason),
/// in the order of [`find_vias`].
pub fn reconstruct_vias(
    points: &[V3],
    normals: Option<&[V3]>,
    vias: &[Vec<u32>],
    opts: &ReconstructOptions,
) -> Vec<Result<Reconstruction, ReconstructError>> {
    // A queue rather than `parallel::map`'s fixed chunks: a via that is refused
    // early costs far less than one measured, so chunks would leave a core idle.
    let threads = crate::parallel::threads().min(vias.len().max(1));
    let next = std::sync::atomic::AtomicUsize::new(0);
    let mut results: Vec<Option<Result<Reconstruction, ReconstructError>>> =
        (0..vias.len()).map(|_| None).collect();
    let done = std::sync::Mutex::new(&mut results);
    std::thread::scope(|scope| {
        for _ in 0..threads {
            scope.spawn(|| loop {
                let k = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                if k >= vias.len() {
                    break;
                }
                let cloud: Vec<V3> = vias[k].iter().map(|&i| points[i as usize]).collect();
                let via_normals: Option<Vec<V3>> =
                    normals.map(|n| vias[k].iter().map(|&i| n[i as usize]).collect());
                let r = reconstruct_with_normals(&cloud, via_normals.as_deref(), opts);
                done.lock().expect("results")[k] = Some(r);
            });
        }
    });
    results.into_iter().map(|r| r.expect("every via ran")).collect()
}

/// Statistics of the measured vias' Model 2 CDs and the pitch of their axes.
pub fn array_stats(results: &[Result<Reconstruction, ReconstructError>]) -> ArrayStats {
    let ok: Vec<&Reconstruction> = results.iter().filter_map(|r| r.as_ref().ok()).collect();
    let cds: Vec<&CriticalDimensions> = ok.iter().map(|r| &r.model2_cds).collect();
    let spread =
        |f: fn(&CriticalDimensions) -> f64| Spread::of(&cds.iter().map(|c| f(c)).collect::<Vec<_>>());
    let centres: Vec<V3> = ok.iter().map(|r| r.frame.to_world([0.0, 0.0, r.lock.z_min])).collect();
    // Each via's nearest neighbour along x and along y (within 30° of the axis).
    let (mut along_x, mut along_y) = (Vec::new(), Vec::new());
    for (i, a) in centres.iter().enumerate() {
        let nearest = |axis: usize| {
            centres
                .iter()
                .enumerate()
                .filter(|&(j, b)| j != i && (b[axis] - a[axis]) > 0.0)
                .map(|(_, b)| (b[0] - a[0], b[1] - a[1]))
                .filter(|d| d.0.hypot(d.1) > 0.0 && [d.0, d.1][axis].abs() > 0.866 * d.0.hypot(d.1))
                .map(|d| d.0.hypot(d.1))
                .fold(None, |m: Option<f64>, d| Some(m.map_or(d, |m| m.min(d))))
        };
        along_x.extend(nearest(0));
        along_y.extend(nearest(1));
    }
    ArrayStats {
        vias: results.len(),
        measured: ok.len(),
        d_top: spread(|c| c.d_top),
        d_waist: spread(|c| c.d_waist),
        d_bottom: spread(|c| c.d_bottom),
        height: spread(|c| c.height),
        volume: spread(|c| c.volume),
        pitch_x: (!along_x.is_empty()).then(|| Spread::of(&along_x)),
        pitch_y: (!along_y.is_empty()).then(|| Spread::of(&along_y)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{synthesize_array, ArrayLayout, SynthOptions, TgvParams};

    #[test]
    fn a_3_by_2_array_splits_into_its_vias_in_row_order() {
        let opts = SynthOptions {
            points_per_layer: 60,
            random_points: 4_000,
            outlier_fraction: 0.01,
            ..Default::default()
        };
        let layout = ArrayLayout { columns: 3, rows: 2, pitch: 150.0, waist_drift: 0.0 };
        let (points, sites) = synthesize_array(TgvParams::default(), &opts, &layout).unwrap();
        let vias = find_vias(&points);
        assert_eq!(vias.len(), 6);
        for (via, site) in vias.iter().zip(&sites) {
            let n = via.len() as f64;
            let cx = via.iter().map(|&i| points[i as usize][0]).sum::<f64>() / n;
            let cy = via.iter().map(|&i| points[i as usize][1]).sum::<f64>() / n;
            assert!(
                (cx - site.centre[0]).abs() < 2.0 && (cy - site.centre[1]).abs() < 2.0,
                "{cx}, {cy} vs {site:?}"
            );
        }
    }
}
