//! The bench's recovery section: does alignment bring the physical
//! parameters back, not just lower the distance? Targets are drawn with a
//! fixed seed from the middle 80 % of each range and rendered with another
//! Cycles seed and 4× the samples the search uses; each method and reward
//! searches them; the errors are fractions of each range, over all
//! parameters and over those the sensitivity analysis at the truth says the
//! view identifies, with each unidentified parameter's combination.

use std::path::Path;

use anyhow::{bail, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{leak, section_dir, Figure, Target};
use tgv_twin::align::analysis::{analyse_at, RewardAnalysis, STEP};
use tgv_twin::align::driver::search;
use tgv_twin::align::identify::TOLERANCE;
use tgv_twin::align::Method;
use tgv_twin::align::{Objective, Recovery, Reward};
use tgv_twin::commands::scene_at_size;
use tgv_twin::report::figure::GroupedBars;
use tgv_twin::twin::{load_rgb, Histogram, Physical, RenderJob, Renderer, RendererOptions, SceneSpec};

/// Targets (by default), their seed, and the search's size and (by default) samples.
pub const TARGETS: usize = 5;
const TARGET_DRAW_SEED: u64 = 2026;
pub const SEARCH_SIZE: (u32, u32) = (128, 96);
pub const SEARCH_SAMPLES: u32 = 16;
/// The targets' samples over the search's: 4×, so that their noise is not the search's.
const TARGET_SAMPLES_OVER_SEARCH: u32 = 4;
/// The budgets reported (the last is the search's length).
const BUDGETS: [usize; 2] = [250, 1000];
/// A refined run's second stage: the shipped scene's own size (256 × 192)
/// at the samples where the view identifies the most (the benchmarks diary (docs/notebook), "What a
/// top view identifies"), for at most this many iterations: about the 104
/// renders that 4 iterations cost when each linearised by finite differences
/// (session 13), now that Broyden's updates make most cost 4.
const REFINE_SAMPLES: u32 = 64;
const REFINE_ITERATIONS: usize = 20;
/// The refinement's target: 4× its samples, as the search's has.
const REFINE_TARGET_SAMPLES: u32 = 256;
/// Where the recovery searches render: their size and samples per pixel
/// (`bench --recovery-size`, `--recovery-samples`); the targets get
/// [`TARGET_SAMPLES_OVER_SEARCH`] × the samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SearchSetting {
    pub size: (u32, u32),
    pub samples: u32,
}

impl std::fmt::Display for SearchSetting {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}×{}, {} spp", self.size.0, self.size.1, self.samples)
    }
}

/// One search the bench compares: a method on a reward, refined or not.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecoveryRun {
    method: Method,
    reward: Reward,
    /// Whether the search's best is then refined at the scene's own size
    /// ([`tgv_twin::align::refine`], as `align --refine`).
    refined: bool,
}

impl RecoveryRun {
    /// `method` on `reward`, not refined.
    const fn search(method: Method, reward: Reward) -> Self {
        Self { method, reward, refined: false }
    }

    const fn refined(self) -> Self {
        Self { refined: true, ..self }
    }

    /// Every run the bench knows, by the names `--recovery-runs` takes.
    pub const ALL: [(&'static str, RecoveryRun); 7] = [
        ("combined-lm", Self::search(Method::Lm, Reward::Combined)),
        ("combined", Self::search(Method::CmaEs, Reward::Combined)),
        ("vias", Self::search(Method::CmaEs, Reward::Vias)),
        ("vias-refined", Self::search(Method::CmaEs, Reward::Vias).refined()),
        ("regions-refined", Self::search(Method::CmaEs, Reward::Regions).refined()),
        ("regions", Self::search(Method::CmaEs, Reward::Regions)),
        ("histogram", Self::search(Method::CmaEs, Reward::Histogram)),
    ];

    /// "cma-es regions, 128×96, 16 spp, refined" (the search's size and samples per pixel).
    fn label(&self, setting: SearchSetting) -> String {
        let refined = if self.refined { ", refined" } else { "" };
        format!("{} {}, {setting}{refined}", self.method.name(), self.reward)
    }

    /// What each row of its summary reports: the best within each budget,
    /// then, refined, the refinement's.
    fn stages(&self) -> Vec<String> {
        let mut stages: Vec<String> = BUDGETS.iter().map(|b| format!("{b} renders")).collect();
        if self.refined {
            stages.push(format!(
                "{} renders + refinement at 256×192, {REFINE_SAMPLES} spp",
                BUDGETS.last().unwrap()
            ));
        }
        stages
    }
}

/// Each run and stage's errors over the targets: means of the means, worsts of the worsts.
fn summary_figures(rows: &[(String, Vec<Recovery>)]) -> Vec<Figure> {
    let mut figures = Vec::new();
    for (label, rows) in rows {
        let finite =
            |f: fn(&Recovery) -> f64| rows.iter().map(f).filter(|v| v.is_finite()).collect::<Vec<_>>();
        let avg = |f| {
            let v = finite(f);
            v.iter().sum::<f64>() / v.len() as f64
        };
        let max = |f| finite(f).into_iter().fold(f64::NAN, f64::max);
        let fig = |what: &str, value: f64, target: Target| Figure {
            name: leak(format!("{label}: {what}")),
            value,
            unit: "range",
            target,
        };
        // Over the identified ones, a target needs at least one: with none, the
        // figure says so instead of an empty mean or maximum that reads as met.
        let identified = |what: &str, value: f64, target: Target| {
            if value.is_nan() {
                fig(&format!("{what}: none identified"), value, Target::None)
            } else {
                fig(what, value, target)
            }
        };
        figures.push(fig("mean error, all parameters", avg(|r| r.mean), Target::None));
        figures.push(fig("worst error, all parameters", max(|r| r.worst), Target::None));
        figures.push(identified(
            "mean error, identified parameters",
            avg(|r| r.mean_identified.unwrap_or(f64::NAN)),
            Target::AtMost(0.05),
        ));
        figures.push(identified(
            "worst error, identified parameters",
            max(|r| r.worst_identified.unwrap_or(f64::NAN)),
            Target::AtMost(0.10),
        ));
        figures.push(identified(
            "worst error, identified combinations",
            max(|r| r.worst_combination.unwrap_or(f64::NAN)),
            Target::AtMost(0.05),
        ));
    }
    figures
}

/// The mean error per parameter of each run, against 5 %.
fn draw_recovery(
    path: &Path,
    runs: &[RecoveryRun],
    setting: SearchSetting,
    targets: usize,
    names: Vec<String>,
    per_parameter: &[Vec<f64>],
) -> Result<()> {
    GroupedBars {
        title: format!(
            "Parameter error after {} renders (then refined, where a run refines), mean over {targets} targets",
            BUDGETS.last().unwrap()
        ),
        y_label: "|error| (fraction of the range, log)".into(),
        groups: names,
        series: runs.iter().zip(per_parameter).map(|(run, e)| (run.label(setting), e.clone())).collect(),
        threshold: Some(("5 % of the range".into(), 0.05)),
        range: (1e-3, 1.0),
    }
    .write_png(path, (1300, 700))?;
    Ok(())
}

/// The first `count` targets' parameters: uniform in the middle 80 % of each
/// range (a smaller count draws the same first targets).
fn draw_targets(spec: &SceneSpec, count: usize) -> Result<Vec<Physical>> {
    let mut rng = ChaCha8Rng::seed_from_u64(TARGET_DRAW_SEED);
    (0..count)
        .map(|_| {
            let action: Vec<f64> =
                (0..spec.action_dim()).map(|_| 2.0 * rng.random_range(0.1..0.9) - 1.0).collect();
            Ok(spec.physical_from_action(&action)?)
        })
        .collect()
}

/// The refinement's stage of the bench: a renderer at the scene's own size
/// and [`REFINE_SAMPLES`], and its hole mask.
struct RefineStage {
    renderer: Renderer,
    mask: image::GrayImage,
}

/// One target as each stage sees it: rendered at the stage's size with 4× its samples.
struct Seen<'a> {
    renderer: &'a Renderer,
    mask: &'a image::GrayImage,
    target: image::RgbImage,
    analyses: Vec<RewardAnalysis>,
}

/// The recovery section: each of `runs` on each of the first `targets`
/// targets, searching at `setting` (the targets at 4× its samples). Each
/// target's errors are logged as it ends, so that a run stopped early keeps
/// what it measured.
pub fn bench_recovery(
    blender: &Path,
    dir: &Path,
    runs: &[RecoveryRun],
    setting: SearchSetting,
    targets: usize,
) -> Result<Vec<Figure>> {
    anyhow::ensure!(setting.samples >= 1, "--recovery-samples must be at least 1");
    anyhow::ensure!(setting.size.0 >= 1 && setting.size.1 >= 1, "--recovery-size must be at least 1x1");
    anyhow::ensure!(targets >= 1, "--recovery-targets must be at least 1");
    let SearchSetting { size: search_size, samples: search_samples } = setting;
    let target_samples = TARGET_SAMPLES_OVER_SEARCH * search_samples;
    let (dir, mesh) = section_dir(dir, "recovery")?;
    let full_scene = tgv_twin::twin::default_scene();
    let search_scene = scene_at_size(&full_scene, &dir, search_size, search_samples)?;
    let mut search_renderer = Renderer::start(
        &RendererOptions::new(blender, &search_scene, &mesh, &dir.join("search")).workers(2),
    )?;
    let full = Renderer::start(&RendererOptions::new(blender, &full_scene, &mesh, &dir.join("full")))?;
    let refine_stage = if runs.iter().any(|r| r.refined) {
        std::fs::create_dir_all(dir.join("refine"))?;
        let scene = scene_at_size(&full_scene, &dir.join("refine"), (0, 0), REFINE_SAMPLES)?;
        let renderer =
            Renderer::start(&RendererOptions::new(blender, &scene, &mesh, &dir.join("refine")).workers(2))?;
        let mask = renderer.hole_mask()?;
        Some(RefineStage { renderer, mask })
    } else {
        None
    };
    let spec = search_renderer.scene().clone();
    let mask = search_renderer.hole_mask()?;
    let names: Vec<String> = spec.parameters.iter().map(|p| p.name.clone()).collect();
    let rewards: Vec<Reward> = runs.iter().map(|r| r.reward).collect();
    let refined_rewards: Vec<Reward> = runs.iter().filter(|r| r.refined).map(|r| r.reward).collect();
    let mut figures = Vec::new();
    // Per run: the per-parameter errors of its last stage, over the targets.
    let mut per_parameter: Vec<Vec<f64>> = vec![vec![0.0; names.len()]; runs.len()];
    let mut summary: Vec<(String, Vec<Recovery>)> = runs
        .iter()
        .flat_map(|run| {
            run.stages()
                .into_iter()
                .map(|stage| (format!("{}, {stage}, {targets} targets", run.label(setting)), Vec::new()))
        })
        .collect();
    let truths = draw_targets(&spec, targets)?;
    // Each truth beside its target (search/target{k}.png), all first, so that
    // `align --target` by hand can be compared with it.
    for (k, truth) in truths.iter().enumerate() {
        tgv_metrology::io_util::write_atomically(
            &dir.join("search").join(format!("target{k}_params.json")),
            |w| {
                serde_json::to_writer_pretty(&mut *w, truth)?;
                std::io::Write::write_all(w, b"\n")
            },
        )?;
    }
    for (k, truth) in truths.iter().enumerate() {
        let seed = 1000 + k as u64;
        let target_job = |name: &str, samples: u32| RenderJob {
            samples: Some(samples),
            ..RenderJob::new(truth.clone(), name, seed)
        };
        let render_target = |renderer: &Renderer, samples: u32| -> Result<image::RgbImage> {
            Ok(load_rgb(
                &renderer.render(vec![target_job(&format!("target{k}.png"), samples)])?.remove(0).path,
            )?)
        };
        let target = render_target(&search_renderer, target_samples)?;
        let target_full = render_target(&full, target_samples)?;
        let (analyses, _) = analyse_at(&search_renderer, truth, &rewards, Some(&mask), STEP, TOLERANCE)?;
        // A refined run's errors are counted over what its refinement's setting identifies.
        let refine_seen = match &refine_stage {
            Some(stage) => Some(Seen {
                renderer: &stage.renderer,
                mask: &stage.mask,
                target: render_target(&stage.renderer, REFINE_TARGET_SAMPLES)?,
                analyses: analyse_at(
                    &stage.renderer,
                    truth,
                    &refined_rewards,
                    Some(&stage.mask),
                    STEP,
                    TOLERANCE,
                )?
                .0,
            }),
            None => None,
        };
        // The full-size floor: the truth at the search's seed and samples, against the target.
        let kl_full = |p: &Physical, name: &str| -> Result<f64> {
            let job = RenderJob { samples: Some(search_samples), ..RenderJob::new(p.clone(), name, 0) };
            let image = load_rgb(&full.render(vec![job])?.remove(0).path)?;
            Ok(Histogram::of_rgb(&target_full).kl_from(&Histogram::of_rgb(&image)))
        };
        let floor = kl_full(truth, "truth.png")?;
        let mut row = 0;
        for (r, run) in runs.iter().enumerate() {
            let (analyses, last_reward) = match (&refine_seen, run.refined) {
                (Some(seen), true) => (&seen.analyses, run.reward),
                _ => (&analyses, run.reward),
            };
            let analysis =
                &analyses.iter().find(|a| a.reward == last_reward).expect("analysed above").analysis;
            let objective = Objective::new(run.reward, &target, Some(mask.clone()), search_size)?;
            let (found, back) = search(
                run.method.black_box().expect("the bench searches with alignment's own methods"),
                search_renderer,
                &objective,
                *BUDGETS.last().unwrap(),
                k as u64,
            )?;
            // Figures at fewer renders than their budgets say are not kept.
            if found.interrupted {
                bail!(
                    "interrupted: target {k}, {} stopped after {} renders",
                    run.label(setting),
                    found.renders
                );
            }
            search_renderer = back;
            let label = run.label(setting);
            // At each stage, the best within it.
            let mut bests: Vec<Physical> =
                BUDGETS.iter().map(|&b| found.best_within(b).unwrap_or(&found.best_params).clone()).collect();
            // Below 1: the objective ranks the truth first and the search missed it;
            // above: the objective prefers a scene that is not the truth.
            let (at_truth, at_best, setting) = match (&refine_seen, run.refined) {
                (Some(seen), true) => {
                    let objective = Objective::new(
                        run.reward,
                        &seen.target,
                        Some(seen.mask.clone()),
                        seen.renderer.size(),
                    )?;
                    let refined = tgv_twin::align::refine::refine(
                        seen.renderer,
                        &objective,
                        &found.best_params,
                        tgv_twin::align::refine::Limits::iterations(REFINE_ITERATIONS, STEP),
                    )?;
                    if refined.interrupted {
                        bail!("interrupted: target {k}, {label}: the refinement stopped");
                    }
                    figures.push(Figure {
                        name: leak(format!(
                            "target {k}, {label}: renders of the refinement ({} iterations)",
                            refined.iterations.len()
                        )),
                        value: refined.renders as f64,
                        unit: "",
                        target: Target::None,
                    });
                    bests.push(refined.best_params.clone());
                    let at_truth = tgv_twin::align::refine::distance_at(seen.renderer, &objective, truth)?;
                    (at_truth, refined.best_distance, format!("256×192, {REFINE_SAMPLES} spp"))
                }
                _ => (
                    tgv_twin::align::search::distance_at(&search_renderer, &objective, truth)?,
                    found.best_kl,
                    setting.to_string(),
                ),
            };
            let name = format!(
                "target {k}, {label}: the objective at the truth / at the best found, {setting} ({at_truth:.4} / {at_best:.4})"
            );
            figures.push(Figure {
                name: leak(name),
                value: at_truth / at_best,
                unit: "×",
                target: Target::None,
            });
            for ((stage, best), stage_name) in bests.iter().enumerate().zip(run.stages()) {
                let recovered = Recovery::of(&spec, truth, best, Some(analysis))?;
                let errors: Vec<String> = recovered
                    .parameters
                    .iter()
                    .map(|p| format!("{} {:.1} %", p.name, 100.0 * p.error))
                    .collect();
                // Every stage's line, so that a run stopped early keeps each.
                tracing::info!(
                    target_index = k,
                    run = %label,
                    stage = %stage_name,
                    // Measured at the last stage's setting only.
                    at_truth_over_best = ?(stage + 1 == bests.len()).then_some(at_truth / at_best),
                    mean_error = recovered.mean,
                    mean_error_identified = ?recovered.mean_identified,
                    errors = %errors.join(", "),
                    best = %serde_json::to_string(best)?,
                    "recovery: a target done"
                );
                let last = stage + 1 == bests.len();
                if last {
                    let errors = recovered.parameters.iter().map(|p| p.error);
                    per_parameter[r].iter_mut().zip(errors).for_each(|(s, v)| *s += v / targets as f64);
                }
                let mean_identified = recovered.mean_identified;
                summary[row + stage].1.push(recovered);
                if !last {
                    continue;
                }
                let ratio = kl_full(best, "best.png")? / floor;
                let name = format!("target {k}, {label}: full-size KL / floor ({floor:.4})");
                figures.push(Figure {
                    name: leak(name),
                    value: ratio,
                    unit: "×",
                    target: Target::AtMost(2.0),
                });
                let seen = analysis.identified().len();
                // No mean over no parameter: say so rather than print NaN over its target.
                figures.push(if let Some(mean) = mean_identified {
                    Figure {
                        name: leak(format!("target {k}, {label}: mean error of the {seen} identified")),
                        value: mean,
                        unit: "range",
                        target: Target::AtMost(0.05),
                    }
                } else {
                    Figure {
                        name: leak(format!("target {k}, {label}: parameters the view identifies here")),
                        value: 0.0,
                        unit: "",
                        target: Target::None,
                    }
                });
            }
            row += bests.len();
        }
    }
    figures.extend(summary_figures(&summary));
    draw_recovery(&dir.join("recovery.png"), runs, setting, targets, names, &per_parameter)?;
    Ok(figures)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Errors 0.02 and 0.3, the first identified or not, no combination resolved.
    fn errors(first_identified: bool) -> Recovery {
        Recovery {
            mean: 0.16,
            worst: 0.3,
            mean_identified: first_identified.then_some(0.02),
            worst_identified: first_identified.then_some(0.02),
            worst_combination: None,
            parameters: Vec::new(),
            pinned: Vec::new(),
            combinations: Vec::new(),
        }
    }

    #[test]
    fn a_summary_over_nothing_identified_says_so_instead_of_meeting_its_target() {
        let rows = vec![("cma-es".to_owned(), vec![errors(false)])];
        let figures = summary_figures(&rows);
        let over_identified: Vec<_> = figures.iter().filter(|f| f.name.contains("identified")).collect();
        assert_eq!(over_identified.len(), 3);
        for f in over_identified {
            assert!(f.name.ends_with("none identified"), "{}", f.name);
            assert!(matches!(f.target, Target::None) && f.value.is_nan(), "{}", f.name);
        }
        let rows = vec![("cma-es".to_owned(), vec![errors(true)])];
        let figures = summary_figures(&rows);
        let mean = figures.iter().find(|f| f.name == "cma-es: mean error, identified parameters").unwrap();
        assert!((mean.value - 0.02).abs() < 1e-12 && matches!(mean.target, Target::AtMost(_)));
        let worst = figures.iter().find(|f| f.name == "cma-es: worst error, all parameters").unwrap();
        assert_eq!(worst.value, 0.3);
        assert!(figures.iter().any(|f| f.name.ends_with("identified combinations: none identified")));
    }
}
