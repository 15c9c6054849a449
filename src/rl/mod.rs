//! Reinforcement learning: Gymnasium-style environments, the digital twin as
//! one (`TgvTwinEnv`), PPO on libtorch, and training runs with checkpoints.

pub mod classic;
pub mod env;
mod normalize;
mod optim;
pub mod ppo;
pub mod run;
pub mod twin_env;

pub use env::{check_env, BoxSpace, Env, Info, Step, SyncVecEnv, VecEnv, VecStep};
pub use normalize::RunningNorm;
pub use ppo::{LrSchedule, Ppo, PpoConfig, UpdateStats};
pub use twin_env::{EnvRender, TgvTwinEnv, TwinEnvOptions};

#[derive(Debug, thiserror::Error)]
pub enum RlError {
    #[error(transparent)]
    Twin(#[from] crate::twin::TwinError),
    #[error(transparent)]
    Image(#[from] crate::twin::ImageError),
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    #[error(transparent)]
    Io(#[from] std::io::Error),
    #[error(transparent)]
    Param(#[from] crate::twin::ParamError),
    #[error("JSON: {0}")]
    Json(#[from] serde_json::Error),
    #[error("{0}")]
    Env(String),
    #[error("checkpoint {}: {message}", path.display())]
    Checkpoint { path: std::path::PathBuf, message: String },
}
