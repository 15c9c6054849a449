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
use super::twin::{mesh_or_paper_via, search_scene};
use crate::io_util::write_atomically;
use crate::report::figure::GroupedBars;
use crate::twin::identify::Identifiability;
use crate::twin::jacobian::FiniteDifferences;
use crate::twin::{self, Objective, Physical, Renderer, RendererOptions, Reward, Timeouts};

/// The finite-difference step, as a fraction of each range (`--step`).
pub const STEP: f64 = 0.05;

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
            tolerance: crate::twin::identify::TOLERANCE,
            rewards: Vec::new(),
            workers: 1,
            timeouts: Timeouts::default(),
        }
    }
}

#[derive(Debug, Serialize)]
pub struct RewardAnalysis {
    pub reward: Reward,
    #[serde(flatten)]
    pub analysis: Identifiability,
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
        }
        write!(f, "wrote {}, {}", self.json.display(), self.figure.display())
    }
}

/// The finite-difference renders around `at` and each reward's analysis of
/// them (with `mask` where a reward needs one); also the renders made.
pub(crate) fn analyse_at(
    renderer: &Renderer,
    at: &Physical,
    rewards: &[Reward],
    mask: Option<&image::GrayImage>,
    step: f64,
    tolerance: f64,
) -> Result<(Vec<RewardAnalysis>, usize)> {
    let fd = FiniteDifferences::around(renderer, at, step, 0)?;
    let names: Vec<String> = renderer.scene().parameters.iter().map(|p| p.name.clone()).collect();
    let mut analyses = Vec::new();
    for &reward in rewards {
        let objective = Objective::new(reward, fd.base(), mask.cloned(), renderer.size())?;
        let floor = objective.distance(fd.base_other_seed())?;
        let (_, jacobian) = fd.linearise(&objective, None)?;
        let analysis = Identifiability::analyse(&names, &jacobian, floor, tolerance);
        analyses.push(RewardAnalysis { reward, analysis });
    }
    Ok((analyses, fd.renders()))
}

pub fn sensitivity(opts: &SensitivityOptions) -> Result<SensitivityReport> {
    if !(opts.step > 0.0 && opts.step <= 0.25) {
        bail!("--step {} must be in (0, 0.25]: a fraction of each parameter's range", opts.step);
    }
    // The scene and the parameters are checked before anything is written.
    let given_scene = opts.scene.clone().unwrap_or_else(twin::default_scene);
    let at = match &opts.params {
        Some(p) => read_params(p, &twin::SceneSpec::load(&given_scene)?)?,
        None => twin::SceneSpec::load(&given_scene)?.defaults(),
    };
    std::fs::create_dir_all(&opts.out).with_context(|| format!("creating {}", opts.out.display()))?;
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
    let (analyses, renders) = analyse_at(&renderer, &at, &rewards, mask.as_ref(), opts.step, opts.tolerance)?;
    let figure = opts.out.join("sensitivity.png");
    draw(&analyses, opts.tolerance, &figure)?;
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
        json: json.clone(),
    };
    write_atomically(&json, |w| {
        serde_json::to_writer_pretty(&mut *w, &report)?;
        std::io::Write::write_all(w, b"\n")
    })?;
    Ok(report)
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
