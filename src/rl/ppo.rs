//! Proximal Policy Optimization (Schulman et al. 2017) on libtorch, CPU.
//!
//! Reads top to bottom like CleanRL's single file: the hyperparameters (SB3's
//! names and defaults), the network (one shared trunk, a Gaussian policy head
//! with a state-independent log-std, a value head), Adam (our own, so that
//! its moments go into checkpoints), the rollout, GAE(λ), and the clipped
//! update. `Ppo::learn` drives them and reports each update to a callback.

use std::collections::BTreeMap;
use std::path::Path;

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::{nn, nn::Module, Device, Kind, Tensor};

use super::env::{Info, VecEnv};
use super::RlError;

// ---------------------------------------------------------------------------
// Hyperparameters, with Stable-Baselines3's names and defaults.

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PpoConfig {
    pub learning_rate: f64,
    /// `constant` or `linear` (annealed to 0 over the run's steps).
    pub lr_schedule: String,
    /// Steps per environment per rollout.
    pub n_steps: usize,
    pub batch_size: usize,
    pub n_epochs: usize,
    pub gamma: f64,
    pub gae_lambda: f64,
    pub clip_range: f64,
    /// Clip the value function's change too (SB3's `clip_range_vf`); None: no.
    pub clip_range_vf: Option<f64>,
    pub normalize_advantage: bool,
    pub ent_coef: f64,
    pub vf_coef: f64,
    pub max_grad_norm: f64,
    /// Stop an update's epochs early when the approximate KL exceeds this.
    pub target_kl: Option<f64>,
    /// Normalise observations with running mean and variance (SB3's VecNormalize).
    pub normalize_observations: bool,
    /// Hidden layer sizes of the shared trunk (tanh).
    pub net_arch: Vec<i64>,
    pub log_std_init: f64,
    pub seed: u64,
}

impl Default for PpoConfig {
    fn default() -> Self {
        Self {
            learning_rate: 3e-4,
            lr_schedule: "constant".into(),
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
            log_std_init: 0.0,
            seed: 0,
        }
    }
}

// ---------------------------------------------------------------------------
// The network: shared trunk → policy mean and value; log-std is a parameter.

struct Policy {
    trunk: nn::Sequential,
    mean: nn::Linear,
    value: nn::Linear,
    log_std: Tensor,
}

fn orthogonal(gain: f64) -> nn::LinearConfig {
    nn::LinearConfig {
        ws_init: nn::Init::Orthogonal { gain },
        bs_init: Some(nn::Init::Const(0.0)),
        bias: true,
    }
}

impl Policy {
    fn new(vs: &nn::Path, obs_dim: i64, act_dim: i64, cfg: &PpoConfig) -> Self {
        // SB3's orthogonal init: √2 on the trunk, 0.01 on the policy head, 1 on the value head.
        let mut trunk = nn::seq();
        let mut width = obs_dim;
        for (i, &h) in cfg.net_arch.iter().enumerate() {
            trunk = trunk
                .add(nn::linear(vs / format!("trunk{i}"), width, h, orthogonal(2f64.sqrt())))
                .add_fn(|x| x.tanh());
            width = h;
        }
        Self {
            trunk,
            mean: nn::linear(vs / "mean", width, act_dim, orthogonal(0.01)),
            value: nn::linear(vs / "value", width, 1, orthogonal(1.0)),
            log_std: vs.var("log_std", &[act_dim], nn::Init::Const(cfg.log_std_init)),
        }
    }

    /// (action mean, value) for a batch of observations.
    fn forward(&self, obs: &Tensor) -> (Tensor, Tensor) {
        let h = self.trunk.forward(obs);
        (self.mean.forward(&h), self.value.forward(&h).squeeze_dim(-1))
    }

    /// log π(a|s) summed over action components, and the entropy, for `mean`.
    fn log_prob_entropy(&self, mean: &Tensor, actions: &Tensor) -> (Tensor, Tensor) {
        let std = self.log_std.exp();
        let z = (actions - mean) / &std;
        let log_prob =
            (z.pow_tensor_scalar(2) * -0.5 - &self.log_std - 0.5 * (2.0 * std::f64::consts::PI).ln())
                .sum_dim_intlist(-1, false, Kind::Float);
        let entropy = (&self.log_std + 0.5 + 0.5 * (2.0 * std::f64::consts::PI).ln()).sum(Kind::Float);
        (log_prob, entropy.expand([mean.size()[0]], false))
    }
}

// ---------------------------------------------------------------------------
// Adam, with its moments kept as tensors so that checkpoints carry them.

struct Adam {
    lr: f64,
    betas: (f64, f64),
    eps: f64,
    step: i64,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
}

impl Adam {
    fn new(params: &[Tensor], lr: f64) -> Self {
        let zeros = |p: &Tensor| p.zeros_like();
        Self {
            lr,
            betas: (0.9, 0.999),
            eps: 1e-8,
            step: 0,
            m: params.iter().map(zeros).collect(),
            v: params.iter().map(zeros).collect(),
        }
    }

    fn step(&mut self, params: &[Tensor]) {
        self.step += 1;
        let (b1, b2) = self.betas;
        let (c1, c2) = (1.0 - b1.powi(self.step as i32), 1.0 - b2.powi(self.step as i32));
        tch::no_grad(|| {
            for ((p, m), v) in params.iter().zip(&mut self.m).zip(&mut self.v) {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let _ = m.g_mul_scalar_(b1).g_add_(&(&g * (1.0 - b1)));
                let _ = v.g_mul_scalar_(b2).g_add_(&(&g * &g * (1.0 - b2)));
                let update = (&*m / c1) / ((&*v / c2).sqrt() + self.eps) * self.lr;
                let mut p = p.shallow_clone();
                let _ = p.g_sub_(&update);
            }
        });
    }
}

/// Scales all gradients so that their global L2 norm is at most `max_norm`.
fn clip_grad_norm(params: &[Tensor], max_norm: f64) {
    let total: f64 = params
        .iter()
        .map(|p| p.grad())
        .filter(|g| g.defined())
        .map(|g| g.pow_tensor_scalar(2).sum(Kind::Double).double_value(&[]))
        .sum::<f64>()
        .sqrt();
    if total > max_norm {
        tch::no_grad(|| {
            for p in params {
                let mut g = p.grad();
                if g.defined() {
                    let _ = g.g_mul_scalar_(max_norm / (total + 1e-6));
                }
            }
        });
    }
}

// ---------------------------------------------------------------------------
// Running observation statistics (SB3's VecNormalize, observations only).

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunningNorm {
    pub mean: Vec<f64>,
    pub var: Vec<f64>,
    pub count: f64,
}

impl RunningNorm {
    fn new(dim: usize) -> Self {
        Self { mean: vec![0.0; dim], var: vec![1.0; dim], count: 1e-4 }
    }

    fn update(&mut self, batch: &[Vec<f32>]) {
        let n = batch.len() as f64;
        for i in 0..self.mean.len() {
            let bm = batch.iter().map(|o| o[i] as f64).sum::<f64>() / n;
            let bv = batch.iter().map(|o| (o[i] as f64 - bm).powi(2)).sum::<f64>() / n;
            let delta = bm - self.mean[i];
            let total = self.count + n;
            self.mean[i] += delta * n / total;
            self.var[i] =
                (self.var[i] * self.count + bv * n + delta * delta * self.count * n / total) / total;
        }
        self.count += n;
    }

    fn apply(&self, obs: &[f32]) -> Vec<f32> {
        obs.iter()
            .enumerate()
            .map(|(i, &o)| {
                (((o as f64 - self.mean[i]) / (self.var[i] + 1e-8).sqrt()).clamp(-10.0, 10.0)) as f32
            })
            .collect()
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
    for e in 0..n_envs {
        let mut running = 0f64;
        for t in (0..steps).rev() {
            let i = t * n_envs + e;
            let next_value = if t + 1 < steps { values[i + n_envs] } else { last_values[e] } as f64;
            let live = 1.0 - dones[i] as f64;
            let delta = rewards[i] as f64 + gamma * next_value * live - values[i] as f64;
            running = delta + gamma * lambda * live * running;
            adv[i] = running as f32;
        }
    }
    let returns = adv.iter().zip(values).map(|(a, v)| a + v).collect();
    (adv, returns)
}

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

    fn normalized(&self, obs: &[Vec<f32>]) -> Tensor {
        let flat: Vec<f32> = match &self.obs_norm {
            Some(norm) => obs.iter().flat_map(|o| norm.apply(o)).collect(),
            None => obs.iter().flatten().copied().collect(),
        };
        Tensor::from_slice(&flat).view([obs.len() as i64, self.obs_dim as i64])
    }

    /// The deterministic action (the policy's mean) for observations.
    pub fn predict(&self, obs: &[Vec<f32>]) -> Vec<Vec<f32>> {
        let mean = tch::no_grad(|| self.policy.forward(&self.normalized(obs)).0);
        let flat = Vec::<f32>::try_from(mean.flatten(0, -1)).expect("f32 tensor");
        flat.chunks(self.act_dim).map(<[f32]>::to_vec).collect()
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
            let z: Vec<f32> = (0..n_envs * self.act_dim)
                .map(|_| noise.sample::<f32, _>(rand_distr::StandardNormal))
                .collect();
            let z = Tensor::from_slice(&z).view([n_envs as i64, self.act_dim as i64]);
            let (actions, log_prob, value) = tch::no_grad(|| {
                let (mean, value) = self.policy.forward(&obs_t);
                let actions = &mean + self.policy.log_std.exp() * z;
                let (log_prob, _) = self.policy.log_prob_entropy(&mean, &actions);
                (actions, log_prob, value)
            });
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

    /// The clipped-surrogate update: `n_epochs` passes of shuffled minibatches.
    pub fn update(&mut self, r: &Rollout) -> UpdateStats {
        let n = r.rewards.len();
        let obs = Tensor::from_slice(&r.obs).view([n as i64, self.obs_dim as i64]);
        let actions = Tensor::from_slice(&r.actions).view([n as i64, self.act_dim as i64]);
        let old_log_probs = Tensor::from_slice(&r.log_probs);
        let old_values = Tensor::from_slice(&r.values);
        let advantages = Tensor::from_slice(&r.advantages);
        let returns = Tensor::from_slice(&r.returns);
        let params = self.vs.trainable_variables();
        let clip = self.config.clip_range;
        let mut indices: Vec<i64> = (0..n as i64).collect();
        // Minibatch order depends only on (seed, update number): a resumed
        // agent shuffles exactly as the uninterrupted one would have.
        let mut rng = self.update_rng(MINIBATCH_STREAM);
        let (mut pg_sum, mut v_sum, mut ent_sum, mut kl_sum, mut clip_sum, mut batches) =
            (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        'epochs: for _ in 0..self.config.n_epochs {
            indices.shuffle(&mut rng);
            for chunk in indices.chunks(self.config.batch_size.max(1)) {
                let idx = Tensor::from_slice(chunk);
                let (mean, value) = self.policy.forward(&obs.index_select(0, &idx));
                let (log_prob, entropy) = self.policy.log_prob_entropy(&mean, &actions.index_select(0, &idx));
                let log_ratio = &log_prob - old_log_probs.index_select(0, &idx);
                let ratio = log_ratio.exp();
                let mut adv = advantages.index_select(0, &idx);
                if self.config.normalize_advantage && chunk.len() > 1 {
                    adv = (&adv - adv.mean(Kind::Float)) / (adv.std(true) + 1e-8);
                }
                let pg_loss = (-&adv * &ratio)
                    .max_other(&(-&adv * ratio.clamp(1.0 - clip, 1.0 + clip)))
                    .mean(Kind::Float);
                let ret = returns.index_select(0, &idx);
                let value_pred = match self.config.clip_range_vf {
                    Some(c) => {
                        let old = old_values.index_select(0, &idx);
                        &old + (&value - &old).clamp(-c, c)
                    }
                    None => value,
                };
                let v_loss = (&ret - &value_pred).pow_tensor_scalar(2).mean(Kind::Float);
                let ent = entropy.mean(Kind::Float);
                let loss = &pg_loss - self.config.ent_coef * &ent + self.config.vf_coef * &v_loss;
                for p in &params {
                    let mut g = p.grad();
                    if g.defined() {
                        let _ = g.zero_();
                    }
                }
                loss.backward();
                clip_grad_norm(&params, self.config.max_grad_norm);
                self.adam.step(&params);
                let approx_kl =
                    tch::no_grad(|| ((&ratio - 1.0) - &log_ratio).mean(Kind::Float).double_value(&[]));
                pg_sum += pg_loss.double_value(&[]);
                v_sum += v_loss.double_value(&[]);
                ent_sum += ent.double_value(&[]);
                kl_sum += approx_kl;
                clip_sum += tch::no_grad(|| {
                    (&ratio - 1.0).abs().gt(clip).to_kind(Kind::Float).mean(Kind::Float).double_value(&[])
                });
                batches += 1.0;
                if self.config.target_kl.is_some_and(|t| approx_kl > 1.5 * t) {
                    break 'epochs;
                }
            }
        }
        let var_ret = returns.var(true).double_value(&[]);
        let explained_variance = if var_ret > 0.0 {
            1.0 - (&returns - &old_values).var(true).double_value(&[]) / var_ret
        } else {
            f64::NAN
        };
        self.updates += 1;
        UpdateStats {
            update: self.updates,
            total_steps: self.total_steps,
            learning_rate: self.adam.lr,
            policy_loss: pg_sum / batches,
            value_loss: v_sum / batches,
            entropy: ent_sum / batches,
            approx_kl: kl_sum / batches,
            clip_fraction: clip_sum / batches,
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
            if self.config.lr_schedule == "linear" {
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

    // -----------------------------------------------------------------------
    // Checkpoints: weights and Adam's moments as safetensors, the rest as JSON.

    fn named_tensors(&self) -> Vec<(String, Tensor)> {
        let mut named: Vec<(String, Tensor)> =
            self.vs.variables().into_iter().map(|(k, v)| (format!("param.{k}"), v)).collect();
        named.sort_by(|a, b| a.0.cmp(&b.0));
        let order: Vec<String> = self.param_names();
        for (i, name) in order.iter().enumerate() {
            named.push((format!("adam.m.{name}"), self.adam.m[i].shallow_clone()));
            named.push((format!("adam.v.{name}"), self.adam.v[i].shallow_clone()));
        }
        named
    }

    /// Names of the trainable variables in `trainable_variables()` order.
    fn param_names(&self) -> Vec<String> {
        let vars = self.vs.variables();
        let trainable = self.vs.trainable_variables();
        trainable
            .iter()
            .map(|t| {
                vars.iter()
                    .find(|(_, v)| v.data_ptr() == t.data_ptr())
                    .map(|(k, _)| k.clone())
                    .expect("every trainable variable is named")
            })
            .collect()
    }

    /// Writes `weights.safetensors` and `agent.json` into `dir` (which the
    /// caller creates and later renames into place).
    pub fn save(&self, dir: &Path) -> Result<(), RlError> {
        Tensor::write_safetensors(&self.named_tensors(), dir.join("weights.safetensors"))?;
        let meta = AgentMeta {
            config: self.config.clone(),
            obs_dim: self.obs_dim,
            act_dim: self.act_dim,
            total_steps: self.total_steps,
            updates: self.updates,
            adam_step: self.adam.step,
            learning_rate: self.adam.lr,
            obs_norm: self.obs_norm.clone(),
        };
        let json = serde_json::to_string_pretty(&meta).map_err(|e| RlError::Env(e.to_string()))?;
        std::fs::write(dir.join("agent.json"), json)?;
        Ok(())
    }

    /// Restores an agent saved by `save`.
    pub fn load(dir: &Path) -> Result<Self, RlError> {
        let bad = |message: String| RlError::Checkpoint { path: dir.to_owned(), message };
        let text =
            std::fs::read_to_string(dir.join("agent.json")).map_err(|e| bad(format!("agent.json: {e}")))?;
        let meta: AgentMeta = serde_json::from_str(&text).map_err(|e| bad(format!("agent.json: {e}")))?;
        let mut agent = Self::new(meta.obs_dim, meta.act_dim, meta.config.clone());
        let tensors = Tensor::read_safetensors(dir.join("weights.safetensors"))
            .map_err(|e| bad(format!("weights.safetensors: {e}")))?;
        let tensors: BTreeMap<String, Tensor> = tensors.into_iter().collect();
        let names = agent.param_names();
        let mut vars = agent.vs.variables();
        tch::no_grad(|| -> Result<(), RlError> {
            for (name, var) in vars.iter_mut() {
                let t = tensors
                    .get(&format!("param.{name}"))
                    .ok_or_else(|| bad(format!("missing weight '{name}'")))?;
                if t.size() != var.size() {
                    return Err(bad(format!(
                        "weight '{name}' has shape {:?}, the agent {:?}",
                        t.size(),
                        var.size()
                    )));
                }
                var.copy_(t);
            }
            for (i, name) in names.iter().enumerate() {
                for (which, store) in [("m", &mut agent.adam.m), ("v", &mut agent.adam.v)] {
                    let t = tensors
                        .get(&format!("adam.{which}.{name}"))
                        .ok_or_else(|| bad(format!("missing Adam state for '{name}'")))?;
                    store[i].copy_(t);
                }
            }
            Ok(())
        })?;
        agent.adam.step = meta.adam_step;
        agent.adam.lr = meta.learning_rate;
        agent.total_steps = meta.total_steps;
        agent.updates = meta.updates;
        agent.obs_norm = meta.obs_norm;
        Ok(agent)
    }
}

#[derive(Debug, Serialize, Deserialize)]
struct AgentMeta {
    config: PpoConfig,
    obs_dim: usize,
    act_dim: usize,
    total_steps: u64,
    updates: usize,
    adam_step: i64,
    learning_rate: f64,
    obs_norm: Option<RunningNorm>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gae_with_lambda_one_is_the_discounted_return_minus_value() {
        let rewards = [1.0, 1.0, 1.0];
        let values = [0.5, 0.5, 0.5];
        let (adv, ret) = gae(&rewards, &values, &[0.0, 0.0, 1.0], &[9.0], 0.9, 1.0);
        // The episode ends at the last step: the bootstrap value 9 is ignored.
        let g0 = 1.0 + 0.9 + 0.81;
        assert!((ret[0] as f64 - g0).abs() < 1e-6 && (adv[0] as f64 - (g0 - 0.5)).abs() < 1e-6);
        let (_, ret) = gae(&rewards, &values, &[0.0, 0.0, 0.0], &[9.0], 0.9, 1.0);
        assert!((ret[2] as f64 - (1.0 + 0.9 * 9.0)).abs() < 1e-6);
    }

    #[test]
    fn log_prob_matches_the_gaussian_density() {
        let cfg = PpoConfig { log_std_init: -0.5, ..Default::default() };
        let vs = nn::VarStore::new(Device::Cpu);
        let p = Policy::new(&vs.root(), 3, 2, &cfg);
        let mean = Tensor::from_slice(&[0.1f32, -0.2]).view([1, 2]);
        let a = Tensor::from_slice(&[0.3f32, 0.0]).view([1, 2]);
        let (lp, ent) = p.log_prob_entropy(&mean, &a);
        let s = (-0.5f64).exp();
        let expect: f64 = [0.2f64, 0.2]
            .iter()
            .map(|d| -0.5 * (d / s).powi(2) - s.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln())
            .sum();
        assert!((lp.double_value(&[0]) - expect).abs() < 1e-5);
        let expect_ent = 2.0 * (0.5 + 0.5 * (2.0 * std::f64::consts::PI).ln() + s.ln());
        assert!((ent.double_value(&[0]) - expect_ent).abs() < 1e-5);
    }

    #[test]
    fn a_policy_started_at_an_action_predicts_it() {
        let mut agent = Ppo::new(4, 3, PpoConfig::default());
        agent.start_policy_at(&[-0.5, 0.25, 0.8]);
        for obs in [[0.0f32; 4], [0.1, 0.2, 0.3, 0.4]] {
            let a = agent.predict(&[obs.to_vec()]).remove(0);
            for (got, want) in a.iter().zip([-0.5, 0.25, 0.8]) {
                // The head's weights start at gain 0.01: the bias dominates.
                assert!((got - want).abs() < 0.02, "{a:?}");
            }
        }
    }
}
