//! What `train` reports: the summary it prints and returns.

use std::fmt;
use std::path::PathBuf;

use serde::Serialize;

use crate::align::Reward;

#[derive(Debug, Serialize)]
pub struct TrainSummary {
    pub run: PathBuf,
    pub stage: String,
    pub total_steps: u64,
    pub steps_this_stage: u64,
    /// What `initial_kl` and `best_kl` measure.
    pub reward: Reward,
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
    /// A conditioned run's last rollout, where `initial_kl` and `best_kl`
    /// (one target's) do not apply.
    pub conditioned: Option<ConditionedSummary>,
}

/// How far a conditioned run's last rollout got, over all its steps.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct ConditionedSummary {
    /// The share of the episodes' first distance removed (1 − d / d₀).
    pub mean_gain: f64,
    /// The parameters' mean distance from the target's, as a share of each range.
    pub mean_parameter_error: f64,
    pub bank: usize,
    /// The run's behaviour cloning, where it had one.
    pub behaviour_cloning: Option<crate::rl::CloneStats>,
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
        match &self.conditioned {
            Some(c) => {
                if let Some(b) = &c.behaviour_cloning {
                    write!(
                        f,
                        "  behaviour cloned on {} of the bank's moves ({} epochs at rate {:e}): squared error {:.3} → {:.3}",
                        b.demonstrations, b.epochs, b.learning_rate, b.loss_before, b.loss,
                    )?;
                    match (b.held_out_loss_before, b.held_out_loss) {
                        (Some(before), Some(after)) => writeln!(
                            f,
                            ", on {} moves to held-out targets {before:.3} → {after:.3}",
                            b.held_out_demonstrations
                        )?,
                        _ => writeln!(f, " (no target held out: a bank of fewer than 8)")?,
                    }
                    if let Some(std) = b.std {
                        writeln!(f, "  the policy's std set to the fit's spread: {std:.3} on average")?;
                    }
                }
                if self.steps_this_stage > 0 {
                    writeln!(
                        f,
                        "  over a bank of {} targets, last rollout: {:.1} % of the {} removed, parameters {:.1} % of their range off",
                        c.bank,
                        100.0 * c.mean_gain,
                        self.reward.distance_name(),
                        100.0 * c.mean_parameter_error
                    )?;
                }
            }
            None => writeln!(
                f,
                "  {d} at the initial parameters {:.5}, best {d} this stage {:.5}",
                self.initial_kl,
                self.best_kl,
                d = self.reward.distance_name()
            )?,
        }
        writeln!(
            f,
            "  wall {:.1} s, of which PPO updates {:.1} s; {} renders, {} worker restarts, {} renders repeated",
            self.wall_seconds, self.ppo_update_seconds, self.renders, self.worker_restarts, self.renders_repeated
        )?;
        write!(f, "  checkpoint {}", self.checkpoint.display())?;
        if self.conditioned.is_none() {
            write!(f, "\n  best parameters in {}", self.run.join("best_params.json").display())?;
        }
        Ok(())
    }
}
