//! PPO's flags: the settings as one unit (`--ppo`, a preset or a JSON file
//! with Stable-Baselines3's names), and the two a run changes on its own.

use std::path::Path;

use crate::commands;
use crate::rl::{LrSchedule, PpoConfig};
use clap::Args;

/// PPO hyperparameters of a new run: a resumed run keeps its checkpoint's,
/// so with `--resume` `--ppo` and `--seed` are refused (rather than ignored);
/// `--lr` is not, since transfer learning changes it.
#[derive(Args)]
pub struct PpoArgs {
    /// PPO's settings: sb3 (Stable-Baselines3's defaults), twin (those `run` uses), or a JSON file of them.
    #[arg(long, conflicts_with = "resume", default_value = "sb3", value_parser = parse_ppo)]
    ppo: PpoConfig,
    /// Adam's learning rate, over --ppo's (a resumed run keeps its own unless given).
    #[arg(long = "lr", alias = "learning-rate")]
    pub lr: Option<f64>,
    /// How the rate changes over this stage: constant, or linear to 0 (a resumed run keeps its own unless given).
    #[arg(long, value_parser = parse_schedule)]
    pub lr_schedule: Option<LrSchedule>,
    /// Seeds the weights, the action noise and the minibatch order, over --ppo's (default 0).
    #[arg(long, conflicts_with = "resume")]
    seed: Option<u64>,
}

fn parse_schedule(s: &str) -> Result<LrSchedule, String> {
    match s {
        "constant" => Ok(LrSchedule::Constant),
        "linear" => Ok(LrSchedule::Linear),
        other => Err(format!("'{other}': give constant or linear")),
    }
}

/// `sb3`, `twin`, or a file: a JSON object of [`PpoConfig`]'s keys (SB3's
/// names, as a run's `run.json` writes them); a key left out keeps SB3's default.
fn parse_ppo(s: &str) -> Result<PpoConfig, String> {
    match s {
        "sb3" => Ok(PpoConfig::default()),
        "twin" => Ok(commands::twin_ppo()),
        path => commands::read_ppo_config(Path::new(path)).map_err(|e| format!("{e:#}")),
    }
}

impl From<PpoArgs> for PpoConfig {
    fn from(a: PpoArgs) -> Self {
        Self {
            learning_rate: a.lr.unwrap_or(a.ppo.learning_rate),
            lr_schedule: a.lr_schedule.unwrap_or(a.ppo.lr_schedule),
            seed: a.seed.unwrap_or(a.ppo.seed),
            ..a.ppo
        }
    }
}
