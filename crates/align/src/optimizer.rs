//! The optimisers of the alignment, pure ask/tell over the scene's action box
//! [-1, 1]^n: uniform random search and CMA-ES (Hansen's (μ/μ_w, λ) strategy
//! with rank-one and rank-μ updates), which restarts when it stagnates. They
//! never render: [`super::search::run_search`] renders what they ask.

use ndarray::{Array1, Array2};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use tgv_metrology::math::symmetric_eigen;

/// An optimizer that proposes batches of points and learns from their costs.
pub trait Optimizer {
    fn name(&self) -> &'static str;
    /// The next batch of candidate actions (unclipped).
    fn ask(&mut self) -> Vec<Vec<f64>>;
    /// The costs of the batch `ask` returned, in its order.
    fn tell(&mut self, costs: &[f64]);
}

/// Actions uniform in [-1, 1]^n, `batch` at a time.
pub struct RandomSearch {
    dim: usize,
    batch: usize,
    rng: ChaCha8Rng,
}

impl RandomSearch {
    pub fn new(dim: usize, batch: usize, seed: u64) -> Self {
        Self { dim, batch, rng: ChaCha8Rng::seed_from_u64(seed) }
    }
}

impl Optimizer for RandomSearch {
    fn name(&self) -> &'static str {
        "random search"
    }

    fn ask(&mut self) -> Vec<Vec<f64>> {
        (0..self.batch).map(|_| (0..self.dim).map(|_| self.rng.random_range(-1.0..=1.0)).collect()).collect()
    }

    fn tell(&mut self, _costs: &[f64]) {}
}

/// CMA-ES with the default strategy parameters of Hansen's tutorial
/// (arXiv:1604.00772, table 1). Points outside the box are scored at their
/// projection onto it plus a quadratic penalty on the distance, so the
/// distribution is pushed back inside instead of piling up on a face.
pub struct CmaEs {
    n: usize,
    lambda: usize,
    weights: Array1<f64>,
    mu_eff: f64,
    c_sigma: f64,
    d_sigma: f64,
    c_c: f64,
    c_1: f64,
    c_mu: f64,
    chi_n: f64,
    mean: Array1<f64>,
    sigma: f64,
    cov: Array2<f64>,
    /// Eigenvectors (columns) and square roots of the eigenvalues of `cov`.
    basis: Array2<f64>,
    scales: Array1<f64>,
    p_sigma: Array1<f64>,
    p_c: Array1<f64>,
    generation: usize,
    /// The steps y = (x − mean)/σ of the batch in flight.
    steps: Vec<Array1<f64>>,
    rng: ChaCha8Rng,
}

/// CMA-ES restarted whenever it stagnates, alternately from the best point
/// any run has found (a local restart: step [`LOCAL_SIGMA`], the tutorial's
/// population) and from a point drawn uniformly in the box with twice the
/// last such restart's population (IPOP-CMA-ES, Auger and Hansen 2005, with
/// random restart points). Why both: one run can settle in a local minimum
/// within 200 renders and stay there for the rest of a 1,000-render budget
/// (tried: the noise-matched regions reward on the demo target, stuck at
/// 11 × the truth's distance), and on a noisy objective a run's best can be
/// a sample its own distribution then leaves: on the recovery bench's
/// target 0 (the mean via at a free exposure, 256 × 192, 16 spp) the best of 1,000 renders
/// was one of the first generation's, 17 % off, where the truth scores
/// 0.80 × it: the runs after it, from uniform points, never came back to its
/// basin (the benchmarks diary (docs/notebook), "Local restarts"). Until it first stagnates it is plain
/// CMA-ES.
pub struct RestartingCmaEs {
    run: CmaEs,
    sigma: f64,
    seed: u64,
    restarts: u64,
    /// The current run's best cost, and its generations since it last improved.
    run_best: f64,
    stale: usize,
    /// The lowest cost told and its point, over every run (where a local restart starts).
    best: (f64, Vec<f64>),
    /// The batch in flight, to know the point of each cost told.
    asked: Vec<Vec<f64>>,
    /// The population of the last restart from a uniform point (the first run's before any).
    global_lambda: usize,
    rng: ChaCha8Rng,
}

/// Generations without a 0.1 % better point that count as stagnation.
const STALL_GENERATIONS: usize = 10;
/// A step size (σ times the largest axis) below which a run has converged.
const CONVERGED_STEP: f64 = 1e-3;
/// A local restart's step size: a quarter of the box, against the 0.4 of a
/// run from the defaults, since it starts at the best point seen.
const LOCAL_SIGMA: f64 = 0.25;

impl RestartingCmaEs {
    pub fn new(start: &[f64], sigma: f64, seed: u64) -> Self {
        let run = CmaEs::new(start, sigma, seed);
        Self {
            sigma,
            seed,
            restarts: 0,
            run_best: f64::INFINITY,
            stale: 0,
            best: (f64::INFINITY, run.mean.to_vec()),
            asked: Vec::new(),
            global_lambda: run.lambda,
            run,
            rng: ChaCha8Rng::seed_from_u64(seed.wrapping_add(0x5eed_0000)),
        }
    }

    /// λ of the first run (what random search is compared at).
    pub fn population(&self) -> usize {
        self.run.population()
    }

    /// How many times it has restarted.
    pub fn restarts(&self) -> u64 {
        self.restarts
    }
}

impl Optimizer for RestartingCmaEs {
    fn name(&self) -> &'static str {
        "CMA-ES"
    }

    fn ask(&mut self) -> Vec<Vec<f64>> {
        self.asked = self.run.ask();
        self.asked.clone()
    }

    fn tell(&mut self, costs: &[f64]) {
        self.run.tell(costs);
        let (i, best) = costs
            .iter()
            .copied()
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .unwrap_or((0, f64::INFINITY));
        if best < self.best.0 {
            self.best = (best, self.asked[i].clone());
        }
        // Before a run's first finite cost, any finite one is an improvement (∞ − ∞ is NaN).
        let improvement = if self.run_best.is_finite() {
            self.run_best - 1e-3 * self.run_best.abs()
        } else {
            f64::INFINITY
        };
        if best < improvement {
            (self.run_best, self.stale) = (best, 0);
        } else {
            self.stale += 1;
        }
        let step = self.run.sigma * self.run.scales.iter().copied().fold(0.0, f64::max);
        if self.stale >= STALL_GENERATIONS || step < CONVERGED_STEP {
            self.restarts += 1;
            let seed = self.seed + self.restarts;
            let local = self.restarts % 2 == 1;
            self.run = if local {
                let start: Vec<f64> = self.best.1.iter().map(|v| v.clamp(-1.0, 1.0)).collect();
                CmaEs::new(&start, LOCAL_SIGMA, seed)
            } else {
                let start: Vec<f64> = (0..self.run.n).map(|_| self.rng.random_range(-1.0..=1.0)).collect();
                self.global_lambda *= 2;
                CmaEs::with_population(&start, self.sigma, seed, self.global_lambda)
            };
            tracing::debug!(
                restarts = self.restarts,
                local,
                lambda = self.run.lambda,
                best = self.best.0,
                "CMA-ES stagnated: restarting"
            );
            (self.run_best, self.stale) = (f64::INFINITY, 0);
        }
    }
}

/// Penalty per squared unit of distance outside the box (KL is O(1)).
const BOX_PENALTY: f64 = 10.0;

/// The cost of a point: `f` at its projection onto the box [-1, 1]^n (where
/// it is rendered), plus the penalty on its distance outside.
pub fn boxed_cost(x: &[f64], f: impl FnOnce(&[f64]) -> f64) -> f64 {
    let clipped: Vec<f64> = x.iter().map(|v| v.clamp(-1.0, 1.0)).collect();
    let outside: f64 = x.iter().zip(&clipped).map(|(a, b)| (a - b) * (a - b)).sum();
    f(&clipped) + BOX_PENALTY * outside
}

impl CmaEs {
    /// With the tutorial's population, λ = 4 + ⌊3 ln n⌋.
    pub fn new(start: &[f64], sigma: f64, seed: u64) -> Self {
        let lambda = 4 + (3.0 * (start.len() as f64).ln()).floor() as usize;
        Self::with_population(start, sigma, seed, lambda)
    }

    pub fn with_population(start: &[f64], sigma: f64, seed: u64, lambda: usize) -> Self {
        let n = start.len();
        let nf = n as f64;
        let mu = lambda / 2;
        let raw: Vec<f64> = (1..=mu).map(|i| ((lambda as f64 + 1.0) / 2.0).ln() - (i as f64).ln()).collect();
        let total: f64 = raw.iter().sum();
        let weights = Array1::from(raw.iter().map(|w| w / total).collect::<Vec<_>>());
        let mu_eff = 1.0 / weights.iter().map(|w| w * w).sum::<f64>();
        let c_sigma = (mu_eff + 2.0) / (nf + mu_eff + 5.0);
        let c_1 = 2.0 / ((nf + 1.3).powi(2) + mu_eff);
        Self {
            n,
            lambda,
            mu_eff,
            c_sigma,
            d_sigma: 1.0 + 2.0 * (((mu_eff - 1.0) / (nf + 1.0)).sqrt() - 1.0).max(0.0) + c_sigma,
            c_c: (4.0 + mu_eff / nf) / (nf + 4.0 + 2.0 * mu_eff / nf),
            c_1,
            c_mu: (1.0 - c_1).min(2.0 * (mu_eff - 2.0 + 1.0 / mu_eff) / ((nf + 2.0).powi(2) + mu_eff)),
            chi_n: nf.sqrt() * (1.0 - 1.0 / (4.0 * nf) + 1.0 / (21.0 * nf * nf)),
            weights,
            mean: Array1::from(start.to_vec()),
            sigma,
            cov: Array2::eye(n),
            basis: Array2::eye(n),
            scales: Array1::ones(n),
            p_sigma: Array1::zeros(n),
            p_c: Array1::zeros(n),
            generation: 0,
            steps: Vec::new(),
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// λ, the points per generation.
    pub fn population(&self) -> usize {
        self.lambda
    }

    pub fn sigma(&self) -> f64 {
        self.sigma
    }
}

impl Optimizer for CmaEs {
    fn name(&self) -> &'static str {
        "CMA-ES"
    }

    fn ask(&mut self) -> Vec<Vec<f64>> {
        self.steps = (0..self.lambda)
            .map(|_| {
                let z: Array1<f64> = (0..self.n).map(|_| self.rng.sample::<f64, _>(StandardNormal)).collect();
                self.basis.dot(&(&self.scales * &z))
            })
            .collect();
        self.steps.iter().map(|y| (&self.mean + &(y * self.sigma)).to_vec()).collect()
    }

    fn tell(&mut self, costs: &[f64]) {
        assert_eq!(costs.len(), self.steps.len(), "tell() takes the costs of the last ask()");
        let mut order: Vec<usize> = (0..costs.len()).collect();
        order.sort_by(|&a, &b| costs[a].total_cmp(&costs[b]));
        let elite: Vec<&Array1<f64>> =
            order.iter().take(self.weights.len()).map(|&i| &self.steps[i]).collect();
        let mut y_w = Array1::zeros(self.n);
        for (w, y) in self.weights.iter().zip(&elite) {
            y_w.scaled_add(*w, *y);
        }
        self.mean.scaled_add(self.sigma, &y_w);

        // C^{-1/2} y_w = B D^{-1} Bᵀ y_w.
        let whitened = self.basis.dot(&(self.basis.t().dot(&y_w) / &self.scales));
        let cs = self.c_sigma;
        self.p_sigma = &self.p_sigma * (1.0 - cs) + &whitened * (cs * (2.0 - cs) * self.mu_eff).sqrt();
        self.generation += 1;
        let ps_norm = self.p_sigma.dot(&self.p_sigma).sqrt();
        let h_sigma = ps_norm / (1.0 - (1.0 - cs).powi(2 * self.generation as i32)).sqrt()
            < (1.4 + 2.0 / (self.n as f64 + 1.0)) * self.chi_n;
        let h = if h_sigma { 1.0 } else { 0.0 };
        let cc = self.c_c;
        self.p_c = &self.p_c * (1.0 - cc) + &y_w * (h * (cc * (2.0 - cc) * self.mu_eff).sqrt());

        let outer = |v: &Array1<f64>| {
            let col = v.view().insert_axis(ndarray::Axis(1));
            col.dot(&col.t())
        };
        let mut rank_mu = Array2::zeros((self.n, self.n));
        for (w, y) in self.weights.iter().zip(&elite) {
            rank_mu.scaled_add(*w, &outer(y));
        }
        let decay = 1.0 - self.c_1 - self.c_mu + (1.0 - h) * self.c_1 * cc * (2.0 - cc);
        self.cov = &self.cov * decay + outer(&self.p_c) * self.c_1 + rank_mu * self.c_mu;
        self.sigma *= ((cs / self.d_sigma) * (ps_norm / self.chi_n - 1.0)).exp();

        let (values, vectors) = symmetric_eigen(&self.cov);
        self.scales = values.mapv(|v| v.max(1e-20).sqrt());
        self.basis = vectors;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sphere(x: &[f64], centre: &[f64]) -> f64 {
        x.iter().zip(centre).map(|(a, c)| (a - c).powi(2)).sum()
    }

    /// The best of `f` that `opt` finds in `evaluations` (points outside the box boxed).
    fn minimise_by(opt: &mut dyn Optimizer, f: impl Fn(&[f64]) -> f64, evaluations: usize) -> f64 {
        let (mut best, mut done) = (f64::INFINITY, 0);
        while done < evaluations {
            let xs = opt.ask();
            let costs: Vec<f64> = xs.iter().map(|x| boxed_cost(x, &f)).collect();
            best = costs.iter().copied().fold(best, f64::min);
            done += xs.len();
            opt.tell(&costs);
        }
        best
    }

    fn minimise(opt: &mut dyn Optimizer, centre: &[f64], evaluations: usize) -> f64 {
        minimise_by(opt, |c| sphere(c, centre), evaluations)
    }

    #[test]
    fn cma_es_beats_random_search_on_a_shifted_sphere() {
        let centre = [0.3, -0.5, 0.7, 0.1, -0.2, 0.4, -0.8, 0.6, 0.0, -0.3];
        let cma = minimise(&mut CmaEs::new(&[0.0; 10], 0.5, 1), &centre, 1000);
        let random = minimise(&mut RandomSearch::new(10, 10, 1), &centre, 1000);
        assert!(cma < 1e-4, "CMA-ES reached {cma}");
        assert!(random > 100.0 * cma, "random {random} vs CMA-ES {cma}");
    }

    #[test]
    fn cma_es_finds_an_optimum_on_the_box_face() {
        // The minimum of the unclipped sphere lies outside; the boxed cost's is on the face.
        let centre = [1.5, 0.2, -0.4];
        let mut opt = CmaEs::new(&[0.0; 3], 0.5, 2);
        let best = minimise(&mut opt, &centre, 600);
        assert!((best - 0.25).abs() < 1e-3, "best {best}: the face optimum costs 0.25");
        assert!(opt.sigma() < 0.1, "sigma {} did not shrink", opt.sigma());
    }

    /// A wide well at the origin (floor 0.5) and a narrower, deeper one in a corner.
    fn wells(x: &[f64]) -> f64 {
        let local = 0.5 + x.iter().map(|v| v * v).sum::<f64>();
        local.min(4.0 * sphere(x, &[0.7, -0.7, 0.6]))
    }

    #[test]
    fn restarts_leave_a_local_minimum_that_holds_plain_cma_es() {
        let plain = minimise_by(&mut CmaEs::new(&[0.0; 3], 0.1, 3), wells, 1000);
        assert!(plain > 0.49, "plain CMA-ES left the local well: {plain}");
        let mut restarting = RestartingCmaEs::new(&[0.0; 3], 0.1, 3);
        let best = minimise_by(&mut restarting, wells, 20_000);
        assert!(
            best < 1e-3 && restarting.restarts() >= 1,
            "best {best} after {} restarts",
            restarting.restarts()
        );
    }

    #[test]
    fn a_run_that_keeps_improving_does_not_restart() {
        // Each generation beats the last on a sphere; a run stops only when it stagnates.
        let centre = [0.3, -0.5, 0.7, 0.1, -0.2, 0.4, -0.8, 0.6, 0.0, -0.3];
        let mut opt = RestartingCmaEs::new(&[0.0; 10], 0.4, 1);
        let evaluations = 60 * opt.population();
        let best = minimise(&mut opt, &centre, evaluations);
        assert_eq!(opt.restarts(), 0, "restarted while improving (best {best})");
        assert!(best < 1e-3, "best {best}");
    }

    #[test]
    fn restarts_alternate_between_the_best_point_so_far_and_a_uniform_one() {
        // One lucky point in the first generation, then nothing better: the run stagnates.
        let mut opt = RestartingCmaEs::new(&[0.0; 4], 0.4, 5);
        let first = opt.ask();
        let mut costs = vec![1.0; first.len()];
        costs[3] = 0.2;
        opt.tell(&costs);
        let flat = |opt: &mut RestartingCmaEs| {
            let n = opt.ask().len();
            opt.tell(&vec![1.0; n]);
        };
        for _ in 0..STALL_GENERATIONS {
            flat(&mut opt);
        }
        assert_eq!(opt.restarts(), 1);
        let lucky: Vec<f64> = first[3].iter().map(|v| v.clamp(-1.0, 1.0)).collect();
        assert_eq!(opt.run.mean.to_vec(), lucky, "a local restart starts at the best point");
        // The tutorial's population in 4 dimensions: 4 + ⌊3 ln 4⌋.
        assert_eq!((opt.run.sigma, opt.run.lambda), (LOCAL_SIGMA, 8));
        let lambda = opt.run.lambda;
        while opt.restarts() == 1 {
            flat(&mut opt);
        }
        assert_ne!(opt.run.mean.to_vec(), lucky, "the next restart is from a uniform point");
        assert_eq!((opt.run.sigma, opt.run.lambda), (0.4, 2 * lambda));
    }
}
