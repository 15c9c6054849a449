//! What a PPO update measured: plain data, so that a training run's metrics
//! can be read by a build without libtorch (the `rl` feature) too.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// What one update measured, for logs and metrics.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct UpdateStats {
    pub update: usize,
    pub total_steps: u64,
    pub learning_rate: f64,
    pub policy_loss: f64,
    pub value_loss: f64,
    pub entropy: f64,
    pub approx_kl: f64,
    pub clip_fraction: f64,
    pub explained_variance: f64,
    pub std: f64,
    /// Mean return of the episodes that ended in this rollout (NaN if none).
    pub mean_episode_reward: f64,
    pub episodes: usize,
    /// Mean of each numeric info key over the rollout's steps (e.g. "kl").
    pub info_means: BTreeMap<String, f64>,
    pub steps_per_second: f64,
    /// Seconds spent in the PPO update itself (not in the environment).
    pub update_seconds: f64,
    pub rollout_seconds: f64,
}
