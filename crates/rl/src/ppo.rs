//! Proximal Policy Optimization (Schulman et al. 2017) on libtorch, CPU.
//!
//! Reads top to bottom like CleanRL's single file: the hyperparameters (SB3's
//! names and defaults), the network (one shared trunk, a Gaussian policy head
//! with a state-independent log-std, a value head), the rollout, GAE(λ), the
//! named losses and the clipped update. `Ppo::learn` drives them and reports
//! each update to a callback. Adam and gradient clipping are in `rl::optim`,
//! observation normalisation in `rl::normalize`, checkpoints in `ppo/checkpoint.rs`,
//! behaviour cloning before the first rollout in `ppo/behaviour.rs`.

mod behaviour;
mod checkpoint;
mod policy;

use std::collections::BTreeMap;

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{nn, Device, Kind, Tensor};

use super::env::{Info, VecEnv};
use super::normalize::RunningNorm;
use super::optim::{clip_grad_norm, Adam};
pub use super::stats::UpdateStats;
use super::RlError;
pub use behaviour::CloneOptions;
use policy::Policy;

// ---------------------------------------------------------------------------
// Hyperparameters, with Stable-Baselines3's names and defaults.

/// How the learning rate changes over a call of [`Ppo::learn`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LrSchedule {
    /// The same rate throughout.
    #[default]
    Constant,
    /// Annealed linearly from the rate to 0 over the call's rollouts.
    Linear,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PpoConfig {
    /// Adam's step size.
    pub learning_rate: f64,
    pub lr_schedule: LrSchedule,
    /// Steps per environment per rollout.
    pub n_steps: usize,
    /// Transitions per minibatch of the update.
    pub batch_size: usize,
    /// Passes over the rollout per update.
    pub n_epochs: usize,
    /// Discount factor.
    pub gamma: f64,
    /// GAE's λ: 1 is the Monte-Carlo return, 0 the one-step TD error.
    pub gae_lambda: f64,
    /// The surrogate's clip ε: the ratio π/π_old is kept within 1 ± ε.
    pub clip_range: f64,
    /// Clip the value function's change too (SB3's `clip_range_vf`); None: no.
    pub clip_range_vf: Option<f64>,
    /// Normalise the advantages within each minibatch.
    pub normalize_advantage: bool,
    /// Weight of the entropy bonus in the loss.
    pub ent_coef: f64,
    /// Weight of the value loss in the loss.
    pub vf_coef: f64,
    /// Gradients are scaled so that their global L2 norm is at most this.
    pub max_grad_norm: f64,
    /// Stop an update's epochs early when the approximate KL exceeds 1.5 × this.
    pub target_kl: Option<f64>,
    /// Normalise observations with running mean and variance (SB3's VecNormalize).
    pub normalize_observations: bool,
    /// Hidden layer sizes (tanh) of the policy's and the value's networks
    /// (SB3's `net_arch=[64, 64]`: two networks of these sizes).
    pub net_arch: Vec<i64>,
    /// One trunk of `net_arch` for both heads instead (the paper's "shared"
    /// network; SB3's PPO has two). A checkpoint written before this option
    /// had a shared trunk, so a missing key reads as true.
    #[serde(default = "PpoConfig::shared_before_the_option")]
    pub shared_trunk: bool,
    /// The policy's initial log standard deviation, every action component.
    pub log_std_init: f64,
    /// Seeds the weights, the action noise and the minibatch order.
    pub seed: u64,
}

impl PpoConfig {
    fn shared_before_the_option() -> bool {
        true
    }
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            learning_rate: 3e-4,
            lr_schedule: LrSchedule::Constant,
            n_steps: 2048,
            batch_size: 64,
            n_epochs: 10,
            gamma: 0.99,
            gae_lambda: 0.95,
            clip_range: 0.2,
            clip_range_vf: None,
            normalize_advantage: true,
            ent_coef: 0.0,
            vf_coef: 0.5,
            max_grad_norm: 0.5,
            target_kl: None,
            normalize_observations: false,
            net_arch: vec![64, 64],
            shared_trunk: false,
            log_std_init: 0.0,
            seed: 0,
        }
    }
}

// ---------------------------------------------------------------------------
// The rollout: n_steps × n_envs transitions, then GAE(λ).

/// One rollout, flattened step-major (index = step · n_envs + env).
pub struct Rollout {
    pub obs: Vec<f32>,
    pub actions: Vec<f32>,
    pub log_probs: Vec<f32>,
    pub values: Vec<f32>,
    pub rewards: Vec<f32>,
    /// 1 where the episode ended at this step (terminated or truncated).
    pub dones: Vec<f32>,
    pub advantages: Vec<f32>,
    pub returns: Vec<f32>,
}

/// Generalised advantage estimation over a step-major rollout.
pub fn gae(
    rewards: &[f32],
    values: &[f32],
    dones: &[f32],
    last_values: &[f32],
    gamma: f64,
    lambda: f64,
) -> (Vec<f32>, Vec<f32>) {
    let n_envs = last_values.len();
    let steps = rewards.len() / n_envs;
    let mut adv = vec![0f32; rewards.len()];
    for (e, &last_value) in last_values.iter().enumerate() {
        let mut running = 0f64;
        for t in (0..steps).rev() {
            let i = t * n_envs + e;
            let next_value = if t + 1 < steps { values[i + n_envs] } else { last_value } as f64;
            let live = 1.0 - dones[i] as f64;
            let delta = rewards[i] as f64 + gamma * next_value * live - values[i] as f64;
            running = delta + gamma * lambda * live * running;
            adv[i] = running as f32;
        }
    }
    let returns = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, returns)
}

/// A rollout's tensors, or a minibatch of them.
struct Minibatch {
    obs: Tensor,
    actions: Tensor,
    old_log_probs: Tensor,
    old_values: Tensor,
    advantages: Tensor,
    returns: Tensor,
    len: usize,
}

impl Minibatch {
    fn select(&self, rows: &[i64]) -> Self {
        let idx = Tensor::from_slice(rows);
        let pick = |t: &Tensor| t.index_select(0, &idx);
        Self {
            obs: pick(&self.obs),
            actions: pick(&self.actions),
            old_log_probs: pick(&self.old_log_probs),
            old_values: pick(&self.old_values),
            advantages: pick(&self.advantages),
            returns: pick(&self.returns),
            len: rows.len(),
        }
    }
}

/// One minibatch's losses: the tensors for the gradient, the diagnostics as numbers.
struct Losses {
    policy: Tensor,
    value: Tensor,
    entropy: Tensor,
    approx_kl: f64,
    clip_fraction: f64,
}

// ---------------------------------------------------------------------------
// The agent.

pub struct Ppo {
    pub config: PpoConfig,
    vs: nn::VarStore,
    policy: Policy,
    adam: Adam,
    pub obs_norm: Option<RunningNorm>,
    obs_dim: usize,
    act_dim: usize,
    /// Environment steps taken so far, over all runs resumed from this agent.
    pub total_steps: u64,
    pub updates: usize,
}

/// Called after each update; returning false stops learning (Ctrl-C, say).
pub type Callback<'a> = dyn FnMut(&Ppo, &UpdateStats, &[Vec<(Info, f64)>]) -> Result<bool, RlError> + 'a;

/// The streams of [`Ppo::update_rng`].
const MINIBATCH_STREAM: u64 = 0;
const NOISE_STREAM: u64 = 1;

impl Ppo {
    pub fn new(obs_dim: usize, act_dim: usize, config: PpoConfig) -> Self {
        // libtorch's generator is global: agents built on several threads at
        // once (tests do) would take each other's numbers without the lock.
        static INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());
        let guard = INIT.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        tch::manual_seed(config.seed as i64);
        let vs = nn::VarStore::new(Device::Cpu);
        let policy = Policy::new(&vs.root(), obs_dim as i64, act_dim as i64, &config);
        drop(guard);
        let adam = Adam::new(&vs.trainable_variables(), config.learning_rate);
        let obs_norm = config.normalize_observations.then(|| RunningNorm::new(obs_dim));
        Self { config, vs, policy, adam, obs_norm, obs_dim, act_dim, total_steps: 0, updates: 0 }
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    pub fn learning_rate(&self) -> f64 {
        self.adam.lr
    }

    /// Centres a new policy's action mean on `action` (the mean head's bias;
    /// its weights start near zero): the twin's search starts at the scene's
    /// default parameters, not at the middle of every range.
    pub fn start_policy_at(&mut self, action: &[f64]) {
        assert_eq!(action.len(), self.act_dim, "one value per action component");
        let bias = Tensor::from_slice(&action.iter().map(|&a| a as f32).collect::<Vec<_>>());
        tch::no_grad(|| {
            let mut b = self.policy.mean.bs.as_ref().expect("the mean head has a bias").shallow_clone();
            b.copy_(&bias);
        });
    }

    /// Moves the policy's mean at observation `obs` onto `action` (the mean
    /// head's bias shifts; the learned dependence on the observation stays):
    /// a stage resumed in another scene sees other observations, and would
    /// otherwise start wherever they move the mean.
    pub fn centre_policy_at(&mut self, obs: &[f32], action: &[f64]) {
        assert_eq!(action.len(), self.act_dim, "one value per action component");
        let mean = self.predict(std::slice::from_ref(&obs.to_vec())).remove(0);
        let shift: Vec<f32> = action.iter().zip(&mean).map(|(&a, &m)| a as f32 - m).collect();
        tch::no_grad(|| {
            let mut b = self.policy.mean.bs.as_ref().expect("the mean head has a bias").shallow_clone();
            let _ = b.g_add_(&Tensor::from_slice(&shift));
        });
    }

    /// The generator of this update's `stream`: it depends only on (seed,
    /// update number), so a resumed agent draws what an uninterrupted one would.
    fn update_rng(&self, stream: u64) -> ChaCha8Rng {
        let mut rng = ChaCha8Rng::seed_from_u64(
            self.config.seed.wrapping_mul(0x9E37_79B9).wrapping_add(self.updates as u64),
        );
        rng.set_stream(stream);
        rng
    }

    /// Sets Adam's learning rate (transfer learning anneals it to 1e-4).
    pub fn set_learning_rate(&mut self, lr: f64) {
        self.adam.lr = lr;
        self.config.learning_rate = lr;
    }

    /// Sets the policy's standard deviation, every action component: a
    /// stage that refines what an earlier one found explores closer to it.
    pub fn set_std(&mut self, std: f64) {
        tch::no_grad(|| {
            let _ = self.policy.log_std.shallow_clone().fill_(std.ln());
        });
    }

    /// Sets how the rate changes over each call of [`Ppo::learn`] (a stage).
    pub fn set_lr_schedule(&mut self, schedule: LrSchedule) {
        self.config.lr_schedule = schedule;
    }

    fn normalized(&self, obs: &[Vec<f32>]) -> Tensor {
        let flat: Vec<f32> = match &self.obs_norm {
            Some(norm) => obs.iter().flat_map(|o| norm.apply(o)).collect(),
            None => obs.iter().flatten().copied().collect(),
        };
        Tensor::from_slice(&flat).view([obs.len() as i64, self.obs_dim as i64])
    }

    /// The deterministic action (the policy's mean) for observations.
    pub fn predict(&self, obs: &[Vec<f32>]) -> Vec<Vec<f32>> {
        self.action_rows(&tch::no_grad(|| self.policy.forward(&self.normalized(obs)).0))
    }

    /// Actions drawn from the policy's Gaussian at observations `obs` (as the
    /// rollout draws them), from the caller's generator.
    pub fn sample(&self, obs: &[Vec<f32>], noise: &mut ChaCha8Rng) -> Vec<Vec<f32>> {
        self.action_rows(&self.sample_actions(&self.normalized(obs), noise).0)
    }

    /// A batch of actions, one row per environment.
    fn action_rows(&self, actions: &Tensor) -> Vec<Vec<f32>> {
        let flat = Vec::<f32>::try_from(actions.flatten(0, -1)).expect("f32 tensor");
        flat.chunks(self.act_dim).map(<[f32]>::to_vec).collect()
    }

    /// Actions drawn from the policy at (normalised) observations `obs_t`,
    /// with their log-probabilities and the value estimates.
    fn sample_actions(&self, obs_t: &Tensor, noise: &mut ChaCha8Rng) -> (Tensor, Tensor, Tensor) {
        let n_envs = obs_t.size()[0];
        let z: Vec<f32> = (0..n_envs as usize * self.act_dim)
            .map(|_| noise.sample::<f32, _>(rand_distr::StandardNormal))
            .collect();
        let z = Tensor::from_slice(&z).view([n_envs, self.act_dim as i64]);
        tch::no_grad(|| {
            let (mean, value) = self.policy.forward(obs_t);
            let actions = &mean + self.policy.log_std.exp() * z;
            let (log_prob, _) = self.policy.log_prob_entropy(&mean, &actions);
            (actions, log_prob, value)
        })
    }

    /// Collects one rollout of `n_steps` per environment, starting from `obs`.
    fn collect_rollout(
        &mut self,
        env: &mut dyn VecEnv,
        obs: &mut Vec<Vec<f32>>,
        episode_returns: &mut [f64],
        finished: &mut Vec<f64>,
        infos: &mut Vec<Vec<(Info, f64)>>,
    ) -> Result<Rollout, RlError> {
        let (n_envs, steps) = (env.num_envs(), self.config.n_steps);
        // The action noise, likewise, follows (seed, update number), from the
        // agent's own generator.
        let mut noise = self.update_rng(NOISE_STREAM);
        let space = env.action_space();
        let mut r = Rollout {
            obs: Vec::with_capacity(steps * n_envs * self.obs_dim),
            actions: Vec::with_capacity(steps * n_envs * self.act_dim),
            log_probs: Vec::new(),
            values: Vec::new(),
            rewards: Vec::new(),
            dones: Vec::new(),
            advantages: Vec::new(),
            returns: Vec::new(),
        };
        for _ in 0..steps {
            if let Some(norm) = &mut self.obs_norm {
                norm.update(obs);
            }
            let obs_t = self.normalized(obs);
            let (actions, log_prob, value) = self.sample_actions(&obs_t, &mut noise);
            let flat = Vec::<f32>::try_from(actions.flatten(0, -1)).expect("f32");
            // The env sees actions clipped to its box; the buffer keeps the sample.
            let to_env: Vec<Vec<f32>> = flat
                .chunks(self.act_dim)
                .map(|a| a.iter().enumerate().map(|(k, x)| x.clamp(space.low[k], space.high[k])).collect())
                .collect();
            let results = env.step(&to_env)?;
            let mut values = Vec::<f32>::try_from(value).expect("f32");
            r.obs.extend(Vec::<f32>::try_from(obs_t.flatten(0, -1)).expect("f32"));
            r.actions.extend(flat);
            r.log_probs.extend(Vec::<f32>::try_from(log_prob).expect("f32"));
            let mut step_infos = Vec::with_capacity(n_envs);
            for (e, s) in results.iter().enumerate() {
                let mut reward = s.reward;
                episode_returns[e] += s.reward;
                // A truncated episode did not end in the MDP: bootstrap its
                // value into the last reward, as SB3 does.
                if s.truncated && !s.terminated {
                    if let Some(final_obs) = &s.final_obs {
                        let v = tch::no_grad(|| {
                            self.policy.forward(&self.normalized(std::slice::from_ref(final_obs))).1
                        });
                        reward += self.config.gamma * v.double_value(&[0]);
                    }
                }
                r.rewards.push(reward as f32);
                r.dones.push(if s.terminated || s.truncated { 1.0 } else { 0.0 });
                if s.terminated || s.truncated {
                    finished.push(episode_returns[e]);
                    episode_returns[e] = 0.0;
                }
                step_infos.push((s.info.clone(), s.reward));
            }
            infos.push(step_infos);
            r.values.append(&mut values);
            *obs = results.into_iter().map(|s| s.obs).collect();
        }
        let last_values = tch::no_grad(|| self.policy.forward(&self.normalized(obs)).1);
        let last_values = Vec::<f32>::try_from(last_values).expect("f32");
        let (advantages, returns) =
            gae(&r.rewards, &r.values, &r.dones, &last_values, self.config.gamma, self.config.gae_lambda);
        r.advantages = advantages;
        r.returns = returns;
        self.total_steps += (steps * n_envs) as u64;
        Ok(r)
    }

    /// PPO's losses on one minibatch (the paper's Eq. 7 and CleanRL's names).
    fn losses(&self, mb: &Minibatch) -> Losses {
        let (mean, value) = self.policy.forward(&mb.obs);
        let (log_prob, entropy) = self.policy.log_prob_entropy(&mean, &mb.actions);
        let log_ratio = &log_prob - &mb.old_log_probs;
        let ratio = log_ratio.exp();
        let mut adv = mb.advantages.shallow_clone();
        if self.config.normalize_advantage && mb.len > 1 {
            adv = (&adv - adv.mean(Kind::Float)) / (adv.std(true) + 1e-8);
        }
        let clip = self.config.clip_range;
        // policy loss: the clipped surrogate, as a loss to minimise
        let policy =
            (-&adv * &ratio).max_other(&(-&adv * ratio.clamp(1.0 - clip, 1.0 + clip))).mean(Kind::Float);
        // value loss: squared error to the GAE returns, optionally clipped around the old values
        let value_pred = match self.config.clip_range_vf {
            Some(c) => &mb.old_values + (&value - &mb.old_values).clamp(-c, c),
            None => value,
        };
        let value = (&mb.returns - &value_pred).pow_tensor_scalar(2).mean(Kind::Float);
        // entropy bonus
        let entropy = entropy.mean(Kind::Float);
        let (approx_kl, clip_fraction) = tch::no_grad(|| {
            (
                ((&ratio - 1.0) - &log_ratio).mean(Kind::Float).double_value(&[]),
                (&ratio - 1.0).abs().gt(clip).to_kind(Kind::Float).mean(Kind::Float).double_value(&[]),
            )
        });
        Losses { policy, value, entropy, approx_kl, clip_fraction }
    }

    /// The clipped-surrogate update: `n_epochs` passes of shuffled minibatches.
    pub fn update(&mut self, r: &Rollout) -> UpdateStats {
        let n = r.rewards.len();
        let data = Minibatch {
            obs: Tensor::from_slice(&r.obs).view([n as i64, self.obs_dim as i64]),
            actions: Tensor::from_slice(&r.actions).view([n as i64, self.act_dim as i64]),
            old_log_probs: Tensor::from_slice(&r.log_probs),
            old_values: Tensor::from_slice(&r.values),
            advantages: Tensor::from_slice(&r.advantages),
            returns: Tensor::from_slice(&r.returns),
            len: n,
        };
        let params = self.vs.trainable_variables();
        let mut indices: Vec<i64> = (0..n as i64).collect();
        // Minibatch order depends only on (seed, update number): a resumed
        // agent shuffles exactly as the uninterrupted one would have.
        let mut rng = self.update_rng(MINIBATCH_STREAM);
        let mut sums = [0.0; 5];
        let mut batches = 0.0;
        'epochs: for _ in 0..self.config.n_epochs {
            indices.shuffle(&mut rng);
            for chunk in indices.chunks(self.config.batch_size.max(1)) {
                let l = self.losses(&data.select(chunk));
                let loss = &l.policy - self.config.ent_coef * &l.entropy + self.config.vf_coef * &l.value;
                let values = [&l.policy, &l.value, &l.entropy].map(|t| t.double_value(&[]));
                for (sum, v) in sums.iter_mut().zip(values.into_iter().chain([l.approx_kl, l.clip_fraction]))
                {
                    *sum += v;
                }
                batches += 1.0;
                // As SB3: a minibatch whose policy has already moved too far
                // (measured before its step) ends the update without a step.
                if self.config.target_kl.is_some_and(|t| l.approx_kl > 1.5 * t) {
                    break 'epochs;
                }
                for p in &params {
                    let mut g = p.grad();
                    if g.defined() {
                        let _ = g.zero_();
                    }
                }
                loss.backward();
                clip_grad_norm(&params, self.config.max_grad_norm);
                self.adam.step(&params);
            }
        }
        let var_ret = data.returns.var(true).double_value(&[]);
        let explained_variance = if var_ret > 0.0 {
            1.0 - (&data.returns - &data.old_values).var(true).double_value(&[]) / var_ret
        } else {
            f64::NAN
        };
        self.updates += 1;
        let [policy_loss, value_loss, entropy, approx_kl, clip_fraction] = sums.map(|s| s / batches);
        let entropy_loss = -entropy;
        UpdateStats {
            update: self.updates,
            total_steps: self.total_steps,
            learning_rate: self.adam.lr,
            policy_loss,
            value_loss,
            entropy_loss,
            approx_kl,
            clip_fraction,
            explained_variance,
            std: self.policy.log_std.exp().mean(Kind::Float).double_value(&[]),
            ..Default::default()
        }
    }

    /// Trains for `steps` more environment steps (rounded up to whole rollouts).
    pub fn learn(
        &mut self,
        env: &mut dyn VecEnv,
        steps: u64,
        callback: &mut Callback<'_>,
    ) -> Result<(), RlError> {
        if env.observation_space().shape() != self.obs_dim || env.action_space().shape() != self.act_dim {
            return Err(RlError::Env(format!(
                "the environment's spaces ({} → {}) do not match the agent's ({} → {})",
                env.observation_space().shape(),
                env.action_space().shape(),
                self.obs_dim,
                self.act_dim
            )));
        }
        let per_rollout = (self.config.n_steps * env.num_envs()) as u64;
        let rollouts = steps.div_ceil(per_rollout).max(1);
        let base_lr = self.config.learning_rate;
        let mut obs = env.reset(Some(self.config.seed + self.updates as u64))?;
        let mut episode_returns = vec![0.0; env.num_envs()];
        for k in 0..rollouts {
            if self.config.lr_schedule == LrSchedule::Linear {
                self.adam.lr = base_lr * (1.0 - k as f64 / rollouts as f64);
            }
            let started = std::time::Instant::now();
            let (mut finished, mut infos) = (Vec::new(), Vec::new());
            let rollout =
                self.collect_rollout(env, &mut obs, &mut episode_returns, &mut finished, &mut infos)?;
            let rollout_seconds = started.elapsed().as_secs_f64();
            let update_started = std::time::Instant::now();
            let mut stats = self.update(&rollout);
            stats.update_seconds = update_started.elapsed().as_secs_f64();
            stats.rollout_seconds = rollout_seconds;
            stats.steps_per_second = per_rollout as f64 / started.elapsed().as_secs_f64();
            stats.episodes = finished.len();
            stats.mean_episode_reward = if finished.is_empty() {
                f64::NAN
            } else {
                finished.iter().sum::<f64>() / finished.len() as f64
            };
            let mut sums: BTreeMap<String, (f64, usize)> = BTreeMap::new();
            for (info, _) in infos.iter().flatten() {
                for (k, v) in info {
                    let e = sums.entry(k.clone()).or_default();
                    e.0 += v;
                    e.1 += 1;
                }
            }
            stats.info_means = sums.into_iter().map(|(k, (s, c))| (k, s / c as f64)).collect();
            if !callback(self, &stats, &infos)? {
                break;
            }
        }
        self.config.learning_rate = base_lr;
        Ok(())
    }
}

#[cfg(test)]
mod tests;
