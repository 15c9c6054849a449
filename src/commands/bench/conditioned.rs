//! The bench's target-conditioned section (issue 14): a policy trained with
//! `train --conditioned` against CMA-ES on targets it never saw (real
//! Blender, CI size, the `rl` feature).

use std::path::Path;

use anyhow::Result;
use rand::{Rng, SeedableRng};

use super::twin::fixture;
use super::{Figure, Target};
use crate::commands::{self, AlignOptions, Method};
use crate::rl::run::Conditioning;
use crate::rl::PpoConfig;
use crate::twin::{Physical, RenderJob, Renderer, RendererOptions, Reward, SceneSpec, Timeouts};

/// Training steps of the conditioned policy.
const TRAIN_STEPS: u64 = 4096;
/// Unseen targets, drawn with this seed (not the bank's) from the middle 80 % of each range.
const TARGETS: usize = 3;
const TARGET_SEED: u64 = 99;
/// The budgets: the policy's, and the one CMA-ES is measured at too.
const POLICY_BUDGET: usize = 32;
const CMA_BUDGET: usize = 500;

/// Trains a conditioned policy (bank of 32, 8 steps per episode) for
/// `TRAIN_STEPS`, then aligns each unseen target with it in 32 renders and
/// with CMA-ES in 32 and 500: the mean best KL and mean parameter error of each.
pub fn bench_conditioned(blender: &Path, dir: &Path) -> Result<Vec<Figure>> {
    let _ = std::fs::remove_dir_all(dir.join("conditioned"));
    let (dir, mesh, _, scene) = fixture(&dir.join("conditioned"))?;
    let run = dir.join("policy");
    let trained = commands::train(&commands::TrainOptions {
        blender: Some(blender.to_owned()),
        scene: Some(scene.clone()),
        mesh: Some(mesh.clone()),
        out: Some(run.clone()),
        steps: TRAIN_STEPS,
        workers: Some(2),
        episode_length: Some(8),
        ppo: PpoConfig {
            n_steps: 64,
            batch_size: 64,
            gamma: 0.9,
            log_std_init: -1.0,
            ..PpoConfig::default()
        },
        checkpoint_every: 8,
        reward: Some(Reward::Histogram),
        conditioned: Some(Conditioning::default()),
        ..Default::default()
    })?;
    let spec = SceneSpec::load(&scene)?;
    let truths = unseen_targets(&spec, blender, &scene, &mesh, &dir)?;
    let mut rows = vec![(0.0, 0.0); 3];
    for (k, truth) in truths.iter().enumerate() {
        let runs =
            [(Method::Policy, POLICY_BUDGET), (Method::CmaEs, POLICY_BUDGET), (Method::CmaEs, CMA_BUDGET)];
        for (row, (method, budget)) in rows.iter_mut().zip(runs) {
            let report = commands::align(&AlignOptions {
                blender: Some(blender.to_owned()),
                backend: Default::default(),
                scene: Some(scene.clone()),
                mesh: Some(mesh.clone()),
                target: dir.join(format!("target-{k}.png")),
                out: dir.join(format!("align-{k}-{}-{budget}", method.name())),
                method,
                reward: Reward::Histogram,
                mask: None,
                budget,
                resolution: (0, 0),
                samples: 0,
                seed: k as u64,
                workers: 2,
                identify: false,
                timeouts: Timeouts::default(),
                policy: (method == Method::Policy).then(|| run.clone()),
            })?;
            row.0 += report.best_distance / TARGETS as f64;
            row.1 += 100.0 * parameter_error(&spec, &report.best_params, truth) / TARGETS as f64;
        }
    }
    let [policy, cma_same, cma_500] = [rows[0], rows[1], rows[2]];
    let figure = |name, value, unit| Figure { name, value, unit, target: Target::None };
    Ok(vec![
        figure("conditioned policy: training wall time (4,096 steps, 2 workers)", trained.wall_seconds, "s"),
        figure("policy, 32 renders: mean best KL over 3 unseen targets", policy.0, ""),
        figure("CMA-ES, 32 renders: mean best KL", cma_same.0, ""),
        figure("CMA-ES, 500 renders: mean best KL", cma_500.0, ""),
        figure("policy, 32 renders: mean parameter error", policy.1, "%"),
        figure("CMA-ES, 32 renders: mean parameter error", cma_same.1, "%"),
        figure("CMA-ES, 500 renders: mean parameter error", cma_500.1, "%"),
        Figure {
            name: "policy@32 KL / CMA-ES@500 KL (the issue: ≤ 1)",
            value: policy.0 / cma_500.0,
            unit: "×",
            target: Target::AtMost(1.0),
        },
    ])
}

/// `TARGETS` parameter sets from the middle 80 % of each range, rendered as
/// `target-K.png` with a Cycles seed no search uses.
fn unseen_targets(
    spec: &SceneSpec,
    blender: &Path,
    scene: &Path,
    mesh: &Path,
    dir: &Path,
) -> Result<Vec<Physical>> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(TARGET_SEED);
    let truths: Vec<Physical> = (0..TARGETS)
        .map(|_| {
            let action: Vec<f64> = (0..spec.action_dim()).map(|_| rng.random_range(-0.8..=0.8)).collect();
            spec.physical_from_action(&action)
        })
        .collect::<Result<_, _>>()?;
    let renderer =
        Renderer::start(&RendererOptions::new(blender, scene, mesh, &dir.join("targets")).workers(2))?;
    let jobs = truths
        .iter()
        .enumerate()
        .map(|(k, p)| RenderJob::new(p.clone(), format!("target-{k}.png"), 4242 + k as u64));
    for (k, r) in renderer.render(jobs.collect())?.into_iter().enumerate() {
        std::fs::copy(&r.path, dir.join(format!("target-{k}.png")))?;
    }
    Ok(truths)
}

/// The mean distance of `found` from `truth`, as a share of each parameter's range.
fn parameter_error(spec: &SceneSpec, found: &Physical, truth: &Physical) -> f64 {
    let n = spec.parameters.len() as f64;
    spec.parameters.iter().map(|p| (found[&p.name] - truth[&p.name]).abs() / (p.max - p.min)).sum::<f64>() / n
}
