//! Behaviour cloning: the policy's mean fitted by least squares to
//! demonstrated actions before PPO's first rollout (the target-conditioned
//! twin's bank gives them for free, `ConditionedTwinEnv::demonstrations`).
//! The log-std is then set to the fit's residual spread; the value network
//! is left to PPO.

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::{Kind, Tensor};

use super::Ppo;
use crate::optim::Adam;
use crate::{CloneStats, DemonstrationSplit, Demonstrations};

/// How a fit goes.
#[derive(Debug, Clone, Copy)]
pub struct CloneOptions {
    /// Passes over the demonstrations.
    pub epochs: usize,
    /// Demonstrations per minibatch.
    pub batch_size: usize,
    /// Adam's step size for the fit (its own Adam: PPO's moments stay fresh).
    pub learning_rate: f64,
}

/// The least std the fit gives a component (in action units, a step being
/// 1): a component the bank predicts almost exactly still gets explored.
const MIN_STD: f64 = 0.05;

impl Default for CloneOptions {
    fn default() -> Self {
        Self {
            epochs: crate::run::Conditioning::default().clone_epochs,
            batch_size: 256,
            learning_rate: 1e-3,
        }
    }
}

impl Ppo {
    /// Fits the policy's mean to `demos.train` (observations normalised as
    /// the rollouts will be: the running norm first takes them in).
    pub fn clone_behaviour(&mut self, demos: &DemonstrationSplit, opts: CloneOptions) -> CloneStats {
        if let Some(norm) = &mut self.obs_norm {
            norm.update(&demos.train.obs);
        }
        let (obs, actions) = self.tensors(&demos.train);
        let (held_obs, held_actions) = self.tensors(&demos.held_out);
        let loss_of = |agent: &Ppo, o: &Tensor, a: &Tensor| -> Option<f64> {
            (o.size()[0] > 0).then(|| tch::no_grad(|| agent.mean_loss(o, a).double_value(&[])))
        };
        let mut stats = CloneStats {
            demonstrations: demos.train.obs.len(),
            held_out_demonstrations: demos.held_out.obs.len(),
            epochs: opts.epochs,
            learning_rate: opts.learning_rate,
            // (Target 0 is always fitted: a bank of one gives one demonstration.)
            loss_before: loss_of(self, &obs, &actions).unwrap_or_default(),
            held_out_loss_before: loss_of(self, &held_obs, &held_actions),
            ..Default::default()
        };
        let params = self.vs.trainable_variables();
        let mut adam = Adam::new(&params, opts.learning_rate);
        let mut rng = ChaCha8Rng::seed_from_u64(self.config.seed);
        let mut rows: Vec<i64> = (0..stats.demonstrations as i64).collect();
        for _ in 0..opts.epochs {
            rows.shuffle(&mut rng);
            for chunk in rows.chunks(opts.batch_size.max(1)) {
                let idx = Tensor::from_slice(chunk);
                // the mean's squared error to the demonstrated actions
                let loss = self.mean_loss(&obs.index_select(0, &idx), &actions.index_select(0, &idx));
                for p in &params {
                    let mut g = p.grad();
                    if g.defined() {
                        let _ = g.zero_();
                    }
                }
                loss.backward();
                adam.step(&params);
            }
        }
        stats.loss = loss_of(self, &obs, &actions).unwrap_or_default();
        stats.held_out_loss = loss_of(self, &held_obs, &held_actions);
        let judged =
            if stats.held_out_loss.is_some() { (&held_obs, &held_actions) } else { (&obs, &actions) };
        stats.std = Some(self.fit_log_std(judged.0, judged.1));
        stats
    }

    /// Sets the log-std to the spread of the fitted mean's residuals, per
    /// action component (the Gaussian's maximum-likelihood fit given its
    /// mean), on held-out demonstrations where there are any: the fitted ones
    /// understate it. Rolls that sample then explore along what the view
    /// leaves uncertain, not all ten parameters alike (at most 1, a step). Returns
    /// the mean std.
    fn fit_log_std(&mut self, obs: &Tensor, actions: &Tensor) -> f64 {
        tch::no_grad(|| {
            let residual = self.policy.forward(obs).0 - actions;
            let variance = residual.pow_tensor_scalar(2).mean_dim(0, false, Kind::Float);
            let log_std = (variance.clamp_min(MIN_STD * MIN_STD).log() * 0.5).clamp_max(0.0);
            self.policy.log_std.copy_(&log_std);
            self.policy.log_std.exp().mean(Kind::Float).double_value(&[])
        })
    }

    fn tensors(&self, d: &Demonstrations) -> (Tensor, Tensor) {
        let actions: Vec<f32> = d.actions.iter().flatten().copied().collect();
        (
            self.normalized(&d.obs),
            Tensor::from_slice(&actions).view([d.actions.len() as i64, self.act_dim as i64]),
        )
    }

    fn mean_loss(&self, obs: &Tensor, actions: &Tensor) -> Tensor {
        (self.policy.forward(obs).0 - actions).pow_tensor_scalar(2).mean(Kind::Float)
    }
}
