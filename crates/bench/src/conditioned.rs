//! The bench's target-conditioned section (issue 14): a policy trained with
//! `train --conditioned` against CMA-ES on targets it never saw (real
//! Blender, CI size, the `rl` feature).

use std::path::Path;

use anyhow::Result;
use rand::{Rng, SeedableRng};

use super::twin::fixture;
use super::{Figure, Target};
use tgv_twin::align::Method;
use tgv_twin::align::{Recovery, Reward};
use tgv_twin::commands::{self, AlignOptions, PolicyStart};
use tgv_twin::report::figure::BarChart;
use tgv_twin::rl::run::Conditioning;
use tgv_twin::rl::PpoConfig;
use tgv_twin::twin::{Physical, RenderJob, Renderer, RendererOptions, SceneSpec};

/// Training steps of the conditioned policy.
const TRAIN_STEPS: u64 = 4096;
/// The bank the policies are cloned from and trained on (`train
/// --conditioned`'s default, fixed here so that the bench's figures stay
/// comparable if the default moves); the cloning's epochs are the default's.
const BANK: usize = 1024;
/// PPO's rate after behaviour cloning: SB3's 3e-4 undoes the cloned policy
/// in a few updates (session 15, by hand: mean best KL 0.096 → 0.208).
const FINE_TUNE_LEARNING_RATE: f64 = 3e-5;
/// Stop an update when the policy has moved this far from the cloned one.
const FINE_TUNE_TARGET_KL: f64 = 0.01;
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

/// Two conditioned policies on a bank of `BANK` (8 steps per episode): one
/// behaviour-cloned from the bank alone (no PPO step), one cloned and then
/// trained by PPO for `TRAIN_STEPS`. Then aligns each of `TARGETS` unseen
/// targets with each in 32 renders (`ROLLS` rolls; the cloned one from the
/// nearest bank target, `align`'s default, and from the defaults), with the
/// nearest bank target alone (its one render), and with CMA-ES in 32
/// (`ROLLS` rolls) and 500 (one): the mean and median best KL and the mean
/// parameter error of each, and on how many targets each policy does at
/// least as well as CMA-ES at 500.
pub fn bench_conditioned(blender: &Path, dir: &Path) -> Result<Vec<Figure>> {
    let _ = std::fs::remove_dir_all(dir.join("conditioned"));
    let (dir, mesh, _, scene) = fixture(&dir.join("conditioned"))?;
    let bank = Conditioning { bank: BANK, ..Conditioning::default() };
    let (cloned_run, run) = (dir.join("cloned"), dir.join("policy"));
    let cloned = commands::train(&conditioned_run(blender, (&scene, &mesh), &cloned_run, 0, bank))?;
    let trained = commands::train(&commands::TrainOptions {
        ppo: PpoConfig {
            learning_rate: FINE_TUNE_LEARNING_RATE,
            target_kl: Some(FINE_TUNE_TARGET_KL),
            ..conditioned_ppo()
        },
        ..conditioned_run(blender, (&scene, &mesh), &run, TRAIN_STEPS, bank)
    })?;
    let spec = SceneSpec::load(&scene)?;
    let unseen = Unseen { blender, scene: &scene, mesh: &mesh, dir: &dir, spec: &spec };
    let truths = unseen.targets()?;
    let (nearest, defaults) = (PolicyStart::NearestBank, PolicyStart::Defaults);
    let roll = (Method::Policy, POLICY_BUDGET, ROLLS);
    let clone_only = unseen.evaluate(&truths, roll, Some((&cloned_run, nearest)), "cloned")?;
    let from_defaults = unseen.evaluate(&truths, roll, Some((&cloned_run, defaults)), "cloned-defaults")?;
    // The nearest bank target alone: the policy's start, rendered once, no step.
    let lookup =
        unseen.evaluate(&truths, (Method::Policy, 1, 1), Some((&cloned_run, nearest)), "nearest-bank")?;
    let policy = unseen.evaluate(&truths, roll, Some((&run, nearest)), "policy")?;
    let cma_same = unseen.evaluate(&truths, (Method::CmaEs, POLICY_BUDGET, ROLLS), None, "cma-32")?;
    let cma_500 = unseen.evaluate(&truths, (Method::CmaEs, CMA_BUDGET, 1), None, "cma-500")?;
    let figure = |name, value, unit| Figure { name, value, unit, target: Target::None };
    let fit = cloned.conditioned.and_then(|c| c.behaviour_cloning).unwrap_or_default();
    let mut figures = vec![
        figure(
            "cloned policy: training wall time (the bank of 1,024 and 10 epochs, 2 workers)",
            cloned.wall_seconds,
            "s",
        ),
        figure(
            "cloned policy: squared action error on held-out targets before the fit",
            fit.held_out_loss_before.unwrap_or(f64::NAN),
            "",
        ),
        figure(
            "cloned policy: squared action error on held-out targets after the fit",
            fit.held_out_loss.unwrap_or(f64::NAN),
            "",
        ),
        figure(
            "cloned + PPO: training wall time (the bank, then 4,096 steps, 2 workers)",
            trained.wall_seconds,
            "s",
        ),
    ];
    figures.extend(lookup.figures("the bank's target nearest each micrograph, rendered once"));
    figures.extend(clone_only.figures("cloned policy from the nearest bank target, 32 renders (3 rolls)"));
    figures.extend(from_defaults.figures("cloned policy from the defaults, 32 renders (3 rolls)"));
    figures.extend(policy.figures("cloned + PPO policy, 32 renders (3 rolls)"));
    figures.extend(cma_same.figures("CMA-ES, 32 renders (3 rolls)"));
    figures.extend(cma_500.figures("CMA-ES, 500 renders"));
    for (what, scores) in
        [("cloned", &clone_only), ("cloned, from the defaults,", &from_defaults), ("cloned + PPO", &policy)]
    {
        figures.push(figure(
            super::leak(format!("targets where the {what} policy@32 KL ≤ CMA-ES@500 KL (of 10)")),
            scores.at_least_as_good_as(&cma_500) as f64,
            "",
        ));
        figures.push(Figure {
            name: super::leak(format!(
                "{what} policy@32 KL / CMA-ES@500 KL, means over the targets (the issue: ≤ 1)"
            )),
            value: scores.mean_kl() / cma_500.mean_kl(),
            unit: "×",
            target: Target::AtMost(1.0),
        });
    }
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
        policy: Option<(&Path, PolicyStart)>,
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
                error +=
                    100.0 * Recovery::of(self.spec, truth, &report.best_params, None)?.mean / rolls as f64;
            }
            tracing::info!(target = k, tag, kl, error, "unseen target aligned");
            scores.kl.push(kl);
            scores.error.push(error);
        }
        Ok(scores)
    }
}

/// The calibrated scene's bank in stage 2, for the fine-tuned run and the
/// new one alike: an eighth of stage 1's.
const STAGE2_BANK: usize = 128;
/// The paper's stage-2 learning rate, here the rate of the second cloning.
const STAGE2_LEARNING_RATE: f64 = 1e-4;

/// Transfer (issue 14, item 2): a policy cloned in the shipped scene from a
/// bank of `BANK`, then cloned again in the calibrated scene (pitch 165 µm)
/// from a bank of `STAGE2_BANK` at the paper's 1e-4 (`train --resume
/// --clone-epochs`), against a new run cloned there from the same bank
/// (equal renders) and one cloned from `BANK` (8 × the renders), and the
/// shipped scene's policy as it is (no render in the calibrated scene). Each
/// aligns `TARGETS` unseen targets of the calibrated scene in 32 renders
/// (`ROLLS` rolls): the mean and median best KL and the parameter error.
pub fn bench_transfer(blender: &Path, dir: &Path) -> Result<Vec<Figure>> {
    let _ = std::fs::remove_dir_all(dir.join("transfer"));
    let (dir, mesh, _, scene) = fixture(&dir.join("transfer"))?;
    let calibrated = commands::scene_at_size(
        &tgv_twin::twin::shipped("scenes/tgv_array_8x6_calibrated.json"),
        &dir.join("scenes"),
        (128, 96),
        4,
    )?;
    let runs = ["stage1", "finetuned", "scratch", "scratch-large"].map(|r| dir.join(r));
    let [stage1, finetuned, scratch, large] = &runs;
    let [tuned, fresh, fresh_large] = train_transfer(blender, &mesh, (&scene, &calibrated), &runs)?;
    let eval_dir = dir.join("calibrated");
    std::fs::create_dir_all(&eval_dir)?;
    let spec = SceneSpec::load(&calibrated)?;
    let unseen = Unseen { blender, scene: &calibrated, mesh: &mesh, dir: &eval_dir, spec: &spec };
    let truths = unseen.targets()?;
    let policy = (Method::Policy, POLICY_BUDGET, ROLLS);
    // From the defaults: what each policy learnt, not what its bank holds
    // (the as-is policy's bank is of the other scene).
    fn from(run: &Path) -> Option<(&Path, PolicyStart)> {
        Some((run, PolicyStart::Defaults))
    }
    let as_is = unseen.evaluate(&truths, policy, from(stage1), "as-is")?;
    let tuned_scores = unseen.evaluate(&truths, policy, from(finetuned), "finetuned")?;
    let fresh_scores = unseen.evaluate(&truths, policy, from(scratch), "scratch")?;
    let large_scores = unseen.evaluate(&truths, policy, from(large), "scratch-large")?;
    draw_transfer(&dir.join("transfer.png"), [&as_is, &tuned_scores, &fresh_scores, &large_scores])?;
    let figure = |name, value, unit| Figure { name, value, unit, target: Target::None };
    let held_out = |s: &commands::TrainSummary| {
        s.conditioned.and_then(|c| c.behaviour_cloning).and_then(|b| b.held_out_loss).unwrap_or(f64::NAN)
    };
    Ok(vec![
        figure("stage 2: bank renders of the fine-tuned and the small new run", STAGE2_BANK as f64, ""),
        figure("fine-tuned: stage-2 wall time (bank and cloning, 2 workers)", tuned.wall_seconds, "s"),
        figure("from scratch, 128: wall time", fresh.wall_seconds, "s"),
        figure("from scratch, 1,024: wall time", fresh_large.wall_seconds, "s"),
        figure("fine-tuned: squared action error on held-out calibrated targets", held_out(&tuned), ""),
        figure("from scratch, 128: squared action error on held-out targets", held_out(&fresh), ""),
        figure("from scratch, 1,024: squared action error on held-out targets", held_out(&fresh_large), ""),
    ]
    .into_iter()
    .chain(as_is.figures("shipped scene's policy as is, 32 renders (3 rolls)"))
    .chain(tuned_scores.figures("fine-tuned on 128, 32 renders (3 rolls)"))
    .chain(fresh_scores.figures("from scratch on 128, 32 renders (3 rolls)"))
    .chain(large_scores.figures("from scratch on 1,024, 32 renders (3 rolls)"))
    .chain([
        figure(
            "targets where fine-tuned KL ≤ from scratch KL, both on 128 (of 10)",
            tuned_scores.at_least_as_good_as(&fresh_scores) as f64,
            "",
        ),
        Figure::new(
            "fine-tuned KL / from scratch KL, equal renders (128), means (≤ 1)",
            tuned_scores.mean_kl() / fresh_scores.mean_kl(),
            "×",
            Target::AtMost(1.0),
        ),
        figure(
            "fine-tuned on 128 KL / from scratch on 1,024 KL, means",
            tuned_scores.mean_kl() / large_scores.mean_kl(),
            "×",
        ),
    ])
    .collect())
}

/// The transfer's four runs: stage 1 in the shipped scene, then in the
/// calibrated one the fine-tuned run and the two new ones; their summaries.
fn train_transfer(
    blender: &Path,
    mesh: &Path,
    (shipped, calibrated): (&Path, &Path),
    [stage1, finetuned, scratch, large]: &[std::path::PathBuf; 4],
) -> Result<[commands::TrainSummary; 3]> {
    let bank = Conditioning { bank: BANK, ..Conditioning::default() };
    let small = Conditioning { bank: STAGE2_BANK, ..bank };
    commands::train(&conditioned_run(blender, (shipped, mesh), stage1, 0, bank))?;
    let tuned = commands::train(&commands::TrainOptions {
        resume: Some(stage1.clone()),
        conditioned: None,
        restage: commands::Restage {
            bank: Some(STAGE2_BANK),
            bank_seed: None,
            clone_epochs: Some(bank.clone_epochs),
        },
        clone_learning_rate: Some(STAGE2_LEARNING_RATE),
        ..conditioned_run(blender, (calibrated, mesh), finetuned, 0, bank)
    })?;
    let fresh = commands::train(&conditioned_run(blender, (calibrated, mesh), scratch, 0, small))?;
    let fresh_large = commands::train(&conditioned_run(blender, (calibrated, mesh), large, 0, bank))?;
    Ok([tuned, fresh, fresh_large])
}

/// The transfer's bar chart: the mean best KL of each policy on the unseen targets.
fn draw_transfer(path: &Path, [as_is, tuned, fresh, large]: [&Scores; 4]) -> Result<()> {
    BarChart {
        title: "Unseen targets of the calibrated scene: mean best KL in 32 renders".into(),
        y_label: "mean best KL (3 rolls, 10 targets)".into(),
        bars: vec![
            ("shipped scene's policy, 0 renders".into(), as_is.mean_kl()),
            ("fine-tuned, 128 renders".into(), tuned.mean_kl()),
            ("from scratch, 128 renders".into(), fresh.mean_kl()),
            ("from scratch, 1,024 renders".into(), large.mean_kl()),
        ],
    }
    .write_png(path, (1000, 600))?;
    Ok(())
}

/// A new target-conditioned run as the bench trains it: 8 steps per episode,
/// 2 workers, the histogram reward, `conditioning`'s bank and cloning.
fn conditioned_run(
    blender: &Path,
    (scene, mesh): (&Path, &Path),
    out: &Path,
    steps: u64,
    conditioning: Conditioning,
) -> commands::TrainOptions {
    commands::TrainOptions {
        blender: Some(blender.to_owned()),
        scene: Some(scene.to_owned()),
        mesh: Some(mesh.to_owned()),
        out: Some(out.to_owned()),
        steps,
        workers: Some(2),
        episode_length: Some(8),
        ppo: conditioned_ppo(),
        checkpoint_every: 8,
        reward: Some(Reward::Histogram),
        conditioned: Some(conditioning),
        ..Default::default()
    }
}

/// PPO as the bench's conditioned runs have it (session 10's settings).
fn conditioned_ppo() -> PpoConfig {
    PpoConfig { n_steps: 64, batch_size: 64, gamma: 0.9, log_std_init: -1.0, ..PpoConfig::default() }
}

/// One `align` on the histogram reward, 2 workers, seeded by the target's index.
fn align_once(
    blender: &Path,
    (scene, mesh): (&Path, &Path),
    target: &Path,
    out: &Path,
    (method, budget, k): (Method, usize, usize),
    policy: Option<(&Path, PolicyStart)>,
) -> Result<commands::AlignReport> {
    commands::align(&AlignOptions {
        blender: Some(blender.to_owned()),
        scene: Some(scene.to_owned()),
        mesh: Some(mesh.to_owned()),
        method,
        reward: Reward::Histogram,
        budget,
        seed: k as u64,
        workers: 2,
        policy: policy.map(|(run, _)| run.to_owned()),
        policy_start: policy.map_or_else(Default::default, |(_, start)| start),
        ..AlignOptions::new(target.to_owned(), out.to_owned())
    })
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}
