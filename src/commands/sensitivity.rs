//! `tgv-twin sensitivity`: which physical parameters a top view identifies,
//! under each reward. It renders the scene at the given parameters (twice,
//! with two Cycles seeds: the noise floor) and at ± a step in each parameter
//! (common random numbers: one seed for all), differentiates every reward's
//! whitened features and hands the Jacobians to [`Identifiability`]. One set
//! of renders serves all rewards, so they are compared on the same images.

use std::fmt;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::Serialize;

use super::twin::read_params;
use super::twin::{mesh_or_paper_via, pinned_spec, search_scene, write_pinned};
use crate::align::Reward;
use crate::report::figure::GroupedBars;
use crate::twin::{self, Physical, Renderer, RendererOptions, Timeouts};

pub use crate::align::analysis::{analyse_at, profile, RewardAnalysis, STEP};

#[derive(Debug, Clone)]
pub struct SensitivityOptions {
    pub blender: Option<PathBuf>,
    /// Where and on what the workers render (default: local, the scene's device).
    pub backend: crate::twin::Backend,
    /// Default: the shipped scenes/tgv_array_8x6.json.
    pub scene: Option<PathBuf>,
    /// Default: the paper's via, written into `out`.
    pub mesh: Option<PathBuf>,
    /// Where to differentiate (default: the scene's defaults).
    pub params: Option<PathBuf>,
    pub out: PathBuf,
    /// Render size (0×0: the scene's).
    pub resolution: (u32, u32),
    /// Samples per pixel (0: the scene's).
    pub samples: u32,
    /// Finite-difference step, as a fraction of each range.
    pub step: f64,
    /// Largest unresolvable error, as a fraction of the range, that counts as identified.
    pub tolerance: f64,
    /// Only these rewards (empty: all).
    pub rewards: Vec<Reward>,
    /// Renders of each side of each profile (0: no profiles; [`profile`]).
    pub profile_budget: usize,
    /// Parameters held at known values: the analysis is of the others.
    pub pins: Vec<twin::Pin>,
    pub workers: usize,
    pub timeouts: Timeouts,
}

impl Default for SensitivityOptions {
    fn default() -> Self {
        Self {
            blender: None,
            backend: Default::default(),
            scene: None,
            mesh: None,
            params: None,
            out: PathBuf::from("sensitivity"),
            resolution: (0, 0),
            samples: 0,
            step: STEP,
            tolerance: crate::align::identify::TOLERANCE,
            rewards: Vec::new(),
            profile_budget: 0,
            pins: Vec::new(),
            workers: 1,
            timeouts: Timeouts::default(),
        }
    }
}

#[derive(Debug, Serialize)]
pub struct SensitivityReport {
    pub scene: PathBuf,
    pub mesh: PathBuf,
    pub at: Physical,
    pub resolution: (u32, u32),
    pub samples: u32,
    pub step: f64,
    pub renders: usize,
    pub blender_build: String,
    pub rewards: Vec<RewardAnalysis>,
    pub figure: PathBuf,
    /// With `--profile-budget` and a parameter identified: the profiles' figure.
    pub profiles_figure: Option<PathBuf>,
    pub json: PathBuf,
}

impl fmt::Display for SensitivityReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "{} renders at {}×{}, {} spp; unresolvable error per parameter (% of its range; ≤ {:.0} % identified):",
            self.renders,
            self.resolution.0,
            self.resolution.1,
            self.samples,
            100.0 * self.rewards.first().map_or(0.05, |r| r.analysis.tolerance)
        )?;
        write!(f, "  {:<20}", "parameter")?;
        for r in &self.rewards {
            write!(f, " {:>10}", r.reward.name())?;
        }
        writeln!(f)?;
        let names = self.rewards.first().map(|r| r.analysis.parameters.clone()).unwrap_or_default();
        for (i, name) in names.iter().enumerate() {
            write!(f, "  {name:<20}")?;
            for r in &self.rewards {
                let mark = if r.analysis.identifiable[i] { ' ' } else { '*' };
                write!(f, " {:>9.1}{mark}", 100.0 * r.analysis.resolvable[i])?;
            }
            writeln!(f)?;
        }
        for r in &self.rewards {
            let a = &r.analysis;
            writeln!(
                f,
                "{}: {} of {} identified, condition number {:.0}, noise floor {:.2e}",
                r.reward,
                a.identified().len(),
                a.parameters.len(),
                a.condition_number,
                a.noise_floor
            )?;
            for p in &a.pairs {
                writeln!(f, "  cannot tell apart: {} and {} (correlation {:+.3})", p.a, p.b, p.correlation)?;
            }
            for c in &a.combinations {
                let state = if c.identifiable { "identified" } else { "not identified either" };
                writeln!(f, "  combination {} {state} to ±{:.1} %", c.formula(), 100.0 * c.resolvable)?;
            }
            if !a.unseen.is_empty() {
                writeln!(f, "  barely seen: {}", a.unseen.join(", "))?;
            }
            for p in &r.profiles {
                let moves: Vec<String> =
                    p.moves.iter().take(3).map(|(n, m)| format!("{n} {:+.1} %", 100.0 * m)).collect();
                writeln!(
                    f,
                    "  profile: {} held {:+.0} %, the others moved ({}): {:.2} × the floor above the point, {}",
                    p.parameter,
                    100.0 * p.offset,
                    moves.join(", "),
                    p.excess,
                    if p.told_apart { "told apart" } else { "made up for: not identified" }
                )?;
            }
            if !r.profiles.is_empty() {
                let kept = r.identified_on_profiles();
                let kept = if kept.is_empty() { "none".to_string() } else { kept.join(", ") };
                writeln!(f, "  identified on the profiles too: {kept}")?;
            }
        }
        write!(f, "wrote {}, {}", self.json.display(), self.figure.display())?;
        match &self.profiles_figure {
            Some(p) => write!(f, ", {}", p.display()),
            None => Ok(()),
        }
    }
}

pub fn sensitivity(opts: &SensitivityOptions) -> Result<SensitivityReport> {
    if !(opts.step > 0.0 && opts.step <= 0.25) {
        bail!("--step {} must be in (0, 0.25]: a fraction of each parameter's range", opts.step);
    }
    // The scene and the parameters are checked before anything is written.
    let given_scene = opts.scene.clone().unwrap_or_else(twin::default_scene);
    let given = pinned_spec(&given_scene, &opts.pins)?;
    let mut at = match &opts.params {
        Some(p) => read_params(p, &twin::SceneSpec::load(&given_scene)?)?,
        None => given.defaults(),
    };
    for (name, pinned) in given.pinned_values() {
        match at.insert(name.clone(), pinned) {
            Some(v) if v != pinned => tracing::warn!("--pin {name}={pinned} replaces {v} of --params"),
            _ => {}
        }
    }
    let first_iteration = crate::align::refine::fresh_iteration_renders(given.action_dim());
    if opts.profile_budget > 0 && opts.profile_budget < first_iteration {
        bail!(
            "--profile-budget {} is below one Levenberg–Marquardt iteration ({first_iteration} renders with {} parameters)",
            opts.profile_budget,
            given.action_dim()
        );
    }
    std::fs::create_dir_all(&opts.out).with_context(|| format!("creating {}", opts.out.display()))?;
    let given_scene = write_pinned(&given, &given_scene, &opts.out.join("pinned"))?;
    let scene = search_scene(&given_scene, &opts.out, opts.resolution, opts.samples)?;
    let mesh = mesh_or_paper_via(opts.mesh.as_deref(), &opts.out)?;
    let blender = twin::resolve_blender(opts.blender.as_deref());
    let renderer = Renderer::start(
        &RendererOptions::new(&blender, &scene, &mesh, &opts.out.join("renders"))
            .workers(opts.workers)
            .timeouts(opts.timeouts)
            .backend(opts.backend.clone()),
    )?;
    let spec = renderer.scene().clone();
    let rewards = if opts.rewards.is_empty() { Reward::ALL.to_vec() } else { opts.rewards.clone() };
    let mask = if rewards.iter().any(|r| r.needs_mask()) { Some(renderer.hole_mask()?) } else { None };
    let (mut analyses, mut renders) =
        analyse_at(&renderer, &at, &rewards, mask.as_ref(), opts.step, opts.tolerance)?;
    if opts.profile_budget > 0 {
        for analysis in &mut analyses {
            let (profiles, made) =
                profile(&renderer, &at, analysis, mask.as_ref(), opts.profile_budget, opts.step)?;
            (analysis.profiles, renders) = (profiles, renders + made);
        }
    }
    let figure = opts.out.join("sensitivity.png");
    draw(&analyses, opts.tolerance, &figure)?;
    let profiles_figure =
        analyses.iter().any(|a| !a.profiles.is_empty()).then(|| opts.out.join("profiles.png"));
    if let Some(path) = &profiles_figure {
        draw_profiles(&analyses, opts.tolerance, path)?;
    }
    let json = opts.out.join("sensitivity.json");
    let report = SensitivityReport {
        scene,
        mesh,
        at,
        resolution: renderer.size(),
        samples: spec.render.samples,
        step: opts.step,
        renders: renders + usize::from(mask.is_some()),
        blender_build: renderer.hello().build(),
        rewards: analyses,
        figure,
        profiles_figure,
        json: json.clone(),
    };
    crate::io_util::write_json(&json, &report)?;
    Ok(report)
}

/// Each profiled parameter's excess on either side, in noise floors, on a
/// log axis against 1 (a side with no rise left is a stub at the axis's
/// foot; one skipped at the range's edge has no bar).
fn draw_profiles(analyses: &[RewardAnalysis], tolerance: f64, path: &Path) -> Result<()> {
    let mut groups = Vec::new();
    let mut sides = [Vec::new(), Vec::new()];
    for a in analyses {
        let mut names: Vec<&str> = a.profiles.iter().map(|p| p.parameter.as_str()).collect();
        names.dedup();
        for name in names {
            groups.push(format!("{}: {name}", a.reward));
            for (side, values) in sides.iter_mut().enumerate() {
                let held = a.profiles.iter().find(|p| p.parameter == name && (p.offset > 0.0) == (side == 1));
                // A side outside the range was not profiled: no bar.
                values.push(held.map_or(f64::NAN, |p| p.excess));
            }
        }
    }
    let [below, above] = sides;
    let pct = 100.0 * tolerance;
    GroupedBars {
        title: "Profiles: each identified parameter held off while the others move, the rise that is left"
            .into(),
        y_label: "rise above the point (noise floors, log)".into(),
        groups,
        series: vec![(format!("held −{pct:.0} %"), below), (format!("held +{pct:.0} %"), above)],
        threshold: Some(("told apart: above 1".into(), 1.0)),
        range: (1e-2, 1e2),
    }
    .write_png(path, (1000, 600))?;
    Ok(())
}

fn draw(analyses: &[RewardAnalysis], tolerance: f64, path: &Path) -> Result<()> {
    let groups = analyses.first().map(|a| a.analysis.parameters.clone()).unwrap_or_default();
    GroupedBars {
        title: "What a top view can tell: the error no render resolves, per parameter and reward".into(),
        y_label: "unresolvable error (fraction of the range, log)".into(),
        groups,
        series: analyses
            .iter()
            .map(|a| (a.reward.name().to_string(), a.analysis.resolvable.clone()))
            .collect(),
        threshold: Some((format!("identified: ≤ {:.0} %", 100.0 * tolerance), tolerance)),
        range: (1e-3, 2.0),
    }
    .write_png(path, (1300, 700))?;
    Ok(())
}
