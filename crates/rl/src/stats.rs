//! What a PPO update measured: plain data, so that a training run's metrics
//! can be read by a build without libtorch (the `rl` feature) too.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// What one update measured, for logs and metrics. Where a figure means what
/// Stable-Baselines3 logs under a name, it is written under that name (so
/// SB3's tooling reads `metrics.jsonl` and `progress.csv`); the others keep
/// ours (SB3's `train/n_updates` counts gradient steps and its `time/fps`
/// runs from the start: ours are per rollout). Files written before these
/// names still load: the old names are aliases, and what is missing is 0.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct UpdateStats {
    /// PPO updates (rollouts) so far.
    pub update: usize,
    #[serde(rename = "time/total_timesteps", alias = "total_steps")]
    pub total_steps: u64,
    #[serde(rename = "train/learning_rate", alias = "learning_rate")]
    pub learning_rate: f64,
    /// The clipped surrogate's loss, mean over the minibatches.
    #[serde(rename = "train/policy_gradient_loss", alias = "policy_loss")]
    pub policy_loss: f64,
    #[serde(rename = "train/value_loss", alias = "value_loss")]
    pub value_loss: f64,
    /// Minus the policy's mean entropy, as SB3 logs it.
    #[serde(rename = "train/entropy_loss")]
    pub entropy_loss: f64,
    #[serde(rename = "train/approx_kl", alias = "approx_kl")]
    pub approx_kl: f64,
    #[serde(rename = "train/clip_fraction", alias = "clip_fraction")]
    pub clip_fraction: f64,
    #[serde(rename = "train/explained_variance", alias = "explained_variance")]
    pub explained_variance: f64,
    /// The policy's mean standard deviation.
    #[serde(rename = "train/std", alias = "std")]
    pub std: f64,
    /// Mean return of the episodes that ended in this rollout (NaN if none).
    #[serde(
        rename = "rollout/ep_rew_mean",
        alias = "mean_episode_reward",
        deserialize_with = "nan_for_null"
    )]
    pub mean_episode_reward: f64,
    pub episodes: usize,
    /// Mean of each numeric info key over the rollout's steps (e.g. "kl").
    pub info_means: BTreeMap<String, f64>,
    /// This rollout's environment steps per second.
    pub steps_per_second: f64,
    /// Seconds spent in the PPO update itself (not in the environment).
    pub update_seconds: f64,
    pub rollout_seconds: f64,
}

/// JSON has no NaN: serde_json writes one as null, and this reads null
/// back as NaN (a plain f64 field refuses it, which dropped the line).
pub fn nan_for_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

impl UpdateStats {
    /// The columns of `progress.csv` (SB3's CSV logger's file), in order.
    pub const CSV_HEADER: &'static str =
        "time/total_timesteps,train/learning_rate,train/policy_gradient_loss,\
train/value_loss,train/entropy_loss,train/approx_kl,train/clip_fraction,train/explained_variance,train/std,\
rollout/ep_rew_mean,update,episodes,steps_per_second";

    /// This update as a row of `progress.csv` (an empty cell for NaN).
    pub fn csv_row(&self) -> String {
        let cell = |v: f64| if v.is_finite() { v.to_string() } else { String::new() };
        let floats = [
            self.learning_rate,
            self.policy_loss,
            self.value_loss,
            self.entropy_loss,
            self.approx_kl,
            self.clip_fraction,
            self.explained_variance,
            self.std,
            self.mean_episode_reward,
        ];
        let mut row = vec![self.total_steps.to_string()];
        row.extend(floats.into_iter().map(cell));
        row.extend([self.update.to_string(), self.episodes.to_string(), cell(self.steps_per_second)]);
        row.join(",")
    }
}

/// What behaviour cloning (`Ppo::clone_behaviour`, the `rl` feature) measured:
/// plain data, as it goes into `run.json`: the fit's mean squared error per
/// action component, before and after.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize)]
pub struct CloneStats {
    pub demonstrations: usize,
    pub held_out_demonstrations: usize,
    pub epochs: usize,
    /// The fit's Adam rate (runs before it was recorded: 0).
    #[serde(default)]
    pub learning_rate: f64,
    pub loss_before: f64,
    pub loss: f64,
    /// On demonstrations whose targets the fit never saw: what a new
    /// micrograph will meet. None without held-out demonstrations (a bank
    /// of fewer than 8).
    pub held_out_loss_before: Option<f64>,
    pub held_out_loss: Option<f64>,
    /// The policy's mean std after the fit, set from its residuals (None:
    /// runs before it was, which kept the initial std).
    #[serde(default)]
    pub std: Option<f64>,
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_nan_written_as_null_reads_back_as_nan() {
        let stats = super::UpdateStats { mean_episode_reward: f64::NAN, ..Default::default() };
        let back: super::UpdateStats = serde_json::from_str(&serde_json::to_string(&stats).unwrap()).unwrap();
        assert!(back.mean_episode_reward.is_nan());
    }
}
