//! A stage of a target-conditioned run (`train --conditioned`): the bank of
//! targets rendered, the policy cloned from its demonstrations, then PPO.

use std::time::Instant;

use anyhow::Result;

use super::{learn, push_stage, ConditionedSummary, Stage, TrainOptions, TrainSummary};
use crate::rl::run::{Conditioning, RunDir, RunInfo};
use crate::rl::{CloneOptions, ConditionedOptions, ConditionedTwinEnv, Ppo, RlError, TargetBank};
use crate::twin::{Renderer, TwinError};

/// A stage of a target-conditioned run: the bank rendered, then PPO on
/// `ConditionedTwinEnv`; checkpoints and metrics as for one target.
pub(super) fn train_conditioned(
    c: Conditioning,
    (mut agent, mut info, mut run): (Ppo, RunInfo, RunDir),
    renderer: Renderer,
    (stage, opts, started): (&str, &TrainOptions, Instant),
) -> Result<TrainSummary> {
    tracing::info!(targets = c.bank, seed = c.bank_seed, "rendering the target bank");
    let bank = TargetBank::render(&renderer, info.reward, c.bank, c.bank_seed, info.samples)?;
    push_stage(&mut info, stage, &agent, &renderer, opts)?;
    run.write_info(&info)?;
    let env_opts = ConditionedOptions {
        n_envs: info.workers,
        episode_length: info.episode_length,
        step_size: c.step_size,
        samples: info.samples,
        render_seed: 0,
        start: None,
    };
    let mut env = ConditionedTwinEnv::new(renderer, bank, env_opts);
    let start_steps = agent.total_steps;
    let mut cloning = None;
    if c.clone_epochs > 0 {
        let demos = env.demonstrations()?;
        tracing::info!(demonstrations = demos.train.len(), epochs = c.clone_epochs, "behaviour cloning");
        let fit = CloneOptions {
            epochs: c.clone_epochs,
            learning_rate: opts.clone_learning_rate.unwrap_or(CloneOptions::default().learning_rate),
            ..Default::default()
        };
        let stats = agent.clone_behaviour(&demos, fit)?;
        tracing::info!(
            loss = stats.loss,
            held_out = ?stats.held_out_loss,
            held_out_before = ?stats.held_out_loss_before,
            std = ?stats.std,
            "behaviour cloned"
        );
        cloning = Some(stats);
        info.stages.last_mut().expect("the stage just pushed").behaviour_cloning = cloning;
        run.write_info(&info)?;
    }
    // No steps: the cloned policy alone (PPO's contribution is measured against it).
    let (result, update_seconds) = if opts.steps == 0 {
        (Ok(()), 0.0)
    } else {
        learn(&mut agent, &mut env, None, &mut run, &Stage { name: stage, info: &info, opts, started })
    };
    let checkpoint = run.save_checkpoint(&agent, &info)?;
    match result {
        Err(RlError::Twin(TwinError::Interrupted)) => {}
        r => r?,
    }
    let metrics = run.read_metrics()?;
    let last = |k: &str| metrics.last().and_then(|m| m.stats.info_means.get(k).copied()).unwrap_or(f64::NAN);
    let renders = env.renders;
    let renderer = env.into_renderer();
    Ok(TrainSummary {
        run: run.dir.clone(),
        stage: stage.to_owned(),
        total_steps: agent.total_steps,
        steps_this_stage: agent.total_steps - start_steps,
        reward: info.reward,
        initial_kl: f64::NAN,
        best_kl: f64::NAN,
        best_params: Default::default(),
        checkpoint,
        interrupted: crate::interrupt::requested(),
        worker_restarts: renderer.restarts(),
        renders,
        renders_repeated: renderer.repeats(),
        wall_seconds: started.elapsed().as_secs_f64(),
        ppo_update_seconds: update_seconds,
        conditioned: Some(ConditionedSummary {
            mean_gain: last("gain"),
            mean_parameter_error: last("parameter_error"),
            bank: c.bank,
            behaviour_cloning: cloning,
        }),
    })
}
