//! The target-conditioned twin environment (issue 14), beside the paper's
//! (`twin_env`, which stays as it is). The paper's MDP cannot see its target,
//! so a policy trained on it learns one micrograph. Here each episode draws a
//! target from a bank of renders at known parameters and starts at the
//! scene's defaults; the agent sees how its render's features differ from the
//! target's and where its parameters are, and moves them by a step. A policy
//! trained on many targets can then align a new one in a few renders.
//!
//! - Observation: the objective's features of the render minus the target's
//!   (each in [-1, 1]: histogram shares and block means lie in [0, 1]), then
//!   the normalised parameters in [-1, 1].
//! - Action: a move of at most `step_size` per parameter in the normalised
//!   box, clipped to it. Steps, not absolute settings: the same move means the
//!   same change wherever the episode is, which is what can generalise over
//!   targets.
//! - Reward: the distance removed by the step, as a share of the episode's
//!   first distance. An episode's return is then 1 − d_last / d_first, the
//!   share of the distance it removed, comparable across targets whose first
//!   distances differ by orders of magnitude.

use image::{GrayImage, RgbImage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::env::{BoxSpace, Info, VecEnv, VecStep};
use super::RlError;
use crate::twin::{load_rgb, Objective, RenderJob, Renderer, Reward, SceneSpec, TwinError};

#[derive(Debug, Clone)]
pub struct ConditionedOptions {
    /// Sub-environments stepped together (one render each per step).
    pub n_envs: usize,
    /// Steps per episode: the renders one alignment spends.
    pub episode_length: usize,
    /// How far an action of ±1 moves a parameter in the normalised box [-1, 1].
    pub step_size: f64,
    /// Override of the scene's samples per pixel (the bank's targets too).
    pub samples: Option<u32>,
    /// Cycles seed of every render of the agent's; the bank renders with
    /// another, so that no target is matched pixel for pixel.
    pub render_seed: u64,
}

impl Default for ConditionedOptions {
    fn default() -> Self {
        Self { n_envs: 1, episode_length: 8, step_size: 0.25, samples: None, render_seed: 0 }
    }
}

/// Cycles seed of the bank's renders.
const BANK_SEED: u64 = 7_919;
/// Targets are drawn from this middle share of each parameter's range, as
/// the recovery bench draws them.
const BANK_SHARE: f64 = 0.8;

/// One target: the normalised parameters it was rendered at (None for a
/// micrograph), the objective against its image, and its features.
pub struct BankTarget {
    pub action: Option<Vec<f64>>,
    pub objective: Objective,
    pub features: Vec<f64>,
}

/// Targets rendered once at known parameters.
pub struct TargetBank {
    pub targets: Vec<BankTarget>,
}

impl TargetBank {
    /// A bank of one micrograph, whose parameters nobody knows: what `align
    /// --method policy` rolls a trained policy on.
    pub fn of_image(objective: Objective, image: &RgbImage, path: &std::path::Path) -> Result<Self, RlError> {
        let features = features(&objective, image, path)?;
        Ok(Self { targets: vec![BankTarget { action: None, objective, features }] })
    }

    /// `count` targets drawn with `seed` from the middle 80 % of each range,
    /// rendered into the renderer's folder as `bank-N.png`.
    pub fn render(
        renderer: &Renderer,
        reward: Reward,
        count: usize,
        seed: u64,
        samples: Option<u32>,
    ) -> Result<Self, RlError> {
        if count == 0 {
            return Err(RlError::Env("the target bank needs at least one target".into()));
        }
        let scene = renderer.scene();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let actions: Vec<Vec<f64>> = (0..count)
            .map(|_| (0..scene.action_dim()).map(|_| rng.random_range(-BANK_SHARE..=BANK_SHARE)).collect())
            .collect();
        let jobs = actions
            .iter()
            .enumerate()
            .map(|(i, a)| {
                Ok(RenderJob {
                    samples,
                    ..RenderJob::new(
                        scene.physical_from_action(a)?,
                        format!("bank-{i}.png"),
                        BANK_SEED + i as u64,
                    )
                })
            })
            .collect::<Result<Vec<_>, RlError>>()?;
        let mask = if reward.needs_mask() { Some(renderer.hole_mask()?) } else { None };
        let rendered = renderer.render(jobs)?;
        let targets = actions
            .into_iter()
            .zip(rendered)
            .map(|(action, r)| {
                let image = load_rgb(&r.path)?;
                let objective = target_objective(reward, &image, mask.clone(), renderer.size(), &r.path)?;
                let features = features(&objective, &image, &r.path)?;
                Ok(BankTarget { action: Some(action), objective, features })
            })
            .collect::<Result<_, RlError>>()?;
        Ok(Self { targets })
    }
}

fn target_objective(
    reward: Reward,
    image: &RgbImage,
    mask: Option<GrayImage>,
    size: (u32, u32),
    path: &std::path::Path,
) -> Result<Objective, RlError> {
    Objective::new(reward, image, mask, size)
        .map_err(|source| TwinError::Objective { path: path.to_owned(), source }.into())
}

fn features(objective: &Objective, image: &RgbImage, path: &std::path::Path) -> Result<Vec<f64>, RlError> {
    objective
        .observation(image)
        .map_err(|source| TwinError::Objective { path: path.to_owned(), source }.into())
}

/// One sub-environment's episode.
#[derive(Debug, Clone, Default)]
struct Episode {
    target: usize,
    /// The normalised parameters now.
    x: Vec<f64>,
    /// The render's features now.
    features: Vec<f64>,
    distance: f64,
    first_distance: f64,
    t: usize,
}

/// A sub-environment's episode, kept by [`ConditionedTwinEnv::snapshot`].
#[derive(Debug, Clone)]
pub struct Snapshot(Episode);

pub struct ConditionedTwinEnv {
    renderer: Renderer,
    bank: TargetBank,
    opts: ConditionedOptions,
    episodes: Vec<Episode>,
    rng: ChaCha8Rng,
    /// The render at the scene's defaults, where every episode starts.
    start: Option<RgbImage>,
    /// Renders made so far (the start's included).
    pub renders: u64,
}

impl ConditionedTwinEnv {
    pub fn new(renderer: Renderer, bank: TargetBank, opts: ConditionedOptions) -> Self {
        let episodes = vec![Episode::default(); opts.n_envs];
        Self { renderer, bank, opts, episodes, rng: ChaCha8Rng::seed_from_u64(0), start: None, renders: 0 }
    }

    pub fn scene(&self) -> &SceneSpec {
        self.renderer.scene()
    }

    pub fn renderer(&self) -> &Renderer {
        &self.renderer
    }

    /// Sub-environment `i`'s episode's first distance.
    pub fn first_distance(&self, i: usize) -> f64 {
        self.episodes[i].first_distance
    }

    /// Sub-environment `i`'s episode as it stands, to come back to with [`Self::restore`].
    pub fn snapshot(&self, i: usize) -> Snapshot {
        Snapshot(self.episodes[i].clone())
    }

    /// Puts sub-environment `i` back where `snapshot` was taken, as the first
    /// step of a new episode (the reward stays a share of the snapshot's first distance).
    pub fn restore(&mut self, i: usize, snapshot: &Snapshot) -> Vec<f32> {
        self.episodes[i] = Episode { t: 0, ..snapshot.0.clone() };
        self.observation(&self.episodes[i])
    }

    /// The renderer back, its workers still running.
    pub fn into_renderer(self) -> Renderer {
        self.renderer
    }

    fn feature_dim(&self) -> usize {
        self.bank.targets[0].objective.observation_dim()
    }

    fn observation(&self, e: &Episode) -> Vec<f32> {
        let target = &self.bank.targets[e.target].features;
        e.features
            .iter()
            .zip(target)
            .map(|(r, t)| (r - t) as f32)
            .chain(e.x.iter().map(|&x| x as f32))
            .collect()
    }

    /// A new episode on a target drawn from the bank, at the defaults.
    fn begin(&mut self, i: usize) -> Result<Vec<f32>, RlError> {
        if self.start.is_none() {
            let defaults = self.scene().defaults();
            let job = RenderJob {
                samples: self.opts.samples,
                ..RenderJob::new(defaults, "start.png", self.opts.render_seed)
            };
            let rendered = self.renderer.render(vec![job])?.remove(0);
            self.renders += 1;
            self.start = Some(load_rgb(&rendered.path)?);
        }
        let image = self.start.as_ref().expect("rendered above");
        let target = self.rng.random_range(0..self.bank.targets.len());
        let objective = &self.bank.targets[target].objective;
        let path = std::path::Path::new("start.png");
        let distance =
            objective.distance(image).map_err(|source| TwinError::Objective { path: path.into(), source })?;
        self.episodes[i] = Episode {
            target,
            x: self.scene().action_from_physical(&self.scene().defaults())?,
            features: features(objective, image, path)?,
            distance,
            first_distance: distance,
            t: 0,
        };
        Ok(self.observation(&self.episodes[i]))
    }

    /// The mean distance of the parameters to the target's, as a share of
    /// each range (the normalised box is 2 wide); None for a micrograph.
    fn parameter_error(&self, e: &Episode) -> Option<f64> {
        let target = self.bank.targets[e.target].action.as_ref()?;
        Some(e.x.iter().zip(target).map(|(x, t)| 0.5 * (x - t).abs()).sum::<f64>() / e.x.len() as f64)
    }
}

impl VecEnv for ConditionedTwinEnv {
    fn num_envs(&self) -> usize {
        self.opts.n_envs
    }

    fn observation_space(&self) -> BoxSpace {
        BoxSpace::uniform(self.feature_dim() + self.scene().action_dim(), -1.0, 1.0)
    }

    fn action_space(&self) -> BoxSpace {
        BoxSpace::uniform(self.scene().action_dim(), -1.0, 1.0)
    }

    /// Every episode starts at the defaults on a target drawn from the bank;
    /// `seed` reseeds the draw.
    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<Vec<f32>>, RlError> {
        if let Some(s) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(s);
        }
        (0..self.opts.n_envs).map(|i| self.begin(i)).collect()
    }

    fn step(&mut self, actions: &[Vec<f32>]) -> Result<Vec<VecStep>, RlError> {
        if actions.len() != self.opts.n_envs {
            return Err(RlError::Env(format!(
                "{} actions for {} environments",
                actions.len(),
                self.opts.n_envs
            )));
        }
        let step = self.opts.step_size;
        let moved: Vec<Vec<f64>> = actions
            .iter()
            .zip(&self.episodes)
            .map(|(a, e)| {
                if a.len() != e.x.len() || a.iter().any(|v| v.is_nan()) {
                    return Err(RlError::Env(format!(
                        "an action of {} values, {} expected, or NaN",
                        a.len(),
                        e.x.len()
                    )));
                }
                Ok(e.x
                    .iter()
                    .zip(a)
                    .map(|(x, &d)| (x + step * (d as f64).clamp(-1.0, 1.0)).clamp(-1.0, 1.0))
                    .collect())
            })
            .collect::<Result<_, RlError>>()?;
        let jobs = moved
            .iter()
            .enumerate()
            .map(|(i, x)| {
                Ok(RenderJob {
                    samples: self.opts.samples,
                    ..RenderJob::new(
                        self.scene().physical_from_action(x)?,
                        format!("env{i}.png"),
                        self.opts.render_seed,
                    )
                })
            })
            .collect::<Result<Vec<_>, RlError>>()?;
        let rendered = self.renderer.render(jobs)?;
        self.renders += rendered.len() as u64;
        let mut out = Vec::with_capacity(rendered.len());
        for (i, (x, r)) in moved.into_iter().zip(rendered).enumerate() {
            let image = load_rgb(&r.path)?;
            let objective = &self.bank.targets[self.episodes[i].target].objective;
            let distance = objective
                .distance(&image)
                .map_err(|source| TwinError::Objective { path: r.path.clone(), source })?;
            let features = features(objective, &image, &r.path)?;
            // The parameters rendered, under their names (as the paper's env reports them).
            let mut info: Info = self.scene().physical_from_action(&x)?.into_iter().collect();
            let e = &mut self.episodes[i];
            let reward = (e.distance - distance) / e.first_distance.max(1e-12);
            (e.x, e.features, e.distance, e.t) = (x, features, distance, e.t + 1);
            info.insert("distance".into(), distance);
            info.insert("gain".into(), 1.0 - distance / e.first_distance.max(1e-12));
            if let Some(error) = self.parameter_error(&self.episodes[i]) {
                info.insert("parameter_error".into(), error);
            }
            let last = self.observation(&self.episodes[i]);
            let truncated = self.episodes[i].t >= self.opts.episode_length;
            let (obs, final_obs) = if truncated { (self.begin(i)?, Some(last)) } else { (last, None) };
            out.push(VecStep { obs, reward, terminated: false, truncated, final_obs, info });
        }
        Ok(out)
    }
}
