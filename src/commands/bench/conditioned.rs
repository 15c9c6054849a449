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
/// Unseen targets, drawn with this seed (not the bank's) from the middle 80 % of each range:
/// 10, as 3 could not tell the methods apart (per-target ratios 0.37–12.6 in session 10).
const TARGETS: usize = 10;
const TARGET_SEED: u64 = 99;
/// Rolls of each short run per target, seeds apart (the policy's restarts and
/// CMA-ES's population draw): one roll's luck is not the method's.
const ROLLS: usize = 3;
/// The budgets: the policy's, and the one CMA-ES is measured at too.
const POLICY_BUDGET: usize = 32;
const CMA_BUDGET: usize = 500;

/// Trains a conditioned policy (bank of 32, 8 steps per episode) for
/// `TRAIN_STEPS`, then aligns each of `TARGETS` unseen targets with it in 32
/// renders (`ROLLS` rolls) and with CMA-ES in 32 (`ROLLS` rolls) and 500 (one):
/// the mean and median best KL and the mean parameter error of each, and on how
/// many targets the policy does at least as well as CMA-ES at 500.
pub fn bench_conditioned(blender: &Path, dir: &Path) -> Result<Vec<Figure>> {
    let _ = std::fs::remove_dir_all(dir.join("conditioned"));
    let (dir, mesh, _, scene) = fixture(&dir.join("conditioned"))?;
    let run = dir.join("policy");
    let trained = commands::train(&conditioned_run(blender, &scene, &mesh, &run, TRAIN_STEPS))?;
    let spec = SceneSpec::load(&scene)?;
    let unseen = Unseen { blender, scene: &scene, mesh: &mesh, dir: &dir, spec: &spec };
    let truths = unseen.targets()?;
    let policy = unseen.evaluate(&truths, (Method::Policy, POLICY_BUDGET, ROLLS), Some(&run), "policy")?;
    let cma_same = unseen.evaluate(&truths, (Method::CmaEs, POLICY_BUDGET, ROLLS), None, "cma-32")?;
    let cma_500 = unseen.evaluate(&truths, (Method::CmaEs, CMA_BUDGET, 1), None, "cma-500")?;
    let figure = |name, value, unit| Figure { name, value, unit, target: Target::None };
    let mut figures = vec![figure(
        "conditioned policy: training wall time (4,096 steps, 2 workers)",
        trained.wall_seconds,
        "s",
    )];
    figures.extend(policy.figures("policy, 32 renders (3 rolls)"));
    figures.extend(cma_same.figures("CMA-ES, 32 renders (3 rolls)"));
    figures.extend(cma_500.figures("CMA-ES, 500 renders"));
    figures.push(figure(
        "targets where the policy@32 KL ≤ CMA-ES@500 KL (of 10)",
        policy.at_least_as_good_as(&cma_500) as f64,
        "",
    ));
    figures.push(Figure {
        name: "policy@32 KL / CMA-ES@500 KL, means over the targets (the issue: ≤ 1)",
        value: policy.mean_kl() / cma_500.mean_kl(),
        unit: "×",
        target: Target::AtMost(1.0),
    });
    Ok(figures)
}

/// Each unseen target's best KL and parameter error (%), meaned over its rolls.
struct Scores {
    kl: Vec<f64>,
    error: Vec<f64>,
}

impl Scores {
    fn mean_kl(&self) -> f64 {
        mean(&self.kl)
    }

    fn figures(&self, what: &'static str) -> Vec<Figure> {
        let figure =
            |name: String, value, unit| Figure { name: super::leak(name), value, unit, target: Target::None };
        vec![
            figure(format!("{what}: mean best KL over {TARGETS} unseen targets"), self.mean_kl(), ""),
            figure(format!("{what}: median best KL"), super::median(self.kl.clone()), ""),
            figure(format!("{what}: mean parameter error"), mean(&self.error), "%"),
        ]
    }

    /// The targets on which these scores' KL is at most `other`'s.
    fn at_least_as_good_as(&self, other: &Scores) -> usize {
        self.kl.iter().zip(&other.kl).filter(|(a, b)| a <= b).count()
    }
}

/// The unseen targets of one scene, and how a method aligns them.
struct Unseen<'a> {
    blender: &'a Path,
    scene: &'a Path,
    mesh: &'a Path,
    dir: &'a Path,
    spec: &'a SceneSpec,
}

impl Unseen<'_> {
    /// `TARGETS` parameter sets from the middle 80 % of each range, rendered as
    /// `target-K.png` with a Cycles seed no search uses.
    fn targets(&self) -> Result<Vec<Physical>> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(TARGET_SEED);
        let spec = self.spec;
        let truths: Vec<Physical> = (0..TARGETS)
            .map(|_| {
                let action: Vec<f64> = (0..spec.action_dim()).map(|_| rng.random_range(-0.8..=0.8)).collect();
                spec.physical_from_action(&action)
            })
            .collect::<Result<_, _>>()?;
        let renderer = Renderer::start(
            &RendererOptions::new(self.blender, self.scene, self.mesh, &self.dir.join("targets")).workers(2),
        )?;
        let jobs = truths
            .iter()
            .enumerate()
            .map(|(k, p)| RenderJob::new(p.clone(), format!("target-{k}.png"), 4242 + k as u64));
        for (k, r) in renderer.render(jobs.collect())?.into_iter().enumerate() {
            std::fs::copy(&r.path, self.dir.join(format!("target-{k}.png")))?;
        }
        Ok(truths)
    }

    /// Aligns every target with `method` in `budget` renders, `rolls` times
    /// (seeds target × rolls + roll), into `align-K-R-{tag}/`.
    fn evaluate(
        &self,
        truths: &[Physical],
        (method, budget, rolls): (Method, usize, usize),
        policy: Option<&Path>,
        tag: &str,
    ) -> Result<Scores> {
        let mut scores = Scores { kl: Vec::new(), error: Vec::new() };
        for (k, truth) in truths.iter().enumerate() {
            let (mut kl, mut error) = (0.0, 0.0);
            for roll in 0..rolls {
                let report = align_once(
                    self.blender,
                    (self.scene, self.mesh),
                    &self.dir.join(format!("target-{k}.png")),
                    &self.dir.join(format!("align-{k}-{roll}-{tag}")),
                    (method, budget, k * rolls + roll),
                    policy,
                )?;
                kl += report.best_distance / rolls as f64;
                error += 100.0 * parameter_error(self.spec, &report.best_params, truth) / rolls as f64;
            }
            tracing::info!(target = k, tag, kl, error, "unseen target aligned");
            scores.kl.push(kl);
            scores.error.push(error);
        }
        Ok(scores)
    }
}

/// Stage-2 steps of the transfer section, for the fine-tuned run and the new one alike.
const STAGE2_STEPS: u64 = 2048;
/// The paper's stage-2 learning rate.
const STAGE2_LEARNING_RATE: f64 = 1e-4;
/// Updates at the end of a stage whose mean gain is its "final" gain.
const LAST_UPDATES: usize = 4;

/// Transfer (issue 14, item 2): a conditioned policy trained in the shipped
/// scene for `TRAIN_STEPS`, then fine-tuned in the calibrated scene (pitch
/// 165 µm) at the paper's 1e-4 for `STAGE2_STEPS`, against a new run trained
/// there for the same steps. Compared at equal renders: the mean gain over the
/// stage's updates and over its last ones, and each policy's best KL and
/// parameter error in 32 renders (`ROLLS` rolls) on `TARGETS` unseen targets
/// of the calibrated scene.
pub fn bench_transfer(blender: &Path, dir: &Path) -> Result<Vec<Figure>> {
    let _ = std::fs::remove_dir_all(dir.join("transfer"));
    let (dir, mesh, _, scene) = fixture(&dir.join("transfer"))?;
    let calibrated = commands::scene_at_size(
        &crate::twin::shipped("scenes/tgv_array_8x6_calibrated.json"),
        &dir.join("scenes"),
        (128, 96),
        4,
    )?;
    let (stage1, finetuned, scratch) = (dir.join("stage1"), dir.join("finetuned"), dir.join("scratch"));
    commands::train(&conditioned_run(blender, &scene, &mesh, &stage1, TRAIN_STEPS))?;
    let tuned = commands::train(&commands::TrainOptions {
        resume: Some(stage1),
        scene: Some(calibrated.clone()),
        learning_rate: Some(STAGE2_LEARNING_RATE),
        ..conditioned_run(blender, &calibrated, &mesh, &finetuned, STAGE2_STEPS)
    })?;
    let fresh = commands::train(&conditioned_run(blender, &calibrated, &mesh, &scratch, STAGE2_STEPS))?;
    let tuned_curve = gains(&tuned.run, tuned.total_steps - tuned.steps_this_stage)?;
    let fresh_curve = gains(&fresh.run, 0)?;
    draw_transfer(&dir.join("transfer.png"), &tuned_curve, &fresh_curve)?;
    let (tuned_curve, fresh_curve): (Vec<f64>, Vec<f64>) =
        (tuned_curve.iter().map(|p| p.1).collect(), fresh_curve.iter().map(|p| p.1).collect());
    let eval_dir = dir.join("calibrated");
    std::fs::create_dir_all(&eval_dir)?;
    let spec = SceneSpec::load(&calibrated)?;
    let unseen = Unseen { blender, scene: &calibrated, mesh: &mesh, dir: &eval_dir, spec: &spec };
    let truths = unseen.targets()?;
    let policy = (Method::Policy, POLICY_BUDGET, ROLLS);
    let tuned_scores = unseen.evaluate(&truths, policy, Some(&finetuned), "finetuned")?;
    let fresh_scores = unseen.evaluate(&truths, policy, Some(&scratch), "scratch")?;
    let last = |v: &[f64]| mean(&v[v.len().saturating_sub(LAST_UPDATES)..]);
    let figure = |name, value, unit| Figure { name, value, unit, target: Target::None };
    Ok(vec![
        figure("stage 2: renders per run (steps and the start; bank aside)", tuned.renders as f64, ""),
        figure("fine-tuned: mean gain over stage 2's updates", mean(&tuned_curve), ""),
        figure("from scratch: mean gain over stage 2's updates", mean(&fresh_curve), ""),
        figure("fine-tuned: mean gain of the last 4 updates", last(&tuned_curve), ""),
        figure("from scratch: mean gain of the last 4 updates", last(&fresh_curve), ""),
    ]
    .into_iter()
    .chain(tuned_scores.figures("fine-tuned, 32 renders (3 rolls)"))
    .chain(fresh_scores.figures("from scratch, 32 renders (3 rolls)"))
    .chain([
        figure(
            "targets where fine-tuned KL ≤ from scratch KL (of 10)",
            tuned_scores.at_least_as_good_as(&fresh_scores) as f64,
            "",
        ),
        Figure {
            name: "fine-tuned KL / from scratch KL at 32 renders, means (≤ 1)",
            value: tuned_scores.mean_kl() / fresh_scores.mean_kl(),
            unit: "×",
            target: Target::AtMost(1.0),
        },
    ])
    .collect())
}

/// Each update's (steps since `start`, mean gain 1 − d / d₀ of its rollout) in a run's metrics.
fn gains(run: &Path, start: u64) -> Result<Vec<(f64, f64)>> {
    Ok(crate::rl::run::RunDir::at(run)
        .read_metrics()?
        .iter()
        .filter_map(|m| Some(((m.stats.total_steps - start) as f64, *m.stats.info_means.get("gain")?)))
        .collect())
}

/// `transfer.png`: both stage-2 learning curves on the renders of the stage.
fn draw_transfer(path: &Path, tuned: &[(f64, f64)], fresh: &[(f64, f64)]) -> Result<()> {
    use crate::report::figure::{LineChart, Mark, Series};
    let series = |name: &str, points: &[(f64, f64)]| Series {
        name: name.into(),
        points: points.to_vec(),
        mark: Mark::LineAndDots,
    };
    LineChart {
        title: "Stage 2 in the calibrated scene: fine-tuned against from scratch".into(),
        x_label: "stage-2 renders".into(),
        y_label: "mean gain per step (1 − KL / KL₀)".into(),
        series: vec![
            series("fine-tuned from the shipped scene's policy (lr 1e-4)", tuned),
            series("from scratch (lr 3e-4)", fresh),
        ],
    }
    .write_png(path, (1000, 600))?;
    Ok(())
}

/// A new target-conditioned run as the bench trains it: a bank of 32, 8 steps
/// per episode, 2 workers, the histogram reward.
fn conditioned_run(
    blender: &Path,
    scene: &Path,
    mesh: &Path,
    out: &Path,
    steps: u64,
) -> commands::TrainOptions {
    commands::TrainOptions {
        blender: Some(blender.to_owned()),
        scene: Some(scene.to_owned()),
        mesh: Some(mesh.to_owned()),
        out: Some(out.to_owned()),
        steps,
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
    }
}

/// One `align` on the histogram reward, 2 workers, seeded by the target's index.
fn align_once(
    blender: &Path,
    (scene, mesh): (&Path, &Path),
    target: &Path,
    out: &Path,
    (method, budget, k): (Method, usize, usize),
    policy: Option<&Path>,
) -> Result<commands::AlignReport> {
    commands::align(&AlignOptions {
        blender: Some(blender.to_owned()),
        backend: Default::default(),
        scene: Some(scene.to_owned()),
        mesh: Some(mesh.to_owned()),
        target: target.to_owned(),
        out: out.to_owned(),
        method,
        reward: Reward::Histogram,
        mask: None,
        match_noise: commands::MatchNoise::No,
        budget,
        resolution: (0, 0),
        samples: 0,
        refine: 0,
        refine_samples: 0,
        seed: k as u64,
        workers: 2,
        identify: false,
        timeouts: Timeouts::default(),
        policy: policy.map(Path::to_owned),
    })
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

/// The mean distance of `found` from `truth`, as a share of each parameter's range.
fn parameter_error(spec: &SceneSpec, found: &Physical, truth: &Physical) -> f64 {
    let n = spec.parameters.len() as f64;
    spec.parameters.iter().map(|p| (found[&p.name] - truth[&p.name]).abs() / (p.max - p.min)).sum::<f64>() / n
}
