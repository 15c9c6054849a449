//! The bench's paper-workflow section: `run`'s two stages on micrographs
//! they were not tuned on. Stage 1 trains PPO in the idealised scene (pitch
//! 150), stage 2 resumes it in the calibrated scene (pitch 165, the target's),
//! each at `run`'s defaults; random search and CMA-ES get the same render
//! budget in the calibrated scene. Targets: the recovery section's draw (the
//! middle 80 % of each range) and the shipped demo target, each rendered in
//! the calibrated scene at `run`'s size and [`TARGET_SAMPLES`].
//!
//! Each (target, setting) is appended to `paper_workflow.jsonl` as it ends,
//! so that a stopped bench resumes at the target in flight.

use std::path::Path;
use std::time::Instant;

use anyhow::Result;
use serde::{Deserialize, Serialize};

use super::targets::{draw_targets, uninformed_figure};
use super::{jsonl, leak, section_dir, Figure, Target};
use tgv_twin::align::Recovery;
use tgv_twin::commands::{
    self, calibrated_scene, paper_stages, policy_made, read_params, PipelineOptions, WarmStart,
};
use tgv_twin::report::figure::GroupedBars;
use tgv_twin::rl::run::Conditioning;
use tgv_twin::rl::run::RunDir;
use tgv_twin::twin::{self, Histogram, Physical, RenderJob, Renderer, RendererOptions, SceneSpec};
use truth::{rescore, summarize_rescored, truths_own_kls, TruthKl};

mod truth;

/// Drawn targets; the demo target comes on top.
pub const TARGETS: usize = 5;
/// The micrographs' samples (the user micrograph had 32).
const TARGET_SAMPLES: u32 = 32;
/// How many of the targets each target of issue 46 asks for (of 6).
const OF_SIX: usize = 5;

/// A setting: the name the log keeps, and how it departs from `run`'s defaults.
type Setting = (&'static str, fn(&mut PipelineOptions));

/// `--paper-settings`' names of [`SETTINGS`], in their order.
pub const SETTING_NAMES: [&str; 3] = ["paper", "cold", "run"];

/// The settings compared. (Measured on the first two targets and dropped, their
/// lines kept in the log: stage 2 from stage 1's best at stage 1's std and
/// lr 1e-4, with and without the log reward; from there with std 0.1 at lr
/// 1e-4; the same at lr 3e-3 annealed with the paper's reward.)
const SETTINGS: [Setting; 3] = [
    ("the paper's", |o| *o = o.clone().paper_stages()),
    // `run --no-policy`.
    ("log reward; from stage 1's best, std 0.1, lr 3e-3 annealed", |o| {
        *o = PipelineOptions {
            out: o.out.clone(),
            blender: o.blender.clone(),
            seed: o.seed,
            warm_start: WarmStart::Cold,
            ..Default::default()
        }
    }),
    // `run`: warm, from the section's one policy, made before the first target.
    ("the same, stage 1 warm-started from a cloned policy", |o| {
        let section = o.out.parent().and_then(Path::parent).expect("out is section/target/setting");
        *o = PipelineOptions {
            out: o.out.clone(),
            blender: o.blender.clone(),
            seed: o.seed,
            warm_start: WarmStart::Policy(section.join(POLICY)),
            ..Default::default()
        }
    }),
];

/// The warm start's policy folder in the section, made once for every target.
const POLICY: &str = "policy";
/// Its bank's seed. Not the default (2026), which is the targets' own draw
/// seed: the bank's first targets would be the bench's targets.
const POLICY_BANK_SEED: u64 = 1;

/// One method's best: its KL to the target and its parameters' errors.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Found {
    kl: f64,
    /// Mean and worst error over the parameters, in fractions of each range.
    mean_error: f64,
    worst_error: f64,
}

/// One target under one setting, as the log keeps it.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Outcome {
    target: String,
    setting: String,
    stage1: Found,
    stage2: Found,
    /// Stage 1's best parameters rendered in stage 2's scene: what the
    /// transfer starts from.
    transfer_kl: f64,
    /// Stage 1's mean KL over its last update's rollout (where stage 2's
    /// policy leaves off), None in a log written before it was kept.
    #[serde(default)]
    stage1_last_mean_kl: Option<f64>,
    /// Stage 2's mean KL over its first and its last update's rollout.
    stage2_first_mean_kl: f64,
    stage2_last_mean_kl: f64,
    /// Random search and CMA-ES (the first setting's outcome only: the
    /// baselines do not depend on PPO's settings).
    baselines: Vec<(String, Found)>,
    seconds: f64,
}

/// What the section runs.
#[derive(Debug, Clone)]
pub struct Section {
    /// Drawn targets besides the demo target.
    pub targets: usize,
    /// The settings run, of [`SETTING_NAMES`] (all when empty).
    pub settings: Vec<String>,
    /// The seed of PPO and the baselines (`run --seed`); the targets are drawn from their own.
    pub seed: u64,
}

/// The section over the first `targets` drawn targets and the demo target,
/// for the settings named.
pub fn bench_paper_workflow(blender: &Path, dir: &Path, section: &Section) -> Result<Vec<Figure>> {
    let Section { targets, ref settings, seed } = *section;
    let (dir, mesh) = section_dir(dir, "paper-workflow")?;
    let base =
        PipelineOptions { blender: Some(blender.to_owned()), out: dir.clone(), seed, ..Default::default() };
    let scene = calibrated_scene(&base)?;
    let spec = SceneSpec::load(&scene)?;
    let mut truths: Vec<(String, Physical)> = draw_targets(&spec, targets)?
        .into_iter()
        .enumerate()
        .map(|(k, t)| (format!("drawn {k}"), t))
        .collect();
    truths.push(("demo".into(), read_params(&twin::shipped("scenes/demo_target_params.json"), &spec)?));
    let micrographs = render_targets(&base, &scene, &mesh, &truths)?;
    let targets = Targets { scene: &scene, mesh: &mesh, truths: &truths, micrographs: &micrographs };
    let truth_kls = truths_own_kls(&base, &targets)?;

    let log = dir.join("paper_workflow.jsonl");
    let mut done: Vec<Outcome> = jsonl::read(&log)?;
    make_policy(&base, &mesh)?;
    // Drawn from the log at the start and after each target, so that a long run shows what it has.
    let figure = dir.join("paper_workflow.png");
    draw(&figure, &done, &truths, &truth_kls)?;
    for ((name, truth), micrograph) in truths.iter().zip(&micrographs) {
        let chosen = SETTINGS
            .iter()
            .zip(SETTING_NAMES)
            .filter(|(_, n)| settings.is_empty() || settings.iter().any(|s| s == n));
        for ((setting, apply), _) in chosen {
            if done.iter().any(|o| &o.target == name && o.setting == *setting) {
                continue;
            }
            // The baselines once per target, with whichever setting runs first.
            let baselines = !done.iter().any(|o| &o.target == name && !o.baselines.is_empty());
            let mut opts = PipelineOptions { out: dir.join(slug(name)).join(slug(setting)), ..base.clone() };
            apply(&mut opts);
            let stage1_from = trained_stage1(&dir.join(slug(name)), &opts)?;
            let outcome = one_target(
                &opts,
                (&mesh, micrograph),
                (name, truth, &spec),
                (setting, baselines),
                stage1_from.as_deref(),
            )?;
            jsonl::append(&log, &outcome)?;
            done.push(outcome);
            draw(&figure, &done, &truths, &truth_kls)?;
        }
    }
    let rescored = rescore(&base, &targets)?;
    let mut figures = summarize(&done, &truths, &truth_kls);
    figures.extend(summarize_rescored(&rescored));
    let truth_values: Vec<Physical> = truths.iter().map(|(_, t)| t.clone()).collect();
    figures.push(uninformed_figure("paper-workflow", &spec, &truth_values)?);
    Ok(figures)
}

/// The warm start's conditioned policy in stage 1's scene, as `run --policy`
/// makes it but from a bank of [`POLICY_BANK_SEED`]; kept once made.
fn make_policy(base: &PipelineOptions, mesh: &Path) -> Result<()> {
    let policy = base.out.join(POLICY);
    if policy_made(&policy) {
        return Ok(());
    }
    // A making that stopped before its checkpoint starts again.
    let _ = std::fs::remove_dir_all(&policy);
    let conditioning = Conditioning { bank_seed: POLICY_BANK_SEED, ..Default::default() };
    // As in tgv-twin-ppo, where `run` makes it (from here on this process keeps freed memory).
    tgv_twin::alloc::keep_freed_memory();
    let made = commands::make_policy(base, mesh, &policy, conditioning)?;
    tracing::info!(seconds = made.wall_seconds, "the warm start's policy made");
    Ok(())
}

/// A stage 1 that another setting trained on this target as `opts` would
/// (the settings differ in the reward's scale and in stage 2), to copy rather than train again.
fn trained_stage1(target_dir: &Path, opts: &PipelineOptions) -> Result<Option<std::path::PathBuf>> {
    // A warm-started stage 1 is its own.
    if opts.warm_start != WarmStart::Cold {
        return Ok(None);
    }
    let Ok(entries) = std::fs::read_dir(target_dir) else { return Ok(None) };
    for entry in entries {
        let stage1 = entry?.path().join("stage1");
        if stage1.parent() == Some(opts.out.as_path()) || !stage1.join("best.json").is_file() {
            continue;
        }
        // Only a finished stage 1: a stopped one has a best.json too.
        let run = RunDir::at(&stage1);
        let finished = run.read_metrics()?.last().is_some_and(|m| m.stats.total_steps >= opts.steps_stage1);
        if finished && run.read_info().is_ok_and(|i| i.reward_scale == opts.reward_scale) {
            return Ok(Some(stage1));
        }
    }
    Ok(None)
}

fn slug(name: &str) -> String {
    name.chars().map(|c| if c.is_ascii_alphanumeric() { c } else { '_' }).collect()
}

/// Each target rendered in the calibrated scene at `run`'s size, [`TARGET_SAMPLES`], its own seed.
fn render_targets(
    base: &PipelineOptions,
    scene: &Path,
    mesh: &Path,
    truths: &[(String, Physical)],
) -> Result<Vec<std::path::PathBuf>> {
    let folder = base.out.join("targets");
    std::fs::create_dir_all(&folder)?;
    // Each target's parameters beside it, for `align --target-params` and `validate`.
    for (name, truth) in truths {
        tgv_metrology::io_util::write_json(&folder.join(format!("{}.json", slug(name))), truth)?;
    }
    let renderer = calibrated_renderer(base, (scene, mesh), &folder)?;
    let jobs = truths
        .iter()
        .enumerate()
        .map(|(k, (name, truth))| RenderJob {
            samples: Some(TARGET_SAMPLES),
            ..RenderJob::new(truth.clone(), format!("{}.png", slug(name)), 777 + k as u64)
        })
        .collect();
    Ok(renderer.render(jobs)?.into_iter().map(|r| r.path).collect())
}

/// The section's targets in the calibrated scene: their truths and micrographs.
struct Targets<'a> {
    scene: &'a Path,
    mesh: &'a Path,
    truths: &'a [(String, Physical)],
    micrographs: &'a [std::path::PathBuf],
}

impl Targets<'_> {
    /// Two workers rendering the calibrated scene into `folder`.
    fn renderer(&self, base: &PipelineOptions, folder: &Path) -> Result<Renderer> {
        calibrated_renderer(base, (self.scene, self.mesh), folder)
    }
}

/// Two workers rendering `scene` with `mesh` into `folder`.
fn calibrated_renderer(
    base: &PipelineOptions,
    (scene, mesh): (&Path, &Path),
    folder: &Path,
) -> Result<Renderer> {
    let blender = base.blender.as_deref().expect("given");
    Ok(Renderer::start(&RendererOptions::new(blender, scene, mesh, folder).workers(2))?)
}

/// Both stages and (for the first setting) the baselines on one target.
fn one_target(
    opts: &PipelineOptions,
    (mesh, micrograph): (&Path, &Path),
    (name, truth, spec): (&str, &Physical, &SceneSpec),
    (setting, baselines): (&str, bool),
    stage1_from: Option<&Path>,
) -> Result<Outcome> {
    let started = Instant::now();
    tracing::info!(target = name, setting, "paper workflow");
    let cmp = paper_stages(opts, (mesh, micrograph), baselines, stage1_from)?;
    let found = |kl: f64, params: &Physical| -> Result<Found> {
        let r = Recovery::of(spec, truth, params, None)?;
        Ok(Found { kl, mean_error: r.mean, worst_error: r.worst })
    };
    let stage1 = found(cmp.runs[0].kl, &cmp.runs[0].params)?;
    let stage2 = found(cmp.runs[1].kl, &cmp.runs[1].params)?;
    let transfer_kl = transfer_kl(opts, mesh, micrograph, &cmp.runs[0].params)?;
    let metrics = RunDir::at(&cmp.runs[1].run).read_metrics()?;
    let last_stage = metrics.last().map(|m| m.stage.clone()).unwrap_or_default();
    let (stage1_kls, stage2_kls): (Vec<_>, Vec<_>) = metrics.iter().partition(|m| m.stage != last_stage);
    let stage2_kls: Vec<f64> = stage2_kls.iter().map(|m| m.mean_kl).collect();
    let baselines = cmp
        .baselines
        .iter()
        .zip(&cmp.baseline_kls)
        .map(|(b, &kl)| Ok((b.method.clone(), found(kl, &b.best_params)?)))
        .collect::<Result<_>>()?;
    let outcome = Outcome {
        target: name.into(),
        setting: setting.into(),
        stage1,
        stage2,
        transfer_kl,
        stage1_last_mean_kl: stage1_kls.last().map(|m| m.mean_kl),
        stage2_first_mean_kl: stage2_kls.first().copied().unwrap_or(f64::NAN),
        stage2_last_mean_kl: stage2_kls.last().copied().unwrap_or(f64::NAN),
        baselines,
        seconds: started.elapsed().as_secs_f64(),
    };
    tracing::info!(
        target = name,
        setting,
        stage1 = outcome.stage1.kl,
        stage2 = outcome.stage2.kl,
        transfer = outcome.transfer_kl,
        "paper workflow"
    );
    Ok(outcome)
}

/// KL(target ‖ stage 1's best rendered in the calibrated scene), as stage 2 renders.
fn transfer_kl(opts: &PipelineOptions, mesh: &Path, micrograph: &Path, params: &Physical) -> Result<f64> {
    let scene = calibrated_scene(opts)?;
    let blender = opts.blender.as_deref().expect("given");
    let renderer = RendererOptions::new(blender, &scene, mesh, &opts.out.join("transfer"));
    let job =
        RenderJob { samples: Some(opts.samples), ..RenderJob::new(params.clone(), "stage1_best.png", 0) };
    let (rendered, _) = Renderer::render_once(&renderer, job)?;
    Ok(Histogram::of_file(micrograph)?.kl_from(&Histogram::of_file(&rendered.path)?))
}

/// The baselines of `target` (logged with the first setting's outcome).
fn baseline<'a>(done: &'a [Outcome], target: &str, method: &str) -> Option<&'a Found> {
    done.iter()
        .filter(|o| o.target == target)
        .flat_map(|o| &o.baselines)
        .find(|(m, _)| m == method)
        .map(|(_, f)| f)
}

/// Each drawn target's truth rendered as the searches render and at the
/// micrograph's samples, beside CMA-ES's best.
fn truth_figures(done: &[Outcome], truths: &[(String, Physical)], truth_kls: &[TruthKl]) -> Vec<Figure> {
    let mut figures = Vec::new();
    for t in truth_kls.iter().filter(|t| truths.iter().any(|(n, _)| *n == t.target)) {
        let name = &t.target;
        let cma = baseline(done, name, "CMA-ES").map_or(f64::NAN, |f| f.kl);
        for (what, value) in [
            ("the truth's KL at the searches' samples", t.at_search()),
            ("the truth's KL at the micrograph's samples (the floor)", t.floor),
            ("the truth at the searches' samples over CMA-ES's best", t.at_search() / cma),
        ] {
            figures.push(Figure::new(
                leak(format!("paper-workflow, {name}: {what}")),
                value,
                "",
                Target::None,
            ));
        }
    }
    figures
}

/// The section's figures: per target and setting, then the counts
/// and the mean parameter errors against their targets.
fn summarize(done: &[Outcome], truths: &[(String, Physical)], truth_kls: &[TruthKl]) -> Vec<Figure> {
    let mut figures = truth_figures(done, truths, truth_kls);
    let in_draw = |o: &&Outcome| truths.iter().any(|(n, _)| *n == o.target);
    for (setting, _) in SETTINGS {
        let of: Vec<&Outcome> = done.iter().filter(|o| o.setting == setting).filter(in_draw).collect();
        for o in &of {
            let t = &o.target;
            let ppo = o.stage1.kl.min(o.stage2.kl);
            let rs = baseline(done, t, "random search").map_or(f64::NAN, |f| f.kl);
            let cma = baseline(done, t, "CMA-ES").map_or(f64::NAN, |f| f.kl);
            for (what, value) in [
                ("stage 1 best KL", o.stage1.kl),
                ("stage 1 last update's mean KL", o.stage1_last_mean_kl.unwrap_or(f64::NAN)),
                ("stage 1's best in stage 2's scene, KL", o.transfer_kl),
                ("stage 2 first update's mean KL", o.stage2_first_mean_kl),
                ("stage 2 best KL", o.stage2.kl),
                ("random search best KL", rs),
                ("CMA-ES best KL", cma),
                ("PPO (both stages) over random search", ppo / rs),
                ("stage 2 mean parameter error", o.stage2.mean_error),
            ] {
                figures.push(Figure::new(
                    leak(format!("paper-workflow, {setting}, {t}: {what}")),
                    value,
                    "",
                    Target::None,
                ));
            }
        }
        let count = |f: &dyn Fn(&&Outcome) -> bool| of.iter().filter(|o| f(o)).count() as f64;
        let n = of.len();
        if n == 0 {
            continue;
        }
        figures.push(Figure::new(
            leak(format!("paper-workflow, {setting}: targets where stage 2 < stage 1, of {n}")),
            count(&|o| o.stage2.kl < o.stage1.kl),
            "",
            Target::AtLeast(OF_SIX as f64 * n as f64 / 6.0),
        ));
        figures.push(Figure::new(
            leak(format!("paper-workflow, {setting}: targets where PPO ≤ random search, of {n}")),
            count(&|o| {
                baseline(done, &o.target, "random search")
                    .is_some_and(|rs| o.stage1.kl.min(o.stage2.kl) <= rs.kl)
            }),
            "",
            Target::AtLeast(OF_SIX as f64 * n as f64 / 6.0),
        ));
        let mean = |f: &dyn Fn(&Outcome) -> Option<f64>| {
            let v: Vec<f64> = of.iter().filter_map(|o| f(o)).collect();
            v.iter().sum::<f64>() / v.len().max(1) as f64
        };
        let cma = mean(&|o| baseline(done, &o.target, "CMA-ES").map(|f| f.mean_error));
        figures.push(Figure::new(
            leak(format!("paper-workflow, {setting}: mean parameter error after stage 2")),
            mean(&|o| Some(o.stage2.mean_error)),
            "",
            Target::AtMost(cma),
        ));
        figures.push(Figure::new(
            leak(format!("paper-workflow, {setting}: CMA-ES's mean parameter error")),
            cma,
            "",
            Target::None,
        ));
    }
    figures
}

/// Best KL per target: each setting's two stages beside random search and CMA-ES,
/// and what the truth itself scores at the searches' samples.
fn draw(path: &Path, done: &[Outcome], truths: &[(String, Physical)], truth_kls: &[TruthKl]) -> Result<()> {
    let names: Vec<String> = truths.iter().map(|(n, _)| n.clone()).collect();
    let of = |setting: &str, t: &str| done.iter().find(|o| o.setting == setting && o.target == t);
    let mut series = Vec::new();
    // The settings measured so far (`--paper-settings` may leave some out).
    for (setting, _) in SETTINGS.iter().filter(|(s, _)| done.iter().any(|o| o.setting == *s)) {
        for (stage, pick) in [("stage 1", 1), ("stage 2", 2)] {
            let values = names
                .iter()
                .map(|t| {
                    of(setting, t).map_or(f64::NAN, |o| if pick == 1 { o.stage1.kl } else { o.stage2.kl })
                })
                .collect();
            series.push((format!("{stage} ({setting})"), values));
        }
    }
    for method in ["random search", "CMA-ES"] {
        series.push((
            method.to_string(),
            names.iter().map(|t| baseline(done, t, method).map_or(f64::NAN, |f| f.kl)).collect(),
        ));
    }
    let truth = |t: &String| truth_kls.iter().find(|k| k.target == *t);
    series.push((
        "the truth, at the searches' samples".into(),
        names.iter().map(|t| truth(t).map_or(f64::NAN, TruthKl::at_search)).collect(),
    ));
    GroupedBars {
        title: "The two stages, random search and CMA-ES at one render budget, and the truth itself: best KL per target".into(),
        y_label: "best KL(target ‖ render), log".into(),
        groups: names,
        series,
        threshold: None,
        range: (0.01, 20.0),
    }
    .write_png(path, (1300, 700))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_setting_keeps_the_sections_folder_blender_and_seed() {
        let base = PipelineOptions {
            out: "section/target/setting".into(),
            blender: Some("/usr/bin/blender".into()),
            seed: 7,
            ..Default::default()
        };
        for (name, apply) in SETTINGS {
            let mut o = base.clone();
            apply(&mut o);
            assert_eq!((&o.out, &o.blender, o.seed), (&base.out, &base.blender, 7), "{name}");
        }
    }
}
