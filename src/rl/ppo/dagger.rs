//! DAgger (Ross, Gordon and Bagnell, 2011) on the bank. Behaviour cloning
//! fits the moves between the bank's renders, but a rolled policy visits
//! states that no bank pair shows: mostly near its target, where few pairs
//! lie (two random bank points are far apart, their move clipped to a full
//! step). Each round rolls the policy on bank targets, labels every state it
//! visits with the move that the target's known parameters give
//! (`ConditionedTwinEnv::expert_action`), and refits the policy on all the
//! states labelled so far, with as many of the bank's moves beside them.

use rand::seq::index::sample;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{CloneOptions, Ppo};
use crate::rl::{
    ConditionedTwinEnv, DaggerRound, DaggerStats, DemonstrationSplit, Demonstrations, RlError, VecEnv,
};

/// How DAgger goes.
#[derive(Debug, Clone, Copy)]
pub struct DaggerOptions {
    /// Rounds of roll, label and refit.
    pub rounds: usize,
    /// Episodes rolled per round, over the bank's targets (each one the
    /// env's episode length in renders).
    pub episodes: usize,
    /// Each refit's options.
    pub fit: CloneOptions,
}

/// Seeds the rolls' target draws and action noise apart from PPO's streams.
const DAGGER_STREAM: u64 = 0xDA66;

impl Ppo {
    /// DAgger's rounds after behaviour cloning on `bank` (its demonstrations).
    pub fn dagger(
        &mut self,
        env: &mut ConditionedTwinEnv,
        bank: &DemonstrationSplit,
        opts: DaggerOptions,
    ) -> Result<DaggerStats, RlError> {
        let mut rng = ChaCha8Rng::seed_from_u64(self.config.seed ^ DAGGER_STREAM);
        let mut visited = DemonstrationSplit::default();
        let mut stats = DaggerStats { episodes_per_round: opts.episodes, rounds: Vec::new() };
        for round in 1..=opts.rounds {
            let renders_before = env.renders;
            let new = self.roll_labelled(env, opts.episodes, &mut rng)?;
            // The policy's error on its own path, to targets it never saw:
            // what the last fit leaves where the policy goes.
            let on_policy_held_out_loss = self.demonstration_loss(&new.held_out);
            let states = new.train.obs.len() + new.held_out.obs.len();
            extend(&mut visited.train, new.train);
            extend(&mut visited.held_out, new.held_out);
            let fit = self.fit_behaviour(&with_bank_moves(&visited, bank, &mut rng), opts.fit);
            let r = DaggerRound {
                renders: env.renders - renders_before,
                states,
                on_policy_held_out_loss,
                held_out_loss: fit.held_out_loss,
                std: fit.std,
            };
            tracing::info!(round, renders = r.renders, states, on_policy = ?on_policy_held_out_loss, after = ?r.held_out_loss, "DAgger round");
            stats.rounds.push(r);
        }
        Ok(stats)
    }

    /// Rolls `episodes` episodes and labels every state where the policy
    /// acts with the expert's move. The episodes alternate between the
    /// policy's mean (the path `align` takes first) and draws from its
    /// Gaussian (the restarts around the best that follow).
    fn roll_labelled(
        &self,
        env: &mut ConditionedTwinEnv,
        episodes: usize,
        rng: &mut ChaCha8Rng,
    ) -> Result<DemonstrationSplit, RlError> {
        let n = env.num_envs();
        let steps = (episodes * env.episode_length()).div_ceil(n);
        let mut obs = env.reset(Some(rng.random()))?;
        let mut episode = vec![0usize; n];
        let mut labelled = DemonstrationSplit::default();
        let bar = crate::progress::bar((steps * n) as u64, "renders");
        for step in 0..steps {
            let (mean, drawn) = (self.predict(&obs), self.sample(&obs, rng));
            let mut actions = Vec::with_capacity(n);
            for i in 0..n {
                if let Some((action, held_out)) = env.expert_action(i) {
                    let into = if held_out { &mut labelled.held_out } else { &mut labelled.train };
                    into.obs.push(obs[i].clone());
                    into.actions.push(action);
                }
                let from = if (episode[i] + i) % 2 == 0 { &mean } else { &drawn };
                actions.push(from[i].clone());
            }
            for (i, s) in env.step(&actions)?.into_iter().enumerate() {
                episode[i] += usize::from(s.truncated);
                obs[i] = s.obs;
            }
            bar.set_position(((step + 1) * n) as u64);
        }
        bar.finish_and_clear();
        Ok(labelled)
    }
}

fn extend(into: &mut Demonstrations, from: Demonstrations) {
    into.obs.extend(from.obs);
    into.actions.extend(from.actions);
}

/// The refit's demonstrations: the visited states, and as many of the bank's
/// moves drawn at random, so the fit learns the path without forgetting the
/// bank (of a million moves, a few thousand states would weigh nothing).
/// Held out: the visited states on held-out targets alone, on the policy's path.
fn with_bank_moves(
    visited: &DemonstrationSplit,
    bank: &DemonstrationSplit,
    rng: &mut ChaCha8Rng,
) -> DemonstrationSplit {
    let mut train = visited.train.clone();
    let n = visited.train.obs.len().min(bank.train.obs.len());
    for k in sample(rng, bank.train.obs.len(), n) {
        train.obs.push(bank.train.obs[k].clone());
        train.actions.push(bank.train.actions[k].clone());
    }
    DemonstrationSplit { train, held_out: visited.held_out.clone() }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn demos(n: usize, value: f32) -> Demonstrations {
        Demonstrations { obs: vec![vec![value]; n], actions: vec![vec![value]; n] }
    }

    #[test]
    fn a_refit_weighs_the_visited_states_as_much_as_the_bank_and_judges_on_the_path() {
        let bank = DemonstrationSplit { train: demos(1000, 0.0), held_out: demos(100, 0.5) };
        let visited = DemonstrationSplit { train: demos(30, 1.0), held_out: demos(4, -1.0) };
        let mixed = with_bank_moves(&visited, &bank, &mut ChaCha8Rng::seed_from_u64(1));
        let from_bank = mixed.train.obs.iter().filter(|o| o[0] == 0.0).count();
        assert_eq!((mixed.train.obs.len(), from_bank), (60, 30));
        assert_eq!(mixed.held_out.obs, visited.held_out.obs, "judged on the policy's path alone");
        // A bank smaller than the visited states gives all it has.
        let small = DemonstrationSplit { train: demos(10, 0.0), ..Default::default() };
        assert_eq!(with_bank_moves(&visited, &small, &mut ChaCha8Rng::seed_from_u64(1)).train.obs.len(), 40);
    }
}
