//! Adam and gradient clipping for PPO. Our own Adam rather than tch's, so
//! that its moments are tensors we can put into checkpoints (a resumed run
//! continues with the same optimiser state, as the paper's transfer does).

use tch::{Kind, Tensor};

/// Adam's ε, SB3's for PPO.
pub(crate) const EPS: f64 = 1e-5;

/// Adam (Kingma & Ba 2015) as SB3's PPO configures PyTorch's: β = (0.9,
/// 0.999), ε = 1e-5 (SB3 passes `eps=1e-5` to Adam for its actor-critic
/// policies; PyTorch's own default is 1e-8).
pub(crate) struct Adam {
    pub(crate) lr: f64,
    betas: (f64, f64),
    eps: f64,
    /// Steps taken (bias correction).
    pub(crate) step: i64,
    /// First and second moments, one tensor per parameter.
    pub(crate) m: Vec<Tensor>,
    pub(crate) v: Vec<Tensor>,
}

impl Adam {
    pub(crate) fn new(params: &[Tensor], lr: f64) -> Self {
        let zeros = |p: &Tensor| p.zeros_like();
        Self {
            lr,
            betas: (0.9, 0.999),
            eps: EPS,
            step: 0,
            m: params.iter().map(zeros).collect(),
            v: params.iter().map(zeros).collect(),
        }
    }

    /// One update of every parameter with a gradient.
    pub(crate) fn step(&mut self, params: &[Tensor]) {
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
pub(crate) fn clip_grad_norm(params: &[Tensor], max_norm: f64) {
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
