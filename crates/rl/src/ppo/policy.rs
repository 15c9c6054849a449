//! PPO's networks: a tanh network for the policy and one for the value, as
//! SB3's PPO has (or one shared trunk for both, as the paper says), a
//! Gaussian policy head with a state-independent log-std, and a value head,
//! with SB3's orthogonal initialisation.

use tch::{nn, nn::Module, Kind, Tensor};

use super::PpoConfig;

pub(super) struct Policy {
    /// The policy's hidden layers; the value's too where the trunk is shared.
    pi: nn::Sequential,
    /// The value's hidden layers (None: the shared trunk).
    vf: Option<nn::Sequential>,
    pub(super) mean: nn::Linear,
    value: nn::Linear,
    pub(super) log_std: Tensor,
}

fn orthogonal(gain: f64) -> nn::LinearConfig {
    nn::LinearConfig {
        ws_init: nn::Init::Orthogonal { gain },
        bs_init: Some(nn::Init::Const(0.0)),
        bias: true,
    }
}

impl Policy {
    pub(super) fn new(vs: &nn::Path, obs_dim: i64, act_dim: i64, cfg: &PpoConfig) -> Self {
        // SB3's orthogonal init: √2 on the hidden layers, 0.01 on the policy head, 1 on the value head.
        let hidden = |name: &str| {
            let mut net = nn::seq();
            let mut width = obs_dim;
            for (i, &h) in cfg.net_arch.iter().enumerate() {
                net = net
                    .add(nn::linear(vs / format!("{name}{i}"), width, h, orthogonal(2f64.sqrt())))
                    .add_fn(|x| x.tanh());
                width = h;
            }
            net
        };
        // A shared trunk keeps the name checkpoints have always given it.
        let (pi, vf) =
            if cfg.shared_trunk { (hidden("trunk"), None) } else { (hidden("pi"), Some(hidden("vf"))) };
        let width = cfg.net_arch.last().copied().unwrap_or(obs_dim);
        Self {
            pi,
            vf,
            mean: nn::linear(vs / "mean", width, act_dim, orthogonal(0.01)),
            value: nn::linear(vs / "value", width, 1, orthogonal(1.0)),
            log_std: vs.var("log_std", &[act_dim], nn::Init::Const(cfg.log_std_init)),
        }
    }

    /// (action mean, value) for a batch of observations.
    pub(super) fn forward(&self, obs: &Tensor) -> (Tensor, Tensor) {
        let h = self.pi.forward(obs);
        let v = self.vf.as_ref().map_or_else(|| h.shallow_clone(), |vf| vf.forward(obs));
        (self.mean.forward(&h), self.value.forward(&v).squeeze_dim(-1))
    }

    /// log π(a|s) summed over action components, and the entropy, for `mean`.
    pub(super) fn log_prob_entropy(&self, mean: &Tensor, actions: &Tensor) -> (Tensor, Tensor) {
        let std = self.log_std.exp();
        let z = (actions - mean) / &std;
        let log_prob =
            (z.pow_tensor_scalar(2) * -0.5 - &self.log_std - 0.5 * (2.0 * std::f64::consts::PI).ln())
                .sum_dim_intlist(-1, false, Kind::Float);
        let entropy = (&self.log_std + 0.5 + 0.5 * (2.0 * std::f64::consts::PI).ln()).sum(Kind::Float);
        (log_prob, entropy.expand([mean.size()[0]], false))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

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
}
