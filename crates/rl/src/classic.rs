//! Fast pure-Rust environments that prove PPO correct before Blender is
//! involved: a continuous target-matching task shaped like the twin's, and
//! Gymnasium's Pendulum-v1.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::env::{BoxSpace, Env, Info, Step};
use super::RlError;

/// Find a hidden point in [-1, 1]^d: reward −‖a − target‖² per step, the
/// observation is the previous action (zeros at reset), episodes of `horizon`.
pub struct TargetMatch {
    pub target: Vec<f32>,
    pub horizon: usize,
    t: usize,
    last: Vec<f32>,
}

impl TargetMatch {
    pub fn new(target: Vec<f32>, horizon: usize) -> Self {
        let d = target.len();
        Self { target, horizon, t: 0, last: vec![0.0; d] }
    }
}

impl Env for TargetMatch {
    fn observation_space(&self) -> BoxSpace {
        BoxSpace::uniform(self.target.len(), -1.0, 1.0)
    }

    fn action_space(&self) -> BoxSpace {
        BoxSpace::uniform(self.target.len(), -1.0, 1.0)
    }

    fn reset(&mut self, _seed: Option<u64>) -> Result<(Vec<f32>, Info), RlError> {
        self.t = 0;
        self.last.iter_mut().for_each(|x| *x = 0.0);
        Ok((self.last.clone(), Info::new()))
    }

    fn step(&mut self, action: &[f32]) -> Result<Step, RlError> {
        let a: Vec<f32> = action.iter().map(|x| x.clamp(-1.0, 1.0)).collect();
        let err: f64 = a.iter().zip(&self.target).map(|(x, t)| ((x - t) as f64).powi(2)).sum();
        self.t += 1;
        self.last = a;
        let mut info = Info::new();
        info.insert("distance".into(), err.sqrt());
        Ok(Step {
            obs: self.last.clone(),
            reward: -err,
            terminated: false,
            truncated: self.t >= self.horizon,
            info,
        })
    }
}

/// Gymnasium's Pendulum-v1: the same dynamics, reward, bounds and 200-step limit.
pub struct Pendulum {
    theta: f64,
    theta_dot: f64,
    t: usize,
    rng: ChaCha8Rng,
}

impl Pendulum {
    const MAX_SPEED: f64 = 8.0;
    const MAX_TORQUE: f64 = 2.0;
    const DT: f64 = 0.05;
    const G: f64 = 10.0;
    const M: f64 = 1.0;
    const L: f64 = 1.0;
    pub const HORIZON: usize = 200;

    pub fn new(seed: u64) -> Self {
        Self { theta: 0.0, theta_dot: 0.0, t: 0, rng: ChaCha8Rng::seed_from_u64(seed) }
    }

    fn obs(&self) -> Vec<f32> {
        vec![self.theta.cos() as f32, self.theta.sin() as f32, self.theta_dot as f32]
    }
}

impl Env for Pendulum {
    fn observation_space(&self) -> BoxSpace {
        BoxSpace { low: vec![-1.0, -1.0, -8.0], high: vec![1.0, 1.0, 8.0] }
    }

    fn action_space(&self) -> BoxSpace {
        BoxSpace::uniform(1, -2.0, 2.0)
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<(Vec<f32>, Info), RlError> {
        if let Some(s) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(s);
        }
        self.theta = self.rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
        self.theta_dot = self.rng.random_range(-1.0..1.0);
        self.t = 0;
        Ok((self.obs(), Info::new()))
    }

    fn step(&mut self, action: &[f32]) -> Result<Step, RlError> {
        let u = (action[0] as f64).clamp(-Self::MAX_TORQUE, Self::MAX_TORQUE);
        let angle =
            (self.theta + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI;
        let cost = angle * angle + 0.1 * self.theta_dot * self.theta_dot + 0.001 * u * u;
        let acc =
            3.0 * Self::G / (2.0 * Self::L) * self.theta.sin() + 3.0 / (Self::M * Self::L * Self::L) * u;
        self.theta_dot = (self.theta_dot + acc * Self::DT).clamp(-Self::MAX_SPEED, Self::MAX_SPEED);
        self.theta += self.theta_dot * Self::DT;
        self.t += 1;
        Ok(Step {
            obs: self.obs(),
            reward: -cost,
            terminated: false,
            truncated: self.t >= Self::HORIZON,
            info: Info::new(),
        })
    }
}
