//! Behaviour cloning: the policy's mean fitted by least squares to
//! demonstrated actions before PPO's first rollout (the target-conditioned
//! twin's bank gives them for free, `ConditionedTwinEnv::demonstrations`).
//! The log-std is then set to the fit's residual spread; the value network
//! is left to PPO. The demonstrations are pairs of the bank's points; their
//! rows (observation, action) are built a minibatch at a time.

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use tch::nn::{self, OptimizerConfig};
use tch::{Kind, Tensor};

use super::Ppo;
use crate::normalize::RowNorm;
use crate::{CloneStats, DemonstrationSplit, Pair, RlError};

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

/// Demonstrations per chunk where all of them are gone over without a
/// gradient (statistics, losses): 16,384 rows of the histogram's 778 numbers
/// are 100 MB in f64.
const CHUNK: usize = 1 << 14;

impl Default for CloneOptions {
    fn default() -> Self {
        Self {
            epochs: crate::run::Conditioning::default().clone_epochs,
            batch_size: 256,
            learning_rate: 1e-3,
        }
    }
}

/// The demonstrations' points as tensors, and how to build rows from them.
struct Rows {
    /// One row of features per point.
    features: Tensor,
    /// One row of normalised parameters per point.
    x: Tensor,
    step_size: f64,
    /// The running norm, once it has taken the demonstrations in.
    norm: Option<RowNorm>,
}

impl Rows {
    fn new(demos: &DemonstrationSplit) -> Self {
        let table = |row: fn(&crate::DemonstrationPoint) -> &Vec<f32>| {
            let width = demos.points.first().map_or(0, |p| row(p).len());
            let flat: Vec<f32> = demos.points.iter().flat_map(|p| row(p).iter().copied()).collect();
            Tensor::from_slice(&flat).view([demos.points.len() as i64, width as i64])
        };
        Self { features: table(|p| &p.features), x: table(|p| &p.x), step_size: demos.step_size, norm: None }
    }

    /// The rows of `pairs`, their observations normalised as the rollouts'
    /// are (`RunningNorm::apply`).
    fn normalized(&self, pairs: &[Pair]) -> (Tensor, Tensor) {
        let (obs, actions) = self.of(pairs);
        match &self.norm {
            Some(norm) => (norm.apply(&obs), actions),
            None => (obs, actions),
        }
    }

    /// The observations and the actions of `pairs`, unnormalised: the
    /// environment's observation (`conditioned_env::observation_of`) and
    /// `DemonstrationSplit::action`, a minibatch at once.
    fn of(&self, pairs: &[Pair]) -> (Tensor, Tensor) {
        let from = Tensor::from_slice(&pairs.iter().map(|p| i64::from(p.from)).collect::<Vec<_>>());
        let to = Tensor::from_slice(&pairs.iter().map(|p| i64::from(p.to)).collect::<Vec<_>>());
        let (x_from, x_to) = (self.x.index_select(0, &from), self.x.index_select(0, &to));
        let difference = self.features.index_select(0, &from) - self.features.index_select(0, &to);
        let obs = Tensor::cat(&[difference, x_from.shallow_clone()], 1);
        let actions = ((x_to - x_from) / self.step_size).clamp(-1.0, 1.0);
        (obs, actions)
    }
}

impl Ppo {
    /// Fits the policy's mean to `demos.train` (observations normalised as
    /// the rollouts will be: the running norm first takes them in).
    pub fn clone_behaviour(
        &mut self,
        demos: &DemonstrationSplit,
        opts: CloneOptions,
    ) -> Result<CloneStats, RlError> {
        let mut rows = Rows::new(demos);
        if let Some(norm) = &mut self.obs_norm {
            for chunk in demos.train.chunks(CHUNK) {
                let obs = rows.of(chunk).0.to_kind(Kind::Double);
                let mean = Vec::<f64>::try_from(obs.mean_dim(0, false, Kind::Double)).expect("f64 tensor");
                let var = Vec::<f64>::try_from(obs.var_dim(0, false, false)).expect("f64 tensor");
                norm.update_moments(&mean, &var, chunk.len() as f64);
            }
            rows.norm = Some(norm.on_rows());
        }
        let mut stats = CloneStats {
            demonstrations: demos.train.len(),
            held_out_demonstrations: demos.held_out.len(),
            epochs: opts.epochs,
            learning_rate: opts.learning_rate,
            // (Target 0 is always fitted: a bank of one gives one demonstration.)
            loss_before: self.loss_over(&rows, &demos.train).unwrap_or_default(),
            held_out_loss_before: self.loss_over(&rows, &demos.held_out),
            ..Default::default()
        };
        // libtorch's Adam, one call a step where ours is some fifty ops (its
        // moments need no checkpoint: the fit ends before PPO's first update).
        let mut adam =
            nn::Adam { eps: crate::optim::EPS, ..Default::default() }.build(&self.vs, opts.learning_rate)?;
        let mut rng = ChaCha8Rng::seed_from_u64(self.config.seed);
        let mut order: Vec<usize> = (0..stats.demonstrations).collect();
        let bar = tgv_runtime::progress::bar(opts.epochs as u64, "epochs");
        bar.set_message("behaviour cloning");
        for epoch in 1..=opts.epochs {
            order.shuffle(&mut rng);
            for chunk in order.chunks(opts.batch_size.max(1)) {
                let pairs: Vec<Pair> = chunk.iter().map(|&i| demos.train[i]).collect();
                let (obs, actions) = rows.normalized(&pairs);
                // the mean's squared error to the demonstrated actions
                let loss = self.mean_loss(&obs, &actions);
                adam.backward_step(&loss);
            }
            bar.set_position(epoch as u64);
            tracing::info!(epoch, of = opts.epochs, "behaviour cloning");
        }
        bar.finish_and_clear();
        stats.loss = self.loss_over(&rows, &demos.train).unwrap_or_default();
        stats.held_out_loss = self.loss_over(&rows, &demos.held_out);
        let judged = if demos.held_out.is_empty() { &demos.train } else { &demos.held_out };
        stats.std = Some(self.fit_log_std(&rows, judged));
        Ok(stats)
    }

    /// Sets the log-std to the spread of the fitted mean's residuals, per
    /// action component (the Gaussian's maximum-likelihood fit given its
    /// mean), on held-out demonstrations where there are any: the fitted ones
    /// understate it. Rolls that sample then explore along what the view
    /// leaves uncertain, not all ten parameters alike (at most 1, a step). Returns
    /// the mean std.
    fn fit_log_std(&mut self, rows: &Rows, pairs: &[Pair]) -> f64 {
        tch::no_grad(|| {
            let mut squares = Tensor::zeros([self.act_dim as i64], (Kind::Double, tch::Device::Cpu));
            for chunk in pairs.chunks(CHUNK) {
                let (obs, actions) = rows.normalized(chunk);
                let residual = (self.policy.forward(&obs).0 - actions).to_kind(Kind::Double);
                squares += residual.pow_tensor_scalar(2).sum_dim_intlist(0, false, Kind::Double);
            }
            let variance = (squares / pairs.len().max(1) as f64).to_kind(Kind::Float);
            let log_std = (variance.clamp_min(MIN_STD * MIN_STD).log() * 0.5).clamp_max(0.0);
            self.policy.log_std.copy_(&log_std);
            self.policy.log_std.exp().mean(Kind::Float).double_value(&[])
        })
    }

    /// The mean's squared error over all of `pairs`, a chunk at a time; None for none.
    fn loss_over(&self, rows: &Rows, pairs: &[Pair]) -> Option<f64> {
        (!pairs.is_empty()).then(|| {
            let sum: f64 = pairs
                .chunks(CHUNK)
                .map(|chunk| {
                    let (obs, actions) = rows.normalized(chunk);
                    tch::no_grad(|| self.mean_loss(&obs, &actions).double_value(&[])) * chunk.len() as f64
                })
                .sum();
            sum / pairs.len() as f64
        })
    }

    fn mean_loss(&self, obs: &Tensor, actions: &Tensor) -> Tensor {
        (self.policy.forward(obs).0 - actions).pow_tensor_scalar(2).mean(Kind::Float)
    }
}
