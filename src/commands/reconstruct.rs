//! `tgv-twin reconstruct`: a cloud file in; meshes, `report.json` and the
//! profile figure out. Nothing is written unless reconstruction succeeds.

use std::fmt;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde::Serialize;

use crate::geometry::{read_cloud, TgvParams};
use crate::reconstruct::{
    self, CriticalDimensions, ReconstructOptions, Reconstruction, Timings, ViaFrame, ZLock,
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
    pub narrowest_ring_diameter: f64,
    pub volume_mesh: f64,
    pub vertices: usize,
    pub faces: usize,
}

#[derive(Debug, Serialize)]
pub struct Model1Report {
    pub cds: CriticalDimensions,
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
    pub points: usize,
    pub inliers: usize,
    pub noise_sigma: f64,
    pub axis: AxisReport,
    pub z_lock: ZLock,
    pub models: Models,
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
    LineChart {
        title: format!(
            "TGV profile r(z): {}",
            input.file_name().map_or("cloud".into(), |n| n.to_string_lossy())
        ),
        x_label: "height above the bottom end z (µm)".into(),
        y_label: "radius r (µm)".into(),
        series,
    }
}

/// A cloud to reconstruct, the folder for the results, and the options.
#[derive(Debug, Clone)]
pub struct ReconstructRequest {
    pub input: PathBuf,
    pub out: PathBuf,
    pub options: ReconstructOptions,
}

/// `tgv-twin reconstruct`: [`reconstruct_file`] on a request.
pub fn reconstruct(req: &ReconstructRequest) -> Result<ReconstructReport> {
    reconstruct_file(&req.input, &req.out, &req.options)
}

/// Reads `input`, reconstructs, writes everything into `out`.
pub fn reconstruct_file(input: &Path, out: &Path, opts: &ReconstructOptions) -> Result<ReconstructReport> {
    let points = read_cloud(input)?;
    let r = reconstruct::reconstruct(&points, opts)
        .with_context(|| format!("{}: reconstruction failed", input.display()))?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut files: Vec<PathBuf> = Vec::new();
    for name in ["model2.obj", "model2.ply", "model2.stl"] {
        let path = out.join(name);
        r.model2.mesh.write(&path).with_context(|| format!("writing {}", path.display()))?;
        files.push(path);
    }
    if let Some((m1, _)) = &r.model1 {
        let path = out.join("model1.ply");
        m1.mesh.write(&path).with_context(|| format!("writing {}", path.display()))?;
        files.push(path);
    }
    let figure = out.join("profile.png");
    profile_chart(&r, input).write_png(&figure, (1000, 700))?;
    files.push(figure);

    let report = ReconstructReport {
        input: input.display().to_string(),
        points: r.points,
        inliers: r.inliers,
        noise_sigma: r.noise_sigma,
        axis: axis_report(&r.frame, &r.lock, r.axis_iterations),
        z_lock: r.lock,
        models: Models {
            model2: Model2Report {
                cds: r.model2_cds,
                narrowest_ring_diameter: r.model2_narrowest_ring_diameter,
                volume_mesh: r.model2.mesh.volume(),
                vertices: r.model2.mesh.vertices.len(),
                faces: r.model2.mesh.faces.len(),
            },
            model1: r.model1.as_ref().map(|(m, cds)| Model1Report {
                cds: *cds,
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
        files: files.iter().map(|f| f.display().to_string()).collect(),
        timings: r.timings.clone(),
        options: opts.clone(),
    };
    let json = out.join("report.json");
    crate::io_util::write_atomically(&json, |w| {
        serde_json::to_writer_pretty(&mut *w, &report)?;
        writeln!(w)
    })
    .with_context(|| format!("writing {}", json.display()))?;
    Ok(report)
}

use std::io::Write as _;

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
        }
        writeln!(
            f,
            "Model 2 mesh: {} vertices, {} faces; parametric fit RMS {:.4} µm",
            m.model2.vertices, m.model2.faces, m.parametric.rms_residual
        )?;
        write!(f, "wrote {}", self.files.join(", "))?;
        write!(f, ", report.json ({:.2} s)", self.timings.total)
    }
}
