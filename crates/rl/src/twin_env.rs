//! The digital twin as a vectorised Gymnasium-style environment: the action
//! is the scene schema's [-1, 1]^n, Blender renders it (one pool batch per
//! step for all sub-environments), the observation and the reward come from
//! the [`Objective`]: with the paper's `histogram`, the render's 768-bin
//! histogram and −KL(Q‖P) against the target micrograph.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use super::env::{BoxSpace, Info, VecEnv, VecStep};
use super::RlError;
use tgv_align::Objective;
use tgv_render::{Physical, RenderJob, Renderer, SceneSpec};

/// How the reward follows from the distance d to the target.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RewardScale {
    /// −d, the paper's.
    #[default]
    Linear,
    /// −ln d: each halving of the distance is worth the same, so that the
    /// few renders far off (d 10–20 beside a best of 0.1) do not set every
    /// advantage's scale.
    Log,
}

impl RewardScale {
    pub fn reward(self, distance: f64) -> f64 {
        match self {
            RewardScale::Linear => -distance,
            RewardScale::Log => -distance.max(1e-9).ln(),
        }
    }
}

#[derive(Debug, Clone)]
pub struct TwinEnvOptions {
    /// Sub-environments stepped together (one render each per step).
    pub n_envs: usize,
    /// Steps per episode; episodes are truncated there.
    pub episode_length: usize,
    /// Override of the scene's samples per pixel.
    pub samples: Option<u32>,
    /// Cycles seed of every render: the same parameters give the same image,
    /// so the reward carries no render noise from one step to the next.
    pub render_seed: u64,
    /// Where every episode starts (None: the scene's defaults, the paper's start).
    pub start: Option<Physical>,
    pub reward_scale: RewardScale,
}

impl Default for TwinEnvOptions {
    fn default() -> Self {
        Self {
            n_envs: 1,
            episode_length: 16,
            samples: None,
            render_seed: 0,
            start: None,
            reward_scale: RewardScale::Linear,
        }
    }
}

/// The lowest distance seen (`kl`: the KL for the paper's histogram, the
/// objective's distance for another reward), its parameters and a copy of its render.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Best {
    pub kl: f64,
    pub physical: Physical,
    pub image: PathBuf,
    pub at_render: u64,
    /// KL of the first render, at the scene's default parameters.
    pub initial_kl: f64,
}

/// The environment's best so far, readable while PPO holds the environment.
pub type SharedBest = Arc<Mutex<Option<Best>>>;

/// One sub-environment's render: what the agent observes and its score.
#[derive(Debug, Clone)]
pub struct EnvRender {
    /// The objective's observation (the paper's: the 768-bin histogram).
    pub obs: Vec<f32>,
    /// The objective's distance to the target (the paper's: KL(target ‖ render)).
    pub kl: f64,
    pub image: PathBuf,
}

pub struct TgvTwinEnv {
    renderer: Renderer,
    objective: Objective,
    opts: TwinEnvOptions,
    t: Vec<usize>,
    initial_obs: Option<Vec<f32>>,
    best: SharedBest,
    /// Renders made so far (resets included).
    pub renders: u64,
}

impl TgvTwinEnv {
    /// The environment over a started renderer (one worker per
    /// sub-environment is the natural size); the best render is copied to
    /// `best.png` in the renderer's folder.
    pub fn new(renderer: Renderer, objective: Objective, opts: TwinEnvOptions) -> Self {
        let t = vec![0; opts.n_envs];
        Self { renderer, objective, opts, t, initial_obs: None, best: SharedBest::default(), renders: 0 }
    }

    pub fn scene(&self) -> &SceneSpec {
        self.renderer.scene()
    }

    /// The lowest-KL render so far; it stays current while training runs.
    pub fn best(&self) -> SharedBest {
        self.best.clone()
    }

    pub fn objective(&self) -> &Objective {
        &self.objective
    }

    pub fn renderer(&self) -> &Renderer {
        &self.renderer
    }

    /// Renders each set of physical values and scores it against the target.
    pub fn render(&mut self, physical: &[Physical]) -> Result<Vec<EnvRender>, RlError> {
        let jobs: Vec<RenderJob> = physical
            .iter()
            .enumerate()
            .map(|(i, p)| RenderJob {
                samples: self.opts.samples,
                ..RenderJob::new(p.clone(), format!("env{i}.png"), self.opts.render_seed)
            })
            .collect();
        let scored = tgv_align::score(&self.renderer, &self.objective, jobs)?;
        let mut out = Vec::with_capacity(scored.len());
        for (p, s) in physical.iter().zip(scored) {
            self.renders += 1;
            self.keep_if_best(s.distance, p, &s.rendered.path)?;
            out.push(EnvRender {
                obs: s.observation.iter().map(|&x| x as f32).collect(),
                kl: s.distance,
                image: s.rendered.path,
            });
        }
        Ok(out)
    }

    fn keep_if_best(&self, kl: f64, physical: &Physical, image: &std::path::Path) -> Result<(), RlError> {
        let mut best = self.best.lock().expect("best: poisoned");
        if best.as_ref().is_none_or(|b| kl < b.kl) {
            let copy = self.renderer.out_dir().join("best.png");
            std::fs::copy(image, &copy)?;
            let initial_kl = best.as_ref().map_or(kl, |b| b.initial_kl);
            *best = Some(Best {
                kl,
                physical: physical.clone(),
                image: copy,
                at_render: self.renders,
                initial_kl,
            });
        }
        Ok(())
    }

    /// The renderer back, its workers still running.
    pub fn into_renderer(self) -> Renderer {
        self.renderer
    }

    /// Shuts the workers down cleanly.
    pub fn close(self) {
        self.renderer.shutdown();
    }
}

impl VecEnv for TgvTwinEnv {
    fn num_envs(&self) -> usize {
        self.opts.n_envs
    }

    fn observation_space(&self) -> BoxSpace {
        BoxSpace::uniform(self.objective.observation_dim(), 0.0, 1.0)
    }

    fn action_space(&self) -> BoxSpace {
        BoxSpace::uniform(self.scene().action_dim(), -1.0, 1.0)
    }

    /// Every episode starts from the render at the start (the scene's
    /// default parameters unless given).
    fn reset(&mut self, _seed: Option<u64>) -> Result<Vec<Vec<f32>>, RlError> {
        self.t.iter_mut().for_each(|t| *t = 0);
        if self.initial_obs.is_none() {
            let start = self.opts.start.clone().unwrap_or_else(|| self.scene().defaults());
            self.initial_obs = Some(self.render(&[start])?.remove(0).obs);
        }
        Ok(vec![self.initial_obs.clone().expect("rendered above"); self.opts.n_envs])
    }

    fn step(&mut self, actions: &[Vec<f32>]) -> Result<Vec<VecStep>, RlError> {
        let physical: Vec<Physical> = actions
            .iter()
            .map(|a| {
                self.scene()
                    .physical_from_action(&a.iter().map(|&x| x as f64).collect::<Vec<_>>())
                    .map_err(RlError::from)
            })
            .collect::<Result<_, _>>()?;
        let rendered = self.render(&physical)?;
        let initial = self.initial_obs.clone();
        let scale = self.opts.reward_scale;
        Ok(rendered
            .into_iter()
            .zip(physical)
            .enumerate()
            .map(|(i, (EnvRender { obs, kl, .. }, p))| {
                self.t[i] += 1;
                let mut info: Info = p.into_iter().collect();
                info.insert("kl".into(), kl);
                let truncated = self.t[i] >= self.opts.episode_length;
                if truncated {
                    self.t[i] = 0;
                }
                let (obs, final_obs) = match (truncated, &initial) {
                    (true, Some(first)) => (first.clone(), Some(obs)),
                    _ => (obs, None),
                };
                VecStep { obs, reward: scale.reward(kl), terminated: false, truncated, final_obs, info }
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::RewardScale;

    #[test]
    fn the_log_scale_counts_each_halving_the_same() {
        assert_eq!(RewardScale::Linear.reward(0.25), -0.25);
        let step = |d: f64| RewardScale::Log.reward(d / 2.0) - RewardScale::Log.reward(d);
        assert!((step(10.0) - step(0.1)).abs() < 1e-12 && (step(0.1) - 2f64.ln()).abs() < 1e-12);
        // A distance of zero (a render equal to its target) stays finite.
        assert!(RewardScale::Log.reward(0.0).is_finite());
    }
}
