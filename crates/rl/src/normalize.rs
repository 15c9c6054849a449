//! Running observation statistics (SB3's VecNormalize, observations only):
//! Chan et al.'s parallel update of mean and variance, clipped at ±10 σ.

use serde::{Deserialize, Serialize};
use tch::Tensor;

/// Added to a variance before its root, so a constant dimension divides by 1e-4, not 0.
const VAR_EPS: f64 = 1e-8;
/// Normalised observations are clipped to ±this many standard deviations.
const CLIP: f64 = 10.0;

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
        let column = |i: usize| batch.iter().map(move |o| o[i] as f64);
        let mean: Vec<f64> = (0..self.mean.len()).map(|i| column(i).sum::<f64>() / n).collect();
        let var: Vec<f64> = mean
            .iter()
            .enumerate()
            .map(|(i, m)| column(i).map(|o| (o - m).powi(2)).sum::<f64>() / n)
            .collect();
        self.update_moments(&mean, &var, n);
    }

    /// Takes in a batch of `n` observations given by its per-dimension mean
    /// and (population) variance.
    pub(crate) fn update_moments(&mut self, batch_mean: &[f64], batch_var: &[f64], n: f64) {
        for (i, (&bm, &bv)) in batch_mean.iter().zip(batch_var).enumerate() {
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
                (((o as f64 - self.mean[i]) / (self.var[i] + VAR_EPS).sqrt()).clamp(-CLIP, CLIP)) as f32
            })
            .collect()
    }

    /// The same normalisation for rows of observations already in a tensor
    /// (behaviour cloning builds its minibatches there).
    pub(crate) fn on_rows(&self) -> RowNorm {
        let f32s = |v: Vec<f64>| Tensor::from_slice(&v.into_iter().map(|v| v as f32).collect::<Vec<f32>>());
        RowNorm {
            mean: f32s(self.mean.clone()),
            std: f32s(self.var.iter().map(|v| (v + VAR_EPS).sqrt()).collect()),
        }
    }
}

/// [`RunningNorm::apply`] on a tensor of rows, its statistics frozen.
pub(crate) struct RowNorm {
    mean: Tensor,
    std: Tensor,
}

impl RowNorm {
    pub(crate) fn apply(&self, rows: &Tensor) -> Tensor {
        ((rows - &self.mean) / &self.std).clamp(-CLIP, CLIP)
    }
}

#[cfg(test)]
mod tests {
    use super::RunningNorm;

    #[test]
    fn a_batch_taken_in_two_halves_gives_the_same_statistics_as_at_once() {
        let batch: Vec<Vec<f32>> = (0..10).map(|i| vec![i as f32, (i * i) as f32 * 0.1]).collect();
        let mut once = RunningNorm::new(2);
        once.update(&batch);
        let mut halves = RunningNorm::new(2);
        halves.update(&batch[..4]);
        halves.update(&batch[4..]);
        for i in 0..2 {
            assert!(
                (once.mean[i] - halves.mean[i]).abs() < 1e-9 && (once.var[i] - halves.var[i]).abs() < 1e-9
            );
        }
        assert!((once.mean[0] - 4.5).abs() < 1e-3 && (once.var[0] - 8.25).abs() < 1e-2, "{once:?}");
    }
}
