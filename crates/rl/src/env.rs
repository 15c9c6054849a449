//! Gymnasium-shaped environments: Box spaces, a single `Env`, a vectorised
//! `VecEnv` with auto-reset (as Gymnasium's vector envs and SB3's VecEnv do),
//! and an env checker in the spirit of `gymnasium.utils.env_checker`.

use std::collections::BTreeMap;

use super::RlError;

/// A box in R^n: `low[i] ≤ x[i] ≤ high[i]` (infinite bounds allowed).
#[derive(Debug, Clone, PartialEq)]
pub struct BoxSpace {
    pub low: Vec<f32>,
    pub high: Vec<f32>,
}

impl BoxSpace {
    pub fn uniform(dim: usize, low: f32, high: f32) -> Self {
        Self { low: vec![low; dim], high: vec![high; dim] }
    }

    pub fn shape(&self) -> usize {
        self.low.len()
    }

    pub fn contains(&self, x: &[f32]) -> bool {
        x.len() == self.shape()
            && x.iter().zip(&self.low).zip(&self.high).all(|((v, lo), hi)| v >= lo && v <= hi)
    }
}

/// Numbers an environment reports besides the reward (KL, physical parameters…).
pub type Info = BTreeMap<String, f64>;

#[derive(Debug, Clone)]
pub struct Step {
    pub obs: Vec<f32>,
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    pub info: Info,
}

/// One environment, Gymnasium's `reset` and `step`.
pub trait Env {
    fn observation_space(&self) -> BoxSpace;
    fn action_space(&self) -> BoxSpace;
    fn reset(&mut self, seed: Option<u64>) -> Result<(Vec<f32>, Info), RlError>;
    fn step(&mut self, action: &[f32]) -> Result<Step, RlError>;
}

/// What a vectorised step returns for one sub-environment. When the episode
/// ended, `obs` is already the first observation of the next one and
/// `final_obs` the last of the old one (needed to bootstrap truncations).
#[derive(Debug, Clone)]
pub struct VecStep {
    pub obs: Vec<f32>,
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    pub final_obs: Option<Vec<f32>>,
    pub info: Info,
}

/// Several environments stepped together, each reset automatically.
pub trait VecEnv {
    fn num_envs(&self) -> usize;
    fn observation_space(&self) -> BoxSpace;
    fn action_space(&self) -> BoxSpace;
    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<Vec<f32>>, RlError>;
    fn step(&mut self, actions: &[Vec<f32>]) -> Result<Vec<VecStep>, RlError>;
}

/// Steps `Env`s one after another in this thread.
pub struct SyncVecEnv<E: Env> {
    pub envs: Vec<E>,
}

impl<E: Env> VecEnv for SyncVecEnv<E> {
    fn num_envs(&self) -> usize {
        self.envs.len()
    }

    fn observation_space(&self) -> BoxSpace {
        self.envs[0].observation_space()
    }

    fn action_space(&self) -> BoxSpace {
        self.envs[0].action_space()
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<Vec<f32>>, RlError> {
        self.envs.iter_mut().enumerate().map(|(i, e)| Ok(e.reset(seed.map(|s| s + i as u64))?.0)).collect()
    }

    fn step(&mut self, actions: &[Vec<f32>]) -> Result<Vec<VecStep>, RlError> {
        self.envs
            .iter_mut()
            .zip(actions)
            .map(|(env, a)| {
                let s = env.step(a)?;
                if s.terminated || s.truncated {
                    let (obs, _) = env.reset(None)?;
                    Ok(VecStep {
                        obs,
                        reward: s.reward,
                        terminated: s.terminated,
                        truncated: s.truncated,
                        final_obs: Some(s.obs),
                        info: s.info,
                    })
                } else {
                    Ok(VecStep {
                        obs: s.obs,
                        reward: s.reward,
                        terminated: false,
                        truncated: false,
                        final_obs: None,
                        info: s.info,
                    })
                }
            })
            .collect()
    }
}

/// Checks what Gymnasium's env checker checks that applies here: observation
/// and action shapes, observations inside their space, finite rewards, and
/// determinism: the same seed and actions give the same observations and rewards.
pub fn check_env(env: &mut dyn VecEnv, steps: usize, seed: u64) -> Result<(), String> {
    let (obs_space, act_space) = (env.observation_space(), env.action_space());
    if obs_space.low.iter().zip(&obs_space.high).any(|(l, h)| l > h) || act_space.shape() == 0 {
        return Err("a space has low > high, or the action space is empty".into());
    }
    let run = |env: &mut dyn VecEnv| -> Result<Vec<(Vec<f32>, f64)>, String> {
        let obs = env.reset(Some(seed)).map_err(|e| e.to_string())?;
        if obs.len() != env.num_envs() {
            return Err(format!("reset returned {} observations for {} envs", obs.len(), env.num_envs()));
        }
        let mut trace: Vec<(Vec<f32>, f64)> = obs.into_iter().map(|o| (o, 0.0)).collect();
        for t in 0..steps {
            // A fixed, deterministic sweep through the action box.
            let actions: Vec<Vec<f32>> = (0..env.num_envs())
                .map(|i| {
                    act_space
                        .low
                        .iter()
                        .zip(&act_space.high)
                        .enumerate()
                        .map(|(k, (lo, hi))| lo + (hi - lo) * (((t + i + k) % 5) as f32 / 4.0))
                        .collect()
                })
                .collect();
            for s in env.step(&actions).map_err(|e| e.to_string())? {
                if !s.reward.is_finite() {
                    return Err(format!("step {t}: reward {} is not finite", s.reward));
                }
                trace.push((s.obs, s.reward));
            }
        }
        Ok(trace)
    };
    let first = run(env)?;
    for (obs, _) in &first {
        if !obs_space.contains(obs) {
            return Err(format!("an observation of length {} is outside the observation space", obs.len()));
        }
    }
    let second = run(env)?;
    if first != second {
        return Err("the same seed and actions gave different observations or rewards".into());
    }
    Ok(())
}
