//! One via's request and outputs: the cloud's unit, the meshes, the profile
//! figure and `report.json` (`reconstruct` writes one, an array one per via).

use std::fmt;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde::Serialize;

use crate::geometry::TgvParams;
use crate::reconstruct::{
    self, uncertainty::Uncertainty, CriticalDimensions, ReconstructOptions, Reconstruction, Timings,
    ViaFrame, ZLock,
};
use crate::report::figure::{LineChart, Mark, Series};

#[derive(Debug, Serialize)]
pub struct AxisReport {
    /// Angle of the fitted axis from world +z, and its direction in the xy plane, degrees.
    pub tilt_deg: f64,
    pub tilt_azimuth_deg: f64,
    /// The axis's unit direction and its point at world z = 0 (the via frame's origin).
    pub direction: [f64; 3],
    pub origin: [f64; 3],
    /// The bottom end's centre (the axis at z_min), world µm.
    pub bottom_centre: [f64; 3],
    pub iterations: usize,
}

#[derive(Debug, Serialize)]
pub struct Model2Report {
    pub cds: CriticalDimensions,
    /// The CDs' standard (u) and expanded (U = 2u) uncertainties, by a
    /// bootstrap over points; absent with `--bootstrap 0`.
    pub uncertainty: Option<Uncertainty>,
    pub narrowest_ring_diameter: f64,
    pub volume_mesh: f64,
    pub vertices: usize,
    pub faces: usize,
}

#[derive(Debug, Serialize)]
pub struct Model1Report {
    pub cds: CriticalDimensions,
    /// Where its normals came from: the file's (`file`) or PCA's (`pca`).
    pub normals: reconstruct::NormalSource,
    pub vertices: usize,
    pub triangles: usize,
    pub grid: [usize; 3],
    pub cell: f64,
}

#[derive(Debug, Serialize)]
pub struct FitReport {
    pub cds: CriticalDimensions,
    /// RMS of the inliers' radial residuals, µm.
    pub rms_residual: f64,
}

#[derive(Debug, Serialize)]
pub struct ParametricReport {
    pub params: TgvParams,
    pub cds: CriticalDimensions,
    pub rms_residual: f64,
}

#[derive(Debug, Serialize)]
pub struct Models {
    pub model2: Model2Report,
    pub model1: Option<Model1Report>,
    pub parametric: ParametricReport,
    pub cylinder: FitReport,
    pub double_cone: CriticalDimensions,
}

/// `report.json`: every length in µm, volumes in µm³, times in seconds.
#[derive(Debug, Serialize)]
pub struct ReconstructReport {
    pub input: String,
    /// The unit the input was read in (and converted from to µm).
    pub units: Units,
    pub points: usize,
    pub inliers: usize,
    pub noise_sigma: f64,
    pub axis: AxisReport,
    pub z_lock: ZLock,
    pub models: Models,
    /// Where the data are along and around the axis.
    pub coverage: crate::reconstruct::coverage::Coverage,
    /// Warnings a reader of the CDs must know (a gap interpolated over, a barrel).
    pub flags: Vec<String>,
    pub files: Vec<String>,
    pub timings: Timings,
    pub options: ReconstructOptions,
}

fn axis_report(frame: &ViaFrame, lock: &ZLock, iterations: usize) -> AxisReport {
    AxisReport {
        tilt_deg: frame.tilt_deg(),
        tilt_azimuth_deg: frame.tilt_azimuth_deg(),
        direction: frame.axis,
        origin: frame.origin,
        bottom_centre: frame.to_world([0.0, 0.0, lock.z_min]),
        iterations,
    }
}

fn profile_chart(r: &Reconstruction, input: &Path) -> LineChart {
    let lock = &r.lock;
    let h = lock.height;
    let curve = |f: &dyn Fn(f64) -> f64| (0..=460).map(|i| h * i as f64 / 460.0).map(|z| (z, f(z))).collect();
    let p = r.parametric;
    let dc = r.double_cone_cds;
    let cone = move |z: f64| {
        let (rb, rw, rt) = (dc.d_bottom / 2.0, dc.d_waist / 2.0, dc.d_top / 2.0);
        if z <= dc.z_waist {
            rb + (rw - rb) * z / dc.z_waist
        } else {
            rw + (rt - rw) * (z - dc.z_waist) / (h - dc.z_waist)
        }
    };
    let series = vec![
        Series {
            name: "data (mean radius per 0.5 µm bin)".into(),
            points: r.profile.clone(),
            mark: Mark::Dots,
        },
        Series {
            name: "Model 2 (ring mean radius)".into(),
            points: (0..r.model2.radii.len())
                .map(|k| (r.model2.ring_z[k] - lock.z_min, r.model2.ring_diameter(k) / 2.0))
                .collect(),
            mark: Mark::LineAndDots,
        },
        Series {
            name: "parametric NURBS fit".into(),
            points: curve(&|z| reconstruct::template_radius(&p, z)),
            mark: Mark::Line,
        },
        Series {
            name: "cylinder".into(),
            points: curve(&|_| r.cylinder_cds.d_waist / 2.0),
            mark: Mark::Line,
        },
        Series { name: "double cone".into(), points: curve(&cone), mark: Mark::Line },
    ];
    let name = input.file_name().map_or("cloud".into(), |n| n.to_string_lossy());
    let c = &r.model2_cds;
    let title = match &r.uncertainty {
        Some(u) => format!(
            "TGV profile r(z): {name}; waist {:.3} ± {:.3} µm, H {:.2} ± {:.2} µm (k = 2)",
            c.d_waist, u.expanded.d_waist, c.height, u.expanded.height
        ),
        None => format!("TGV profile r(z): {name}"),
    };
    LineChart {
        title,
        x_label: "height above the bottom end z (µm)".into(),
        y_label: "radius r (µm)".into(),
        series,
    }
}

/// The length unit of a cloud file; everything inside is µm.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Units {
    #[default]
    Um,
    Mm,
    Nm,
    M,
}

impl Units {
    pub const ALL: [Units; 4] = [Units::Um, Units::Mm, Units::Nm, Units::M];

    /// The name `--units` takes.
    pub fn name(self) -> &'static str {
        match self {
            Units::Um => "um",
            Units::Mm => "mm",
            Units::Nm => "nm",
            Units::M => "m",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|u| u.name() == name)
    }

    /// Micrometres per unit.
    pub fn to_um(self) -> f64 {
        match self {
            Units::Um => 1.0,
            Units::Mm => 1e3,
            Units::Nm => 1e-3,
            Units::M => 1e6,
        }
    }
}

/// A cloud to reconstruct, the folder for the results, and the options.
#[derive(Debug, Clone)]
pub struct ReconstructRequest {
    pub input: PathBuf,
    pub out: PathBuf,
    pub units: Units,
    /// Fit the whole cloud as one via, whatever it holds.
    pub single: bool,
    pub options: ReconstructOptions,
}

/// One via's meshes, STEP solid and profile figure, written into `dir` and
/// named as they will be in `out`.
fn write_files(r: &Reconstruction, input: &Path, dir: &Path, out: &Path) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    // Model 1's mesh (the largest file by far) and the figure are each
    // written on a thread of their own, beside Model 2's files.
    let (rest, model1, figure) = std::thread::scope(|scope| {
        let model1 = r.model1.as_ref().map(|(m1, _)| {
            scope.spawn(move || {
                m1.mesh
                    .write(&dir.join("model1.ply"))
                    .with_context(|| format!("writing {}", out.join("model1.ply").display()))
            })
        });
        let figure = scope.spawn(|| profile_chart(r, input).write_png(&dir.join("profile.png"), (1000, 700)));
        let rest = write_model2_and_step(r, dir, out);
        let model1 = model1.map(|h| h.join().expect("writing model1.ply panicked")).transpose();
        (rest, model1, figure.join().expect("drawing profile.png panicked"))
    });
    let mut files = rest?;
    if model1?.is_some() {
        files.insert(MODEL2_MESHES.len(), out.join("model1.ply"));
    }
    // The figure is for reading, the numbers are the measurement: without a
    // font (or a figure) the CDs and meshes still stand.
    match figure {
        Ok(()) => files.push(out.join("profile.png")),
        Err(e) => tracing::warn!("profile.png not written: {e}"),
    }
    Ok(files)
}

/// Model 2's mesh files, listed first in the report.
const MODEL2_MESHES: [&str; 3] = ["model2.obj", "model2.ply", "model2.stl"];

/// Model 2's meshes and the parametric fit's STEP solid.
fn write_model2_and_step(r: &Reconstruction, dir: &Path, out: &Path) -> Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = Vec::new();
    for name in MODEL2_MESHES {
        r.model2
            .mesh
            .write(&dir.join(name))
            .with_context(|| format!("writing {}", out.join(name).display()))?;
        files.push(out.join(name));
    }
    match crate::geometry::TgvProfile::new(r.parametric) {
        Ok(profile) => {
            crate::geometry::write_step(&profile, &dir.join("parametric.step"), "parametric_fit")
                .with_context(|| format!("writing {}", out.join("parametric.step").display()))?;
            files.push(out.join("parametric.step"));
        }
        Err(e) => tracing::warn!("parametric.step not written: the fitted template is invalid ({e})"),
    }
    Ok(files)
}

/// Writes one reconstructed via's meshes, figure and `report.json` into
/// `dir`, naming them as they will be in `out`.
pub fn write_via(
    r: &Reconstruction,
    input: &Path,
    units: Units,
    dir: &Path,
    out: &Path,
    opts: &ReconstructOptions,
) -> Result<ReconstructReport> {
    let files = write_files(r, input, dir, out)?;
    let report = ReconstructReport {
        input: input.display().to_string(),
        units,
        points: r.points,
        inliers: r.inliers,
        noise_sigma: r.noise_sigma,
        axis: axis_report(&r.frame, &r.lock, r.axis_iterations),
        z_lock: r.lock,
        models: Models {
            model2: Model2Report {
                cds: r.model2_cds,
                uncertainty: r.uncertainty.clone(),
                narrowest_ring_diameter: r.model2_narrowest_ring_diameter,
                volume_mesh: r.model2.mesh.volume(),
                vertices: r.model2.mesh.vertices.len(),
                faces: r.model2.mesh.faces.len(),
            },
            model1: r.model1.as_ref().map(|(m, cds)| Model1Report {
                cds: *cds,
                normals: m.normals,
                vertices: m.mesh.vertices.len(),
                triangles: m.mesh.faces.len(),
                grid: m.grid,
                cell: m.cell,
            }),
            parametric: ParametricReport {
                params: r.parametric,
                cds: r.parametric_cds,
                rms_residual: r.parametric_rms,
            },
            cylinder: FitReport { cds: r.cylinder_cds, rms_residual: r.cylinder_rms },
            double_cone: r.double_cone_cds,
        },
        coverage: r.coverage.clone(),
        flags: r.flags.clone(),
        files: files.iter().map(|f| f.display().to_string()).collect(),
        timings: r.timings.clone(),
        options: opts.clone(),
    };
    let json = dir.join("report.json");
    crate::io_util::write_json(&json, &report)
        .with_context(|| format!("writing {}", out.join("report.json").display()))?;
    Ok(report)
}

impl fmt::Display for ReconstructReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "{}: {} points, {} inliers, noise σ ≈ {:.3} µm",
            self.input, self.points, self.inliers, self.noise_sigma
        )?;
        let a = &self.axis;
        writeln!(
            f,
            "axis: tilt {:.3}° towards {:.1}°, bottom centre ({:.3}, {:.3}, {:.3}) µm",
            a.tilt_deg, a.tilt_azimuth_deg, a.bottom_centre[0], a.bottom_centre[1], a.bottom_centre[2]
        )?;
        let z = &self.z_lock;
        writeln!(
            f,
            "Z-lock: z_min {:.3}, z_max {:.3}, centre {:.3}, H {:.3} µm",
            z.z_min, z.z_max, z.z_center, z.height
        )?;
        writeln!(
            f,
            "{:<12} {:>10} {:>10} {:>10} {:>10} {:>8} {:>14}",
            "model", "top µm", "waist µm", "bottom µm", "H µm", "ratio", "volume µm³"
        )?;
        let m = &self.models;
        let mut rows = vec![("Model 2", &m.model2.cds)];
        if let Some(m1) = &m.model1 {
            rows.push(("Model 1", &m1.cds));
        }
        rows.extend([
            ("parametric", &m.parametric.cds),
            ("cylinder", &m.cylinder.cds),
            ("double cone", &m.double_cone),
        ]);
        for (name, c) in rows {
            writeln!(
                f,
                "{name:<12} {:>10.3} {:>10.3} {:>10.3} {:>10.3} {:>8.4} {:>14.1}",
                c.d_top, c.d_waist, c.d_bottom, c.height, c.waist_ratio, c.volume
            )?;
            if let (true, Some(u)) = (name == "Model 2", &m.model2.uncertainty) {
                let e = &u.expanded;
                writeln!(
                    f,
                    "{:<12} {:>10.3} {:>10.3} {:>10.3} {:>10.3} {:>8} {:>14.1}",
                    "  ± U (k=2)", e.d_top, e.d_waist, e.d_bottom, e.height, "", e.volume
                )?;
            }
        }
        if let Some(u) = &m.model2.uncertainty {
            write_budget(f, u)?;
        }
        writeln!(
            f,
            "Model 2 mesh: {} vertices, {} faces; parametric fit RMS {:.4} µm",
            m.model2.vertices, m.model2.faces, m.parametric.rms_residual
        )?;
        let c = &self.coverage;
        writeln!(
            f,
            "coverage: {:.1} % of the height; largest gap along the axis {:.1} µm, around it {:.0}°",
            100.0 * c.height_share,
            c.largest_height_gap.map_or(0.0, |g| g.length()),
            c.largest_angle_gap_deg
        )?;
        for flag in &self.flags {
            writeln!(f, "WARNING: {flag}")?;
        }
        write!(f, "wrote {}", self.files.join(", "))?;
        write!(f, ", report.json ({:.2} s)", self.timings.total)
    }
}

/// The uncertainty's budget as a table: one row per term, standard u per CD.
fn write_budget(f: &mut std::fmt::Formatter<'_>, u: &Uncertainty) -> std::fmt::Result {
    writeln!(f, "uncertainty budget of Model 2 (standard u; U = {} u):", u.coverage_factor)?;
    writeln!(
        f,
        "  {:<24} {:>10} {:>10} {:>10} {:>10} {:>14}  kind",
        "term", "top µm", "waist µm", "bottom µm", "H µm", "volume µm³"
    )?;
    for term in &u.budget {
        let v = &term.u;
        writeln!(
            f,
            "  {:<24} {:>10.4} {:>10.4} {:>10.4} {:>10.4} {:>14.1}  {:?}",
            term.name, v.d_top, v.d_waist, v.d_bottom, v.height, v.volume, term.kind
        )?;
    }
    Ok(())
}
