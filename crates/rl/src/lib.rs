//! Reinforcement learning: Gymnasium-style environments, the digital twin as
//! one (`TgvTwinEnv`, the paper's; `ConditionedTwinEnv`, over a bank of targets), PPO on libtorch, and training runs with checkpoints.
//! PPO and its optimiser need the `rl` feature (libtorch); the environments,
//! the run folder's files and the metrics do not.

pub mod classic;
pub mod conditioned_env;
pub mod env;
#[cfg(feature = "torch")]
mod normalize;
#[cfg(feature = "torch")]
mod optim;
#[cfg(feature = "torch")]
pub mod ppo;
pub mod run;
mod stats;
pub mod twin_env;

pub use conditioned_env::{
    ConditionedOptions, ConditionedTwinEnv, DemonstrationPoint, DemonstrationSplit, Pair, Snapshot,
    TargetBank,
};
pub use env::{check_env, BoxSpace, Env, Info, Step, SyncVecEnv, VecEnv, VecStep};
#[cfg(feature = "torch")]
pub use normalize::RunningNorm;
#[cfg(feature = "torch")]
pub use ppo::{CloneOptions, LrSchedule, Ppo, PpoConfig};
pub use stats::{CloneStats, UpdateStats};
pub use twin_env::{EnvRender, RewardScale, TgvTwinEnv, TwinEnvOptions};

#[derive(Debug, thiserror::Error)]
pub enum RlError {
    #[error(transparent)]
    Twin(#[from] tgv_render::TwinError),
    #[error(transparent)]
    Image(#[from] tgv_render::ImageError),
    #[cfg(feature = "torch")]
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    #[error(transparent)]
    Io(#[from] std::io::Error),
    #[error(transparent)]
    Param(#[from] tgv_render::ParamError),
    #[error("JSON: {0}")]
    Json(#[from] serde_json::Error),
    #[error("{0}")]
    Env(String),
    #[error("checkpoint {}: {message}", path.display())]
    Checkpoint { path: std::path::PathBuf, message: String },
}
