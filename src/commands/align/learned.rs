//! The learned methods of `align`: PPO from scratch, and a policy of
//! `train --conditioned` rolled from the bank render nearest the micrograph.

use std::path::{Path, PathBuf};

#[cfg(feature = "rl")]
use anyhow::Context;
use anyhow::{bail, Result};

use super::options::AlignOptions;
#[cfg(feature = "rl")]
use super::options::PolicyStart;
#[cfg(feature = "rl")]
use super::report::PolicyStarted;
#[cfg(feature = "rl")]
use crate::align::search::SearchResult;
#[cfg(feature = "rl")]
use crate::align::Objective;
#[cfg(feature = "rl")]
use crate::commands::train::twin_ppo;
#[cfg(feature = "rl")]
use crate::rl::{Ppo, RlError, TgvTwinEnv, TwinEnvOptions};
#[cfg(feature = "rl")]
use crate::twin::Physical;
#[cfg(feature = "rl")]
use crate::twin::{self, load_rgb, Renderer, TwinError};

#[cfg(feature = "rl")]
pub(super) fn ppo_search(
    renderer: Renderer,
    objective: &Objective,
    budget: usize,
    seed: u64,
) -> Result<(SearchResult, Renderer)> {
    let spec = renderer.scene().clone();
    let n_envs = renderer.workers();
    let mut agent =
        Ppo::new(objective.observation_dim(), spec.action_dim(), crate::rl::PpoConfig { seed, ..twin_ppo() });
    agent.start_policy_at(&spec.action_from_physical(&spec.defaults())?);
    let opts = TwinEnvOptions { n_envs, ..TwinEnvOptions::default() };
    let mut env = TgvTwinEnv::new(renderer, objective.clone(), opts);
    let best = env.best();
    let (mut curve, mut improvements) = (Vec::new(), Vec::<(usize, f64, Physical)>::new());
    let bar = crate::progress::bar(budget as u64, "renders");
    // The first reset renders once; the rollouts make the rest of the budget.
    let steps = (budget as u64).saturating_sub(1).max(1);
    let learned = agent.learn(&mut env, steps, &mut |agent, _stats, _infos| {
        let renders = agent.total_steps as usize + 1;
        let kl = match best.lock().expect("best: poisoned").as_ref() {
            Some(b) => {
                if improvements.last().is_none_or(|i| b.kl < i.1) {
                    improvements.push((b.at_render as usize, b.kl, b.physical.clone()));
                }
                b.kl
            }
            None => f64::INFINITY,
        };
        curve.push((renders, kl));
        bar.set_position(renders as u64);
        bar.set_message(format!("PPO: best {kl:.4}"));
        Ok(!crate::interrupt::requested() && renders < budget)
    });
    match learned {
        // A stop cut a rollout's render: the best so far stays.
        Err(RlError::Twin(TwinError::Interrupted)) => {}
        r => r?,
    }
    bar.finish_and_clear();
    let best = best.lock().expect("best: poisoned").clone().context("PPO made no render")?;
    let found = SearchResult {
        method: "PPO".into(),
        reward: objective.reward(),
        renders: env.renders as usize,
        best_kl: best.kl,
        best_params: best.physical,
        best_image: best.image,
        best_so_far: curve,
        improvements,
        verification: Vec::new(),
        per_capture: Vec::new(),
        replayed: 0,
        interrupted: crate::interrupt::requested(),
    };
    Ok((found, env.into_renderer()))
}

/// Refuses a policy that cannot align in this scene and reward, before
/// anything starts; warns where it was trained in another scene. (Its
/// dimensions against `spec` are checked where PPO is built in.)
#[cfg_attr(not(feature = "rl"), allow(unused_variables))]
pub(super) fn check_policy(
    opts: &AlignOptions,
    run: &Path,
    scene: &Path,
    spec: &crate::twin::SceneSpec,
) -> Result<()> {
    let (ckpt, info) = policy_run(run)?;
    #[cfg(feature = "rl")]
    {
        let agent = Ppo::load(&ckpt)?;
        let n = spec.action_dim();
        let want = info.reward.observation_dim() + n;
        if (agent.obs_dim(), agent.act_dim()) != (want, n) {
            bail!(
                "{}: the policy takes {} observations and {} actions; {} on reward {} gives {want} and {n}",
                ckpt.display(),
                agent.obs_dim(),
                agent.act_dim(),
                scene.display(),
                info.reward
            );
        }
    }
    if trained_in_another_scene(&info, scene) == Some(true) {
        tracing::warn!(
            "{}: the policy was trained in {}, not in this scene: from the shipped to the \
                 calibrated pitch it aligned as well as a clone made there (docs/notebook, \"Transfer \
                 by cloning\"); where the scenes differ more, `train --resume {} --scene {} --bank 128 \
                 --clone-epochs 10 --clone-lr 1e-4` clones it again on this scene's bank",
            run.display(),
            info.scene.display(),
            run.display(),
            scene.display()
        );
    }
    if info.reward != opts.reward {
        bail!(
            "{}: the policy observes reward {}'s features: align with --reward {}",
            ckpt.display(),
            info.reward,
            info.reward
        );
    }
    Ok(())
}

/// Whether two scene files describe different scenes, their render settings
/// (size, samples, device) and labels aside; None where one cannot be read (a training
/// scene since deleted, say).
fn scenes_differ(a: &Path, b: &Path) -> Option<bool> {
    let content = |p: &Path| -> Option<serde_json::Value> {
        let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(p).ok()?).ok()?;
        let v_mut = v.as_object_mut()?;
        for label in ["render", "name", "description"] {
            v_mut.remove(label);
        }
        Some(v)
    };
    Some(content(a)? != content(b)?)
}

/// Whether `scene` is another scene than the one the run `info` trained in,
/// render settings and labels aside. Once the run's scene file is gone (the
/// folder of the `run` that made a cached policy since removed), by the
/// SHA-256 recorded of it: the same file is the same scene, another unknown.
fn trained_in_another_scene(info: &crate::rl::run::RunInfo, scene: &Path) -> Option<bool> {
    if !info.scene.is_file() {
        let same = crate::rl::run::sha256_file(scene).ok()? == info.scene_sha256;
        return same.then_some(false);
    }
    scenes_differ(&info.scene, scene)
}

/// The newest checkpoint of `run` and its run's info; refused unless the
/// run is a conditioned one (the paper's policy knows one target).
fn policy_run(run: &Path) -> Result<(PathBuf, crate::rl::run::RunInfo)> {
    let ckpt = crate::rl::run::resolve_checkpoint(run)?;
    let info = crate::rl::run::checkpoint_info(&ckpt)?;
    if info.conditioned.is_none() {
        bail!(
            "{}: not a conditioned run (`train --conditioned`): its policy knows one target",
            ckpt.display()
        );
    }
    Ok((ckpt, info))
}

/// A bank target (normalised parameters, index, distance), or why the bank does not fit.
#[cfg(feature = "rl")]
type BankMatch = std::result::Result<(Vec<f64>, usize, f64), String>;

/// The bank target of a conditioned run (its last stage's bank, found again
/// by its count and seed) whose render in the run folder is nearest the
/// target: its normalised parameters, index and distance. Where the bank
/// does not fit (trained in another scene or at other samples, its renders
/// gone or of another size), why not.
#[cfg(feature = "rl")]
pub(super) fn nearest_bank_target(
    ckpt: &Path,
    info: &crate::rl::run::RunInfo,
    renderer: &Renderer,
    objective: &Objective,
    scene: &Path,
) -> Result<BankMatch> {
    let c = info.conditioned.expect("policy_run checks it");
    let renders = ckpt.parent().and_then(Path::parent).map(|run| run.join("renders"));
    let (size, samples) = (renderer.size(), renderer.scene().render.samples);
    // Without samples of its own the bank took its scene's; once that file is
    // gone, `scene` is the same file (its SHA-256 matched).
    let trained_in = if info.scene.is_file() { info.scene.as_path() } else { scene };
    let why = if trained_in_another_scene(info, scene) != Some(false) {
        format!("its bank is of {}, not of this scene", info.scene.display())
    } else if info
        .samples
        .map_or_else(|| twin::SceneSpec::load(trained_in).map(|s| s.render.search_samples()), Ok)?
        != samples
    {
        format!("its bank was rendered at other samples per pixel than this search's {samples}")
    } else {
        let mut nearest: Option<(usize, f64)> = None;
        for i in 0..c.bank {
            let path = renders.as_ref().map(|r| r.join(format!("bank-{i}.png")));
            let Some(image) = path.as_ref().and_then(|p| load_rgb(p).ok()) else {
                nearest = None;
                break;
            };
            if (image.width(), image.height()) != size {
                nearest = None;
                break;
            }
            let d = objective.distance(&image).map_err(|e| e.at(path.clone().unwrap_or_default()))?;
            if nearest.is_none_or(|(_, best)| d < best) {
                nearest = Some((i, d));
            }
        }
        if let Some((i, d)) = nearest {
            let dim = renderer.scene().action_dim();
            let x = crate::rl::conditioned_env::bank_actions(dim, c.bank, c.bank_seed).swap_remove(i);
            return Ok(Ok((x, i, d)));
        }
        format!("its bank's {} renders are not all in the run folder at {} × {}", c.bank, size.0, size.1)
    };
    Ok(Err(format!("the run's bank does not fit: {why}")))
}

/// Where the policy's first episode starts: the bank's target nearest the
/// micrograph (its action), or the defaults (None), and what to report of it.
#[cfg(feature = "rl")]
fn policy_start(
    start: PolicyStart,
    ckpt: &Path,
    info: &crate::rl::run::RunInfo,
    renderer: &Renderer,
    objective: &Objective,
    scene: &Path,
) -> Result<(Option<Vec<f64>>, PolicyStarted)> {
    Ok(match start {
        PolicyStart::Defaults => (None, PolicyStarted::at_defaults(None)),
        PolicyStart::NearestBank => match nearest_bank_target(ckpt, info, renderer, objective, scene)? {
            Ok((x, i, d)) => {
                let s = PolicyStarted {
                    bank_target: Some(i),
                    bank_distance: Some(d),
                    ..PolicyStarted::at_defaults(None)
                };
                (Some(x), s)
            }
            Err(why) => {
                tracing::warn!("the policy starts at the scene's defaults: {why}");
                (None, PolicyStarted::at_defaults(Some(why)))
            }
        },
    })
}

/// The one-target environment the policy rolls in, from its start (the
/// nearest bank target or the defaults): the env, the start's parameters,
/// and where it started for the report.
#[cfg(feature = "rl")]
fn policy_env(
    renderer: Renderer,
    objective: &Objective,
    opts: &AlignOptions,
    scene: &Path,
    (ckpt, info): (&Path, &crate::rl::run::RunInfo),
) -> Result<(crate::rl::ConditionedTwinEnv, Physical, PolicyStarted)> {
    use crate::rl::{ConditionedOptions, ConditionedTwinEnv, TargetBank};
    let image = load_rgb(&opts.target)?;
    let (start_x, mut started) = policy_start(opts.policy_start, ckpt, info, &renderer, objective, scene)?;
    let bank = TargetBank::of_image(objective.clone(), &image, &opts.target)?;
    let env_opts = ConditionedOptions {
        n_envs: 1,
        // The env never truncates: the restarts of `policy_search` are its own.
        episode_length: opts.budget,
        step_size: info.conditioned.expect("policy_run checks it").step_size,
        samples: None,
        render_seed: 0,
        start: start_x.clone(),
    };
    // `check` matched the policy's spaces to the scene's and the reward's.
    let env = ConditionedTwinEnv::new(renderer, bank, env_opts);
    let start = match &start_x {
        Some(x) => env.scene().physical_from_action(x)?,
        None => env.scene().defaults(),
    };
    started.params = start.clone();
    Ok((env, start, started))
}

/// A conditioned run's policy (`train --conditioned`) rolled on the target
/// for the budget's renders: its mean action for one trained episode from
/// the start (the nearest bank target or the defaults, `opts.policy_start`),
/// then restarts from the best point with sampled actions (seeded by
/// `opts.seed`); the best render is kept.
#[cfg(feature = "rl")]
pub(super) fn policy_search(
    renderer: Renderer,
    objective: &Objective,
    opts: &AlignOptions,
    scene: &Path,
    run: &Path,
) -> Result<(SearchResult, Renderer, PolicyStarted)> {
    use crate::rl::VecEnv;
    use rand::SeedableRng;
    let (ckpt, info) = policy_run(run)?;
    let agent = Ppo::load(&ckpt)?;
    let (budget, seed) = (opts.budget, opts.seed);
    let (mut env, start, started) = policy_env(renderer, objective, opts, scene, (&ckpt, &info))?;
    let best_image = env.renderer().out_dir().join("policy_best.png");
    let start_names: Vec<String> = start.keys().cloned().collect();
    let mut obs = env.reset(Some(0))?;
    std::fs::copy(env.renderer().out_dir().join("start.png"), &best_image)?;
    let first = env.first_distance(0);
    let (mut best, mut best_params) = (first, start);
    let (mut curve, mut improvements) = (vec![(1, first)], vec![(1, first, best_params.clone())]);
    // The policy's mean for one episode of the length it was trained on, from
    // the defaults; then, every such episode, back to the best point so far,
    // with actions drawn from the policy's Gaussian (its mean from the same
    // state would retrace the same renders).
    let episode = info.episode_length.max(1);
    let (mut best_state, mut t, mut restarted) = (env.snapshot(0), 0, false);
    let mut noise = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let bar = crate::progress::bar(budget as u64, "renders");
    for renders in 2..=budget {
        if crate::interrupt::requested() {
            break;
        }
        if t == episode {
            (obs, t, restarted) = (vec![env.restore(0, &best_state)], 0, true);
        }
        let action = if restarted { agent.sample(&obs, &mut noise) } else { agent.predict(&obs) };
        let step = match env.step(&action) {
            Err(RlError::Twin(TwinError::Interrupted)) => break,
            r => r?.remove(0),
        };
        t += 1;
        let distance = step.info["distance"];
        if distance < best {
            let rendered = start_names.iter().map(|n| (n.clone(), step.info[n])).collect();
            (best, best_params) = (distance, rendered);
            std::fs::copy(env.renderer().out_dir().join("env0.png"), &best_image)?;
            improvements.push((renders, best, best_params.clone()));
            best_state = env.snapshot(0);
        }
        curve.push((renders, best));
        obs = vec![step.obs];
        bar.set_position(renders as u64);
        bar.set_message(format!("policy: best {best:.4}"));
    }
    bar.finish_and_clear();
    let found = SearchResult {
        method: "policy".into(),
        reward: objective.reward(),
        renders: env.renders as usize,
        best_kl: best,
        best_params,
        best_image,
        best_so_far: curve,
        improvements,
        verification: Vec::new(),
        per_capture: Vec::new(),
        replayed: 0,
        interrupted: crate::interrupt::requested(),
    };
    Ok((found, env.into_renderer(), started))
}
