//! `tgv-twin align`: fit the twin's physical parameters to a micrograph, the
//! command a user runs on their own image. One method (CMA-ES, random search
//! or PPO) minimises one reward over a budget of renders at the search size;
//! the best parameters are rendered again at the scene's full size, the
//! parameters the view cannot identify there are named (the sensitivity
//! analysis at the best point), and every figure and number is written.

use std::fmt;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde::Serialize;

use super::sensitivity::{analyse_at, RewardAnalysis, STEP};
#[cfg(feature = "rl")]
use super::train::twin_ppo;
use super::twin::{
    mesh_or_paper_via, pinned_spec, read_params, scene_at_size, search_scene, strip_images, write_pinned,
};
use crate::align::identify::TOLERANCE;
use crate::align::refine::{Limits, Refinement};
use crate::align::search::SearchResult;
use crate::align::Method;
use crate::align::{Objective, Recovery, Reward};
use crate::io_util::write_atomically;
use crate::report::figure::{LineChart, Mark, Series};
#[cfg(feature = "rl")]
use crate::rl::{Ppo, RlError, TgvTwinEnv, TwinEnvOptions};
#[cfg(feature = "rl")]
use crate::twin::TwinError;
use crate::twin::{self, load_rgb, Histogram, Physical, RenderJob, Renderer, RendererOptions, Timeouts};

/// The reward `align` uses unless told: the one that identifies the most
/// parameters in `tgv-twin sensitivity` (the benchmarks diary (docs/notebook), "What a top view identifies").
pub const DEFAULT_REWARD: Reward = Reward::Regions;

#[derive(Debug, Clone)]
pub struct AlignOptions {
    pub blender: Option<PathBuf>,
    /// Where and on what the workers render (default: local, the scene's device).
    pub backend: crate::twin::Backend,
    /// Default: the shipped scenes/tgv_array_8x6.json.
    pub scene: Option<PathBuf>,
    /// Default: the paper's via, written into `out`.
    pub mesh: Option<PathBuf>,
    pub target: PathBuf,
    /// The parameters the target was rendered from, where known (a synthetic
    /// target): the report then gives each parameter's error.
    pub target_params: Option<PathBuf>,
    pub out: PathBuf,
    pub method: Method,
    pub reward: Reward,
    /// A hole mask at the search size (default: rendered).
    pub mask: Option<PathBuf>,
    /// Renders the search may make.
    pub budget: usize,
    /// Search render size (0×0: the scene's); the best is re-rendered at the scene's.
    pub resolution: (u32, u32),
    /// Search samples per pixel (0: the scene's).
    pub samples: u32,
    /// Levenberg–Marquardt iterations refining the search's best at the
    /// scene's full size (0: none; [`crate::align::refine`]).
    pub refine: usize,
    /// Samples per pixel of the refinement (0: the scene's).
    pub refine_samples: u32,
    pub seed: u64,
    pub workers: usize,
    /// Run the identifiability analysis at the best point (2n + 2 renders).
    pub identify: bool,
    /// Parameters held at known values (a datasheet's), out of the search.
    pub pins: Vec<twin::Pin>,
    pub timeouts: Timeouts,
    /// With `Method::Policy`: a run of `train --conditioned`, its ckpt/
    /// folder or one checkpoint.
    pub policy: Option<PathBuf>,
    /// With `Method::Policy`: where the policy's first episode starts.
    pub policy_start: PolicyStart,
}

/// Where `align --method policy` starts the policy's first episode.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum PolicyStart {
    /// At the bank target of the policy's run whose render is nearest the
    /// micrograph (no render: the bank's are in the run folder), where the
    /// run's bank is of this scene and size; otherwise at the defaults.
    #[default]
    NearestBank,
    /// At the scene's defaults, where every training episode started.
    Defaults,
}

#[derive(Debug, Serialize)]
pub struct AlignReport {
    pub target: PathBuf,
    /// The scene searched: the one given, or its copy in the output folder with the pins held.
    pub scene: PathBuf,
    /// The parameters held at known values (`--pin`), by name.
    pub pinned: Physical,
    pub mesh: PathBuf,
    pub method: Method,
    pub reward: Reward,
    pub budget: usize,
    pub renders: usize,
    pub search_resolution: (u32, u32),
    pub search_samples: u32,
    /// The reward's distance of the search's best to the target: the mean
    /// at the verification seeds when `verification` is not empty, else its
    /// one render's.
    pub best_distance: f64,
    /// The search's last new bests re-scored at [`crate::align::search::VERIFY_SEEDS`]
    /// (from a budget of 80), the chosen one the lowest mean.
    pub verification: Vec<crate::align::search::Verified>,
    /// At the scene's full size: the reward's distance and the paper's KL.
    /// None when a stop request came first.
    pub full_size_distance: Option<f64>,
    pub full_size_kl: Option<f64>,
    pub best_params: Physical,
    /// With `--target-params`: the errors against the parameters the target was made from.
    pub recovery: Option<AgainstTruth>,
    /// (renders so far, best distance so far).
    pub convergence: Vec<(usize, f64)>,
    /// With `--refine`: the search's best refined at the scene's full size;
    /// `best_params` are then the refinement's.
    pub refinement: Option<Refinement>,
    /// The analysis at the best point, when asked for: which of the
    /// parameters above the view cannot identify (at the refinement's
    /// setting when refined, else at the search's).
    pub identifiability: Option<RewardAnalysis>,
    /// With `--method policy`: where its first episode started.
    pub policy_start: Option<PolicyStarted>,
    pub blender_build: String,
    /// Cycles' device of the search (CPU and GPU renders differ slightly).
    pub device: twin::Device,
    pub seconds: f64,
    /// Whether a stop request (Ctrl-C, SIGTERM) ended it early: the best
    /// parameters are the best of the renders made, and the steps after
    /// the stop (refinement, analysis, the full-size render and its
    /// figures) were not made.
    pub interrupted: bool,
    pub files: Vec<PathBuf>,
}

/// `align --target-params`: how far the parameters found are from the ones
/// the target was rendered from, each as a fraction of its range.
#[derive(Debug, Serialize)]
pub struct AgainstTruth {
    pub target_params: PathBuf,
    pub truth: Physical,
    /// The search's best; over what the analysis identifies when it was made there (not refined).
    pub search: Recovery,
    /// With `--refine`: the refined best, over what the refinement's analysis identifies.
    pub refined: Option<Recovery>,
}

impl AgainstTruth {
    /// The errors of `best_params` (the refined best where refined).
    pub fn best(&self) -> &Recovery {
        self.refined.as_ref().unwrap_or(&self.search)
    }
}

/// Where `--method policy`'s first episode started.
#[derive(Debug, Clone, Serialize)]
pub struct PolicyStarted {
    /// The bank target of the policy's run it started at (None: the defaults).
    pub bank_target: Option<usize>,
    /// That target's render's distance to the micrograph (a render of the
    /// run's, not of this search).
    pub bank_distance: Option<f64>,
    /// Why the defaults where the nearest bank target was asked for.
    pub note: Option<String>,
    pub params: Physical,
}

#[cfg(feature = "rl")]
impl PolicyStarted {
    /// At the defaults (their values set once the scene is known).
    fn at_defaults(note: Option<String>) -> Self {
        Self { bank_target: None, bank_distance: None, note, params: Physical::default() }
    }
}

impl fmt::Display for AlignReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let d = self.reward.distance_name();
        writeln!(
            f,
            "{} over {} renders: best {d} {:.5} at {}×{}",
            self.method.name(),
            self.renders,
            self.best_distance,
            self.search_resolution.0,
            self.search_resolution.1,
        )?;
        if let Some(chosen) = self.verification.iter().find(|v| v.mean == self.best_distance) {
            writeln!(
                f,
                "  (the mean of {} renders at other seeds: its search render scored {:.5}; \
                 {} new bests re-scored)",
                chosen.distances.len(),
                chosen.search_distance,
                self.verification.len()
            )?;
        }
        if let Some(s) = &self.policy_start {
            match (s.bank_target, s.bank_distance, &s.note) {
                (Some(i), Some(distance), _) => writeln!(
                    f,
                    "the policy started at its bank's target {i}, the nearest to the micrograph ({d} \
                     {distance:.5} for the bank's render of it)"
                )?,
                (_, _, Some(note)) => writeln!(f, "the policy started at the scene's defaults: {note}")?,
                _ => writeln!(f, "the policy started at the scene's defaults")?,
            }
        }
        if self.interrupted {
            writeln!(
                f,
                "interrupted: the best of the renders made is kept; the steps after the stop were not made"
            )?;
        }
        if let Some(r) = &self.refinement {
            let how = match (r.converged, r.interrupted) {
                (true, _) => "converged",
                (_, true) => "interrupted",
                _ => "iterations used up",
            };
            writeln!(
                f,
                "refined at {}×{}, {} spp over {} renders ({} iterations, {how}): {} {:.5} → {:.5}",
                r.resolution.0,
                r.resolution.1,
                r.samples,
                r.renders,
                r.iterations.len(),
                self.reward.distance_name(),
                r.start_distance,
                r.best_distance
            )?;
        }
        if let (Some(distance), Some(kl)) = (self.full_size_distance, self.full_size_kl) {
            writeln!(
                f,
                "best at the scene's own size and samples: {} {distance:.5}, KL {kl:.5}",
                self.reward.distance_name(),
            )?;
        }
        let unidentified: Vec<&str> = match &self.identifiability {
            Some(a) => {
                let a = &a.analysis;
                a.parameters
                    .iter()
                    .zip(&a.identifiable)
                    .filter(|(_, ok)| !**ok)
                    .map(|(p, _)| p.as_str())
                    .collect()
            }
            None => Vec::new(),
        };
        let best_errors = self.recovery.as_ref().map(AgainstTruth::best);
        for (name, value) in &self.best_params {
            let truth = best_errors.and_then(|r| r.parameters.iter().find(|p| &p.name == name));
            let truth = truth.map_or(String::new(), |p| {
                format!("  truth {:>9.4}, {:>5.1} % of its range off", p.truth, 100.0 * p.error)
            });
            let note =
                if unidentified.contains(&name.as_str()) { "  (not identified by this view)" } else { "" };
            writeln!(f, "  {name:<20} {value:>10.4}{truth}{note}")?;
        }
        if let Some(r) = &self.recovery {
            let refined = r.refined.as_ref().map(|x| ("refined best", x));
            for (what, e) in std::iter::once(("search's best", &r.search)).chain(refined) {
                writeln!(f, "  against the truth ({}), the {what}: {e}", r.target_params.display())?;
            }
        }
        if self.identifiability.is_none() {
            let why = if self.interrupted { "interrupted" } else { "--no-identify" };
            writeln!(f, "  (identifiability not analysed: {why})")?;
        } else {
            // Measured: from 30 % away, scenes 10–25 % off on "identified" parameters scored as the truth;
            // and at a truth, the others made up for 5 % moves of three of its four "identified" sides.
            writeln!(
                f,
                "  (the analysis is local and linear: what the view resolves around this point, not that the \
                 search reached the truth, and a curved valley can make up for a move it calls resolvable: \
                 `sensitivity --params best_params.json --profile-budget N` checks; docs/notebook, \"Profiles\")"
            )?;
        }
        write!(
            f,
            "wrote {}",
            self.files.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
        )
    }
}

/// Refuses bad input before Blender starts and before anything is written.
/// `spec` is the scene with the pins held: the parameters searched.
fn check(opts: &AlignOptions, scene: &Path, spec: &twin::SceneSpec) -> Result<()> {
    if opts.budget == 0 {
        bail!("--budget 0: give the number of renders the search may make (at least 1)");
    }
    let first = opts.method.min_budget(spec.parameters.len());
    if opts.budget < first {
        bail!(
            "--method {} --budget {}: its first iteration takes up to {first} renders with {} parameters \
             (2n + 2 finite differences and its candidates); give at least {first}",
            opts.method.name(),
            opts.budget,
            spec.parameters.len()
        );
    }
    if opts.refine_samples > 0 && opts.refine == 0 {
        bail!(
            "--refine-samples {} sets the refinement's samples: give --refine N iterations too",
            opts.refine_samples
        );
    }
    if opts.method.needs_rl() && !cfg!(feature = "rl") {
        bail!("--method {} {}", opts.method.name(), super::NEEDS_RL);
    }
    match (opts.method, &opts.policy) {
        (Method::Policy, None) => {
            bail!("--method policy needs --policy RUN (a run of `train --conditioned`)")
        }
        (Method::Policy, Some(run)) => {
            let (ckpt, info) = policy_run(run)?;
            #[cfg(feature = "rl")]
            {
                let agent = Ppo::load(&ckpt)?;
                let n = spec.action_dim();
                let want = info.reward.observation_dim() + n;
                if (agent.obs_dim(), agent.act_dim()) != (want, n) {
                    bail!(
                        "{}: the policy takes {} observations and {} actions; {} on reward {} gives {want} and {n}",
                        ckpt.display(),
                        agent.obs_dim(),
                        agent.act_dim(),
                        scene.display(),
                        info.reward
                    );
                }
            }
            if scenes_differ(&info.scene, scene) == Some(true) {
                tracing::warn!(
                    "{}: the policy was trained in {}, not in this scene: from the shipped to the \
                     calibrated pitch it aligned as well as a clone made there (docs/notebook, \"Transfer \
                     by cloning\"); where the scenes differ more, `train --resume {} --scene {} --bank 128 \
                     --clone-epochs 10 --clone-lr 1e-4` clones it again on this scene's bank",
                    run.display(),
                    info.scene.display(),
                    run.display(),
                    scene.display()
                );
            }
            if info.reward != opts.reward {
                bail!(
                    "{}: the policy observes reward {}'s features: align with --reward {}",
                    ckpt.display(),
                    info.reward,
                    info.reward
                );
            }
        }
        (m, Some(_)) => bail!("--policy is for --method policy, not {}", m.name()),
        _ => {}
    }
    load_rgb(&opts.target).context("reading the target micrograph")?;
    if let Some(m) = &opts.mask {
        let mask = load_rgb(m).context("reading the hole mask")?;
        let size = match opts.resolution {
            (0, _) | (_, 0) => (spec.render.resolution_x, spec.render.resolution_y),
            size => size,
        };
        if (mask.width(), mask.height()) != size {
            let source =
                crate::align::ObjectiveError::MaskSize { mask: (mask.width(), mask.height()), render: size };
            return Err(source.at(m.clone()).into());
        }
        if opts.reward == crate::align::Reward::Vias {
            let luma = image::DynamicImage::ImageRgb8(mask).to_luma8();
            if let Err(e) = crate::align::mean_via::MeanVia::from_mask(&luma) {
                let source = crate::align::ObjectiveError::MeanVia(e);
                return Err(source.at(m.clone()).into());
            }
        }
    }
    Ok(())
}

pub fn align(opts: &AlignOptions) -> Result<AlignReport> {
    let started = Instant::now();
    let given_scene = opts.scene.clone().unwrap_or_else(twin::default_scene);
    // A bad scene or pin is refused here, before `align` makes its folders.
    let spec = pinned_spec(&given_scene, &opts.pins)?;
    check(opts, &given_scene, &spec)?;
    // Read before anything is written, so that a bad file leaves no folder
    // behind; in the scene as given, since a pin need not be the truth.
    let truth = match &opts.target_params {
        Some(path) => Some((path, read_params(path, &twin::SceneSpec::load(&given_scene)?)?, spec.clone())),
        None => None,
    };
    std::fs::create_dir_all(opts.out.join("search"))
        .with_context(|| format!("creating {}", opts.out.display()))?;
    let scene = write_pinned(&spec, &given_scene, &opts.out)?;
    let search_scene = search_scene(&scene, &opts.out.join("search"), opts.resolution, opts.samples)?;
    let mesh = mesh_or_paper_via(opts.mesh.as_deref(), &opts.out)?;
    let blender = twin::resolve_blender(opts.blender.as_deref());
    let renderer = Renderer::start(
        &RendererOptions::new(&blender, &search_scene, &mesh, &opts.out.join("search/renders"))
            .workers(opts.workers)
            .timeouts(opts.timeouts)
            .backend(opts.backend.clone()),
    )?;
    let objective =
        crate::align::Objective::for_renderer(&renderer, opts.reward, &opts.target, opts.mask.as_deref())?;
    warn_if_averaged_down(opts, renderer.size())?;
    let (found, renderer, policy_start) = match (opts.method, &opts.policy) {
        #[cfg(feature = "rl")]
        (Method::Policy, Some(run)) => {
            let (found, renderer, started) = policy_search(renderer, &objective, opts, &scene, run)?;
            (found, renderer, Some(started))
        }
        (method, _) => {
            let (found, renderer) = search(method, renderer, &objective, opts.budget, opts.seed)?;
            (found, renderer, None)
        }
    };
    if found.best_kl.is_infinite() {
        bail!("interrupted before the first render was scored: nothing to keep");
    }
    // Refined, the analysis is made where the refinement ends, at its setting.
    let identifiability = if opts.identify && opts.refine == 0 && !found.interrupted {
        analyse_at(&renderer, &found.best_params, &[opts.reward], objective.mask(), STEP, TOLERANCE)?.0.pop()
    } else {
        None
    };
    let (search_size, search_samples) = (renderer.size(), renderer.scene().render.samples);
    let (blender_build, device) = (renderer.hello().build(), renderer.scene().render.device);
    renderer.shutdown();
    let refined = match opts.refine > 0 && !found.interrupted {
        true => unless_interrupted(refine_at_full_size(opts, (&blender, &scene, &mesh), &found.best_params))?,
        false => None,
    };
    let (refinement, identifiability) = match refined {
        Some((refined, analysis)) => (Some(refined), analysis),
        None => (None, identifiability),
    };
    let best_params = refinement.as_ref().map_or(&found.best_params, |r| &r.best_params).clone();
    // Written first, so that a stop in the full-size render keeps it.
    let params_file = write_best_params(opts, &best_params)?;
    let full = match crate::interrupt::requested() {
        false => unless_interrupted(FullSize::render(opts, &blender, &scene, &mesh, &best_params))?,
        true => None,
    };
    let files =
        [vec![params_file], write_figures(opts, (&found, search_size), refinement.as_ref(), full.as_ref())?]
            .concat();
    let recovery = match truth {
        Some((path, truth, spec)) => {
            let analysis = identifiability.as_ref().map(|a| &a.analysis);
            // Refined, the analysis is the refinement's: it says nothing of the search's setting.
            let at_search = if refinement.is_none() { analysis } else { None };
            let search = Recovery::of(&spec, &truth, &found.best_params, at_search)?;
            let refined = refinement
                .as_ref()
                .map(|r| Recovery::of(&spec, &truth, &r.best_params, analysis))
                .transpose()?;
            Some(AgainstTruth { target_params: path.clone(), truth, search, refined })
        }
        None => None,
    };
    let report = AlignReport {
        target: opts.target.clone(),
        pinned: spec.pinned_values(),
        scene,
        mesh,
        method: opts.method,
        reward: opts.reward,
        budget: opts.budget,
        renders: found.renders,
        search_resolution: search_size,
        search_samples,
        best_distance: found.best_kl,
        verification: found.verification.clone(),
        full_size_distance: full.as_ref().map(|f| f.distance),
        full_size_kl: full.as_ref().map(|f| f.kl),
        best_params,
        recovery,
        convergence: found.best_so_far.clone(),
        refinement,
        identifiability,
        policy_start,
        blender_build,
        device,
        seconds: started.elapsed().as_secs_f64(),
        interrupted: crate::interrupt::requested(),
        files,
    };
    let json = opts.out.join("align.json");
    write_atomically(&json, |w| {
        serde_json::to_writer_pretty(&mut *w, &report)?;
        std::io::Write::write_all(w, b"\n")
    })?;
    Ok(AlignReport { files: [report.files.clone(), vec![json]].concat(), ..report })
}

/// A spatial reward averages a target larger than the search's renders
/// down to their size, which lowers its noise (by about the ratio of the
/// sizes) and not the renders': the search then prefers a scene
/// that is too smooth or too dark (by hand: a 256 × 192, 256-sample target
/// searched at 128 × 96 ended at a regions distance of 0.91 after 300
/// renders, 41 % of the ranges off on average).
fn warn_if_averaged_down(opts: &AlignOptions, search: (u32, u32)) -> Result<()> {
    if !opts.reward.is_spatial() {
        return Ok(());
    }
    let target = image::image_dimensions(&opts.target)
        .with_context(|| format!("reading the size of {}", opts.target.display()))?;
    if target.0 > search.0 {
        tracing::warn!(
            target = %format!("{}×{}", target.0, target.1),
            search = %format!("{}×{}", search.0, search.1),
            "the target is averaged down to the search's size, which lowers its noise and not the renders': \
             search at the target's size (--resolution) where the time allows"
        );
    }
    Ok(())
}

/// Runs `method` for `budget` renders; hands the renderer back. The
/// black-box methods are alignment's; the learned ones PPO's.
pub(crate) fn search(
    method: Method,
    renderer: Renderer,
    objective: &Objective,
    budget: usize,
    seed: u64,
) -> Result<(SearchResult, Renderer)> {
    match method.black_box() {
        Some(b) => Ok(crate::align::driver::search(b, renderer, objective, budget, seed)?),
        #[cfg(feature = "rl")]
        None if method == Method::Ppo => ppo_search(renderer, objective, budget, seed),
        #[cfg(not(feature = "rl"))]
        None if method == Method::Ppo => bail!("--method ppo {}", super::NEEDS_RL),
        None => bail!("--method policy rolls a trained policy: `align --policy RUN`"),
    }
}

/// PPO from scratch with `run`'s settings for the twin, for `budget` renders.
#[cfg(feature = "rl")]
fn ppo_search(
    renderer: Renderer,
    objective: &Objective,
    budget: usize,
    seed: u64,
) -> Result<(SearchResult, Renderer)> {
    let spec = renderer.scene().clone();
    let n_envs = renderer.workers();
    let mut agent =
        Ppo::new(objective.observation_dim(), spec.action_dim(), crate::rl::PpoConfig { seed, ..twin_ppo() });
    agent.start_policy_at(&spec.action_from_physical(&spec.defaults())?);
    let opts = TwinEnvOptions { n_envs, episode_length: 16, samples: None, render_seed: 0 };
    let mut env = TgvTwinEnv::new(renderer, objective.clone(), opts);
    let best = env.best();
    let (mut curve, mut improvements) = (Vec::new(), Vec::<(usize, f64, Physical)>::new());
    let bar = crate::progress::bar(budget as u64, "renders");
    // The first reset renders once; the rollouts make the rest of the budget.
    let steps = (budget as u64).saturating_sub(1).max(1);
    let learned = agent.learn(&mut env, steps, &mut |agent, _stats, _infos| {
        let renders = agent.total_steps as usize + 1;
        let kl = match best.lock().expect("best: poisoned").as_ref() {
            Some(b) => {
                if improvements.last().is_none_or(|i| b.kl < i.1) {
                    improvements.push((b.at_render as usize, b.kl, b.physical.clone()));
                }
                b.kl
            }
            None => f64::INFINITY,
        };
        curve.push((renders, kl));
        bar.set_position(renders as u64);
        bar.set_message(format!("PPO: best {kl:.4}"));
        Ok(!crate::interrupt::requested() && renders < budget)
    });
    match learned {
        // A stop cut a rollout's render: the best so far stays.
        Err(RlError::Twin(TwinError::Interrupted)) => {}
        r => r?,
    }
    bar.finish_and_clear();
    let best = best.lock().expect("best: poisoned").clone().context("PPO made no render")?;
    let found = SearchResult {
        method: "PPO".into(),
        reward: objective.reward(),
        renders: env.renders as usize,
        best_kl: best.kl,
        best_params: best.physical,
        best_image: best.image,
        best_so_far: curve,
        improvements,
        verification: Vec::new(),
        interrupted: crate::interrupt::requested(),
    };
    Ok((found, env.into_renderer()))
}

/// Whether two scene files describe different scenes, their render settings
/// (size, samples, device) and labels aside; None where one cannot be read (a training
/// scene since deleted, say).
fn scenes_differ(a: &Path, b: &Path) -> Option<bool> {
    let content = |p: &Path| -> Option<serde_json::Value> {
        let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(p).ok()?).ok()?;
        let v_mut = v.as_object_mut()?;
        for label in ["render", "name", "description"] {
            v_mut.remove(label);
        }
        Some(v)
    };
    Some(content(a)? != content(b)?)
}

/// The newest checkpoint of `run` and its run's info; refused unless the
/// run is a conditioned one (the paper's policy knows one target).
fn policy_run(run: &Path) -> Result<(PathBuf, crate::rl::run::RunInfo)> {
    let ckpt = crate::rl::run::resolve_checkpoint(run)?;
    let info = crate::rl::run::checkpoint_info(&ckpt)?;
    if info.conditioned.is_none() {
        bail!(
            "{}: not a conditioned run (`train --conditioned`): its policy knows one target",
            ckpt.display()
        );
    }
    Ok((ckpt, info))
}

/// The bank target of a conditioned run (its last stage's bank, found again
/// by its count and seed) whose render in the run folder is nearest the
/// target: its normalised parameters, index and distance. Where the bank
/// does not fit (trained in another scene or at other samples, its renders
/// gone or of another size), why not.
#[cfg(feature = "rl")]
fn nearest_bank_target(
    ckpt: &Path,
    info: &crate::rl::run::RunInfo,
    renderer: &Renderer,
    objective: &Objective,
    scene: &Path,
) -> Result<std::result::Result<(Vec<f64>, usize, f64), String>> {
    let c = info.conditioned.expect("policy_run checks it");
    let renders = ckpt.parent().and_then(Path::parent).map(|run| run.join("renders"));
    let (size, samples) = (renderer.size(), renderer.scene().render.samples);
    let why = if scenes_differ(&info.scene, scene) != Some(false) {
        format!("its bank is of {}, not of this scene", info.scene.display())
    } else if info
        .samples
        .map_or_else(|| twin::SceneSpec::load(&info.scene).map(|s| s.render.search_samples()), Ok)?
        != samples
    {
        format!("its bank was rendered at other samples per pixel than this search's {samples}")
    } else {
        let mut nearest: Option<(usize, f64)> = None;
        for i in 0..c.bank {
            let path = renders.as_ref().map(|r| r.join(format!("bank-{i}.png")));
            let Some(image) = path.as_ref().and_then(|p| load_rgb(p).ok()) else {
                nearest = None;
                break;
            };
            if (image.width(), image.height()) != size {
                nearest = None;
                break;
            }
            let d = objective.distance(&image).map_err(|e| e.at(path.clone().unwrap_or_default()))?;
            if nearest.is_none_or(|(_, best)| d < best) {
                nearest = Some((i, d));
            }
        }
        if let Some((i, d)) = nearest {
            let dim = renderer.scene().action_dim();
            let x = crate::rl::conditioned_env::bank_actions(dim, c.bank, c.bank_seed).swap_remove(i);
            return Ok(Ok((x, i, d)));
        }
        format!("its bank's {} renders are not all in the run folder at {} × {}", c.bank, size.0, size.1)
    };
    Ok(Err(format!("the run's bank does not fit: {why}")))
}

/// A conditioned run's policy (`train --conditioned`) rolled on the target
/// for the budget's renders: its mean action for one trained episode from
/// the start (the nearest bank target or the defaults, `opts.policy_start`),
/// then restarts from the best point with sampled actions (seeded by
/// `opts.seed`); the best render is kept.
#[cfg(feature = "rl")]
fn policy_search(
    renderer: Renderer,
    objective: &Objective,
    opts: &AlignOptions,
    scene: &Path,
    run: &Path,
) -> Result<(SearchResult, Renderer, PolicyStarted)> {
    use crate::rl::{ConditionedOptions, ConditionedTwinEnv, TargetBank, VecEnv};
    use rand::SeedableRng;
    let (ckpt, info) = policy_run(run)?;
    let step_size = info.conditioned.expect("policy_run checks it").step_size;
    let agent = Ppo::load(&ckpt)?;
    let (target, budget, seed) = (&opts.target, opts.budget, opts.seed);
    let image = load_rgb(target)?;
    let (start_x, mut started) = match opts.policy_start {
        PolicyStart::Defaults => (None, PolicyStarted::at_defaults(None)),
        PolicyStart::NearestBank => match nearest_bank_target(&ckpt, &info, &renderer, objective, scene)? {
            Ok((x, i, d)) => {
                let s = PolicyStarted {
                    bank_target: Some(i),
                    bank_distance: Some(d),
                    ..PolicyStarted::at_defaults(None)
                };
                (Some(x), s)
            }
            Err(why) => {
                tracing::warn!("the policy starts at the scene's defaults: {why}");
                (None, PolicyStarted::at_defaults(Some(why)))
            }
        },
    };
    let bank = TargetBank::of_image(objective.clone(), &image, target)?;
    let env_opts = ConditionedOptions {
        n_envs: 1,
        // The env never truncates: the restarts below are ours.
        episode_length: budget,
        step_size,
        samples: None,
        render_seed: 0,
        start: start_x.clone(),
    };
    // `check` matched the policy's spaces to the scene's and the reward's.
    let mut env = ConditionedTwinEnv::new(renderer, bank, env_opts);
    let best_image = env.renderer().out_dir().join("policy_best.png");
    let start = match &start_x {
        Some(x) => env.scene().physical_from_action(x)?,
        None => env.scene().defaults(),
    };
    started.params = start.clone();
    let start_names: Vec<String> = start.keys().cloned().collect();
    let mut obs = env.reset(Some(0))?;
    std::fs::copy(env.renderer().out_dir().join("start.png"), &best_image)?;
    let first = env.first_distance(0);
    let (mut best, mut best_params) = (first, start);
    let (mut curve, mut improvements) = (vec![(1, first)], vec![(1, first, best_params.clone())]);
    // The policy's mean for one episode of the length it was trained on, from
    // the defaults; then, every such episode, back to the best point so far,
    // with actions drawn from the policy's Gaussian (its mean from the same
    // state would retrace the same renders).
    let episode = info.episode_length.max(1);
    let (mut best_state, mut t, mut restarted) = (env.snapshot(0), 0, false);
    let mut noise = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let bar = crate::progress::bar(budget as u64, "renders");
    for renders in 2..=budget {
        if crate::interrupt::requested() {
            break;
        }
        if t == episode {
            (obs, t, restarted) = (vec![env.restore(0, &best_state)], 0, true);
        }
        let action = if restarted { agent.sample(&obs, &mut noise) } else { agent.predict(&obs) };
        let step = match env.step(&action) {
            Err(RlError::Twin(TwinError::Interrupted)) => break,
            r => r?.remove(0),
        };
        t += 1;
        let distance = step.info["distance"];
        if distance < best {
            let rendered = start_names.iter().map(|n| (n.clone(), step.info[n])).collect();
            (best, best_params) = (distance, rendered);
            std::fs::copy(env.renderer().out_dir().join("env0.png"), &best_image)?;
            improvements.push((renders, best, best_params.clone()));
            best_state = env.snapshot(0);
        }
        curve.push((renders, best));
        obs = vec![step.obs];
        bar.set_position(renders as u64);
        bar.set_message(format!("policy: best {best:.4}"));
    }
    bar.finish_and_clear();
    let found = SearchResult {
        method: "policy".into(),
        reward: objective.reward(),
        renders: env.renders as usize,
        best_kl: best,
        best_params,
        best_image,
        best_so_far: curve,
        improvements,
        verification: Vec::new(),
        interrupted: crate::interrupt::requested(),
    };
    Ok((found, env.into_renderer(), started))
}

/// The search's best refined at the scene's own size with the refinement's
/// samples ([`crate::align::refine`]), and the analysis at the refined point when asked for.
fn refine_at_full_size(
    opts: &AlignOptions,
    (blender, scene, mesh): (&Path, &Path, &Path),
    start: &Physical,
) -> Result<(Refinement, Option<RewardAnalysis>)> {
    let dir = opts.out.join("search/refine");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let refine_scene = scene_at_size(scene, &dir, (0, 0), opts.refine_samples)?;
    let renderer = Renderer::start(
        &RendererOptions::new(blender, &refine_scene, mesh, &dir.join("renders"))
            .workers(opts.workers)
            .timeouts(opts.timeouts)
            .backend(opts.backend.clone()),
    )?;
    // The search's mask is of the search's size: this size's is rendered.
    let reward = opts.reward;
    let objective = crate::align::Objective::for_renderer(&renderer, reward, &opts.target, None)?;
    let refined =
        crate::align::refine::refine(&renderer, &objective, start, Limits::iterations(opts.refine, STEP))?;
    // Stopped, the refinement's best so far is kept and not analysed.
    let analysis = if opts.identify && !refined.interrupted {
        analyse_at(&renderer, &refined.best_params, &[reward], objective.mask(), STEP, TOLERANCE)?.0.pop()
    } else {
        None
    };
    Ok((refined, analysis))
}

/// The best parameters rendered at the scene's own size and samples.
struct FullSize {
    image: PathBuf,
    distance: f64,
    kl: f64,
}

impl FullSize {
    fn render(
        opts: &AlignOptions,
        blender: &Path,
        scene: &Path,
        mesh: &Path,
        params: &Physical,
    ) -> Result<Self> {
        let renderer = Renderer::start(
            &RendererOptions::new(blender, scene, mesh, &opts.out.join("search/full"))
                .timeouts(opts.timeouts)
                .backend(opts.backend.clone()),
        )?;
        let rendered = renderer.render(vec![RenderJob::new(params.clone(), "best.png", 0)])?.remove(0);
        let image = opts.out.join("best.png");
        std::fs::copy(&rendered.path, &image).with_context(|| format!("writing {}", image.display()))?;
        let objective = crate::align::Objective::for_renderer(&renderer, opts.reward, &opts.target, None)?;
        let aligned = load_rgb(&image)?;
        let distance = objective.distance(&aligned)?;
        let kl = Histogram::of_file(&opts.target)?.kl_from(&Histogram::of_rgb(&aligned));
        Ok(Self { image, distance, kl })
    }
}

/// A step of several renders that a stop request cut (every render fails
/// once one is requested) as None, so that what came before it is written:
/// [`twin::unless_stopped`] for the steps that start renderers of their own.
fn unless_interrupted<T>(step: Result<T>) -> Result<Option<T>> {
    match step {
        Err(e) if crate::interrupt::requested() => {
            tracing::warn!("stopped: {e:#}");
            Ok(None)
        }
        r => r.map(Some),
    }
}

fn write_best_params(opts: &AlignOptions, best_params: &Physical) -> Result<PathBuf> {
    let params = opts.out.join("best_params.json");
    write_atomically(&params, |w| {
        serde_json::to_writer_pretty(&mut *w, best_params)?;
        std::io::Write::write_all(w, b"\n")
    })?;
    Ok(params)
}

/// The target | aligned | difference figure (when the full-size render was
/// made) and the convergence figure.
fn write_figures(
    opts: &AlignOptions,
    (found, search_size): (&SearchResult, (u32, u32)),
    refinement: Option<&Refinement>,
    full: Option<&FullSize>,
) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    if let Some(full) = full {
        let aligned = load_rgb(&full.image)?;
        let (w, h) = (aligned.width(), aligned.height());
        let target =
            image::imageops::resize(&load_rgb(&opts.target)?, w, h, image::imageops::FilterType::Triangle);
        // The difference, four times amplified, so that a few levels show.
        let difference = image::RgbImage::from_fn(w, h, |x, y| {
            let (a, b) = (target.get_pixel(x, y), aligned.get_pixel(x, y));
            image::Rgb(std::array::from_fn(|c| {
                ((a[c] as i32 - b[c] as i32).unsigned_abs() * 4).min(255) as u8
            }))
        });
        let difference_png = opts.out.join("difference.png");
        write_atomically(&difference_png, |o| {
            difference.write_to(o, image::ImageFormat::Png).map_err(std::io::Error::other)
        })?;
        let figure = opts.out.join("aligned.png");
        strip_images(&[target, aligned, difference], &figure)?;
        files.extend([full.image.clone(), figure, difference_png]);
    }
    let convergence = opts.out.join("convergence.png");
    let mut series = vec![Series {
        name: format!("{} at {}×{}", opts.method.name(), search_size.0, search_size.1),
        points: found.best_so_far.iter().map(|&(n, d)| (n as f64, d)).collect(),
        mark: Mark::LineAndDots,
    }];
    // The refinement's distances are of another render setting: its own series, after the search's renders.
    if let Some(r) = refinement {
        let after = |n: usize| (found.renders + n) as f64;
        let mut points = vec![(after(0), r.start_distance)];
        points.extend(r.iterations.iter().map(|i| (after(i.renders), i.distance)));
        let name = format!("refined at {}×{}, {} spp", r.resolution.0, r.resolution.1, r.samples);
        series.push(Series { name, points, mark: Mark::LineAndDots });
    }
    LineChart {
        title: format!(
            "{} on the {} reward: the best point against renders{}",
            opts.method.name(),
            opts.reward,
            if crate::interrupt::requested() { " (interrupted)" } else { "" }
        ),
        x_label: "renders".into(),
        // Not monotone where the best point is re-scored at a new seed (lm, the refinement).
        y_label: format!("{} of the best point", opts.reward.distance_name()),
        series,
    }
    .write_png(&convergence, (900, 550))?;
    files.push(convergence);
    Ok(files)
}
