//! `tgv-twin synth` and `tgv-twin template`: a synthetic cloud or the ideal mesh.

use std::fmt;
use std::path::PathBuf;

use anyhow::{Context, Result};
use serde::Serialize;

use crate::geometry::{self, ArrayLayout, ArraySite, CloudFormat, SynthOptions, TgvParams, TgvProfile};
use crate::reconstruct::CriticalDimensions;

/// Critical dimensions and integrals of the template itself, in µm, µm², µm³.
#[derive(Debug, Clone, Serialize)]
pub struct AnalyticCds {
    #[serde(flatten)]
    pub cds: CriticalDimensions,
    pub lateral_area: f64,
}

impl AnalyticCds {
    pub fn of(profile: &TgvProfile) -> Self {
        let p = profile.params();
        let cds = CriticalDimensions {
            d_top: 2.0 * profile.radius_at(p.height),
            d_waist: 2.0 * profile.radius_at(p.z_waist()),
            d_bottom: 2.0 * profile.radius_at(0.0),
            height: p.height,
            z_waist: p.z_waist(),
            waist_ratio: p.waist_ratio,
            volume: profile.volume(),
        };
        Self { cds, lateral_area: profile.lateral_area() }
    }
}

impl fmt::Display for AnalyticCds {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let c = &self.cds;
        writeln!(f, "  top diameter     {:>12.3} µm", c.d_top)?;
        writeln!(
            f,
            "  waist diameter   {:>12.3} µm at z = {:.3} µm (ratio {:.3})",
            c.d_waist, c.z_waist, c.waist_ratio
        )?;
        writeln!(f, "  bottom diameter  {:>12.3} µm", c.d_bottom)?;
        writeln!(f, "  total height     {:>12.3} µm", c.height)?;
        writeln!(f, "  lateral area     {:>12.1} µm²", self.lateral_area)?;
        write!(f, "  volume           {:>12.1} µm³", c.volume)
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct SynthSummary {
    pub out: String,
    pub points: usize,
    pub ring_points: usize,
    pub random_points: usize,
    pub outliers: usize,
    pub layers: usize,
    pub z_min: f64,
    pub z_max: f64,
    pub params: TgvParams,
    pub options: SynthOptions,
    pub analytic: AnalyticCds,
    /// For an array: its layout and every via's place and true parameters.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub array: Option<(ArrayLayout, Vec<ArraySite>)>,
}

impl fmt::Display for SynthSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "wrote {}", self.out)?;
        if let Some((layout, _)) = &self.array {
            writeln!(
                f,
                "  array            {:>12} vias ({} × {} at {} µm pitch, waist drift {} µm across the columns)",
                layout.columns * layout.rows,
                layout.columns,
                layout.rows,
                layout.pitch,
                layout.waist_drift
            )?;
        }
        let per_via = if self.array.is_some() { "each via: " } else { "" };
        writeln!(
            f,
            "  points           {:>12} ({per_via}{} on {} layers, {} random by area, {} outliers)",
            self.points, self.ring_points, self.layers, self.random_points, self.outliers
        )?;
        writeln!(f, "  z range          {:>12.3} .. {:.3} µm", self.z_min, self.z_max)?;
        writeln!(f, "analytic template:")?;
        write!(f, "{}", self.analytic)
    }
}

/// What `synth` samples and where it writes it.
#[derive(Debug, Clone)]
pub struct SynthRequest {
    pub params: TgvParams,
    pub sampling: SynthOptions,
    pub out: PathBuf,
    /// None: the format `out`'s extension implies.
    pub format: Option<CloudFormat>,
    /// A whole array of vias instead of one.
    pub array: Option<ArrayLayout>,
}

/// Samples the dual-track cloud and writes it atomically to `out`.
pub fn synth(req: &SynthRequest) -> Result<SynthSummary> {
    let (params, options, out) = (req.params, req.sampling.clone(), req.out.as_path());
    let profile = TgvProfile::new(params).context("invalid TGV geometry")?;
    let format = match req.format {
        Some(f) => f,
        None => CloudFormat::from_path(out)?,
    };
    let mut cloud = geometry::synthesize(&profile, &options).context("invalid sampling options")?;
    let array = match &req.array {
        Some(layout) => {
            let (points, sites) =
                geometry::synthesize_array(params, &options, layout).context("invalid array options")?;
            cloud.points = points;
            Some((*layout, sites))
        }
        None => None,
    };
    geometry::write_cloud(out, &cloud.points, format)?;
    let (z_min, z_max) = cloud
        .points
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| (lo.min(p[2]), hi.max(p[2])));
    Ok(SynthSummary {
        out: out.display().to_string(),
        points: cloud.points.len(),
        ring_points: cloud.ring_points,
        random_points: cloud.random_points,
        outliers: cloud.outliers,
        layers: cloud.layer_heights.len(),
        z_min,
        z_max,
        params,
        options,
        analytic: AnalyticCds::of(&profile),
        array,
    })
}

#[derive(Debug, Clone, Serialize)]
pub struct TemplateSummary {
    pub out: String,
    pub vertices: usize,
    pub faces: usize,
    pub mesh_volume: f64,
    pub analytic: AnalyticCds,
}

impl fmt::Display for TemplateSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "wrote {} ({} vertices, {} faces, mesh volume {:.1} µm³)",
            self.out, self.vertices, self.faces, self.mesh_volume
        )?;
        writeln!(f, "analytic template:")?;
        write!(f, "{}", self.analytic)
    }
}

/// The reference mesh `template` writes.
#[derive(Debug, Clone)]
pub struct TemplateRequest {
    pub params: TgvParams,
    /// Vertices around each ring.
    pub around: usize,
    /// Ring intervals on each of the two parabolas.
    pub segments_per_half: usize,
    pub out: PathBuf,
}

/// Whether `path` names a STEP file (`.step`, `.stp`).
pub fn is_step(path: &std::path::Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("step") || e.eq_ignore_ascii_case("stp"))
}

/// Writes the ideal NURBS surface, closed with caps: as a reference mesh, or
/// as the exact NURBS solid in a STEP file (`.step`, `.stp`).
pub fn template(req: &TemplateRequest) -> Result<TemplateSummary> {
    let (params, around, segments_per_half, out) =
        (req.params, req.around, req.segments_per_half, req.out.as_path());
    anyhow::ensure!(around >= 3, "--around {around}: need at least 3 vertices per ring");
    anyhow::ensure!(segments_per_half >= 1, "--segments-per-half must be at least 1");
    let profile = TgvProfile::new(params).context("invalid TGV geometry")?;
    let mesh = geometry::template_mesh(&profile, around, segments_per_half);
    if is_step(out) {
        // The exact surface for CAD; the mesh's figures below still describe the facets.
        geometry::write_step(&profile, out, "template")
            .with_context(|| format!("writing {}", out.display()))?;
    } else {
        mesh.write(out).with_context(|| format!("writing {}", out.display()))?;
    }
    Ok(TemplateSummary {
        out: out.display().to_string(),
        vertices: mesh.vertices.len(),
        faces: mesh.faces.len(),
        mesh_volume: mesh.volume(),
        analytic: AnalyticCds::of(&profile),
    })
}
