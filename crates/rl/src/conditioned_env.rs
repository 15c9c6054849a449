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
use tgv_align::{Objective, Reward};
use tgv_render::{load_rgb, RenderJob, Renderer, SceneSpec};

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
    /// Where every episode starts, in the normalised box (None: at the
    /// scene's defaults, as training does).
    pub start: Option<Vec<f64>>,
}

impl Default for ConditionedOptions {
    fn default() -> Self {
        Self { n_envs: 1, episode_length: 8, step_size: 0.25, samples: None, render_seed: 0, start: None }
    }
}

/// Renders of a bank in chunks of [`BANK_CHUNK`], with a bar and a log line
/// every [`BANK_LOG_EVERY`]: a bank of 1,024 is two minutes or more on 2 cores.
fn render_in_chunks(renderer: &Renderer, jobs: &[RenderJob]) -> Result<Vec<tgv_render::Rendered>, RlError> {
    let count = jobs.len();
    let bar = tgv_runtime::progress::bar(count as u64, "renders");
    bar.set_message("the target bank");
    let mut rendered = Vec::with_capacity(count);
    for chunk in jobs.chunks(BANK_CHUNK) {
        rendered.extend(renderer.render(chunk.to_vec())?);
        bar.set_position(rendered.len() as u64);
        if rendered.len() % BANK_LOG_EVERY == 0 || rendered.len() == count {
            tracing::info!(rendered = rendered.len(), of = count, "the target bank");
        }
    }
    bar.finish_and_clear();
    Ok(rendered)
}

/// The normalised parameters of a bank of `count` targets drawn with
/// `seed` in `dim` dimensions, from the middle 80 % of each range: the same
/// seed, the same bank (`align` finds a trained run's bank again by them).
pub fn bank_actions(dim: usize, count: usize, seed: u64) -> Vec<Vec<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..count).map(|_| (0..dim).map(|_| rng.random_range(-BANK_SHARE..=BANK_SHARE)).collect()).collect()
}

/// Cycles seed of the bank's renders.
const BANK_SEED: u64 = 7_919;
/// The bank's renders per call to the pool, between two moves of the bar.
const BANK_CHUNK: usize = 64;
/// A log line after this many of the bank's renders (for logs, where no bar is drawn).
const BANK_LOG_EVERY: usize = 256;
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
        let actions = bank_actions(scene.action_dim(), count, seed);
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
        let rendered = render_in_chunks(renderer, &jobs)?;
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

    /// For every target whose parameters are known, the observation at the
    /// start (`start`: its features and normalised parameters) and at every
    /// other such target's render, each with the action that moves one step
    /// of `step_size` towards it. An agent fitted to them has learnt an
    /// inverse model of the renders (features → parameters) before PPO's
    /// first rollout. Every `HELD_OUT_EVERY`-th target is held out (as
    /// target and as start) to judge the fit on targets it never saw.
    pub fn demonstrations(&self, start: (&[f64], &[f64]), step_size: f64) -> DemonstrationSplit {
        let is_held_out = |j: usize| j % HELD_OUT_EVERY == HELD_OUT_EVERY - 1;
        let mut split = DemonstrationSplit { step_size, ..Default::default() };
        // The bank's points whose parameters are known, then the start (the last point).
        let known: Vec<(usize, &[f64], &[f64])> = self
            .targets
            .iter()
            .enumerate()
            .filter_map(|(j, t)| Some((j, t.features.as_slice(), t.action.as_deref()?)))
            .collect();
        split.points = known
            .iter()
            .map(|&(_, features, x)| DemonstrationPoint::new(features, x))
            .chain([DemonstrationPoint::new(start.0, start.1)])
            .collect();
        let start_point = known.len() as u32;
        for (to, &(j, _, _)) in known.iter().enumerate() {
            let into = if is_held_out(j) { &mut split.held_out } else { &mut split.train };
            let others: Vec<u32> = known
                .iter()
                .enumerate()
                .filter(|&(_, &(i, _, _))| i != j && (is_held_out(j) || !is_held_out(i)))
                .map(|(from, _)| from as u32)
                .collect();
            // A bank past √MAX_DEMONSTRATIONS gives each target an even spread of fewer starts.
            let per_target = (MAX_DEMONSTRATIONS / self.targets.len()).max(1);
            let stride = others.len().div_ceil(per_target).max(1);
            let starts = others.into_iter().skip(j % stride).step_by(stride).chain([start_point]);
            into.extend(starts.map(|from| Pair { from, to: to as u32 }));
        }
        split
    }
}

fn target_objective(
    reward: Reward,
    image: &RgbImage,
    mask: Option<GrayImage>,
    size: (u32, u32),
    path: &std::path::Path,
) -> Result<Objective, RlError> {
    Objective::new(reward, image, mask, size).map_err(|source| source.at(path.to_owned()).into())
}

fn features(objective: &Objective, image: &RgbImage, path: &std::path::Path) -> Result<Vec<f64>, RlError> {
    objective.observation(image).map_err(|source| source.at(path.to_owned()).into())
}

/// A point a demonstration starts or ends at: a render's features and the
/// normalised parameters it was rendered at.
#[derive(Debug, Clone, Default)]
pub struct DemonstrationPoint {
    pub features: Vec<f32>,
    pub x: Vec<f32>,
}

impl DemonstrationPoint {
    fn new(features: &[f64], x: &[f64]) -> Self {
        let f32s = |v: &[f64]| v.iter().map(|&v| v as f32).collect();
        Self { features: f32s(features), x: f32s(x) }
    }
}

/// A demonstration: the agent at point `from`, the target at point `to`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Pair {
    pub from: u32,
    pub to: u32,
}

/// Observations and the actions that answer them: pairs (where the agent
/// is, where the target is) taken from the bank, whose parameters are known,
/// so an inverse model can be fitted without rendering anything more. Kept
/// as pairs of points, not as rows: a bank of 1,024 gives 800,000
/// demonstrations of 778 numbers (2.5 GB as rows) from 1,025 points (3 MB);
/// the fit builds its rows a minibatch at a time.
#[derive(Debug, Clone, Default)]
pub struct DemonstrationSplit {
    /// The bank's points whose parameters are known, then the start.
    pub points: Vec<DemonstrationPoint>,
    /// How far an action of ±1 moves a parameter (the environment's).
    pub step_size: f64,
    /// Demonstrations for fitting.
    pub train: Vec<Pair>,
    /// Held-out ones for judging the fit: no pair in `train` has their
    /// targets as a target or a start.
    pub held_out: Vec<Pair>,
}

// What a pair means, row by row, for the tests; the fit builds its rows as tensors (`ppo::behaviour`).
#[cfg(test)]
impl DemonstrationSplit {
    /// The agent's observation in demonstration `pair` (as the environment gives it).
    pub(crate) fn observation(&self, pair: Pair) -> Vec<f32> {
        let (from, to) = (&self.points[pair.from as usize], &self.points[pair.to as usize]);
        observation_of(&from.features, &to.features, &from.x)
    }

    /// The action that answers it: one step of `step_size` towards the target, each component clipped to ±1.
    pub(crate) fn action(&self, pair: Pair) -> Vec<f32> {
        let (from, to) = (&self.points[pair.from as usize], &self.points[pair.to as usize]);
        let step = self.step_size as f32;
        from.x.iter().zip(&to.x).map(|(f, t)| ((t - f) / step).clamp(-1.0, 1.0)).collect()
    }
}

/// Every `HELD_OUT_EVERY`-th bank target is held out of the fit: no pair
/// the fit sees has it as a target or a start.
const HELD_OUT_EVERY: usize = 8;

/// At most about this many demonstrations (2²⁰), whatever the bank, which
/// bounds an epoch of the fit: a bank of N gives N² of them, all of them up
/// to a bank of 1,024.
const MAX_DEMONSTRATIONS: usize = 1 << 20;

/// The agent's observation: the features of its render minus the target's,
/// then its normalised parameters.
/// (In f64 or, for the bank's demonstration points, f32.)
fn observation_of<T: Copy + Into<f64>>(features: &[T], target: &[T], x: &[T]) -> Vec<f32> {
    let difference = features.iter().zip(target).map(|(&r, &t)| (r.into() - t.into()) as f32);
    difference.chain(x.iter().map(|&x| x.into() as f32)).collect()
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
        observation_of(&e.features, &self.bank.targets[e.target].features, &e.x)
    }

    /// Where every episode starts, normalised.
    fn start_x(&self) -> Result<Vec<f64>, RlError> {
        match &self.opts.start {
            Some(x) => Ok(x.clone()),
            None => Ok(self.scene().action_from_physical(&self.scene().defaults())?),
        }
    }

    /// The render where every episode starts (rendered once, on first use).
    fn start_image(&mut self) -> Result<&RgbImage, RlError> {
        if self.start.is_none() {
            let start = self.scene().physical_from_action(&self.start_x()?)?;
            let job = RenderJob {
                samples: self.opts.samples,
                ..RenderJob::new(start, "start.png", self.opts.render_seed)
            };
            let rendered = self.renderer.render(vec![job])?.remove(0);
            self.renders += 1;
            self.start = Some(load_rgb(&rendered.path)?);
        }
        Ok(self.start.as_ref().expect("rendered above"))
    }

    /// A new episode on a target drawn from the bank, at the start.
    fn begin(&mut self, i: usize) -> Result<Vec<f32>, RlError> {
        self.start_image()?;
        let image = self.start.as_ref().expect("rendered above");
        let target = self.rng.random_range(0..self.bank.targets.len());
        let objective = &self.bank.targets[target].objective;
        let path = std::path::Path::new("start.png");
        let distance = objective.distance(image).map_err(|source| source.at(path))?;
        self.episodes[i] = Episode {
            target,
            x: self.start_x()?,
            features: features(objective, image, path)?,
            distance,
            first_distance: distance,
            t: 0,
        };
        Ok(self.observation(&self.episodes[i]))
    }

    /// What the bank teaches without another render
    /// ([`TargetBank::demonstrations`], from the start's render).
    pub fn demonstrations(&mut self) -> Result<DemonstrationSplit, RlError> {
        let start_x = self.start_x()?;
        let start_image = self.start_image()?.clone();
        let objective = &self.bank.targets[0].objective;
        let start_features = features(objective, &start_image, std::path::Path::new("start.png"))?;
        Ok(self.bank.demonstrations((&start_features, &start_x), self.opts.step_size))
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
            let distance = objective.distance(&image).map_err(|source| source.at(r.path.clone()))?;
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

#[cfg(test)]
mod tests {
    use super::*;

    /// A bank of `n` targets: flat grey images, parameters (k/n − ½) in each of 2 dimensions.
    fn bank(n: usize) -> TargetBank {
        let targets = (0..n)
            .map(|k| {
                let grey = (20 + 20 * k) as u8;
                let image = RgbImage::from_pixel(8, 6, image::Rgb([grey; 3]));
                let objective = Objective::new(Reward::Histogram, &image, None, (8, 6)).unwrap();
                let features = objective.observation(&image).unwrap();
                let x = k as f64 / n as f64 - 0.5;
                BankTarget { action: Some(vec![x, -x]), objective, features }
            })
            .collect();
        TargetBank { targets }
    }

    #[test]
    fn a_bank_s_parameters_come_back_from_its_seed_and_lie_in_the_middle_of_each_range() {
        let a = bank_actions(10, 64, 2026);
        assert_eq!(a, bank_actions(10, 64, 2026), "the same seed, the same bank");
        assert_ne!(a, bank_actions(10, 64, 2027));
        // A larger bank of the same seed starts with the smaller one (align looks targets up by index).
        assert_eq!(&bank_actions(10, 128, 2026)[..64], &a[..]);
        assert!(a.iter().flatten().all(|x| x.abs() <= BANK_SHARE));
        assert!(a.iter().flatten().any(|x| x.abs() > 0.7), "spread over the middle 80 %");
    }

    #[test]
    fn the_bank_demonstrates_a_step_towards_each_target_and_holds_every_eighth_out() {
        let bank = bank(9);
        let dim = bank.targets[0].features.len();
        let start_features = vec![0.0; dim];
        let split = bank.demonstrations((&start_features, &[0.0, 0.0]), 0.25);
        // 8 targets fitted, each from the 7 other fitted ones and the start;
        // target 7 held out, from all 8 others and the start (the last point).
        assert_eq!((split.train.len(), split.held_out.len(), split.points.len()), (8 * 8, 9, 10));
        assert_eq!(split.train[0], Pair { from: 1, to: 0 });
        assert_eq!(split.train[7], Pair { from: 9, to: 0 }, "each target from the start too");
        // The first demonstration: from target 1 towards target 0 (one step of 0.25
        // covers 1/9 of the box: the action is the move over the step, unclipped).
        let (from, to) = (&bank.targets[1], &bank.targets[0]);
        let obs = split.observation(split.train[0]);
        assert_eq!(obs.len(), dim + 2);
        for (o, (f, t)) in obs.iter().zip(from.features.iter().zip(&to.features)) {
            assert!((*o as f64 - (f - t)).abs() < 1e-6);
        }
        let (fx, tx) = (from.action.as_ref().unwrap(), to.action.as_ref().unwrap());
        assert_eq!(&obs[dim..], &[fx[0] as f32, fx[1] as f32]);
        let expected = ((tx[0] - fx[0]) / 0.25) as f32;
        assert!((split.action(split.train[0])[0] - expected).abs() < 1e-6 && expected < 0.0);
        // A move further than a step is clipped to ±1; no held-out target appears in the fit.
        let actions: Vec<f32> = split.train.iter().flat_map(|&p| split.action(p)).collect();
        assert!(actions.iter().all(|a| a.abs() <= 1.0));
        assert!(actions.iter().any(|a| a.abs() == 1.0));
        assert!(split.train.iter().all(|p| p.from != 7 && p.to != 7));
        assert!(split.held_out.iter().all(|p| p.to == 7));
    }
}
