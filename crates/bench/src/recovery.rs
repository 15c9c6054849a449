//! The bench's recovery section: does alignment bring the physical
//! parameters back, not just lower the distance? Targets are drawn with a
//! fixed seed from the middle 80 % of each range and rendered with another
//! Cycles seed and 4× the samples the search uses; each method and reward
//! searches them; the errors are fractions of each range, over all
//! parameters and over those the sensitivity analysis at the truth says the
//! view identifies, with each unidentified parameter's combination.

use std::path::Path;

use anyhow::{bail, Result};

use super::targets::{draw_targets, uninformed_figure};
use super::{leak, section_dir, Figure, Target};
use tgv_twin::align::analysis::{analyse_at, RewardAnalysis, STEP};
use tgv_twin::align::driver::search;
use tgv_twin::align::identify::TOLERANCE;
use tgv_twin::align::search::View;
use tgv_twin::align::Method;
use tgv_twin::align::{Objective, Recovery, Reward};
use tgv_twin::commands::scene_at_size;
use tgv_twin::report::figure::GroupedBars;
use tgv_twin::twin::{load_rgb, Histogram, Physical, RenderJob, Renderer, RendererOptions, SceneSpec};

/// Targets (by default), their seed, and the search's size and (by default) samples.
pub const TARGETS: usize = 5;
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
    let (dir, mesh) = section_dir(dir, "recovery")?;
    let (section, mut search_renderer) = Section::start(blender, &dir, &mesh, runs, setting)?;
    let names: Vec<String> = section.spec.parameters.iter().map(|p| p.name.clone()).collect();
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
    let truths = draw_targets(&section.spec, targets)?;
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
        let seen = section.see(&search_renderer, k, truth, runs)?;
        let mut row = 0;
        for (r, run) in runs.iter().enumerate() {
            let outcome;
            (outcome, search_renderer) = section.recover(&seen, run, search_renderer)?;
            figures.extend(outcome.figures);
            let errors =
                outcome.stages.last().expect("every run has a stage").parameters.iter().map(|p| p.error);
            per_parameter[r].iter_mut().zip(errors).for_each(|(s, v)| *s += v / targets as f64);
            for (stage, recovered) in outcome.stages.into_iter().enumerate() {
                summary[row + stage].1.push(recovered);
            }
            row += run.stages().len();
        }
    }
    figures.extend(summary_figures(&summary));
    figures.push(uninformed_figure("recovery", &section.spec, &truths)?);
    draw_recovery(&dir.join("recovery.png"), runs, setting, targets, names, &per_parameter)?;
    Ok(figures)
}

/// What the section renders with, beside the search's own renderer: the
/// full-size one (the targets' floor), the refinement's, and the search's mask.
struct Section {
    spec: SceneSpec,
    setting: SearchSetting,
    mask: image::GrayImage,
    full: Renderer,
    refine: Option<RefineStage>,
}

/// One target as every stage sees it.
struct SeenTarget<'a> {
    k: usize,
    truth: &'a Physical,
    /// At the search's setting, with its analyses at the truth.
    search: image::RgbImage,
    analyses: Vec<RewardAnalysis>,
    /// At full size: the floor is the truth rendered as the search renders, against it.
    full: image::RgbImage,
    floor: f64,
    refine: Option<Seen<'a>>,
}

/// One run on one target: its figures, and the recovery at each of its stages.
struct RunOutcome {
    figures: Vec<Figure>,
    stages: Vec<Recovery>,
}

impl Section {
    /// The renderers (the search's handed back beside), started once for every target.
    fn start(
        blender: &Path,
        dir: &Path,
        mesh: &Path,
        runs: &[RecoveryRun],
        setting: SearchSetting,
    ) -> Result<(Self, Renderer)> {
        let full_scene = tgv_twin::twin::default_scene();
        let search_scene = scene_at_size(&full_scene, dir, setting.size, setting.samples)?;
        let search = Renderer::start(
            &RendererOptions::new(blender, &search_scene, mesh, &dir.join("search")).workers(2),
        )?;
        let full = Renderer::start(&RendererOptions::new(blender, &full_scene, mesh, &dir.join("full")))?;
        let refine = if runs.iter().any(|r| r.refined) {
            std::fs::create_dir_all(dir.join("refine"))?;
            let scene = scene_at_size(&full_scene, &dir.join("refine"), (0, 0), REFINE_SAMPLES)?;
            let renderer = Renderer::start(
                &RendererOptions::new(blender, &scene, mesh, &dir.join("refine")).workers(2),
            )?;
            let mask = renderer.hole_mask()?;
            Some(RefineStage { renderer, mask })
        } else {
            None
        };
        let (spec, mask) = (search.scene().clone(), search.hole_mask()?);
        Ok((Self { spec, setting, mask, full, refine }, search))
    }

    /// Target `k` rendered at each stage's setting (another Cycles seed, 4× the
    /// samples), the analyses at the truth, and the full-size floor.
    fn see<'a>(
        &'a self,
        search: &Renderer,
        k: usize,
        truth: &'a Physical,
        runs: &[RecoveryRun],
    ) -> Result<SeenTarget<'a>> {
        let render_target = |renderer: &Renderer, samples: u32| -> Result<image::RgbImage> {
            let job = RenderJob {
                samples: Some(samples),
                ..RenderJob::new(truth.clone(), format!("target{k}.png"), 1000 + k as u64)
            };
            Ok(load_rgb(&renderer.render(vec![job])?.remove(0).path)?)
        };
        let target_samples = TARGET_SAMPLES_OVER_SEARCH * self.setting.samples;
        let (target, full) =
            (render_target(search, target_samples)?, render_target(&self.full, target_samples)?);
        let rewards: Vec<Reward> = runs.iter().map(|r| r.reward).collect();
        let refined_rewards: Vec<Reward> = runs.iter().filter(|r| r.refined).map(|r| r.reward).collect();
        let (analyses, _) = analyse_at(search, truth, &rewards, Some(&self.mask), STEP, TOLERANCE)?;
        // A refined run's errors are counted over what its refinement's setting identifies.
        let refine = match &self.refine {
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
        let mut seen = SeenTarget { k, truth, search: target, analyses, full, floor: 0.0, refine };
        seen.floor = self.kl_full(&seen, truth, "truth.png")?;
        Ok(seen)
    }

    /// The full-size KL of `p`, rendered at the search's seed and samples, from the target.
    fn kl_full(&self, seen: &SeenTarget, p: &Physical, name: &str) -> Result<f64> {
        let job = RenderJob { samples: Some(self.setting.samples), ..RenderJob::new(p.clone(), name, 0) };
        let image = load_rgb(&self.full.render(vec![job])?.remove(0).path)?;
        Ok(Histogram::of_rgb(&seen.full).kl_from(&Histogram::of_rgb(&image)))
    }

    /// `run` on one target: the search, then (refined) the refinement; hands the renderer back.
    fn recover(
        &self,
        seen: &SeenTarget,
        run: &RecoveryRun,
        renderer: Renderer,
    ) -> Result<(RunOutcome, Renderer)> {
        let (k, truth, label) = (seen.k, seen.truth, run.label(self.setting));
        let refined_seen = seen.refine.as_ref().filter(|_| run.refined);
        let analyses = refined_seen.map_or(&seen.analyses, |s| &s.analyses);
        let analysis = &analyses.iter().find(|a| a.reward == run.reward).expect("analysed above").analysis;
        let objective = Objective::new(run.reward, &seen.search, Some(self.mask.clone()), self.setting.size)?;
        let (found, renderer) = search(
            run.method.black_box().expect("the bench searches with alignment's own methods"),
            renderer,
            &objective,
            *BUDGETS.last().unwrap(),
            k as u64,
            None,
        )?;
        // Figures at fewer renders than their budgets say are not kept.
        if found.interrupted {
            bail!("interrupted: target {k}, {label} stopped after {} renders", found.renders);
        }
        let mut figures = Vec::new();
        // At each stage, the best within it.
        let mut bests: Vec<Physical> =
            BUDGETS.iter().map(|&b| found.best_within(b).unwrap_or(&found.best_params).clone()).collect();
        // Below 1: the objective ranks the truth first and the search missed it;
        // above: the objective prefers a scene that is not the truth.
        let (at_truth, at_best, setting) = match refined_seen {
            Some(seen) => {
                let (figure, best, at_truth, at_best) =
                    refine_run(seen, run.reward, (k, &label), truth, &found.best_params)?;
                figures.push(figure);
                bests.push(best);
                (at_truth, at_best, format!("256×192, {REFINE_SAMPLES} spp"))
            }
            None => (
                tgv_twin::align::search::distance_at(&[View::only(&renderer, &objective)], truth)?,
                found.best_kl,
                self.setting.to_string(),
            ),
        };
        figures.push(Figure::new(
            leak(format!("target {k}, {label}: the objective at the truth / at the best found, {setting} ({at_truth:.4} / {at_best:.4})")),
            at_truth / at_best,
            "×",
            Target::None,
        ));
        let mut stages = Vec::new();
        for ((stage, best), stage_name) in bests.iter().enumerate().zip(run.stages()) {
            let recovered = Recovery::of(&self.spec, truth, best, Some(analysis))?;
            let last = stage + 1 == bests.len();
            log_stage(k, &label, &stage_name, last.then_some(at_truth / at_best), &recovered, best)?;
            if last {
                figures.extend(self.last_stage_figures(
                    seen,
                    &label,
                    analysis.identified().len(),
                    &recovered,
                    best,
                )?);
            }
            stages.push(recovered);
        }
        Ok((RunOutcome { figures, stages }, renderer))
    }

    /// A run's figures at its last stage: the full-size KL over the floor, and
    /// the mean error of what the view identifies (or that it identifies none).
    fn last_stage_figures(
        &self,
        seen: &SeenTarget,
        label: &str,
        identified: usize,
        recovered: &Recovery,
        best: &Physical,
    ) -> Result<Vec<Figure>> {
        let (k, floor) = (seen.k, seen.floor);
        let ratio = self.kl_full(seen, best, "best.png")? / floor;
        let kl = Figure::new(
            leak(format!("target {k}, {label}: full-size KL / floor ({floor:.4})")),
            ratio,
            "×",
            Target::AtMost(2.0),
        );
        // No mean over no parameter: say so rather than print NaN over its target.
        let error = match recovered.mean_identified {
            Some(mean) => Figure::new(
                leak(format!("target {k}, {label}: mean error of the {identified} identified")),
                mean,
                "range",
                Target::AtMost(0.05),
            ),
            None => Figure::new(
                leak(format!("target {k}, {label}: parameters the view identifies here")),
                0.0,
                "",
                Target::None,
            ),
        };
        Ok(vec![kl, error])
    }
}

/// A refined run's second stage: the refinement from the search's best at the
/// refinement's setting. Its figure (the renders it took), its best, and the
/// objective at the truth and at that best.
fn refine_run(
    seen: &Seen,
    reward: Reward,
    (k, label): (usize, &str),
    truth: &Physical,
    from: &Physical,
) -> Result<(Figure, Physical, f64, f64)> {
    let objective = Objective::new(reward, &seen.target, Some(seen.mask.clone()), seen.renderer.size())?;
    let limits = tgv_twin::align::refine::Limits::iterations(REFINE_ITERATIONS, STEP);
    let refined = tgv_twin::align::refine::refine(seen.renderer, &objective, from, limits)?;
    if refined.interrupted {
        bail!("interrupted: target {k}, {label}: the refinement stopped");
    }
    let figure = Figure::new(
        leak(format!(
            "target {k}, {label}: renders of the refinement ({} iterations)",
            refined.iterations.len()
        )),
        refined.renders as f64,
        "",
        Target::None,
    );
    let at_truth = tgv_twin::align::refine::distance_at(seen.renderer, &objective, truth)?;
    Ok((figure, refined.best_params, at_truth, refined.best_distance))
}

/// Every stage's line, so that a run stopped early keeps each.
fn log_stage(
    k: usize,
    label: &str,
    stage: &str,
    at_truth_over_best: Option<f64>,
    recovered: &Recovery,
    best: &Physical,
) -> Result<()> {
    let errors: Vec<String> =
        recovered.parameters.iter().map(|p| format!("{} {:.1} %", p.name, 100.0 * p.error)).collect();
    tracing::info!(
        target_index = k,
        run = %label,
        stage = %stage,
        // Measured at the last stage's setting only.
        at_truth_over_best = ?at_truth_over_best,
        mean_error = recovered.mean,
        mean_error_identified = ?recovered.mean_identified,
        errors = %errors.join(", "),
        best = %serde_json::to_string(best)?,
        "recovery: a target done"
    );
    Ok(())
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
