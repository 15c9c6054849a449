//! `run`'s options, their checks, and what it returns.

use std::path::PathBuf;

use anyhow::{bail, Result};
use serde::Serialize;

use super::policy_made;
use crate::rl::run::RunDir;
use crate::rl::{LrSchedule, RewardScale};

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
            n_steps: crate::commands::twin_ppo().n_steps,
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
            crate::commands::DEFAULT_REWARD,
            self.kl_align.1
        )?;
        write!(f, "report: {} ({:.0} s)", self.report.display(), self.seconds)
    }
}

/// Refuses the stages' settings (stage 2's, the warm start's) before stage 1 spends its minutes.
pub(super) fn check_stages(opts: &PipelineOptions) -> Result<()> {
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
    if !policy.join("run.json").exists() {
        // A folder of other files: making a policy there would mix it among them.
        if std::fs::read_dir(policy).is_ok_and(|mut entries| entries.next().is_some()) {
            bail!(
                "--policy {}: holds files but no run (where a making of the policy stopped, remove the folder); give a `train --conditioned` run, or a new or empty folder to make one in",
                policy.display()
            );
        }
    } else {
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
