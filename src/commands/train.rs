//! `tgv-twin train`: PPO against the digital twin, new or resumed from a
//! checkpoint (transfer learning), with metrics, figures and checkpoints.

use std::fmt;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use serde::Serialize;

use super::twin::read_params;
use crate::rl::run::{resolve_checkpoint, sha256_file, MetricsLine, RunDir, RunInfo, StageInfo};
use crate::rl::twin_env::Best;
use crate::rl::RlError;
use crate::rl::{Ppo, PpoConfig, TgvTwinEnv, TwinEnvOptions};
use crate::twin::{self, Histogram, PoolOptions, RenderJob, SceneSpec, Worker, WorkerCommand};

/// Everything `train` takes; `None` means "from the checkpoint" when
/// resuming and the default otherwise.
#[derive(Debug, Clone, Default)]
pub struct TrainOptions {
    pub blender: Option<PathBuf>,
    pub scene: Option<PathBuf>,
    pub mesh: Option<PathBuf>,
    pub target: Option<PathBuf>,
    pub target_params: Option<PathBuf>,
    pub out: Option<PathBuf>,
    pub resume: Option<PathBuf>,
    pub steps: u64,
    pub workers: Option<usize>,
    pub learning_rate: Option<f64>,
    /// PPO hyperparameters for a new run (ignored on resume, but for the rate).
    pub ppo: PpoConfig,
    pub episode_length: Option<usize>,
    pub samples: Option<u32>,
    /// Checkpoint every this many PPO updates (and at the end, and on Ctrl-C).
    pub checkpoint_every: usize,
    pub stage: Option<String>,
    pub render_timeout: Duration,
}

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
        ..PpoConfig::default()
    }
}

/// `best.json`: the lowest KL of the run so far, where, and its parameters.
#[derive(Debug, Serialize, serde::Deserialize)]
pub struct BestRecord {
    pub kl: f64,
    /// KL at the scene's default parameters, where every episode starts.
    pub initial_kl: f64,
    pub stage: String,
    pub total_steps: u64,
    pub params: crate::twin::Physical,
}

#[derive(Debug, Serialize)]
pub struct TrainSummary {
    pub run: PathBuf,
    pub stage: String,
    pub total_steps: u64,
    pub steps_this_stage: u64,
    pub initial_kl: f64,
    pub best_kl: f64,
    pub best_params: crate::twin::Physical,
    pub checkpoint: PathBuf,
    pub interrupted: bool,
    pub worker_restarts: usize,
    /// Renders made (the first reset's included) and renders sent again
    /// because their worker died or hung.
    pub renders: u64,
    pub renders_repeated: usize,
    pub wall_seconds: f64,
    pub ppo_update_seconds: f64,
}

impl fmt::Display for TrainSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "{} {}: {} steps this stage, {} in all{}",
            self.run.display(),
            self.stage,
            self.steps_this_stage,
            self.total_steps,
            if self.interrupted { " (interrupted)" } else { "" }
        )?;
        writeln!(
            f,
            "  KL at the initial parameters {:.5}, best KL this stage {:.5}",
            self.initial_kl, self.best_kl
        )?;
        writeln!(
            f,
            "  wall {:.1} s, of which PPO updates {:.1} s; {} renders, {} worker restarts, {} renders repeated",
            self.wall_seconds, self.ppo_update_seconds, self.renders, self.worker_restarts, self.renders_repeated
        )?;
        writeln!(f, "  checkpoint {}", self.checkpoint.display())?;
        write!(f, "  best parameters in {}", self.run.join("best_params.json").display())
    }
}

fn required<'a>(v: &'a Option<PathBuf>, flag: &str) -> Result<&'a PathBuf> {
    v.as_ref().with_context(|| format!("{flag} is required for a new run (or give --resume)"))
}

/// Renders the target from physical parameters, into `run/target.png`.
async fn render_target(
    command: &WorkerCommand,
    scene: &SceneSpec,
    params: &Path,
    run: &RunDir,
    timeout: Duration,
) -> Result<PathBuf> {
    let physical = read_params(params, scene)?;
    let (r, _) =
        Worker::render_once(command, &RenderJob::new(physical, "target.png", 12_345), timeout).await?;
    let target = run.dir.join("target.png");
    std::fs::rename(&r.path, &target)?;
    Ok(target)
}

/// Writes `best.json`, `best_params.json` and `best.png` when `best` beats the
/// run's recorded best (over all its stages), each file atomically.
/// `recorded` is the KL in `best.json` (None: no file yet), kept current.
fn record_best(
    run: &RunDir,
    best: &Best,
    stage: &str,
    total_steps: u64,
    recorded: &mut Option<f64>,
) -> Result<(), RlError> {
    if recorded.is_some_and(|kl| kl <= best.kl) {
        return Ok(());
    }
    // The image first: a best.json always describes the best.png beside it.
    let tmp = run.dir.join(".best.png.part");
    std::fs::copy(&best.image, &tmp)?;
    std::fs::rename(&tmp, run.dir.join("best.png"))?;
    let record = BestRecord {
        kl: best.kl,
        initial_kl: best.initial_kl,
        stage: stage.to_string(),
        total_steps,
        params: best.physical.clone(),
    };
    let to_env = |e: serde_json::Error| RlError::Env(e.to_string());
    let files = [
        ("best_params.json", serde_json::to_string_pretty(&best.physical).map_err(to_env)?),
        ("best.json", serde_json::to_string_pretty(&record).map_err(to_env)?),
    ];
    for (name, text) in files {
        crate::io_util::write_atomically(&run.dir.join(name), |w| writeln!(w, "{text}"))?;
    }
    *recorded = Some(best.kl);
    Ok(())
}

pub fn train(opts: &TrainOptions) -> Result<TrainSummary> {
    let started = Instant::now();
    let (mut agent, mut info, run) = match &opts.resume {
        Some(resume) => {
            let ckpt = resolve_checkpoint(resume)?;
            let text = std::fs::read_to_string(ckpt.join("checkpoint.json"))
                .with_context(|| format!("{}: reading checkpoint.json", ckpt.display()))?;
            let mut info: RunInfo = serde_json::from_str(&text)
                .with_context(|| format!("{}: checkpoint.json", ckpt.display()))?;
            let agent = Ppo::load(&ckpt)?;
            let run_dir = match &opts.out {
                Some(o) => o.clone(),
                None => ckpt
                    .parent()
                    .and_then(Path::parent)
                    .context("the checkpoint is not inside a run folder: give --out")?
                    .to_path_buf(),
            };
            for (slot, given) in [
                (&mut info.scene, &opts.scene),
                (&mut info.mesh, &opts.mesh),
                (&mut info.blender, &opts.blender),
            ] {
                if let Some(g) = given {
                    *slot = g.clone();
                }
            }
            tracing::info!(checkpoint = %ckpt.display(), steps = agent.total_steps, "resuming");
            let run = RunDir::new(&run_dir)?;
            run.truncate_metrics(agent.total_steps)?;
            (agent, info, run)
        }
        None => {
            let scene = required(&opts.scene, "--scene")?.clone();
            let spec = SceneSpec::load(&scene)?;
            let out = required(&opts.out, "--out")?;
            if opts.target.is_none() == opts.target_params.is_none() {
                bail!("give exactly one of --target IMAGE and --target-params PARAMS.json");
            }
            let mut agent = Ppo::new(twin::histogram::BINS, spec.action_dim(), opts.ppo.clone());
            agent.start_policy_at(&spec.action_from_physical(&spec.defaults()).map_err(anyhow::Error::msg)?);
            let info = RunInfo {
                scene_sha256: sha256_file(&scene)?,
                scene,
                mesh: required(&opts.mesh, "--mesh")?.clone(),
                target: PathBuf::new(),
                target_sha256: String::new(),
                blender: twin::resolve_blender(opts.blender.as_deref()),
                workers: opts.workers.unwrap_or(1),
                episode_length: opts.episode_length.unwrap_or(16),
                samples: opts.samples,
                stages: Vec::new(),
            };
            if resolve_checkpoint(out).is_ok() {
                bail!("{}: already holds a trained run: --resume it, or give another --out", out.display());
            }
            let run = RunDir::new(out)?;
            // A start that crashed before its first checkpoint left nothing to keep.
            run.truncate_metrics(0)?;
            (agent, info, run)
        }
    };
    let stage = opts.stage.clone().unwrap_or_else(|| format!("stage {}", info.stages.len() + 1));
    let spec = SceneSpec::load(&info.scene)?;
    if spec.action_dim() != agent.act_dim() {
        bail!("{}: the scene has {} action parameters, the checkpoint's agent {}: a checkpoint from another scene", info.scene.display(), spec.action_dim(), agent.act_dim());
    }
    if !info.mesh.is_file() {
        bail!("{}: no such mesh file", info.mesh.display());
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
    if let Some(lr) = opts.learning_rate {
        agent.set_learning_rate(lr);
    }
    let renders = run.renders().canonicalize()?;
    let command =
        WorkerCommand::blender(&info.blender, &twin::worker_script(), &renders, &info.scene, &info.mesh);
    let runtime = tokio::runtime::Runtime::new()?;
    if opts.resume.is_none() || opts.target.is_some() || opts.target_params.is_some() {
        info.target = match (&opts.target, &opts.target_params) {
            (Some(t), _) => t.clone(),
            (None, Some(p)) => {
                runtime.block_on(render_target(&command, &spec, p, &run, opts.render_timeout))?
            }
            (None, None) => info.target.clone(),
        };
    }
    drop(runtime);
    let target = Histogram::of_file(&info.target)?;
    info.target_sha256 = sha256_file(&info.target)?;
    info.scene_sha256 = sha256_file(&info.scene)?;
    info.stages.push(StageInfo {
        name: stage.clone(),
        scene: info.scene.clone(),
        scene_sha256: info.scene_sha256.clone(),
        learning_rate: agent.learning_rate(),
        start_step: agent.total_steps,
        steps: opts.steps,
    });
    run.write_info(&info)?;

    let pool =
        PoolOptions { workers: info.workers, render_timeout: opts.render_timeout, ..Default::default() };
    let env_opts = TwinEnvOptions {
        n_envs: info.workers,
        episode_length: info.episode_length,
        samples: info.samples,
        render_seed: 0,
    };
    let mut env = TgvTwinEnv::new(command, &renders, spec, target, pool, env_opts)?;
    let interrupted = Arc::new(AtomicBool::new(false));
    let flag = interrupted.clone();
    env.block_on(async {
        tokio::spawn(async move {
            if tokio::signal::ctrl_c().await.is_ok() {
                flag.store(true, Ordering::SeqCst);
            }
        })
    });

    let start_steps = agent.total_steps;
    let bar = indicatif::ProgressBar::new(opts.steps);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} steps {msg}")
            .expect("template")
            .progress_chars("=> "),
    );
    let mut update_seconds = 0.0;
    let every = opts.checkpoint_every.max(1);
    let best = env.best();
    let current_best = || best.lock().expect("best: poisoned").clone();
    // The run's best over all its stages: replaced only by a lower KL.
    let mut recorded: Option<f64> = std::fs::read_to_string(run.dir.join("best.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<BestRecord>(&t).ok())
        .map(|r| r.kl);
    let result = agent.learn(&mut env, opts.steps, &mut |agent, stats, _infos| {
        update_seconds += stats.update_seconds;
        let best = current_best();
        let line = MetricsLine {
            stage: stage.clone(),
            stats: stats.clone(),
            mean_kl: stats.info_means.get("kl").copied().unwrap_or(f64::NAN),
            best_kl: best.as_ref().map_or(f64::NAN, |b| b.kl),
            best_params: best.as_ref().map(|b| b.physical.clone()).unwrap_or_default(),
            wall_seconds: started.elapsed().as_secs_f64(),
        };
        run.record(&line)?;
        run.draw_reward_curve()?;
        if agent.updates % every == 0 {
            run.save_checkpoint(agent, &info)?;
            if let Some(b) = &best {
                record_best(&run, b, &stage, agent.total_steps, &mut recorded)?;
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
        Ok(!interrupted.load(Ordering::SeqCst))
    });
    bar.finish_and_clear();
    // Whatever happened, the agent as it stands is saved.
    let checkpoint = run.save_checkpoint(&agent, &info)?;
    let best = current_best();
    if let Some(b) = &best {
        record_best(&run, b, &stage, agent.total_steps, &mut recorded)?;
    }
    result?;
    let best = best.context("no render was made")?;
    let (restarts, repeated, renders) = (env.pool().restarts(), env.pool().repeats(), env.renders);
    env.close();
    Ok(TrainSummary {
        run: run.dir.clone(),
        stage,
        total_steps: agent.total_steps,
        steps_this_stage: agent.total_steps - start_steps,
        initial_kl: best.initial_kl,
        best_kl: best.kl,
        best_params: best.physical,
        checkpoint,
        interrupted: interrupted.load(Ordering::SeqCst),
        worker_restarts: restarts,
        renders,
        renders_repeated: repeated,
        wall_seconds: started.elapsed().as_secs_f64(),
        ppo_update_seconds: update_seconds,
    })
}
