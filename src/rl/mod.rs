//! Reinforcement learning: Gymnasium-style environments, the digital twin as
//! one (`TgvTwinEnv`), PPO on libtorch, and training runs with checkpoints.

pub mod classic;
pub mod env;
pub mod ppo;
pub mod run;
pub mod twin_env;

pub use env::{check_env, BoxSpace, Env, Info, Step, SyncVecEnv, VecEnv, VecStep};
pub use ppo::{Ppo, PpoConfig, UpdateStats};
pub use twin_env::{TgvTwinEnv, TwinEnvOptions};

#[derive(Debug, thiserror::Error)]
pub enum RlError {
    #[error(transparent)]
    Worker(#[from] crate::twin::WorkerError),
    #[error(transparent)]
    Image(#[from] crate::twin::ImageError),
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    #[error(transparent)]
    Io(#[from] std::io::Error),
    #[error("{0}")]
    Env(String),
    #[error("checkpoint {}: {message}", path.display())]
    Checkpoint { path: std::path::PathBuf, message: String },
}
