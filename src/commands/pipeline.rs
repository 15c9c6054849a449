//! `tgv-twin run`: the paper's whole workflow on the embedded default, in
//! minutes on two cores: synthesize, reconstruct, build the twin from Model 2,
//! make a target, align in two stages with transfer learning, compare,
//! generate a dataset, and write `report.md` with every figure and number.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use serde::Serialize;

use super::compare::{compare, CompareOptions};
use super::generate::{generate, GenerateOptions};
use super::train::{train, TrainOptions};
use crate::geometry::{SynthOptions, TgvParams};
use crate::reconstruct::ReconstructOptions;
use crate::rl::PpoConfig;
use crate::twin::{self, RenderJob, Worker, WorkerCommand};

/// `tgv-twin run`'s options, parsed by clap as they are.
#[derive(Debug, Clone, clap::Args)]
pub struct PipelineOptions {
    #[arg(long, default_value = "runs/default")]
    pub out: PathBuf,
    #[arg(long)]
    pub blender: Option<PathBuf>,
    /// Your own target micrograph; without it the target is rendered from
    /// the calibrated scene at scenes/demo_target_params.json.
    #[arg(long)]
    pub target: Option<PathBuf>,
    #[arg(long, default_value_t = 768)]
    pub steps_stage1: u64,
    #[arg(long, default_value_t = 512)]
    pub steps_stage2: u64,
    /// Adam's learning rate in stage 2 (the paper anneals it to 1e-4).
    #[arg(long, default_value_t = 1e-4)]
    pub lr_stage2: f64,
    #[arg(long, default_value_t = 1)]
    pub workers: usize,
    /// Training render size WxH (0x0: the scene's own).
    #[arg(long, default_value = "128x96", value_parser = parse_resolution)]
    pub resolution: (u32, u32),
    /// Samples per pixel (0: the scene's own).
    #[arg(long, default_value_t = 4)]
    pub samples: u32,
    /// PPO's rollout length per worker (the rest of the twin's PPO settings:
    /// --batch-size 32 --gamma 0 --lr 3e-3 --log-std-init -1).
    #[arg(long, default_value_t = super::twin_ppo().n_steps)]
    pub n_steps: usize,
    /// Images in the generated dataset.
    #[arg(long, default_value_t = 8)]
    pub dataset: usize,
    /// Renders for each baseline, random search and CMA-ES (default: the PPO budget).
    #[arg(long, alias = "random-budget")]
    pub baseline_budget: Option<usize>,
    /// Seed of PPO, of the baselines and of the dataset's jitter: another seed, another run.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

fn parse_resolution(text: &str) -> Result<(u32, u32), String> {
    text.split_once('x')
        .and_then(|(w, h)| Some((w.parse().ok()?, h.parse().ok()?)))
        .ok_or_else(|| format!("{text}: expected WIDTHxHEIGHT, e.g. 128x96"))
}

#[derive(Debug, Serialize)]
pub struct PipelineSummary {
    pub out: PathBuf,
    pub report: PathBuf,
    pub kl_stage1: f64,
    pub kl_stage2: f64,
    /// (method, best KL) of each baseline at the same render budget.
    pub kl_baselines: Vec<(String, f64)>,
    pub seconds: f64,
}

impl std::fmt::Display for PipelineSummary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "best KL: stage 1 {:.5}, stage 2 {:.5}{}",
            self.kl_stage1,
            self.kl_stage2,
            self.kl_baselines.iter().map(|(m, k)| format!(", {m} {k:.5}")).collect::<String>()
        )?;
        write!(f, "report: {} ({:.0} s)", self.report.display(), self.seconds)
    }
}

/// A copy of scene `src` in folder `out` at another render size and sample
/// count (0 keeps the scene's own).
pub fn scene_at_size(src: &Path, out: &Path, resolution: (u32, u32), samples: u32) -> Result<PathBuf> {
    let mut v: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(src).with_context(|| format!("reading {}", src.display()))?,
    )?;
    if resolution.0 > 0 {
        v["render"]["resolution_x"] = resolution.0.into();
        v["render"]["resolution_y"] = resolution.1.into();
    }
    if samples > 0 {
        v["render"]["samples"] = samples.into();
    }
    let path = out.join(src.file_name().context("scene file name")?);
    std::fs::write(&path, serde_json::to_string_pretty(&v)?)?;
    crate::twin::SceneSpec::load(&path)?;
    Ok(path)
}

pub fn run_pipeline(opts: &PipelineOptions) -> Result<PipelineSummary> {
    let started = Instant::now();
    let out = &opts.out;
    std::fs::create_dir_all(out.join("scenes"))?;
    let scenes = Path::new(env!("CARGO_MANIFEST_DIR")).join("scenes");
    let blender = twin::resolve_blender(opts.blender.as_deref());
    let mut report = String::from("# tgv-twin run: the paper's workflow on the embedded default\n\n");
    let step = |title: &str, command: &str, report: &mut String| {
        tracing::info!("{title}");
        eprintln!("== {title}");
        let _ = write!(report, "## {title}\n\n```sh\n{command}\n```\n\n");
    };

    // 1–2. Geometry and reconstruction.
    let cloud = out.join("cloud.ply");
    step(
        "1. Synthesize the paper's TGV cloud",
        &format!("tgv-twin synth --out {}", cloud.display()),
        &mut report,
    );
    let synth = super::synth(TgvParams::default(), SynthOptions::default(), &cloud, None)?;
    let _ = write!(report, "```text\n{synth}\n```\n\n");
    let recon_dir = out.join("recon");
    step(
        "2. Reconstruct it: Model 1, Model 2, critical dimensions",
        &format!("tgv-twin reconstruct {} --out {}", cloud.display(), recon_dir.display()),
        &mut report,
    );
    let recon = super::reconstruct_file(&cloud, &recon_dir, &ReconstructOptions::default())?;
    let _ = write!(report, "```text\n{recon}\n```\n\n![profile](recon/profile.png)\n\n");

    // 3–4. The twin and the target.
    let mesh = recon_dir.join("model2.obj");
    let scene1 = scene_at_size(
        &scenes.join("tgv_array_8x6.json"),
        &out.join("scenes"),
        opts.resolution,
        opts.samples,
    )?;
    let scene2 = scene_at_size(
        &scenes.join("tgv_array_8x6_calibrated.json"),
        &out.join("scenes"),
        opts.resolution,
        opts.samples,
    )?;
    let target = match &opts.target {
        Some(t) => t.clone(),
        None => {
            let params = scenes.join("demo_target_params.json");
            step(
                "3–4. Build the twin from Model 2; render the target in the calibrated scene at hidden parameters",
                &format!("tgv-twin render --scene {} --mesh {} --params {} --out {}/target.png", scene2.display(), mesh.display(), params.display(), out.display()),
                &mut report,
            );
            let spec = crate::twin::SceneSpec::load(&scene2)?;
            let physical = super::read_params(&params, &spec)?;
            let dir = out.canonicalize()?;
            let runtime = tokio::runtime::Runtime::new()?;
            let t = Duration::from_secs(600);
            let command = WorkerCommand::blender(&blender, &twin::worker_script(), &dir, &scene2, &mesh);
            let (rendered, _) = runtime.block_on(Worker::render_once(
                &command,
                &RenderJob::new(physical, "target.png", 777),
                t,
            ))?;
            let _ = write!(report, "![target](target.png)\n\n");
            rendered.path
        }
    };

    // 5–6. Two stages: the ideal pitch, then the calibrated pitch with transfer.
    let (stage1, stage2) = (out.join("stage1"), out.join("stage2"));
    // A run of the workflow trains afresh: the stages of an earlier one go.
    for stage in [&stage1, &stage2] {
        if stage.exists() {
            std::fs::remove_dir_all(stage).with_context(|| format!("removing {}", stage.display()))?;
        }
    }
    let ppo = PpoConfig { n_steps: opts.n_steps, seed: opts.seed, ..super::twin_ppo() };
    step(
        "5. Stage 1: PPO on the idealised scene (default pitch)",
        &format!(
            "tgv-twin train --scene {} --mesh {} --target {} --steps {} {} --out {}",
            scene1.display(),
            mesh.display(),
            target.display(),
            opts.steps_stage1,
            ppo_flags(&ppo),
            stage1.display()
        ),
        &mut report,
    );
    let base = TrainOptions {
        blender: Some(blender.clone()),
        workers: Some(opts.workers),
        checkpoint_every: 1,
        render_timeout: Duration::from_secs(600),
        ..Default::default()
    };
    let s1 = train(&TrainOptions {
        scene: Some(scene1.clone()),
        mesh: Some(mesh.clone()),
        target: Some(target.clone()),
        out: Some(stage1.clone()),
        steps: opts.steps_stage1,
        ppo: ppo.clone(),
        ..base.clone()
    })?;
    let _ = write!(report, "```text\n{s1}\n```\n\n![stage 1 reward](stage1/reward.png)\n\n");
    step(
        "6. Stage 2: recalibrated pitch, stage-1 weights and Adam state, annealed learning rate",
        &format!(
            "tgv-twin train --resume {} --scene {} --lr {} --steps {} --out {}",
            stage1.display(),
            scene2.display(),
            opts.lr_stage2,
            opts.steps_stage2,
            stage2.display()
        ),
        &mut report,
    );
    copy_dir(&stage1, &stage2)?;
    // Stage 2 records its own best, not stage 1's inherited one.
    for f in ["best.json", "best_params.json", "best.png"] {
        let _ = std::fs::remove_file(stage2.join(f));
    }
    let s2 = train(&TrainOptions {
        resume: Some(stage2.clone()),
        scene: Some(scene2.clone()),
        target: Some(target.clone()),
        learning_rate: Some(opts.lr_stage2),
        steps: opts.steps_stage2,
        ..base
    })?;
    let _ = write!(report, "```text\n{s2}\n```\n\n![both stages](stage2/reward.png)\n\n");

    // 7. Compare, with the baselines at the same render budget.
    let budget = opts.baseline_budget.unwrap_or((opts.steps_stage1 + opts.steps_stage2) as usize);
    let cmp_dir = out.join("compare");
    step(
        "7. Compare the stages (and random search and CMA-ES at the same render budget)",
        &format!(
            "tgv-twin compare --target {} --runs {} {} --baseline-budget {budget} --seed {} --out {}",
            target.display(),
            stage1.display(),
            stage2.display(),
            opts.seed,
            cmp_dir.display()
        ),
        &mut report,
    );
    let cmp = compare(&CompareOptions {
        target: target.clone(),
        runs: vec![stage1.clone(), stage2.clone()],
        out: cmp_dir,
        baseline_budget: budget,
        seed: opts.seed,
        blender: Some(blender.clone()),
        workers: opts.workers,
    })?;
    let _ = write!(
        report,
        "```text\n{cmp}\n```\n\n![KL per stage](compare/kl.png)\n\n![best KL against renders](compare/convergence.png)\n\ntarget | stage 1 | stage 2:\n\n![strip](compare/strip.png)\n\n![stage 1 histograms](compare/histograms_stage1.png)\n\n![stage 2 histograms](compare/histograms_stage2.png)\n\n"
    );

    // 8. A small synthetic dataset around the aligned parameters.
    let dataset = out.join("dataset");
    step(
        "8. Generate a synthetic dataset with hole masks",
        &format!(
            "tgv-twin generate --run {} --count {} --jitter 0.05 --seed {} --out {}",
            stage2.display(),
            opts.dataset,
            opts.seed,
            dataset.display()
        ),
        &mut report,
    );
    let g = generate(&GenerateOptions {
        run: stage2.clone(),
        count: opts.dataset,
        jitter: 0.05,
        seed: opts.seed,
        out: dataset,
        workers: opts.workers,
        samples: None,
        blender: Some(blender),
        timeout: Duration::from_secs(600),
    })?;
    let _ = write!(
        report,
        "```text\n{g}\n```\n\n![sample](dataset/images/000000.png) ![its mask](dataset/masks/000000.png)\n\n"
    );

    let report_path = out.join("report.md");
    crate::io_util::write_atomically(&report_path, |w| std::io::Write::write_all(w, report.as_bytes()))?;
    Ok(PipelineSummary {
        out: out.clone(),
        report: report_path,
        kl_stage1: cmp.runs[0].kl,
        kl_stage2: cmp.runs[1].kl,
        kl_baselines: cmp.baselines.iter().map(|b| (b.method.clone(), b.best_kl)).collect(),
        seconds: started.elapsed().as_secs_f64(),
    })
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
