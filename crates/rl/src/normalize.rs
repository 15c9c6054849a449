//! Running observation statistics (SB3's VecNormalize, observations only):
//! Chan et al.'s parallel update of mean and variance, clipped at ±10 σ.

use serde::{Deserialize, Serialize};

/// Per-dimension mean and variance of the observations seen so far.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunningNorm {
    pub mean: Vec<f64>,
    pub var: Vec<f64>,
    /// Observations seen (starts at 1e-4, as SB3's, so that the first update is defined).
    pub count: f64,
}

impl RunningNorm {
    pub(crate) fn new(dim: usize) -> Self {
        Self { mean: vec![0.0; dim], var: vec![1.0; dim], count: 1e-4 }
    }

    pub(crate) fn update(&mut self, batch: &[Vec<f32>]) {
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

    pub(crate) fn apply(&self, obs: &[f32]) -> Vec<f32> {
        obs.iter()
            .enumerate()
            .map(|(i, &o)| {
                (((o as f64 - self.mean[i]) / (self.var[i] + 1e-8).sqrt()).clamp(-10.0, 10.0)) as f32
            })
            .collect()
    }
}
