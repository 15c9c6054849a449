//! PPO's flags, with Stable-Baselines3's names and defaults.

use clap::{Args, ValueEnum};
use tgv_twin::rl::{LrSchedule, PpoConfig};

/// PPO hyperparameters (see `PpoConfig` for what each does). A new run's:
/// a resumed run keeps its checkpoint's, so with `--resume` each is refused
/// (rather than ignored), except `--lr`, which transfer learning changes.
#[derive(Args)]
pub struct PpoArgs {
    /// Adam's learning rate (a resumed run keeps its own unless given).
    #[arg(long = "lr", alias = "learning-rate")]
    pub lr: Option<f64>,
    /// How the rate changes over the run.
    #[arg(long, conflicts_with = "resume", value_enum, default_value_t = LrScheduleArg::Constant)]
    lr_schedule: LrScheduleArg,
    /// Steps per environment per rollout.
    #[arg(long, conflicts_with = "resume", default_value_t = PpoConfig::default().n_steps)]
    n_steps: usize,
    /// Transitions per minibatch.
    #[arg(long, conflicts_with = "resume", default_value_t = PpoConfig::default().batch_size)]
    batch_size: usize,
    /// Passes over each rollout.
    #[arg(long, conflicts_with = "resume", default_value_t = PpoConfig::default().n_epochs)]
    n_epochs: usize,
    /// Discount factor.
    #[arg(long, conflicts_with = "resume", default_value_t = PpoConfig::default().gamma)]
    gamma: f64,
    /// GAE's λ.
    #[arg(long, conflicts_with = "resume", default_value_t = PpoConfig::default().gae_lambda)]
    gae_lambda: f64,
    /// The surrogate's clip ε.
    #[arg(long, conflicts_with = "resume", default_value_t = PpoConfig::default().clip_range)]
    clip_range: f64,
    /// Clip the value function's change too (none by default).
    #[arg(long, conflicts_with = "resume")]
    clip_range_vf: Option<f64>,
    /// Weight of the entropy bonus.
    #[arg(long, conflicts_with = "resume", default_value_t = PpoConfig::default().ent_coef)]
    ent_coef: f64,
    /// Weight of the value loss.
    #[arg(long, conflicts_with = "resume", default_value_t = PpoConfig::default().vf_coef)]
    vf_coef: f64,
    /// Gradients are scaled to at most this global L2 norm.
    #[arg(long, conflicts_with = "resume", default_value_t = PpoConfig::default().max_grad_norm)]
    max_grad_norm: f64,
    /// Stop an update's epochs when the approximate KL passes 1.5 × this.
    #[arg(long, conflicts_with = "resume")]
    target_kl: Option<f64>,
    /// Normalise observations by running mean and variance (SB3's VecNormalize).
    #[arg(long, conflicts_with = "resume")]
    normalize_observations: bool,
    /// Hidden layer sizes of the policy's and of the value's networks, as 64,64.
    #[arg(long, conflicts_with = "resume", value_delimiter = ',', default_value = "64,64", value_parser = clap::value_parser!(i64).range(1..))]
    net_arch: Vec<i64>,
    /// One trunk of --net-arch for the policy and the value (the paper's
    /// network) instead of SB3's two networks.
    #[arg(long, conflicts_with = "resume")]
    shared_trunk: bool,
    /// The policy's initial log standard deviation (behaviour cloning
    /// replaces it with the fit's spread).
    #[arg(long, conflicts_with = "resume", default_value_t = PpoConfig::default().log_std_init)]
    log_std_init: f64,
    /// Seeds the weights, the action noise and the minibatch order.
    #[arg(long, conflicts_with = "resume", default_value_t = 0)]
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
            net_arch: a.net_arch,
            shared_trunk: a.shared_trunk,
            log_std_init: a.log_std_init,
            seed: a.seed,
            ..PpoConfig::default()
        }
    }
}
