//! `tgv-twin reconstruct` on a cloud that holds several vias: each via
//! reconstructed into its own folder, a per-via table (CSV and JSON), the
//! array's statistics and pitch, and a map of the array coloured by waist.

use std::fmt;
use std::io::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use serde::Serialize;

use super::via::{write_via, ReconstructRequest};
pub use crate::reconstruct::array::ViaRow;
use crate::reconstruct::array::{array_stats, reconstruct_vias, ArrayStats, Spread};
use crate::reconstruct::uncertainty::StandardUncertainty;
use crate::report::figure::MapChart;

/// `vias.json`: the array's statistics and every via's row.
#[derive(Debug, Serialize)]
pub struct ArrayReport {
    pub input: String,
    pub stats: ArrayStats,
    pub vias: Vec<ViaRow>,
    pub files: Vec<String>,
    /// Peak resident memory of the process, GiB (Linux; NaN elsewhere).
    pub peak_memory_gib: f64,
}

/// Reconstructs every via of `vias` and writes the array's outputs into
/// `dir` (to become `req.out`).
pub fn reconstruct_array(
    points: &[[f64; 3]],
    normals: Option<&[[f64; 3]]>,
    vias: &[Vec<u32>],
    req: &ReconstructRequest,
    dir: &Path,
) -> Result<ArrayReport> {
    tracing::info!(vias = vias.len(), "an array: reconstructing each via");
    let results = reconstruct_vias(points, normals, vias, &req.options);
    let mut rows = Vec::with_capacity(results.len());
    for (id, (r, members)) in results.iter().zip(vias).enumerate() {
        let folder = format!("via-{id:03}");
        // Until measured, a via is where its points are.
        let n = members.len() as f64;
        let centroid = members.iter().fold([0.0; 3], |c, &i| {
            let p = points[i as usize];
            [c[0] + p[0] / n, c[1] + p[1] / n, c[2] + p[2] / n]
        });
        let mut row = ViaRow {
            id,
            folder: folder.clone(),
            points: members.len(),
            centre: centroid,
            tilt_deg: f64::NAN,
            d_top: f64::NAN,
            d_waist: f64::NAN,
            d_bottom: f64::NAN,
            height: f64::NAN,
            volume: f64::NAN,
            rms_residual: f64::NAN,
            noise_sigma: f64::NAN,
            expanded_uncertainty: None,
            flags: Vec::new(),
            refused: None,
        };
        match r {
            Ok(r) => {
                let c = &r.model2_cds;
                row = ViaRow {
                    centre: r.frame.to_world([0.0, 0.0, r.lock.z_min]),
                    tilt_deg: r.frame.tilt_deg(),
                    d_top: c.d_top,
                    d_waist: c.d_waist,
                    d_bottom: c.d_bottom,
                    height: c.height,
                    volume: c.volume,
                    rms_residual: r.parametric_rms,
                    noise_sigma: r.noise_sigma,
                    expanded_uncertainty: r.uncertainty.as_ref().map(|u| u.expanded),
                    flags: r.flags.clone(),
                    ..row
                };
            }
            Err(e) => row.refused = Some(e.to_string()),
        }
        rows.push(row);
    }
    write_vias(&results, &rows, req, dir)?;
    let stats = array_stats(&results);
    let names = ["vias.csv", "vias.json", "array_map.png"];
    write_csv(&dir.join(names[0]), &rows)?;
    let pitch = stats.pitch_x.or(stats.pitch_y).map_or(100.0, |p| p.mean);
    draw_map(&dir.join(names[2]), &rows, pitch)?;
    let report = ArrayReport {
        input: req.input.display().to_string(),
        stats,
        vias: rows,
        files: names.iter().map(|n| req.out.join(n).display().to_string()).collect(),
        peak_memory_gib: crate::machine::peak_memory_gib(),
    };
    crate::io_util::write_json(&dir.join(names[1]), &report)
        .with_context(|| format!("writing {}", req.out.join(names[1]).display()))?;
    Ok(report)
}

/// Each measured via's meshes, figure and report into its folder, on all
/// cores (48 profile figures and Model 1 meshes take seconds one by one).
fn write_vias(
    results: &[Result<crate::reconstruct::Reconstruction, crate::reconstruct::ReconstructError>],
    rows: &[ViaRow],
    req: &ReconstructRequest,
    dir: &Path,
) -> Result<()> {
    let jobs: Vec<(&crate::reconstruct::Reconstruction, &ViaRow)> =
        results.iter().zip(rows).filter_map(|(r, row)| Some((r.as_ref().ok()?, row))).collect();
    crate::parallel::map(&jobs, |(r, row)| {
        let (into, named) = (dir.join(&row.folder), req.out.join(&row.folder));
        write_via(r, &req.input, req.units, &into, &named, &req.options).map(drop)
    })
    .into_iter()
    .collect()
}

fn write_csv(path: &Path, rows: &[ViaRow]) -> Result<()> {
    crate::io_util::write_atomically(path, |w| {
        writeln!(
            w,
            "id,x,y,z,tilt_deg,d_top,d_waist,d_bottom,height,volume,rms_residual,noise_sigma,\
             U_d_top,U_d_waist,U_d_bottom,U_height,U_volume,flags,refused"
        )?;
        for r in rows {
            let quote = |s: &str| format!("\"{}\"", s.replace('"', "\"\""));
            let u = r.expanded_uncertainty.unwrap_or(StandardUncertainty {
                d_top: f64::NAN,
                d_waist: f64::NAN,
                d_bottom: f64::NAN,
                height: f64::NAN,
                z_waist: f64::NAN,
                volume: f64::NAN,
            });
            writeln!(
                w,
                "{},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4},{:.1},{:.5},{:.5},{:.4},{:.4},{:.4},{:.4},{:.1},{},{}",
                r.id,
                r.centre[0],
                r.centre[1],
                r.centre[2],
                r.tilt_deg,
                r.d_top,
                r.d_waist,
                r.d_bottom,
                r.height,
                r.volume,
                r.rms_residual,
                r.noise_sigma,
                u.d_top,
                u.d_waist,
                u.d_bottom,
                u.height,
                u.volume,
                quote(&r.flags.join("; ")),
                quote(r.refused.as_deref().unwrap_or(""))
            )?;
        }
        Ok(())
    })
    .with_context(|| format!("writing {}", path.display()))
}

/// The array seen from above: each via a disc coloured by its waist
/// diameter, a cross where a via was refused.
fn draw_map(path: &Path, rows: &[ViaRow], pitch: f64) -> Result<()> {
    let places = rows
        .iter()
        .map(|r| (r.centre[0], r.centre[1], if r.refused.is_none() { r.d_waist } else { f64::NAN }))
        .collect();
    let measured = rows.iter().filter(|r| r.refused.is_none()).count();
    MapChart {
        title: format!("{measured} of {} vias, coloured by Model 2's waist diameter", rows.len()),
        value_label: "waist (µm)".into(),
        places,
        radius: 0.3 * pitch,
        // Waists within 0.1 µm look alike: below a scanner's noise.
        min_span: 0.1,
    }
    .write_png(path, (1100, 800))
    .with_context(|| format!("writing {}", path.display()))
}

impl fmt::Display for ArrayReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let s = &self.stats;
        writeln!(f, "{}: an array of {} vias, {} measured", self.input, s.vias, s.measured)?;
        writeln!(f, "{:<10} {:>10} {:>10} {:>10} {:>10}", "Model 2", "mean", "std", "min", "max")?;
        let line = |f: &mut fmt::Formatter<'_>, name: &str, x: &Spread| {
            writeln!(f, "{name:<10} {:>10.3} {:>10.3} {:>10.3} {:>10.3}", x.mean, x.std, x.min, x.max)
        };
        line(f, "top µm", &s.d_top)?;
        line(f, "waist µm", &s.d_waist)?;
        line(f, "bottom µm", &s.d_bottom)?;
        line(f, "H µm", &s.height)?;
        if let Some(p) = &s.pitch_x {
            line(f, "pitch x", p)?;
        }
        if let Some(p) = &s.pitch_y {
            line(f, "pitch y", p)?;
        }
        for r in self.vias.iter().filter(|r| r.refused.is_some() || !r.flags.is_empty()) {
            match &r.refused {
                Some(why) => writeln!(f, "WARNING: via {} refused: {why}", r.id)?,
                None => writeln!(f, "WARNING: via {}: {}", r.id, r.flags.join("; "))?,
            }
        }
        write!(f, "wrote {} and a folder per via", self.files.join(", "))
    }
}
