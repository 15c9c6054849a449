//! PPO's flags, with Stable-Baselines3's names and defaults.

use clap::{Args, ValueEnum};
use tgv_twin::rl::{LrSchedule, PpoConfig};

/// PPO hyperparameters (see `PpoConfig` for what each does).
#[derive(Args)]
pub struct PpoArgs {
    /// Adam's learning rate (a resumed run keeps its own unless given).
    #[arg(long = "lr", alias = "learning-rate")]
    pub lr: Option<f64>,
    #[arg(long, value_enum, default_value_t = LrScheduleArg::Constant)]
    lr_schedule: LrScheduleArg,
    /// Steps per environment per rollout.
    #[arg(long, default_value_t = PpoConfig::default().n_steps)]
    n_steps: usize,
    #[arg(long, default_value_t = PpoConfig::default().batch_size)]
    batch_size: usize,
    #[arg(long, default_value_t = PpoConfig::default().n_epochs)]
    n_epochs: usize,
    #[arg(long, default_value_t = PpoConfig::default().gamma)]
    gamma: f64,
    #[arg(long, default_value_t = PpoConfig::default().gae_lambda)]
    gae_lambda: f64,
    #[arg(long, default_value_t = PpoConfig::default().clip_range)]
    clip_range: f64,
    #[arg(long)]
    clip_range_vf: Option<f64>,
    #[arg(long, default_value_t = PpoConfig::default().ent_coef)]
    ent_coef: f64,
    #[arg(long, default_value_t = PpoConfig::default().vf_coef)]
    vf_coef: f64,
    #[arg(long, default_value_t = PpoConfig::default().max_grad_norm)]
    max_grad_norm: f64,
    #[arg(long)]
    target_kl: Option<f64>,
    #[arg(long)]
    normalize_observations: bool,
    #[arg(long, default_value_t = PpoConfig::default().log_std_init)]
    log_std_init: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

#[derive(Clone, Copy, ValueEnum)]
enum LrScheduleArg {
    /// The same rate throughout.
    Constant,
    /// Annealed linearly to 0 over the run's steps.
    Linear,
}

impl From<LrScheduleArg> for LrSchedule {
    fn from(s: LrScheduleArg) -> Self {
        match s {
            LrScheduleArg::Constant => Self::Constant,
            LrScheduleArg::Linear => Self::Linear,
        }
    }
}

impl From<PpoArgs> for PpoConfig {
    fn from(a: PpoArgs) -> Self {
        Self {
            learning_rate: a.lr.unwrap_or(PpoConfig::default().learning_rate),
            lr_schedule: a.lr_schedule.into(),
            n_steps: a.n_steps,
            batch_size: a.batch_size,
            n_epochs: a.n_epochs,
            gamma: a.gamma,
            gae_lambda: a.gae_lambda,
            clip_range: a.clip_range,
            clip_range_vf: a.clip_range_vf,
            ent_coef: a.ent_coef,
            vf_coef: a.vf_coef,
            max_grad_norm: a.max_grad_norm,
            target_kl: a.target_kl,
            normalize_observations: a.normalize_observations,
            log_std_init: a.log_std_init,
            seed: a.seed,
            ..PpoConfig::default()
        }
    }
}
