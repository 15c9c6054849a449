//! `tgv-twin train`: PPO against the digital twin, new or resumed from a
//! checkpoint (transfer learning). This file wires the options to the run
//! folder (`rl::run::RunDir`, which owns checkpoints, metrics and the best
//! render), the renderer and the agent.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};

mod conditioned;
mod summary;

use conditioned::train_conditioned;
pub use summary::{ConditionedSummary, TrainSummary};

use super::twin::read_params;
use super::twin::write_paper_via;
use crate::align::Reward;
use crate::rl::run::{
    checkpoint_info, resolve_checkpoint, sha256_file, Conditioning, MetricsLine, RunDir, RunInfo, StageInfo,
};
use crate::rl::twin_env::SharedBest;
use crate::rl::{
    ConditionedOptions, LrSchedule, Ppo, PpoConfig, RewardScale, RlError, TgvTwinEnv, TwinEnvOptions, VecEnv,
};
use crate::twin::{self, Physical, RenderJob, Renderer, RendererOptions, SceneSpec, Timeouts, TwinError};

/// Everything `train` takes; `None` means "from the checkpoint" when
/// resuming and the embedded default for a new run.
#[derive(Debug, Clone, Default)]
pub struct TrainOptions {
    pub blender: Option<PathBuf>,
    /// Where and on what the workers render (default: local, the scene's device).
    pub backend: crate::twin::Backend,
    /// New run default: the shipped `scenes/tgv_array_8x6.json`.
    pub scene: Option<PathBuf>,
    /// New run default: the paper's via, written into the run folder.
    pub mesh: Option<PathBuf>,
    pub target: Option<PathBuf>,
    /// New run default (without `target`): the shipped demo target's parameters.
    pub target_params: Option<PathBuf>,
    /// New run default: `runs/train-N`, the first free N.
    pub out: Option<PathBuf>,
    pub resume: Option<PathBuf>,
    /// Where the stage's episodes start, the policy's mean centred there
    /// (None: the scene's defaults).
    pub start_params: Option<PathBuf>,
    pub steps: u64,
    pub workers: Option<usize>,
    pub learning_rate: Option<f64>,
    /// How the rate changes over this stage (None: the run's).
    pub lr_schedule: Option<LrSchedule>,
    /// The policy's standard deviation from this stage's start (None: as it stands).
    pub std: Option<f64>,
    /// PPO hyperparameters for a new run (ignored on resume, but for the rate).
    pub ppo: PpoConfig,
    pub episode_length: Option<usize>,
    pub samples: Option<u32>,
    /// Checkpoint every this many PPO updates (and at the end, and on a stop).
    pub checkpoint_every: usize,
    pub stage: Option<String>,
    pub timeouts: Timeouts,
    /// New run default: the paper's histogram; a resume keeps its run's.
    pub reward: Option<Reward>,
    /// New run default: the paper's −d; a resume keeps its run's.
    pub reward_scale: Option<RewardScale>,
    /// A hole mask at the render size (default: rendered when the reward needs one).
    pub mask: Option<PathBuf>,
    /// A new run on a bank of targets (`--conditioned`) instead of one target.
    pub conditioned: Option<Conditioning>,
    /// A resumed conditioned run's bank and cloning for this stage.
    pub restage: Restage,
    /// Adam's rate for this stage's behaviour cloning (default `CloneOptions`'s).
    pub clone_learning_rate: Option<f64>,
}

/// What a resumed conditioned run changes for its new stage: each `None` the
/// run's own bank; `clone_epochs` `None` (or 0): no cloning, PPO goes on from
/// the checkpoint; given, the run's policy is cloned again on this stage's bank.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Restage {
    pub bank: Option<usize>,
    pub bank_seed: Option<u64>,
    pub clone_epochs: Option<usize>,
}

impl Restage {
    fn is_empty(&self) -> bool {
        *self == Self::default()
    }
}

impl TrainOptions {
    /// Whether this stage starts with behaviour cloning: a new conditioned
    /// run unless told not to, a resume when told to.
    pub fn stage_clones(&self) -> bool {
        match self.resume {
            None => self.conditioned.is_some_and(|c| c.clone_epochs > 0),
            Some(_) => self.restage.clone_epochs.is_some_and(|e| e > 0),
        }
    }
}

/// Cycles seed of a target rendered from `--target-params`.
const TARGET_SEED: u64 = 12_345;

/// PPO settings for aligning the twin, used by `run` and the bench (`train`
/// keeps Stable-Baselines3's defaults). A step's reward depends on its action
/// alone (actions are absolute parameters), so nothing is gained by crediting
/// later rewards to it: γ = 0 removes the other steps' noise from the
/// advantages. Short rollouts give many small trust-region steps per render.
pub fn twin_ppo() -> PpoConfig {
    PpoConfig {
        n_steps: 32,
        batch_size: 32,
        gamma: 0.0,
        learning_rate: 3e-3,
        log_std_init: -1.0,
        // The paper's network.
        shared_trunk: true,
        ..PpoConfig::default()
    }
}

/// A new run's PPO settings from a JSON file (`train --ppo FILE`): an object
/// of [`PpoConfig`]'s keys, SB3's names; a key left out keeps SB3's default,
/// and a key PPO does not have is refused, naming the file and the key.
pub fn read_ppo_config(path: &Path) -> Result<PpoConfig> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let value: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
    let known = serde_json::to_value(PpoConfig::default())?;
    let (Some(given), Some(known)) = (value.as_object(), known.as_object()) else {
        bail!("{}: PPO's settings must be a JSON object, as {{\"n_steps\": 64}}", path.display());
    };
    if let Some(key) = given.keys().find(|k| !known.contains_key(*k)) {
        let names: Vec<&str> = known.keys().map(String::as_str).collect();
        bail!("{}: PPO has no setting `{key}` (it has: {})", path.display(), names.join(", "));
    }
    let config: PpoConfig =
        serde_json::from_value(value).with_context(|| format!("{}: PPO's settings", path.display()))?;
    let counts =
        [("n_steps", config.n_steps), ("batch_size", config.batch_size), ("n_epochs", config.n_epochs)];
    if let Some((key, _)) = counts.iter().find(|(_, n)| *n == 0) {
        bail!("{}: PPO's settings: `{key}` must be at least 1", path.display());
    }
    if config.net_arch.is_empty() || config.net_arch.iter().any(|&w| w < 1) {
        bail!(
            "{}: PPO's settings: `net_arch` must list layer sizes of at least 1, as [64, 64]",
            path.display()
        );
    }
    Ok(config)
}

/// The run a resume continues: its agent, what it trained on, its folder.
fn resume(opts: &TrainOptions, resume: &Path) -> Result<(Ppo, RunInfo, RunDir)> {
    let ckpt = resolve_checkpoint(resume)?;
    let mut info = checkpoint_info(&ckpt)?;
    let agent = Ppo::load(&ckpt)?;
    let run_dir = match &opts.out {
        Some(o) => o.clone(),
        None => ckpt
            .parent()
            .and_then(Path::parent)
            .context("the checkpoint is not inside a run folder: give --out")?
            .to_path_buf(),
    };
    for (slot, given) in
        [(&mut info.scene, &opts.scene), (&mut info.mesh, &opts.mesh), (&mut info.blender, &opts.blender)]
    {
        if let Some(g) = given {
            *slot = g.clone();
        }
    }
    tracing::info!(checkpoint = %ckpt.display(), steps = agent.total_steps, "resuming");
    let run = RunDir::open(&run_dir)?;
    run.truncate_metrics(agent.total_steps)?;
    Ok((agent, info, run))
}

/// The first `runs/train-N` that does not exist yet.
fn fresh_run_folder() -> PathBuf {
    (1..).map(|n| PathBuf::from(format!("runs/train-{n}"))).find(|p| !p.exists()).expect("a free name")
}

/// A new run: the agent, what it trains on (each missing piece the embedded
/// default, said in the log), and its locked folder.
fn new_run(opts: &TrainOptions) -> Result<(Ppo, RunInfo, RunDir)> {
    let chosen = |what: &str, path: &Path| tracing::info!("no --{what}: using {}", path.display());
    let scene = opts.scene.clone().unwrap_or_else(|| {
        let s = twin::default_scene();
        chosen("scene", &s);
        s
    });
    let spec = SceneSpec::load(&scene)?;
    let out = opts.out.clone().unwrap_or_else(|| {
        let o = fresh_run_folder();
        chosen("out", &o);
        o
    });
    if resolve_checkpoint(&out).is_ok() {
        bail!("{}: already holds a trained run: --resume it, or give another --out", out.display());
    }
    let run = RunDir::open(&out)?;
    // A start that crashed before its first checkpoint left nothing to keep.
    run.truncate_metrics(0)?;
    let mesh = match &opts.mesh {
        Some(m) => m.clone(),
        None => {
            let m = run.dir.join("via.obj");
            write_paper_via(&m)?;
            chosen("mesh", &m);
            m
        }
    };
    let reward = opts.reward.unwrap_or_default();
    // A conditioned agent sees the parameters too, and moves them: its
    // policy starts at "no move", the paper's at the defaults.
    let parameters = if opts.conditioned.is_some() { spec.action_dim() } else { 0 };
    let mut agent = Ppo::new(reward.observation_dim() + parameters, spec.action_dim(), opts.ppo.clone());
    if opts.conditioned.is_none() {
        agent.start_policy_at(&spec.action_from_physical(&spec.defaults())?);
    }
    let info = RunInfo {
        scene_sha256: sha256_file(&scene)?,
        scene,
        mesh,
        target: PathBuf::new(),
        target_sha256: String::new(),
        blender: twin::resolve_blender(opts.blender.as_deref()),
        workers: opts.workers.unwrap_or(1),
        episode_length: opts.episode_length.unwrap_or(match opts.conditioned {
            Some(_) => ConditionedOptions::default().episode_length,
            None => 16,
        }),
        samples: opts.samples,
        reward,
        reward_scale: opts.reward_scale.unwrap_or_default(),
        mask: opts.mask.clone(),
        conditioned: opts.conditioned,
        stages: Vec::new(),
    };
    Ok((agent, info, run))
}

/// Applies this stage's overrides and checks that scene, mesh and agent fit.
fn prepare_stage(opts: &TrainOptions, info: &mut RunInfo, agent: &mut Ppo) -> Result<SceneSpec> {
    let spec = SceneSpec::load(&info.scene)?;
    if spec.action_dim() != agent.act_dim() {
        bail!("{}: the scene has {} action parameters, the checkpoint's agent {}: a checkpoint from another scene", info.scene.display(), spec.action_dim(), agent.act_dim());
    }
    if !info.mesh.is_file() {
        bail!("{}: no such mesh file", info.mesh.display());
    }
    if let Some(s) = opts.reward_scale.filter(|&s| s != info.reward_scale) {
        bail!("the checkpoint's agent learned values on the {:?} reward scale, not {s:?}: train a new run for it", info.reward_scale);
    }
    if let Some(r) = opts.reward.filter(|&r| r != info.reward) {
        bail!("the checkpoint's agent observes reward {}'s features, not {r}'s: train a new run for --reward {r}", info.reward);
    }
    if opts.resume.is_some() && opts.conditioned.is_some() {
        bail!("--conditioned starts a new run: a resume keeps its run's step (--bank, --bank-seed and --clone-epochs may change)");
    }
    match &mut info.conditioned {
        None if !opts.restage.is_empty() => {
            bail!("--bank, --bank-seed and --clone-epochs are for a conditioned run: this one trains on one target")
        }
        None => {}
        Some(c) => {
            let r = opts.restage;
            c.bank = r.bank.unwrap_or(c.bank);
            c.bank_seed = r.bank_seed.unwrap_or(c.bank_seed);
            // The run's setting is this stage's: no cloning on a resume not told to.
            c.clone_epochs = if opts.resume.is_some() { r.clone_epochs.unwrap_or(0) } else { c.clone_epochs };
        }
    }
    if info.conditioned.is_some() && opts.start_params.is_some() {
        bail!(
            "a conditioned run's episodes start at the scene's defaults and move by steps: no --start-params"
        );
    }
    if info.conditioned.is_some() && (opts.target.is_some() || opts.target_params.is_some()) {
        bail!("a conditioned run trains on its bank of targets: no --target or --target-params");
    }
    if opts.mask.is_some() {
        info.mask = opts.mask.clone();
    }
    if let Some(w) = opts.workers {
        info.workers = w;
    }
    if let Some(e) = opts.episode_length {
        info.episode_length = e;
    }
    if opts.samples.is_some() {
        info.samples = opts.samples;
    }
    // Without --samples a run renders at the scene's search samples (recorded
    // in run.json), or at its samples where it names none.
    if info.samples.is_none() {
        info.samples = spec.render.search_samples;
    }
    if let Some(lr) = opts.learning_rate {
        agent.set_learning_rate(lr);
    }
    if let Some(schedule) = opts.lr_schedule {
        agent.set_lr_schedule(schedule);
    }
    if let Some(std) = opts.std {
        agent.set_std(std);
    }
    Ok(spec)
}

/// The target of this stage: the given micrograph, one rendered from
/// parameters (the demo target's for a new run given neither), or the run's own.
fn resolve_target(
    opts: &TrainOptions,
    info: &RunInfo,
    spec: &SceneSpec,
    renderer: &Renderer,
    run: &RunDir,
) -> Result<PathBuf> {
    let params = match (&opts.target, &opts.target_params) {
        (Some(t), _) => return Ok(t.clone()),
        (None, Some(p)) => p.clone(),
        (None, None) if opts.resume.is_some() => return Ok(info.target.clone()),
        (None, None) => {
            let p = twin::shipped("scenes/demo_target_params.json");
            tracing::info!("no --target: rendering the demo target from {}", p.display());
            p
        }
    };
    // At the scene's search samples, where it names them (as before they
    // were named: the shipped scenes' 16), else at its samples.
    let job = RenderJob {
        samples: spec.render.search_samples,
        ..RenderJob::new(read_params(&params, spec)?, "target.png", TARGET_SEED)
    };
    let rendered = renderer.render(vec![job])?.remove(0);
    let target = run.dir.join("target.png");
    std::fs::rename(&rendered.path, &target)?;
    Ok(target)
}

/// Refuses contradicting or empty options before anything is read or written.
fn check_options(opts: &TrainOptions) -> Result<()> {
    if opts.target.is_some() && opts.target_params.is_some() {
        bail!("give at most one of --target IMAGE and --target-params PARAMS.json");
    }
    let clones = opts.stage_clones();
    if opts.steps == 0 && !clones {
        bail!("--steps 0 trains nothing: it is for a conditioned stage that clones (--clone-epochs), the cloned policy alone");
    }
    if let Some(std) = opts.std.filter(|s| !(s.is_finite() && *s > 0.0)) {
        bail!("--std must be positive (got {std})");
    }
    if let Some(c) = opts.conditioned {
        if c.bank == 0 || !(c.step_size.is_finite() && c.step_size > 0.0) {
            bail!("--bank must be at least 1 and --step-size positive (got {} and {})", c.bank, c.step_size);
        }
    }
    if opts.restage.bank == Some(0) {
        bail!("--bank must be at least 1");
    }
    match opts.clone_learning_rate {
        Some(lr) if !(lr.is_finite() && lr > 0.0) => bail!("--clone-lr must be positive (got {lr})"),
        Some(_) if !clones => {
            bail!("--clone-lr sets the cloning's rate: this stage does not clone (--clone-epochs)")
        }
        _ => {}
    }
    Ok(())
}

/// The env of a one-target stage; with a start, the policy's mean there is
/// moved onto it (the start's render is the episodes' first observation,
/// which the env keeps).
fn one_target_env(
    (renderer, objective): (Renderer, crate::align::Objective),
    info: &RunInfo,
    start: Option<&Physical>,
    spec: &SceneSpec,
    agent: &mut Ppo,
) -> Result<TgvTwinEnv> {
    let env_opts = TwinEnvOptions {
        n_envs: info.workers,
        episode_length: info.episode_length,
        samples: info.samples,
        render_seed: 0,
        start: start.cloned(),
        reward_scale: info.reward_scale,
    };
    let mut env = TgvTwinEnv::new(renderer, objective, env_opts);
    if let Some(p) = start {
        let first = env.reset(None)?.remove(0);
        agent.centre_policy_at(&first, &spec.action_from_physical(p)?);
    }
    Ok(env)
}

/// `tgv-twin train`: a stage of PPO, new or resumed from a checkpoint, on
/// one target or (`--conditioned`) a bank; checkpointed as it goes.
pub fn train(opts: &TrainOptions) -> Result<TrainSummary> {
    let started = Instant::now();
    check_options(opts)?;
    let (mut agent, mut info, mut run) = match &opts.resume {
        Some(r) => resume(opts, r)?,
        None => new_run(opts)?,
    };
    let stage = opts.stage.clone().unwrap_or_else(|| format!("stage {}", info.stages.len() + 1));
    let spec = prepare_stage(opts, &mut info, &mut agent)?;
    // Read before anything starts or is written: a bad file leaves the run as it was.
    let start = opts.start_params.as_deref().map(|p| read_params(p, &spec)).transpose()?;
    let renderer = Renderer::start(
        &RendererOptions::new(&info.blender, &info.scene, &info.mesh, &run.renders())
            .workers(info.workers)
            .timeouts(opts.timeouts)
            .backend(opts.backend.clone()),
    )?;
    if let Some(c) = info.conditioned {
        return train_conditioned(c, (agent, info, run), renderer, (&stage, opts, started));
    }
    info.target = resolve_target(opts, &info, &spec, &renderer, &run)?;
    let objective =
        crate::align::Objective::for_renderer(&renderer, info.reward, &info.target, info.mask.as_deref())?;
    info.target_sha256 = sha256_file(&info.target)?;
    push_stage(&mut info, &stage, &agent, &renderer, opts)?;
    run.write_info(&info)?;
    let mut env = one_target_env((renderer, objective), &info, start.as_ref(), &spec, &mut agent)?;
    let start_steps = agent.total_steps;
    let best = env.best();
    let (result, update_seconds) = learn(
        &mut agent,
        &mut env,
        Some(&best),
        &mut run,
        &Stage { name: &stage, info: &info, opts, started },
    );
    // Whatever happened, the agent as it stands is saved.
    let checkpoint = run.save_checkpoint(&agent, &info)?;
    let best = best.lock().expect("best: poisoned").clone();
    if let Some(b) = &best {
        run.record_best(b, &stage, agent.total_steps)?;
    }
    match result {
        // A stop cut a render: the checkpoint above holds the last update.
        Err(RlError::Twin(TwinError::Interrupted)) => {}
        r => r?,
    }
    let best = best.context("no render was made")?;
    let renderer = env.renderer();
    let (restarts, repeated, renders) = (renderer.restarts(), renderer.repeats(), env.renders);
    env.close();
    Ok(TrainSummary {
        run: run.dir.clone(),
        stage,
        total_steps: agent.total_steps,
        steps_this_stage: agent.total_steps - start_steps,
        initial_kl: best.initial_kl,
        reward: info.reward,
        best_kl: best.kl,
        best_params: best.physical,
        checkpoint,
        interrupted: crate::interrupt::requested(),
        worker_restarts: restarts,
        renders,
        renders_repeated: repeated,
        wall_seconds: started.elapsed().as_secs_f64(),
        ppo_update_seconds: update_seconds,
        conditioned: None,
    })
}

/// Records this stage in the run's info: its scene, rate, start, Blender build.
fn push_stage(
    info: &mut RunInfo,
    stage: &str,
    agent: &Ppo,
    renderer: &Renderer,
    opts: &TrainOptions,
) -> Result<()> {
    info.scene_sha256 = sha256_file(&info.scene)?;
    info.stages.push(StageInfo {
        name: stage.to_owned(),
        scene: info.scene.clone(),
        scene_sha256: info.scene_sha256.clone(),
        learning_rate: agent.learning_rate(),
        start_step: agent.total_steps,
        steps: opts.steps,
        blender_build: renderer.hello().build(),
        device: renderer.scene().render.device,
        reward: info.reward,
        conditioned: info.conditioned,
        behaviour_cloning: None,
    });
    Ok(())
}

/// What a stage of training runs under.
struct Stage<'a> {
    name: &'a str,
    info: &'a RunInfo,
    opts: &'a TrainOptions,
    started: Instant,
}

/// PPO's loop: after each update a metrics line, the reward curve, and
/// every `checkpoint_every` updates a checkpoint and the best render. Stops
/// after the update in flight when a stop is requested. Returns the outcome
/// and the seconds spent in PPO's updates.
fn learn(
    agent: &mut Ppo,
    env: &mut dyn VecEnv,
    best: Option<&SharedBest>,
    run: &mut RunDir,
    stage: &Stage,
) -> (Result<(), RlError>, f64) {
    let Stage { name: stage, info, opts, started } = *stage;
    let mut update_seconds = 0.0;
    let bar = crate::progress::bar(opts.steps, "steps");
    let start_steps = agent.total_steps;
    let every = opts.checkpoint_every.max(1);
    let return_is = match info.conditioned {
        Some(_) => format!("share of the {} removed", info.reward.distance_name()),
        None if info.reward_scale == RewardScale::Log => format!("−Σ ln {}", info.reward.distance_name()),
        None => format!("−Σ {}", info.reward.distance_name()),
    };
    let result = agent.learn(env, opts.steps, &mut |agent, stats, _infos| {
        update_seconds += stats.update_seconds;
        let best = best.and_then(|b| b.lock().expect("best: poisoned").clone());
        // The paper's env reports its KL, the conditioned one its distance.
        let mean = |key: &str| stats.info_means.get(key).copied();
        let line = MetricsLine {
            stage: stage.to_string(),
            stats: stats.clone(),
            mean_kl: mean("kl").or(mean("distance")).unwrap_or(f64::NAN),
            best_kl: best.as_ref().map_or(f64::NAN, |b| b.kl),
            best_params: best.as_ref().map(|b| b.physical.clone()).unwrap_or_default(),
            wall_seconds: started.elapsed().as_secs_f64(),
        };
        run.record(&line)?;
        run.draw_reward_curve(&return_is)?;
        if agent.updates % every == 0 {
            run.save_checkpoint(agent, info)?;
            if let Some(b) = &best {
                run.record_best(b, stage, agent.total_steps)?;
            }
        }
        bar.set_position(agent.total_steps - start_steps);
        bar.set_message(format!("mean KL {:.4}  best {:.4}", line.mean_kl, line.best_kl));
        tracing::info!(
            update = agent.updates,
            steps = agent.total_steps,
            mean_kl = line.mean_kl,
            best_kl = line.best_kl,
            "update"
        );
        Ok(!crate::interrupt::requested())
    });
    bar.finish_and_clear();
    (result, update_seconds)
}
