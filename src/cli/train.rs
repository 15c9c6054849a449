//! Flags of the commands that train PPO (`train`, `compare`, `run`): built
//! with the `rl` feature only.

use std::path::PathBuf;

use crate::commands::{self, PipelineOptions, Restage, WarmStart};
use crate::rl::run::Conditioning;
use crate::rl::RewardScale;
use clap::Args;

fn parse_reward_scale(s: &str) -> Result<RewardScale, String> {
    match s {
        "linear" => Ok(RewardScale::Linear),
        "log" => Ok(RewardScale::Log),
        other => Err(format!("'{other}': give linear or log")),
    }
}

use super::backend::BackendArgs;
use super::ppo::PpoArgs;
use super::twin::{parse_resolution, ObjectiveArgs};

#[derive(Args)]
// The bank's flags belong to a new conditioned run or to a resume of one.
#[command(group(clap::ArgGroup::new("bank_owner").args(["conditioned", "resume"]).multiple(true)))]
pub struct TrainArgs {
    #[command(flatten)]
    backend: BackendArgs,
    /// Scene file (new run default: the shipped scenes/tgv_array_8x6.json).
    #[arg(long)]
    scene: Option<PathBuf>,
    /// Via mesh (new run default: the paper's via, written into the run folder).
    #[arg(long)]
    mesh: Option<PathBuf>,
    /// Target micrograph (PNG, JPEG, TIFF).
    #[arg(long, conflicts_with = "target_params")]
    target: Option<PathBuf>,
    /// Physical parameters (JSON) to render the target from (new run
    /// default, without --target: the shipped scenes/demo_target_params.json).
    #[arg(long)]
    target_params: Option<PathBuf>,
    /// Run folder (new run default: runs/train-N, the first free N; when
    /// resuming: the checkpoint's run).
    #[arg(long)]
    out: Option<PathBuf>,
    /// A run folder, its ckpt/ folder or one checkpoint to continue from.
    /// PPO's settings stay the run's: of PPO's flags only --lr may be given.
    #[arg(long)]
    resume: Option<PathBuf>,
    /// Parameters (JSON) where this stage's episodes start, the policy's mean
    /// centred there (default: the scene's defaults); stage 2 of `run` starts at stage 1's best.
    #[arg(long, conflicts_with = "conditioned")]
    start_params: Option<PathBuf>,
    /// A new run's reward: linear (−KL, the paper's) or log (−ln KL: every halving counts the same).
    #[arg(long, value_parser = parse_reward_scale, conflicts_with_all = ["resume", "conditioned"])]
    reward_scale: Option<RewardScale>,
    /// The policy's standard deviation from this stage's start, every parameter (default: as the run left it).
    #[arg(long)]
    std: Option<f64>,
    /// Environment steps (renders) to train for (default 10,000; a new --conditioned run that clones: 0).
    #[arg(long)]
    steps: Option<u64>,
    /// Blender workers = parallel environments.
    #[arg(long)]
    workers: Option<usize>,
    #[command(flatten)]
    ppo: PpoArgs,
    /// Steps per episode (truncated there).
    #[arg(long)]
    episode_length: Option<usize>,
    /// Samples per pixel for the training renders (default: the scene's
    /// search_samples, else its samples; the shipped scenes' 16).
    #[arg(long)]
    samples: Option<u32>,
    /// Checkpoint every N PPO updates (also at the end and on Ctrl-C / SIGTERM).
    #[arg(long, default_value_t = 1)]
    checkpoint_every: usize,
    /// Label of this stage in logs and figures (default "stage 1", "stage 2", …).
    #[arg(long)]
    stage: Option<String>,
    #[command(flatten)]
    objective: ObjectiveArgs,
    /// A new run on a bank of targets instead of one: each episode draws a
    /// target rendered at known parameters, starts at the defaults, and the
    /// agent sees how its render differs from the target's and moves the
    /// parameters by steps (no --target).
    #[arg(long, conflicts_with_all = ["target", "target_params", "resume"])]
    conditioned: bool,
    /// Targets in a conditioned run's bank, rendered at each stage's start (default 1,024; a resume: the run's).
    #[arg(long, requires = "bank_owner")]
    bank: Option<usize>,
    /// Seeds the bank's parameters, drawn from the middle 80 % of each range
    /// (default 2026, on a resume the run's).
    #[arg(long, requires = "bank_owner")]
    bank_seed: Option<u64>,
    /// How far an action of ±1 moves a parameter, in the normalised box [-1, 1].
    /// (A run's policy acts in its steps: a resume keeps it.)
    #[arg(long, default_value_t = Conditioning::default().step_size, requires = "conditioned", conflicts_with = "resume")]
    step_size: f64,
    /// Epochs of behaviour cloning on the bank before the first rollout (new conditioned run: 10; 0: none).
    ///
    /// On a resume it clones the run's policy again on this stage's bank
    /// (docs/commands.md, "Transfer"); not given, PPO goes on.
    #[arg(long, requires = "bank_owner")]
    clone_epochs: Option<usize>,
    /// Adam's rate for the behaviour cloning (default 1e-3).
    #[arg(long, requires = "bank_owner")]
    clone_lr: Option<f64>,
}

impl From<TrainArgs> for commands::TrainOptions {
    fn from(a: TrainArgs) -> Self {
        let defaults = Conditioning::default();
        let restage = match a.resume {
            None => Restage::default(),
            Some(_) => Restage { bank: a.bank, bank_seed: a.bank_seed, clone_epochs: a.clone_epochs },
        };
        let steps = a.steps;
        let mut opts = Self {
            blender: a.backend.blender.clone(),
            backend: (&a.backend).into(),
            scene: a.scene,
            mesh: a.mesh,
            target: a.target,
            target_params: a.target_params,
            out: a.out,
            resume: a.resume,
            start_params: a.start_params,
            // Set below, once the stage's cloning is known.
            steps: 0,
            workers: a.workers,
            learning_rate: a.ppo.lr,
            lr_schedule: a.ppo.lr_schedule,
            std: a.std,
            ppo: a.ppo.into(),
            episode_length: a.episode_length,
            samples: a.samples,
            checkpoint_every: a.checkpoint_every,
            stage: a.stage,
            timeouts: a.backend.timeouts(),
            reward: a.objective.reward,
            reward_scale: a.reward_scale,
            mask: a.objective.mask,
            conditioned: a.conditioned.then_some(Conditioning {
                bank: a.bank.unwrap_or(defaults.bank),
                bank_seed: a.bank_seed.unwrap_or(defaults.bank_seed),
                step_size: a.step_size,
                clone_epochs: a.clone_epochs.unwrap_or(defaults.clone_epochs),
            }),
            restage,
            clone_learning_rate: a.clone_lr,
        };
        opts.steps = steps.unwrap_or(if opts.stage_clones() { 0 } else { 10_000 });
        opts
    }
}

#[derive(Args)]
pub struct CompareArgs {
    /// The micrograph the runs were trained on.
    #[arg(long)]
    target: PathBuf,
    /// Run folders of `train`, in order (stage 1, stage 2, …).
    #[arg(long, num_args = 1.., required = true)]
    runs: Vec<PathBuf>,
    /// Folder for the figures, the baselines' renders and compare.json.
    #[arg(long)]
    out: PathBuf,
    /// Renders for each baseline, random search and CMA-ES, in the last
    /// run's scene (0: none).
    ///
    /// Random search's renders do not depend on the target: they are kept in
    /// the cache ($TGV_TWIN_CACHE, else ~/.cache/tgv-twin) and the next
    /// compare in that scene and mesh takes them from there.
    #[arg(long, alias = "random-budget", default_value_t = 0)]
    baseline_budget: usize,
    /// Seed of the baselines.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    backend: BackendArgs,
    /// Blender workers rendering the baselines in parallel.
    #[arg(long, default_value_t = 1)]
    workers: usize,
}

impl From<CompareArgs> for commands::CompareOptions {
    fn from(a: CompareArgs) -> Self {
        Self {
            target: a.target,
            runs: a.runs,
            out: a.out,
            baseline_budget: a.baseline_budget,
            seed: a.seed,
            blender: a.backend.blender.clone(),
            backend: (&a.backend).into(),
            workers: a.workers,
        }
    }
}

#[derive(Args)]
pub struct RunArgs {
    /// Folder for every step's files and report.md.
    #[arg(long, default_value = "runs/default")]
    out: PathBuf,
    #[command(flatten)]
    backend: BackendArgs,
    /// Your own target micrograph; without it the target is rendered from
    /// the calibrated scene at --target-params.
    #[arg(long)]
    target: Option<PathBuf>,
    /// The hidden parameters the target is rendered from (default: the
    /// shipped scenes/demo_target_params.json); the report then gives every
    /// method's parameter errors.
    #[arg(long, conflicts_with = "target")]
    target_params: Option<PathBuf>,
    /// Stage 1's renders, in the idealised scene (the warm start's 32 among them).
    #[arg(long, default_value_t = PipelineOptions::default().steps_stage1)]
    steps_stage1: u64,
    /// Stage 2's renders, in the calibrated scene.
    #[arg(long, default_value_t = PipelineOptions::default().steps_stage2)]
    steps_stage2: u64,
    /// Adam's rate at stage 2's start, annealed to 0 over it (default 3e-3; with --paper-stages 1e-4 throughout).
    #[arg(long)]
    lr_stage2: Option<f64>,
    /// The policy's std at stage 2's start, which starts at stage 1's best (default 0.1).
    #[arg(long, conflicts_with = "paper_stages")]
    std_stage2: Option<f64>,
    /// Both stages as the paper: reward −KL, stage 2 from the scene's defaults with stage 1's std, rate 1e-4.
    #[arg(long)]
    paper_stages: bool,
    /// The warm start's policy: a folder of `train --conditioned` in stage 1's scene, made there if empty (default: one kept in the cache, TGV_TWIN_CACHE or ~/.cache/tgv-twin).
    #[arg(long, conflicts_with_all = ["paper_stages", "no_policy"])]
    policy: Option<PathBuf>,
    /// Start stage 1 cold, at the scene's defaults, without the warm start (as --paper-stages does).
    #[arg(long)]
    no_policy: bool,
    /// Blender workers = parallel environments (and the baselines' renderers).
    #[arg(long, default_value_t = PipelineOptions::default().workers)]
    workers: usize,
    /// Training render size WxH (0x0: the scene's own).
    #[arg(long, default_value = "128x96", value_parser = parse_resolution)]
    resolution: [u32; 2],
    /// Samples per pixel (0: the scene's own).
    #[arg(long, default_value_t = PipelineOptions::default().samples)]
    samples: u32,
    /// PPO's rollout length per worker (the rest of the twin's PPO settings:
    /// --batch-size 32 --gamma 0 --lr 3e-3 --log-std-init -1 --shared-trunk).
    #[arg(long, default_value_t = commands::twin_ppo().n_steps)]
    n_steps: usize,
    /// Images in the generated dataset.
    #[arg(long, default_value_t = PipelineOptions::default().dataset)]
    dataset: usize,
    /// Renders for each baseline, random search and CMA-ES (default: the PPO budget), and for step 8's align (default: 1,000).
    #[arg(long, alias = "random-budget")]
    baseline_budget: Option<usize>,
    /// Seed of PPO, of the baselines and of the dataset's jitter: another seed, another run.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

impl From<RunArgs> for commands::PipelineOptions {
    fn from(a: RunArgs) -> Self {
        let defaults = if a.paper_stages { Self::default().paper_stages() } else { Self::default() };
        Self {
            out: a.out,
            blender: a.backend.blender.clone(),
            backend: (&a.backend).into(),
            target: a.target,
            target_params: a.target_params,
            steps_stage1: a.steps_stage1,
            steps_stage2: a.steps_stage2,
            lr_stage2: a.lr_stage2.unwrap_or(defaults.lr_stage2),
            std_stage2: a.std_stage2.or(defaults.std_stage2),
            warm_start: match a.policy {
                Some(folder) => WarmStart::Policy(folder),
                None if a.no_policy => WarmStart::Cold,
                None => defaults.warm_start.clone(),
            },
            workers: a.workers,
            resolution: (a.resolution[0], a.resolution[1]),
            samples: a.samples,
            n_steps: a.n_steps,
            dataset: a.dataset,
            baseline_budget: a.baseline_budget,
            seed: a.seed,
            ..defaults
        }
    }
}
