//! `tgv-twin run`: the paper's whole workflow on the embedded default, in
//! minutes on two cores: synthesize, reconstruct, build the twin from Model 2,
//! make a target, align in two stages with transfer learning, compare,
//! generate a dataset, and write `report.md` with every figure and number.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde::Serialize;

use super::align::{align, AlignOptions, AlignReport};
use super::compare::{compare, CompareOptions, Comparison};
use super::generate::{generate, GenerateOptions};
use super::train::{train, TrainOptions, TrainSummary};
use super::twin::scene_at_size;
use crate::align::Method;
use crate::geometry::{SynthOptions, TgvParams};
use crate::reconstruct::ReconstructOptions;
use crate::rl::run::{Conditioning, RunDir};
use crate::rl::{LrSchedule, PpoConfig, RewardScale};
use crate::twin::{self, Physical, RenderJob, Renderer, RendererOptions, Timeouts};

/// Renders the warm start's policy rolls on the target in stage 1's scene
/// (the conditioned bench's budget, where it matched CMA-ES at 500).
pub const WARM_START_RENDERS: u64 = 32;

/// Where stage 1 starts.
#[derive(Debug, Clone, PartialEq)]
pub enum WarmStart {
    /// At the scene's defaults (the paper's; `run --no-policy`).
    Cold,
    /// At the best of [`WARM_START_RENDERS`] rolls of the target-conditioned
    /// policy in this folder, made there first if it has none (`run --policy DIR`).
    Policy(PathBuf),
    /// The same, from the policy kept in the cache for stage 1's scene and
    /// mesh, made there on first use (`run`'s default).
    Cached,
}

/// `tgv-twin run`'s options.
#[derive(Debug, Clone)]
pub struct PipelineOptions {
    pub out: PathBuf,
    pub blender: Option<PathBuf>,
    /// Where and on what the workers render (default: local, the scene's device).
    pub backend: crate::twin::Backend,
    /// Your own target micrograph; without it the target is rendered from
    /// the calibrated scene at `target_params`.
    pub target: Option<PathBuf>,
    /// The target's hidden parameters (default: scenes/demo_target_params.json).
    pub target_params: Option<PathBuf>,
    pub steps_stage1: u64,
    pub steps_stage2: u64,
    /// Adam's learning rate at stage 2's start (the paper's: 1e-4).
    pub lr_stage2: f64,
    /// Both stages' reward: −KL (the paper's) or −ln KL.
    pub reward_scale: RewardScale,
    /// How stage 2's rate changes over the stage (the paper's: constant).
    pub lr_schedule_stage2: LrSchedule,
    /// The policy's standard deviation at stage 2's start (None: stage 1's, the paper's).
    pub std_stage2: Option<f64>,
    /// Stage 2's episodes start at stage 1's best parameters, the policy's
    /// mean centred there (false: at the scene's defaults, the paper's).
    pub stage2_from_best: bool,
    /// Where stage 1 starts. Warm, it starts at a target-conditioned
    /// policy's best of [`WARM_START_RENDERS`] renders on the target, with
    /// `std_stage2`'s width, and trains that many renders fewer.
    pub warm_start: WarmStart,
    pub workers: usize,
    /// Training render size (0×0: the scene's own).
    pub resolution: (u32, u32),
    /// Samples per pixel (0: the scene's own).
    pub samples: u32,
    /// PPO's rollout length per worker.
    pub n_steps: usize,
    /// Images in the generated dataset.
    pub dataset: usize,
    /// Renders for each baseline (None: the PPO budget) and for step 8's align (None: `align`'s 1,000).
    pub baseline_budget: Option<usize>,
    /// Seed of PPO, of the baselines and of the dataset's jitter.
    pub seed: u64,
}

impl PipelineOptions {
    /// Both stages as the paper has them: the reward −KL; stage 2 from the
    /// scene's defaults with stage 1's std, Adam's rate 1e-4 throughout.
    pub fn paper_stages(self) -> Self {
        Self {
            reward_scale: RewardScale::Linear,
            stage2_from_best: false,
            std_stage2: None,
            lr_stage2: 1e-4,
            lr_schedule_stage2: LrSchedule::Constant,
            warm_start: WarmStart::Cold,
            ..self
        }
    }
}

impl Default for PipelineOptions {
    /// `run`'s defaults: minutes on two cores. Stage 1 starts warm, from the
    /// cached conditioned policy; the reward −ln KL; stage 2 refines stage
    /// 1's best (narrower, at a rate annealed over the stage) rather than
    /// resuming from the defaults at a rate that barely moves the policy
    /// (BENCHMARKS, "The paper's two stages").
    fn default() -> Self {
        Self {
            out: PathBuf::from("runs/default"),
            blender: None,
            backend: Default::default(),
            target: None,
            target_params: None,
            steps_stage1: 768,
            steps_stage2: 512,
            lr_stage2: 3e-3,
            reward_scale: RewardScale::Log,
            lr_schedule_stage2: LrSchedule::Linear,
            std_stage2: Some(0.1),
            stage2_from_best: true,
            warm_start: WarmStart::Cached,
            workers: 1,
            resolution: (128, 96),
            samples: 4,
            n_steps: super::twin_ppo().n_steps,
            dataset: 8,
            baseline_budget: None,
            seed: 0,
        }
    }
}

#[derive(Debug, Serialize)]
pub struct PipelineSummary {
    pub out: PathBuf,
    pub report: PathBuf,
    pub kl_stage1: f64,
    pub kl_stage2: f64,
    /// (method, best KL) of each baseline at the same render budget.
    pub kl_baselines: Vec<(String, f64)>,
    /// `align`'s method (on its default reward) and the KL of its best render.
    pub kl_align: (String, f64),
    pub seconds: f64,
}

impl std::fmt::Display for PipelineSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "best KL: stage 1 {:.5}, stage 2 {:.5}{}",
            self.kl_stage1,
            self.kl_stage2,
            self.kl_baselines.iter().map(|(m, k)| format!(", {m} {k:.5}")).collect::<String>()
        )?;
        writeln!(
            f,
            "align ({}, {} reward): KL {:.5}",
            self.kl_align.0,
            super::DEFAULT_REWARD,
            self.kl_align.1
        )?;
        write!(f, "report: {} ({:.0} s)", self.report.display(), self.seconds)
    }
}

/// `report.md` as it grows: a section per step, with its command.
struct Report(String);

impl Report {
    fn step(&mut self, title: &str, command: &str) {
        tracing::info!("== {title}");
        let _ = write!(self.0, "## {title}\n\n```sh\n{command}\n```\n\n");
    }

    fn text(&mut self, text: impl std::fmt::Display) {
        let _ = write!(self.0, "```text\n{text}\n```\n\n");
    }

    fn add(&mut self, markdown: &str) {
        self.0.push_str(markdown);
        self.0.push_str("\n\n");
    }
}

/// Where one run of the workflow keeps its parts.
struct Layout {
    blender: PathBuf,
    mesh: PathBuf,
    scene1: PathBuf,
    scene2: PathBuf,
    stage1: PathBuf,
    stage2: PathBuf,
}

impl Layout {
    /// The stages' scenes at the run's size and samples, written under `opts.out`.
    fn new(opts: &PipelineOptions, mesh: PathBuf) -> Result<Self> {
        let out = &opts.out;
        std::fs::create_dir_all(out.join("scenes"))?;
        let at_size = |name: &str| {
            scene_at_size(
                &twin::shipped(&format!("scenes/{name}")),
                &out.join("scenes"),
                opts.resolution,
                opts.samples,
            )
        };
        Ok(Layout {
            blender: twin::resolve_blender(opts.blender.as_deref()),
            mesh,
            scene1: at_size("tgv_array_8x6.json")?,
            scene2: at_size("tgv_array_8x6_calibrated.json")?,
            stage1: out.join("stage1"),
            stage2: out.join("stage2"),
        })
    }
}

/// Steps 5–7 alone, on `mesh` and the micrograph `target`: both stages, then
/// their comparison with random search and CMA-ES at the same render budget
/// (none with `baselines` false), under `opts.out`; `stage1_from`: a stage 1
/// trained before on this target, copied instead of trained again. The
/// bench's paper-workflow section runs these on targets of its own.
pub fn paper_stages(
    opts: &PipelineOptions,
    (mesh, target): (&Path, &Path),
    baselines: bool,
    stage1_from: Option<&Path>,
) -> Result<Comparison> {
    check_stages(opts)?;
    let layout = Layout::new(opts, mesh.to_owned())?;
    let mut report = Report(String::new());
    train_stages(opts, &layout, target, &mut report, stage1_from)?;
    let opts = PipelineOptions {
        baseline_budget: if baselines { opts.baseline_budget } else { Some(0) },
        ..opts.clone()
    };
    compare_step(&opts, &layout, target, &mut report)
}

/// The calibrated scene (stage 2's and the target's) at `opts`' size and
/// samples, written under `opts.out`.
pub fn calibrated_scene(opts: &PipelineOptions) -> Result<PathBuf> {
    Ok(Layout::new(opts, PathBuf::new())?.scene2)
}

/// Refuses the stages' settings (stage 2's, the warm start's) before stage 1 spends its minutes.
fn check_stages(opts: &PipelineOptions) -> Result<()> {
    if let Some(std) = opts.std_stage2.filter(|s| !(s.is_finite() && *s > 0.0)) {
        bail!("--std-stage2 must be positive (got {std})");
    }
    if !(opts.lr_stage2.is_finite() && opts.lr_stage2 > 0.0) {
        bail!("--lr-stage2 must be positive (got {})", opts.lr_stage2);
    }
    if opts.warm_start != WarmStart::Cold && opts.steps_stage1 <= WARM_START_RENDERS {
        bail!(
            "the warm start spends {WARM_START_RENDERS} of stage 1's renders: --steps-stage1 must be more (got {}), or start cold with --no-policy",
            opts.steps_stage1
        );
    }
    let WarmStart::Policy(policy) = &opts.warm_start else { return Ok(()) };
    let policy = policy.as_path();
    if policy.exists() && !policy.is_dir() {
        bail!(
            "--policy {}: not a folder (a `train --conditioned` run, or a new folder to make one in)",
            policy.display()
        );
    }
    if policy.join("run.json").exists() {
        let info = RunDir::at(policy).read_info()?;
        if info.conditioned.is_none() {
            bail!(
                "--policy {}: a run on one target, not a conditioned one (`tgv-twin train --conditioned`); give a new folder and run makes one there",
                policy.display()
            );
        }
        if !policy_made(policy) {
            bail!(
                "--policy {}: its making stopped before its first checkpoint; remove the folder and run again to make it anew",
                policy.display()
            );
        }
    }
    Ok(())
}

pub fn run_pipeline(opts: &PipelineOptions) -> Result<PipelineSummary> {
    check_stages(opts)?;
    // Read before minutes of work (the warm start's policy may be made first).
    if let Some(target) = &opts.target {
        twin::load_rgb(target)?;
    }
    let started = Instant::now();
    let out = &opts.out;
    std::fs::create_dir_all(out.join("scenes"))?;
    let mut report = Report(String::from("# tgv-twin run: the paper's workflow on the embedded default\n\n"));
    let mesh = geometry_steps(out, &mut report)?;
    let layout = Layout::new(opts, mesh)?;
    let (target, truth) = match &opts.target {
        Some(t) => (t.clone(), None),
        None => {
            let (t, params, truth) = render_target(opts, &layout, &mut report)?;
            (t, Some((params, truth)))
        }
    };
    train_stages(opts, &layout, &target, &mut report, None)?;
    let cmp = compare_step(opts, &layout, &target, &mut report)?;
    let truth_params = truth.as_ref().map(|t| t.0.as_path());
    let aligned = align_step(opts, &layout, (&target, truth_params), &mut report)?;
    if let Some((_, truth)) = &truth {
        recovery_table(&layout, truth, &cmp, &aligned, &mut report)?;
    }
    dataset_step(opts, &layout, &mut report)?;
    let report_path = out.join("report.md");
    crate::io_util::write_atomically(&report_path, |w| std::io::Write::write_all(w, report.0.as_bytes()))?;
    Ok(PipelineSummary {
        out: out.clone(),
        report: report_path,
        kl_stage1: cmp.runs[0].kl,
        kl_stage2: cmp.runs[1].kl,
        kl_baselines: cmp
            .baselines
            .iter()
            .zip(&cmp.baseline_kls)
            .map(|(b, &kl)| (b.method.clone(), kl))
            .collect(),
        kl_align: (
            aligned.method.name().to_string(),
            aligned.full_size_kl.context("align made no full-size render")?,
        ),
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// Steps 1–2: the paper's cloud, reconstructed; returns Model 2's mesh.
fn geometry_steps(out: &Path, report: &mut Report) -> Result<PathBuf> {
    let cloud = out.join("cloud.ply");
    report.step("1. Synthesize the paper's TGV cloud", &format!("tgv-twin synth --out {}", cloud.display()));
    let request = super::SynthRequest {
        params: TgvParams::default(),
        sampling: SynthOptions::default(),
        out: cloud.clone(),
        format: None,
        array: None,
    };
    report.text(super::synth(&request)?);
    let recon_dir = out.join("recon");
    report.step(
        "2. Reconstruct it: Model 1, Model 2, critical dimensions",
        &format!("tgv-twin reconstruct {} --out {}", cloud.display(), recon_dir.display()),
    );
    report.text(super::reconstruct_file(&cloud, &recon_dir, &ReconstructOptions::default())?);
    report.add("![profile](recon/profile.png)");
    Ok(recon_dir.join("model2.obj"))
}

/// Steps 3–4: the target, rendered in the calibrated scene at parameters
/// the optimisers never see: (the target, the parameters' file, them).
fn render_target(
    opts: &PipelineOptions,
    layout: &Layout,
    report: &mut Report,
) -> Result<(PathBuf, PathBuf, Physical)> {
    let params =
        opts.target_params.clone().unwrap_or_else(|| twin::shipped("scenes/demo_target_params.json"));
    report.step(
        "3–4. Build the twin from Model 2; render the target in the calibrated scene at hidden parameters",
        &format!(
            "tgv-twin render --scene {} --mesh {} --params {} --out {}/target.png",
            layout.scene2.display(),
            layout.mesh.display(),
            params.display(),
            opts.out.display()
        ),
    );
    let spec = crate::twin::SceneSpec::load(&layout.scene2)?;
    let truth = super::read_params(&params, &spec)?;
    let job = RenderJob::new(truth.clone(), "target.png", 777);
    let renderer = RendererOptions::new(&layout.blender, &layout.scene2, &layout.mesh, &opts.out)
        .backend(opts.backend.clone());
    let (rendered, _) = Renderer::render_once(&renderer, job)?;
    report.add("![target](target.png)");
    Ok((rendered.path, params, truth))
}

/// Steps 5–6: the ideal pitch, then the calibrated pitch with transfer;
/// `stage1_from`: a stage 1 trained before on the same target, copied
/// rather than trained again.
fn train_stages(
    opts: &PipelineOptions,
    layout: &Layout,
    target: &Path,
    report: &mut Report,
    stage1_from: Option<&Path>,
) -> Result<()> {
    let (stage1, stage2) = (&layout.stage1, &layout.stage2);
    // A run of the workflow trains afresh: the stages of an earlier one go.
    for stage in [stage1, stage2] {
        if stage.exists() {
            std::fs::remove_dir_all(stage).with_context(|| format!("removing {}", stage.display()))?;
        }
    }
    let ppo = PpoConfig { n_steps: opts.n_steps, seed: opts.seed, ..super::twin_ppo() };
    let warm = match (&opts.warm_start, stage1_from) {
        (WarmStart::Cold, _) | (_, Some(_)) => None,
        (WarmStart::Policy(policy), None) => Some(warm_start(opts, layout, target, policy, report)?),
        (WarmStart::Cached, None) => {
            let policy = cached_policy(opts, layout, report)?;
            Some(warm_start(opts, layout, target, &policy, report)?)
        }
    };
    let steps_stage1 = opts.steps_stage1 - if warm.is_some() { WARM_START_RENDERS } else { 0 };
    let std_stage1 = warm.as_ref().and(opts.std_stage2);
    report.step(
        if warm.is_some() {
            "5c. Stage 1: PPO on the idealised scene (default pitch), from the warm start"
        } else {
            "5. Stage 1: PPO on the idealised scene (default pitch)"
        },
        &format!(
            "tgv-twin train --scene {} --mesh {} --target {} --steps {steps_stage1} {}{}{}{} --out {}",
            layout.scene1.display(),
            layout.mesh.display(),
            target.display(),
            ppo_flags(&ppo),
            if opts.reward_scale == RewardScale::Log { " --reward-scale log" } else { "" },
            warm.as_ref().map_or(String::new(), |p| format!(" --start-params {}", p.display())),
            std_stage1.map_or(String::new(), |s| format!(" --std {s}")),
            stage1.display()
        ),
    );
    let base = TrainOptions {
        blender: Some(layout.blender.clone()),
        backend: opts.backend.clone(),
        workers: Some(opts.workers),
        checkpoint_every: 1,
        timeouts: Timeouts::default(),
        ..Default::default()
    };
    match stage1_from {
        Some(from) => copy_dir(from, stage1)?,
        None => {
            let s1 = train(&TrainOptions {
                scene: Some(layout.scene1.clone()),
                mesh: Some(layout.mesh.clone()),
                target: Some(target.to_owned()),
                out: Some(stage1.clone()),
                steps: steps_stage1,
                reward_scale: Some(opts.reward_scale),
                start_params: warm.clone(),
                std: std_stage1,
                ppo,
                ..base.clone()
            })?;
            report.text(&s1);
        }
    }
    report.add("![stage 1 reward](stage1/reward.png)");
    let start_params = opts.stage2_from_best.then(|| stage1.join("best_params.json"));
    report.step(
        "6. Stage 2: recalibrated pitch, stage-1 weights and Adam state, annealed learning rate",
        &format!(
            "tgv-twin train --resume {} --scene {} --lr {}{}{}{} --steps {} --out {}",
            stage1.display(),
            layout.scene2.display(),
            opts.lr_stage2,
            if opts.lr_schedule_stage2 == LrSchedule::Linear { " --lr-schedule linear" } else { "" },
            opts.std_stage2.map_or(String::new(), |s| format!(" --std {s}")),
            start_params.as_ref().map_or(String::new(), |p| format!(" --start-params {}", p.display())),
            opts.steps_stage2,
            stage2.display()
        ),
    );
    copy_dir(stage1, stage2)?;
    // Stage 2 records its own best, not stage 1's inherited one.
    for f in ["best.json", "best_params.json", "best.png"] {
        let _ = std::fs::remove_file(stage2.join(f));
    }
    let s2 = train(&TrainOptions {
        resume: Some(stage2.clone()),
        scene: Some(layout.scene2.clone()),
        target: Some(target.to_owned()),
        learning_rate: Some(opts.lr_stage2),
        lr_schedule: Some(opts.lr_schedule_stage2),
        std: opts.std_stage2,
        start_params,
        steps: opts.steps_stage2,
        ..base
    })?;
    report.text(&s2);
    report.add("![both stages](stage2/reward.png)");
    Ok(())
}

/// The cache's folder: `$TGV_TWIN_CACHE`, else `$XDG_CACHE_HOME/tgv-twin`,
/// else `~/.cache/tgv-twin`.
fn cache_dir() -> Result<PathBuf> {
    let var = |name: &str| std::env::var_os(name).filter(|v| !v.is_empty()).map(PathBuf::from);
    var("TGV_TWIN_CACHE")
        .or_else(|| var("XDG_CACHE_HOME").map(|c| c.join("tgv-twin")))
        .or_else(|| var("HOME").map(|h| h.join(".cache").join("tgv-twin")))
        .context("no cache folder for the warm start's policy: set TGV_TWIN_CACHE, or give --policy DIR or --no-policy")
}

/// The name of the cached policy for a stage-1 scene and mesh (their
/// SHA-256s) and a bank: another scene, size, samples, mesh or bank, another policy.
fn cached_policy_name(scene_sha: &str, mesh_sha: &str, c: &Conditioning) -> String {
    format!(
        "policy-{}-{}-bank{}-seed{}-epochs{}",
        &scene_sha[..12],
        &mesh_sha[..12],
        c.bank,
        c.bank_seed,
        c.clone_epochs
    )
}

/// `run`'s warm-start policy for stage 1's scene and mesh, from the cache,
/// made there first if it has none. It is made beside its name and moved
/// there when whole, so a stopped making leaves nothing that looks made and
/// two runs making it at once both end with one.
fn cached_policy(opts: &PipelineOptions, layout: &Layout, report: &mut Report) -> Result<PathBuf> {
    let sha = |p: &Path| crate::rl::run::sha256_file(p).with_context(|| format!("reading {}", p.display()));
    let name = cached_policy_name(&sha(&layout.scene1)?, &sha(&layout.mesh)?, &Conditioning::default());
    let cache = cache_dir()?;
    let policy = cache.join(&name);
    if policy_made(&policy) {
        return Ok(policy);
    }
    std::fs::create_dir_all(&cache).with_context(|| format!("creating the cache {}", cache.display()))?;
    remove_stopped_makings(&cache, &name);
    let making = cache.join(format!("{name}.making-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&making);
    make_policy_step(opts, layout, (&making, &policy), report)?;
    if let Err(e) = std::fs::rename(&making, &policy) {
        if !policy_made(&policy) {
            return Err(e).with_context(|| format!("moving {} to {}", making.display(), policy.display()));
        }
        // Another run made it first.
        let _ = std::fs::remove_dir_all(&making);
    }
    Ok(policy)
}

/// Removes the `<name>.making-<pid>` folders in `cache` whose process is
/// gone: makings that were stopped (a making still running is left to end).
fn remove_stopped_makings(cache: &Path, name: &str) {
    let prefix = format!("{name}.making-");
    // Without /proc, every process may still be alive.
    let gone = |pid: u32| Path::new("/proc/self").exists() && !Path::new(&format!("/proc/{pid}")).exists();
    for entry in std::fs::read_dir(cache).into_iter().flatten().flatten() {
        let file_name = entry.file_name();
        let pid =
            file_name.to_str().and_then(|n| n.strip_prefix(&prefix)).and_then(|p| p.parse::<u32>().ok());
        if pid.is_some_and(gone) {
            tracing::info!(folder = %entry.path().display(), "removing a stopped making of the policy");
            let _ = std::fs::remove_dir_all(entry.path());
        }
    }
}

/// Step 5a: the target-conditioned policy made in `policy`, in stage 1's
/// scene, reported under the folder it will be moved to.
fn make_policy_step(
    opts: &PipelineOptions,
    layout: &Layout,
    (policy, moved_to): (&Path, &Path),
    report: &mut Report,
) -> Result<()> {
    let c = Conditioning::default();
    report.step(
        "5a. The target-conditioned policy, made once for stage 1's scene (a bank of renders at known parameters, cloned)",
        &format!(
            "tgv-twin train --conditioned --bank {} --bank-seed {} --clone-epochs {} --scene {} --mesh {} --out {}",
            c.bank,
            c.bank_seed,
            c.clone_epochs,
            layout.scene1.display(),
            layout.mesh.display(),
            moved_to.display()
        ),
    );
    tracing::info!(policy = %moved_to.display(), "making the conditioned policy once (later runs reuse it)");
    let made = train_policy(opts, layout, policy, c)?;
    report.text(made.to_string().replace(&policy.display().to_string(), &moved_to.display().to_string()));
    Ok(())
}

/// Step 5's warm start: the target-conditioned policy at `policy` (made
/// there first, in stage 1's scene, if the folder has no run) rolled for
/// [`WARM_START_RENDERS`] renders on the target in stage 1's scene. Returns
/// the best parameters' file, where stage 1 starts.
fn warm_start(
    opts: &PipelineOptions,
    layout: &Layout,
    target: &Path,
    policy: &Path,
    report: &mut Report,
) -> Result<PathBuf> {
    if !policy_made(policy) {
        make_policy_step(opts, layout, (policy, policy), report)?;
    } else if RunDir::at(policy).read_info()?.stages.first().map(|s| &s.scene_sha256)
        != Some(&crate::rl::run::sha256_file(&layout.scene1)?)
    {
        tracing::warn!(
            policy = %policy.display(),
            "the policy was made in another scene than stage 1's: its warm start may be far off"
        );
    }
    let out = opts.out.join("warm_start");
    report.step(
        "5b. Warm start: the conditioned policy's best on the target in stage 1's scene",
        &format!(
            "tgv-twin align --method policy --policy {} --reward histogram --budget {WARM_START_RENDERS} --scene {} --mesh {} --target {} --seed {} --out {}",
            policy.display(),
            layout.scene1.display(),
            layout.mesh.display(),
            target.display(),
            opts.seed,
            out.display()
        ),
    );
    let aligned = align(&AlignOptions {
        method: Method::Policy,
        reward: crate::align::Reward::Histogram,
        policy: Some(policy.to_owned()),
        ..align_options(opts, layout, (&layout.scene1, target), &out, WARM_START_RENDERS as usize)
    })?;
    report.text(format!("warm start: best KL {:.5} in {} renders", aligned.best_distance, aligned.renders));
    Ok(out.join("best_params.json"))
}

/// `align` as the workflow runs it: CMA-ES on the default reward over
/// `budget` renders of `scene` at its own size, with the run's workers and seed.
fn align_options(
    opts: &PipelineOptions,
    layout: &Layout,
    (scene, target): (&Path, &Path),
    out: &Path,
    budget: usize,
) -> AlignOptions {
    AlignOptions {
        blender: Some(layout.blender.clone()),
        backend: opts.backend.clone(),
        scene: Some(scene.to_owned()),
        mesh: Some(layout.mesh.clone()),
        budget,
        seed: opts.seed,
        workers: opts.workers,
        ..AlignOptions::new(target.to_owned(), out.to_owned())
    }
}

/// A target-conditioned policy made in `policy` on `conditioning`'s bank, in
/// stage 1's scene at `opts`' size and samples: what `run --policy` makes on
/// first use (the bench makes its own from another bank seed).
pub fn make_policy(
    opts: &PipelineOptions,
    mesh: &Path,
    policy: &Path,
    conditioning: Conditioning,
) -> Result<TrainSummary> {
    train_policy(opts, &Layout::new(opts, mesh.to_owned())?, policy, conditioning)
}

fn train_policy(
    opts: &PipelineOptions,
    layout: &Layout,
    policy: &Path,
    conditioning: Conditioning,
) -> Result<TrainSummary> {
    train(&TrainOptions {
        blender: Some(layout.blender.clone()),
        backend: opts.backend.clone(),
        scene: Some(layout.scene1.clone()),
        mesh: Some(layout.mesh.clone()),
        out: Some(policy.to_owned()),
        workers: Some(opts.workers),
        reward: Some(crate::align::Reward::Histogram),
        conditioned: Some(conditioning),
        ..Default::default()
    })
}

/// Whether `policy` holds a conditioned policy made to its end (cloned and saved).
pub fn policy_made(policy: &Path) -> bool {
    policy.join("ckpt").join("latest").exists()
}

/// Step 7: compare the stages, with the baselines at the same render budget.
fn compare_step(
    opts: &PipelineOptions,
    layout: &Layout,
    target: &Path,
    report: &mut Report,
) -> Result<Comparison> {
    let budget = opts.baseline_budget.unwrap_or((opts.steps_stage1 + opts.steps_stage2) as usize);
    let cmp_dir = opts.out.join("compare");
    report.step(
        "7. Compare the stages (and random search and CMA-ES at the same render budget)",
        &format!(
            "tgv-twin compare --target {} --runs {} {} --baseline-budget {budget} --seed {} --out {}",
            target.display(),
            layout.stage1.display(),
            layout.stage2.display(),
            opts.seed,
            cmp_dir.display()
        ),
    );
    let cmp = compare(&CompareOptions {
        target: target.to_owned(),
        runs: vec![layout.stage1.clone(), layout.stage2.clone()],
        out: cmp_dir,
        baseline_budget: budget,
        seed: opts.seed,
        blender: Some(layout.blender.clone()),
        backend: opts.backend.clone(),
        workers: opts.workers,
    })?;
    report.text(&cmp);
    report.add(&verdict(&cmp));
    report.add("![KL per stage](compare/kl.png)\n\n![best KL against renders](compare/convergence.png)\n\ntarget | stage 1 | stage 2:\n\n![strip](compare/strip.png)\n\n![stage 1 histograms](compare/histograms_stage1.png)\n\n![stage 2 histograms](compare/histograms_stage2.png)");
    Ok(cmp)
}

/// One line: which stage won here and whether PPO reached random search,
/// beside where the bench measures the same over six targets.
fn verdict(cmp: &Comparison) -> String {
    let (s1, s2) = (cmp.runs[0].kl, cmp.runs[1].kl);
    let random = cmp.baselines.iter().zip(&cmp.baseline_kls).find(|(b, _)| b.method == "random search");
    let against_random = random.map_or(String::new(), |(_, &rs)| {
        let word = if s1.min(s2) <= rs { "at or below" } else { "above" };
        format!("; PPO's best over both stages is {word} random search's ({:.4} against {rs:.4})", s1.min(s2))
    });
    format!(
        "Here stage 2 {} stage 1 ({s2:.4} against {s1:.4}){against_random}. One target and seed say little: \
         BENCHMARKS.md, \"The paper's two stages\", gives the same over six targets (`tgv-bench --only paper-workflow`).",
        if s2 < s1 { "beat" } else { "did not beat" }
    )
}

/// Step 8: `align`, the command for a user's micrograph, at the same budget
/// in the calibrated scene (against the target's parameters where known).
fn align_step(
    opts: &PipelineOptions,
    layout: &Layout,
    (target, target_params): (&Path, Option<&Path>),
    report: &mut Report,
) -> Result<AlignReport> {
    let out = opts.out.join("align");
    // `align`'s own default budget, as a user's first alignment has it.
    let budget = opts.baseline_budget.unwrap_or(AlignOptions::new(target.to_owned(), out.clone()).budget);
    let align_opts = AlignOptions {
        target_params: target_params.map(Path::to_owned),
        identify: true,
        ..align_options(opts, layout, (&layout.scene2, target), &out, budget)
    };
    report.step(
        "8. Align the twin the way a user would on their micrograph: CMA-ES on the regions reward",
        &format!(
            "tgv-twin align --scene {} --mesh {} --target {}{} --method cma-es --reward {} --budget {budget} --seed {} --out {}",
            layout.scene2.display(),
            layout.mesh.display(),
            target.display(),
            target_params.map_or(String::new(), |p| format!(" --target-params {}", p.display())),
            super::DEFAULT_REWARD,
            opts.seed,
            out.display()
        ),
    );
    let aligned = align(&align_opts)?;
    if aligned.interrupted {
        bail!(
            "interrupted in step 8: {} holds the best parameters so far",
            out.join("best_params.json").display()
        );
    }
    report.text(&aligned);
    report.add("target | aligned | 4× difference:\n\n![aligned](align/aligned.png)\n\n![convergence](align/convergence.png)");
    Ok(aligned)
}

/// Where the truth is known: each method's parameter errors, in % of each range.
fn recovery_table(
    layout: &Layout,
    truth: &Physical,
    cmp: &Comparison,
    aligned: &AlignReport,
    report: &mut Report,
) -> Result<()> {
    let spec = crate::twin::SceneSpec::load(&layout.scene2)?;
    // What learning nothing from the image scores: the row the others are worth against.
    let middle = spec.middle();
    let mut rows: Vec<(String, &Physical)> =
        cmp.runs.iter().map(|r| (format!("PPO {}", r.stage), &r.params)).collect();
    rows.extend(cmp.baselines.iter().map(|b| (format!("{} ({})", b.method, b.reward), &b.best_params)));
    rows.push((format!("align {} ({})", aligned.method.name(), aligned.reward), &aligned.best_params));
    rows.push(("the middle of every range (no search)".into(), &middle));
    let names: Vec<&str> = spec.parameters.iter().map(|p| p.name.as_str()).collect();
    let mut table = format!(
        "| method | mean | worst | {} |\n|---|---|---|{}\n",
        names.join(" | "),
        "---|".repeat(names.len())
    );
    for (label, params) in rows {
        let r = crate::align::Recovery::of(&spec, truth, params, None)?;
        let cells: Vec<String> = r.parameters.iter().map(|p| format!("{:.0}", 100.0 * p.error)).collect();
        let _ = writeln!(
            table,
            "| {label} | {:.1} | {:.1} | {} |",
            100.0 * r.mean,
            100.0 * r.worst,
            cells.join(" | ")
        );
    }
    report.step(
        "Parameter recovery: error of each method, in % of each parameter's range",
        "(the target's hidden parameters are known)",
    );
    report.add(&table);
    Ok(())
}

/// Step 9: a small synthetic dataset around the aligned parameters.
fn dataset_step(opts: &PipelineOptions, layout: &Layout, report: &mut Report) -> Result<()> {
    let dataset = opts.out.join("dataset");
    report.step(
        "9. Generate a synthetic dataset with hole masks, ID passes and COCO labels",
        &format!(
            "tgv-twin generate --run {} --count {} --jitter 0.05 --seed {} --out {}",
            layout.stage2.display(),
            opts.dataset,
            opts.seed,
            dataset.display()
        ),
    );
    let g = generate(&GenerateOptions {
        run: Some(layout.stage2.clone()),
        count: opts.dataset,
        jitter: 0.05,
        seed: opts.seed,
        out: dataset,
        workers: opts.workers,
        blender: Some(layout.blender.clone()),
        backend: opts.backend.clone(),
        ..Default::default()
    })?;
    report.text(g);
    report.add("![sample](dataset/images/000000.png) ![its mask](dataset/masks/000000.png)");
    Ok(())
}

/// The `train` flags that give `ppo` where it departs from SB3's defaults.
fn ppo_flags(ppo: &PpoConfig) -> String {
    let sb3 = PpoConfig::default();
    let mut flags = Vec::new();
    for (flag, value, default) in [
        ("--n-steps", ppo.n_steps as f64, sb3.n_steps as f64),
        ("--batch-size", ppo.batch_size as f64, sb3.batch_size as f64),
        ("--n-epochs", ppo.n_epochs as f64, sb3.n_epochs as f64),
        ("--gamma", ppo.gamma, sb3.gamma),
        ("--lr", ppo.learning_rate, sb3.learning_rate),
        ("--log-std-init", ppo.log_std_init, sb3.log_std_init),
        ("--seed", ppo.seed as f64, sb3.seed as f64),
    ] {
        if value != default {
            flags.push(format!("{flag} {value}"));
        }
    }
    if ppo.shared_trunk != sb3.shared_trunk {
        flags.push("--shared-trunk".into());
    }
    flags.join(" ")
}

/// Copies a run folder (stage 2 starts as a copy of stage 1, so both stay).
fn copy_dir(from: &Path, to: &Path) -> Result<()> {
    std::fs::create_dir_all(to)?;
    for entry in std::fs::read_dir(from)? {
        let entry = entry?;
        let target = to.join(entry.file_name());
        if entry.file_type()?.is_dir() {
            copy_dir(&entry.path(), &target)?;
        } else {
            std::fs::copy(entry.path(), target)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cached_policy_is_named_by_its_scene_mesh_and_bank() {
        let (scene, mesh) = ("a".repeat(64), "b".repeat(64));
        let c = Conditioning::default();
        let name = cached_policy_name(&scene, &mesh, &c);
        assert_eq!(name, "policy-aaaaaaaaaaaa-bbbbbbbbbbbb-bank1024-seed2026-epochs10");
        let other = |n: String| assert_ne!(n, name);
        other(cached_policy_name(&"c".repeat(64), &mesh, &c));
        other(cached_policy_name(&scene, &"c".repeat(64), &c));
        other(cached_policy_name(&scene, &mesh, &Conditioning { bank: 512, ..c }));
        other(cached_policy_name(&scene, &mesh, &Conditioning { clone_epochs: 5, ..c }));
    }

    #[test]
    fn a_stopped_making_of_the_policy_is_removed_and_a_running_one_kept() {
        let cache = tempfile::tempdir().unwrap();
        let name = "policy-a-b-bank4-seed1-epochs1";
        // pid_max is at most 2²² on Linux: no process has this pid.
        let stopped = cache.path().join(format!("{name}.making-4294967"));
        let running = cache.path().join(format!("{name}.making-{}", std::process::id()));
        let other = cache.path().join("policy-c-d-bank4-seed1-epochs1.making-4294967");
        for dir in [&stopped, &running, &other] {
            std::fs::create_dir_all(dir).unwrap();
        }
        remove_stopped_makings(cache.path(), name);
        assert!(!stopped.exists() && running.exists(), "the stopped one goes, the running one stays");
        assert!(other.exists(), "another policy's makings are its own run's to clear");
    }

    #[test]
    fn run_starts_warm_and_the_papers_stages_cold() {
        assert_eq!(PipelineOptions::default().warm_start, WarmStart::Cached);
        assert_eq!(PipelineOptions::default().paper_stages().warm_start, WarmStart::Cold);
    }
}
