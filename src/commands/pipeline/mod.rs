//! `tgv-twin run`: the paper's whole workflow on the embedded default, in
//! minutes on two cores: synthesize, reconstruct, build the twin from Model 2,
//! make a target, align in two stages with transfer learning, compare,
//! generate a dataset, and write `report.md` with every figure and number.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};

use super::align::{align, AlignOptions, AlignReport};
use super::compare::{compare, CompareOptions, Comparison};
use super::generate::{generate, GenerateOptions};
use super::train::{train, TrainOptions};
use super::twin::scene_at_size;
use crate::geometry::{SynthOptions, TgvParams};
use crate::reconstruct::ReconstructOptions;
use crate::rl::{LrSchedule, PpoConfig, RewardScale};
use crate::twin::{self, Physical, RenderJob, Renderer, RendererOptions, Timeouts};

mod options;
mod warm_start;
use options::{check_stages, WARM_START_RENDERS};
pub use options::{PipelineOptions, PipelineSummary, WarmStart};
use warm_start::{cached_policy, warm_start};
pub use warm_start::{make_policy, policy_made};

/// `report.md` as it grows: a section per step, with its command.
struct Report(String);

impl Report {
    fn step(&mut self, title: &str, command: &str) {
        tracing::info!("== {title}");
        let _ = write!(self.0, "## {title}\n\n```sh\n{command}\n```\n\n");
    }

    fn text(&mut self, text: impl std::fmt::Display) {
        let _ = write!(self.0, "```text\n{text}\n```\n\n");
    }

    fn add(&mut self, markdown: &str) {
        self.0.push_str(markdown);
        self.0.push_str("\n\n");
    }
}

/// Where one run of the workflow keeps its parts.
struct Layout {
    blender: PathBuf,
    mesh: PathBuf,
    scene1: PathBuf,
    scene2: PathBuf,
    stage1: PathBuf,
    stage2: PathBuf,
}

impl Layout {
    /// The stages' scenes at the run's size and samples, written under `opts.out`.
    fn new(opts: &PipelineOptions, mesh: PathBuf) -> Result<Self> {
        let out = &opts.out;
        std::fs::create_dir_all(out.join("scenes"))?;
        let at_size = |name: &str| {
            scene_at_size(
                &twin::shipped(&format!("scenes/{name}")),
                &out.join("scenes"),
                opts.resolution,
                opts.samples,
            )
        };
        Ok(Layout {
            blender: twin::resolve_blender(opts.blender.as_deref()),
            mesh,
            scene1: at_size("tgv_array_8x6.json")?,
            scene2: at_size("tgv_array_8x6_calibrated.json")?,
            stage1: out.join("stage1"),
            stage2: out.join("stage2"),
        })
    }
}

/// Steps 5–7 alone, on `mesh` and the micrograph `target`: both stages, then
/// their comparison with random search and CMA-ES at the same render budget
/// (none with `baselines` false), under `opts.out`; `stage1_from`: a stage 1
/// trained before on this target, copied instead of trained again. The
/// bench's paper-workflow section runs these on targets of its own.
pub fn paper_stages(
    opts: &PipelineOptions,
    (mesh, target): (&Path, &Path),
    baselines: bool,
    stage1_from: Option<&Path>,
) -> Result<Comparison> {
    check_stages(opts)?;
    let layout = Layout::new(opts, mesh.to_owned())?;
    let mut report = Report(String::new());
    train_stages(opts, &layout, target, &mut report, stage1_from)?;
    let opts = PipelineOptions {
        baseline_budget: if baselines { opts.baseline_budget } else { Some(0) },
        ..opts.clone()
    };
    compare_step(&opts, &layout, target, &mut report)
}

/// The calibrated scene (stage 2's and the target's) at `opts`' size and
/// samples, written under `opts.out`.
pub fn calibrated_scene(opts: &PipelineOptions) -> Result<PathBuf> {
    Ok(Layout::new(opts, PathBuf::new())?.scene2)
}

pub fn run_pipeline(opts: &PipelineOptions) -> Result<PipelineSummary> {
    check_stages(opts)?;
    // Read before minutes of work (the warm start's policy may be made first).
    if let Some(target) = &opts.target {
        twin::load_rgb(target)?;
    }
    let started = Instant::now();
    let out = &opts.out;
    std::fs::create_dir_all(out.join("scenes"))?;
    let mut report = Report(String::from("# tgv-twin run: the paper's workflow on the embedded default\n\n"));
    let mesh = geometry_steps(out, &mut report)?;
    let layout = Layout::new(opts, mesh)?;
    let (target, truth) = match &opts.target {
        Some(t) => (t.clone(), None),
        None => {
            let (t, params, truth) = render_target(opts, &layout, &mut report)?;
            (t, Some((params, truth)))
        }
    };
    train_stages(opts, &layout, &target, &mut report, None)?;
    let cmp = compare_step(opts, &layout, &target, &mut report)?;
    let truth_params = truth.as_ref().map(|t| t.0.as_path());
    let aligned = align_step(opts, &layout, (&target, truth_params), &mut report)?;
    if let Some((_, truth)) = &truth {
        recovery_table(&layout, truth, &cmp, &aligned, &mut report)?;
    }
    dataset_step(opts, &layout, &mut report)?;
    let report_path = out.join("report.md");
    crate::io_util::write_atomically(&report_path, |w| std::io::Write::write_all(w, report.0.as_bytes()))?;
    Ok(PipelineSummary {
        out: out.clone(),
        report: report_path,
        kl_stage1: cmp.runs[0].kl,
        kl_stage2: cmp.runs[1].kl,
        kl_baselines: cmp
            .baselines
            .iter()
            .zip(&cmp.baseline_kls)
            .map(|(b, &kl)| (b.method.clone(), kl))
            .collect(),
        kl_align: (
            aligned.method.name().to_string(),
            aligned.full_size_kl.context("align made no full-size render")?,
        ),
        seconds: started.elapsed().as_secs_f64(),
    })
}

/// Steps 1–2: the paper's cloud, reconstructed; returns Model 2's mesh.
fn geometry_steps(out: &Path, report: &mut Report) -> Result<PathBuf> {
    let cloud = out.join("cloud.ply");
    report.step("1. Synthesize the paper's TGV cloud", &format!("tgv-twin synth --out {}", cloud.display()));
    let request = super::SynthRequest {
        params: TgvParams::default(),
        sampling: SynthOptions::default(),
        out: cloud.clone(),
        format: None,
        array: None,
    };
    report.text(super::synth(&request)?);
    let recon_dir = out.join("recon");
    report.step(
        "2. Reconstruct it: Model 1, Model 2, critical dimensions",
        &format!("tgv-twin reconstruct {} --out {}", cloud.display(), recon_dir.display()),
    );
    report.text(super::reconstruct_file(&cloud, &recon_dir, &ReconstructOptions::default())?);
    report.add("![profile](recon/profile.png)");
    Ok(recon_dir.join("model2.obj"))
}

/// Steps 3–4: the target, rendered in the calibrated scene at parameters
/// the optimisers never see: (the target, the parameters' file, them).
fn render_target(
    opts: &PipelineOptions,
    layout: &Layout,
    report: &mut Report,
) -> Result<(PathBuf, PathBuf, Physical)> {
    let params =
        opts.target_params.clone().unwrap_or_else(|| twin::shipped("scenes/demo_target_params.json"));
    report.step(
        "3–4. Build the twin from Model 2; render the target in the calibrated scene at hidden parameters",
        &format!(
            "tgv-twin render --scene {} --mesh {} --params {} --out {}/target.png",
            layout.scene2.display(),
            layout.mesh.display(),
            params.display(),
            opts.out.display()
        ),
    );
    let spec = crate::twin::SceneSpec::load(&layout.scene2)?;
    let truth = super::read_params(&params, &spec)?;
    let job = RenderJob::new(truth.clone(), "target.png", 777);
    let renderer = RendererOptions::new(&layout.blender, &layout.scene2, &layout.mesh, &opts.out)
        .backend(opts.backend.clone());
    let (rendered, _) = Renderer::render_once(&renderer, job)?;
    report.add("![target](target.png)");
    Ok((rendered.path, params, truth))
}

/// Steps 5–6: the ideal pitch, then the calibrated pitch with transfer
/// ([`train_stage2`]);
/// `stage1_from`: a stage 1 trained before on the same target, copied
/// rather than trained again.
fn train_stages(
    opts: &PipelineOptions,
    layout: &Layout,
    target: &Path,
    report: &mut Report,
    stage1_from: Option<&Path>,
) -> Result<()> {
    let (stage1, stage2) = (&layout.stage1, &layout.stage2);
    // A run of the workflow trains afresh: the stages of an earlier one go.
    for stage in [stage1, stage2] {
        if stage.exists() {
            std::fs::remove_dir_all(stage).with_context(|| format!("removing {}", stage.display()))?;
        }
    }
    let ppo = PpoConfig { n_steps: opts.n_steps, seed: opts.seed, ..super::twin_ppo() };
    let warm = match (&opts.warm_start, stage1_from) {
        (WarmStart::Cold, _) | (_, Some(_)) => None,
        (WarmStart::Policy(policy), None) => Some(warm_start(opts, layout, target, policy, report)?),
        (WarmStart::Cached, None) => {
            let policy = cached_policy(opts, layout, report)?;
            Some(warm_start(opts, layout, target, &policy, report)?)
        }
    };
    let steps_stage1 = opts.steps_stage1 - if warm.is_some() { WARM_START_RENDERS } else { 0 };
    let std_stage1 = warm.as_ref().and(opts.std_stage2);
    report.step(
        if warm.is_some() {
            "5c. Stage 1: PPO on the idealised scene (default pitch), from the warm start"
        } else {
            "5. Stage 1: PPO on the idealised scene (default pitch)"
        },
        &format!(
            "tgv-twin train --scene {} --mesh {} --target {} --steps {steps_stage1} {}{}{}{} --out {}",
            layout.scene1.display(),
            layout.mesh.display(),
            target.display(),
            ppo_flags(&ppo),
            if opts.reward_scale == RewardScale::Log { " --reward-scale log" } else { "" },
            warm.as_ref().map_or(String::new(), |p| format!(" --start-params {}", p.display())),
            std_stage1.map_or(String::new(), |s| format!(" --std {s}")),
            stage1.display()
        ),
    );
    let base = TrainOptions {
        blender: Some(layout.blender.clone()),
        backend: opts.backend.clone(),
        workers: Some(opts.workers),
        checkpoint_every: 1,
        timeouts: Timeouts::default(),
        ..Default::default()
    };
    match stage1_from {
        Some(from) => copy_dir(from, stage1)?,
        None => {
            let s1 = train(&TrainOptions {
                scene: Some(layout.scene1.clone()),
                mesh: Some(layout.mesh.clone()),
                target: Some(target.to_owned()),
                out: Some(stage1.clone()),
                steps: steps_stage1,
                reward_scale: Some(opts.reward_scale),
                start_params: warm.clone(),
                std: std_stage1,
                ppo,
                ..base.clone()
            })?;
            report.text(&s1);
        }
    }
    report.add("![stage 1 reward](stage1/reward.png)");
    train_stage2(opts, layout, target, report, base)
}

/// Step 6: stage 1's run resumed in the calibrated scene (its weights and
/// Adam's state), from a copy, so that both stages' folders stay.
fn train_stage2(
    opts: &PipelineOptions,
    layout: &Layout,
    target: &Path,
    report: &mut Report,
    base: TrainOptions,
) -> Result<()> {
    let (stage1, stage2) = (&layout.stage1, &layout.stage2);
    let start_params = opts.stage2_from_best.then(|| stage1.join("best_params.json"));
    report.step(
        "6. Stage 2: recalibrated pitch, stage-1 weights and Adam state, annealed learning rate",
        &format!(
            "tgv-twin train --resume {} --scene {} --lr {}{}{}{} --steps {} --out {}",
            stage1.display(),
            layout.scene2.display(),
            opts.lr_stage2,
            if opts.lr_schedule_stage2 == LrSchedule::Linear { " --lr-schedule linear" } else { "" },
            opts.std_stage2.map_or(String::new(), |s| format!(" --std {s}")),
            start_params.as_ref().map_or(String::new(), |p| format!(" --start-params {}", p.display())),
            opts.steps_stage2,
            stage2.display()
        ),
    );
    copy_dir(stage1, stage2)?;
    // Stage 2 records its own best, not stage 1's inherited one.
    for f in ["best.json", "best_params.json", "best.png"] {
        let _ = std::fs::remove_file(stage2.join(f));
    }
    let s2 = train(&TrainOptions {
        resume: Some(stage2.clone()),
        scene: Some(layout.scene2.clone()),
        target: Some(target.to_owned()),
        learning_rate: Some(opts.lr_stage2),
        lr_schedule: Some(opts.lr_schedule_stage2),
        std: opts.std_stage2,
        start_params,
        steps: opts.steps_stage2,
        ..base
    })?;
    report.text(&s2);
    report.add("![both stages](stage2/reward.png)");
    Ok(())
}

/// `align` as the workflow runs it: CMA-ES on the default reward over
/// `budget` renders of `scene` at its own size, with the run's workers and seed.
fn align_options(
    opts: &PipelineOptions,
    layout: &Layout,
    (scene, target): (&Path, &Path),
    out: &Path,
    budget: usize,
) -> AlignOptions {
    AlignOptions {
        blender: Some(layout.blender.clone()),
        backend: opts.backend.clone(),
        scene: Some(scene.to_owned()),
        mesh: Some(layout.mesh.clone()),
        budget,
        seed: opts.seed,
        workers: opts.workers,
        ..AlignOptions::new(target.to_owned(), out.to_owned())
    }
}

/// Step 7: compare the stages, with the baselines at the same render budget.
fn compare_step(
    opts: &PipelineOptions,
    layout: &Layout,
    target: &Path,
    report: &mut Report,
) -> Result<Comparison> {
    let budget = opts.baseline_budget.unwrap_or((opts.steps_stage1 + opts.steps_stage2) as usize);
    let cmp_dir = opts.out.join("compare");
    report.step(
        "7. Compare the stages (and random search and CMA-ES at the same render budget)",
        &format!(
            "tgv-twin compare --target {} --runs {} {} --baseline-budget {budget} --seed {} --out {}",
            target.display(),
            layout.stage1.display(),
            layout.stage2.display(),
            opts.seed,
            cmp_dir.display()
        ),
    );
    let cmp = compare(&CompareOptions {
        target: target.to_owned(),
        runs: vec![layout.stage1.clone(), layout.stage2.clone()],
        out: cmp_dir,
        baseline_budget: budget,
        seed: opts.seed,
        blender: Some(layout.blender.clone()),
        backend: opts.backend.clone(),
        workers: opts.workers,
    })?;
    report.text(&cmp);
    report.add(&verdict(&cmp));
    report.add("![KL per stage](compare/kl.png)\n\n![best KL against renders](compare/convergence.png)\n\ntarget | stage 1 | stage 2:\n\n![strip](compare/strip.png)\n\n![stage 1 histograms](compare/histograms_stage1.png)\n\n![stage 2 histograms](compare/histograms_stage2.png)");
    Ok(cmp)
}

/// One line: which stage won here and whether PPO reached random search,
/// beside where the bench measures the same over six targets.
fn verdict(cmp: &Comparison) -> String {
    let (s1, s2) = (cmp.runs[0].kl, cmp.runs[1].kl);
    let random = cmp.baselines.iter().zip(&cmp.baseline_kls).find(|(b, _)| b.method == "random search");
    let against_random = random.map_or(String::new(), |(_, &rs)| {
        let word = if s1.min(s2) <= rs { "at or below" } else { "above" };
        format!("; PPO's best over both stages is {word} random search's ({:.4} against {rs:.4})", s1.min(s2))
    });
    format!(
        "Here stage 2 {} stage 1 ({s2:.4} against {s1:.4}){against_random}. One target and seed say little: \
         BENCHMARKS.md, \"The paper's two stages\", gives the same over six targets (`tgv-bench --only paper-workflow`).",
        if s2 < s1 { "beat" } else { "did not beat" }
    )
}

/// Step 8: `align`, the command for a user's micrograph, at the same budget
/// in the calibrated scene (against the target's parameters where known).
fn align_step(
    opts: &PipelineOptions,
    layout: &Layout,
    (target, target_params): (&Path, Option<&Path>),
    report: &mut Report,
) -> Result<AlignReport> {
    let out = opts.out.join("align");
    // `align`'s own default budget, as a user's first alignment has it.
    let budget = opts.baseline_budget.unwrap_or(AlignOptions::new(target.to_owned(), out.clone()).budget);
    let align_opts = AlignOptions {
        target_params: target_params.map(Path::to_owned),
        identify: true,
        ..align_options(opts, layout, (&layout.scene2, target), &out, budget)
    };
    report.step(
        "8. Align the twin the way a user would on their micrograph: CMA-ES on the regions reward",
        &format!(
            "tgv-twin align --scene {} --mesh {} --target {}{} --method cma-es --reward {} --budget {budget} --seed {} --out {}",
            layout.scene2.display(),
            layout.mesh.display(),
            target.display(),
            target_params.map_or(String::new(), |p| format!(" --target-params {}", p.display())),
            super::DEFAULT_REWARD,
            opts.seed,
            out.display()
        ),
    );
    let aligned = align(&align_opts)?;
    if aligned.interrupted {
        bail!(
            "interrupted in step 8: {} holds the best parameters so far",
            out.join("best_params.json").display()
        );
    }
    report.text(&aligned);
    report.add("target | aligned | 4× difference:\n\n![aligned](align/aligned.png)\n\n![convergence](align/convergence.png)");
    Ok(aligned)
}

/// Where the truth is known: each method's parameter errors, in % of each range.
fn recovery_table(
    layout: &Layout,
    truth: &Physical,
    cmp: &Comparison,
    aligned: &AlignReport,
    report: &mut Report,
) -> Result<()> {
    let spec = crate::twin::SceneSpec::load(&layout.scene2)?;
    // What learning nothing from the image scores: the row the others are worth against.
    let middle = spec.middle();
    let mut rows: Vec<(String, &Physical)> =
        cmp.runs.iter().map(|r| (format!("PPO {}", r.stage), &r.params)).collect();
    rows.extend(cmp.baselines.iter().map(|b| (format!("{} ({})", b.method, b.reward), &b.best_params)));
    rows.push((format!("align {} ({})", aligned.method.name(), aligned.reward), &aligned.best_params));
    rows.push(("the middle of every range (no search)".into(), &middle));
    let names: Vec<&str> = spec.parameters.iter().map(|p| p.name.as_str()).collect();
    let mut table = format!(
        "| method | mean | worst | {} |\n|---|---|---|{}\n",
        names.join(" | "),
        "---|".repeat(names.len())
    );
    for (label, params) in rows {
        let r = crate::align::Recovery::of(&spec, truth, params, None)?;
        let cells: Vec<String> = r.parameters.iter().map(|p| format!("{:.0}", 100.0 * p.error)).collect();
        let _ = writeln!(
            table,
            "| {label} | {:.1} | {:.1} | {} |",
            100.0 * r.mean,
            100.0 * r.worst,
            cells.join(" | ")
        );
    }
    report.step(
        "Parameter recovery: error of each method, in % of each parameter's range",
        "(the target's hidden parameters are known)",
    );
    report.add(&table);
    Ok(())
}

/// Step 9: a small synthetic dataset around the aligned parameters.
fn dataset_step(opts: &PipelineOptions, layout: &Layout, report: &mut Report) -> Result<()> {
    let dataset = opts.out.join("dataset");
    report.step(
        "9. Generate a synthetic dataset with hole masks, ID passes and COCO labels",
        &format!(
            "tgv-twin generate --run {} --count {} --jitter 0.05 --seed {} --out {}",
            layout.stage2.display(),
            opts.dataset,
            opts.seed,
            dataset.display()
        ),
    );
    let g = generate(&GenerateOptions {
        run: Some(layout.stage2.clone()),
        count: opts.dataset,
        jitter: 0.05,
        seed: opts.seed,
        out: dataset,
        workers: opts.workers,
        blender: Some(layout.blender.clone()),
        backend: opts.backend.clone(),
        ..Default::default()
    })?;
    report.text(g);
    report.add("![sample](dataset/images/000000.png) ![its mask](dataset/masks/000000.png)");
    Ok(())
}

/// The `train` flags that give `ppo` where it departs from SB3's defaults.
fn ppo_flags(ppo: &PpoConfig) -> String {
    let sb3 = PpoConfig::default();
    let mut flags = Vec::new();
    for (flag, value, default) in [
        ("--n-steps", ppo.n_steps as f64, sb3.n_steps as f64),
        ("--batch-size", ppo.batch_size as f64, sb3.batch_size as f64),
        ("--n-epochs", ppo.n_epochs as f64, sb3.n_epochs as f64),
        ("--gamma", ppo.gamma, sb3.gamma),
        ("--lr", ppo.learning_rate, sb3.learning_rate),
        ("--log-std-init", ppo.log_std_init, sb3.log_std_init),
        ("--seed", ppo.seed as f64, sb3.seed as f64),
    ] {
        if value != default {
            flags.push(format!("{flag} {value}"));
        }
    }
    if ppo.shared_trunk != sb3.shared_trunk {
        flags.push("--shared-trunk".into());
    }
    flags.join(" ")
}

/// Copies a run folder (stage 2 starts as a copy of stage 1, so both stay).
fn copy_dir(from: &Path, to: &Path) -> Result<()> {
    std::fs::create_dir_all(to)?;
    for entry in std::fs::read_dir(from)? {
        let entry = entry?;
        let target = to.join(entry.file_name());
        if entry.file_type()?.is_dir() {
            copy_dir(&entry.path(), &target)?;
        } else {
            std::fs::copy(entry.path(), target)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn run_starts_warm_and_the_papers_stages_cold() {
        assert_eq!(PipelineOptions::default().warm_start, WarmStart::Cached);
        assert_eq!(PipelineOptions::default().paper_stages().warm_start, WarmStart::Cold);
    }
}
