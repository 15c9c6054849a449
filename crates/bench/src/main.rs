//! `tgv-bench`: measures the figures BENCHMARKS.md records, and prints them
//! with a description of the machine, so that anyone can rerun them. It is a
//! crate of its own: the product (`tgv-twin`) holds the user's commands, this
//! one the studies. `metrology.rs` holds the sections without Blender,
//! `twin.rs` those with, `training.rs` those that train PPO (the `rl` feature).

mod clouds;
#[cfg(feature = "rl")]
mod conditioned;
mod coverage;
mod dataset;
mod identify;
mod jsonl;
mod metrology;
#[cfg(feature = "rl")]
mod paper_workflow;
mod predict;
mod recovery;
#[cfg(feature = "rl")]
mod sb3;
mod targets;
#[cfg(feature = "rl")]
mod training;
mod twin;
mod workers;

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::Result;
use clap::builder::{PossibleValuesParser, TypedValueParser};
use clap::Parser;
use tgv_twin::machine::{machine_description, peak_memory_gib};

#[cfg(feature = "rl")]
use conditioned::{bench_conditioned, bench_transfer};
use coverage::bench_coverage;
use dataset::bench_dataset;
use identify::bench_identify;
use metrology::{bench_array, bench_geometry, bench_open3d, bench_reconstruction, bench_uncertainty};
#[cfg(feature = "rl")]
use paper_workflow::bench_paper_workflow;
use predict::bench_predict;
use recovery::{bench_recovery, RecoveryRun, SearchSetting};
#[cfg(feature = "rl")]
use sb3::bench_sb3_twin;
#[cfg(feature = "rl")]
use training::{bench_alignment, bench_pendulum, bench_training};
use twin::{bench_faults, bench_landscape, bench_runtimes, bench_twin};
use workers::bench_workers;

/// Measures the figures of BENCHMARKS.md and prints them with the machine.
///
/// Build with --release first (scripts/bench does).
///
/// Example: tgv-bench --only geometry --repeats 5
#[derive(Parser)]
#[command(name = "tgv-bench", version)]
struct Args {
    /// Runs per figure; the median is reported.
    #[arg(long, default_value_t = 5)]
    repeats: usize,
    /// Scratch folder for the files it writes and reads.
    #[arg(long, default_value = "target/bench")]
    dir: PathBuf,
    /// A Blender executable or a Python with the bpy module (default: TGV_BLENDER, else `blender`).
    #[arg(long)]
    blender: Option<PathBuf>,
    /// Leave out the figures that need Blender.
    #[arg(long)]
    skip_twin: bool,
    /// Sections to run, comma-separated (default: all but the long ones and those needing a venv).
    #[arg(long, value_delimiter = ',', value_parser = section_parser())]
    only: Vec<Section>,
    /// The recovery section's searches, comma-separated (default: all).
    #[arg(long, value_delimiter = ',', value_parser = recovery_run_parser())]
    recovery_runs: Vec<RecoveryRun>,
    /// The recovery section's search samples per pixel; its targets get 4× as many.
    #[arg(long, default_value_t = recovery::SEARCH_SAMPLES, value_parser = clap::value_parser!(u32).range(1..))]
    recovery_samples: u32,
    /// The recovery section's search size, as 256x192 (default 128x96).
    #[arg(long, value_parser = |s: &str| tgv_twin::twin::parse_render_size(s, false))]
    recovery_size: Option<[u32; 2]>,
    /// How many of the recovery section's targets (the first of its draw).
    #[arg(long, default_value_t = recovery::TARGETS,
          value_parser = clap::value_parser!(u64).range(1..).map(|n| n as usize))]
    recovery_targets: usize,
    /// How many of the predict section's targets (the recovery section's draw).
    #[arg(long, default_value_t = predict::TARGETS,
          value_parser = clap::value_parser!(u64).range(1..).map(|n| n as usize))]
    predict_targets: usize,
    /// Renders per alignment of the predict section (for a quick look; its figures are at 1,000).
    #[arg(long, default_value_t = predict::BUDGET,
          value_parser = clap::value_parser!(u64).range(2..).map(|n| n as usize))]
    predict_budget: usize,
    /// How many drawn targets the paper-workflow section takes besides the demo target.
    #[cfg(feature = "rl")]
    #[arg(long, default_value_t = paper_workflow::TARGETS,
          value_parser = clap::value_parser!(u64).range(1..).map(|n| n as usize))]
    paper_targets: usize,
    /// The paper-workflow section's settings, comma-separated: paper, cold, run (default: all).
    #[cfg(feature = "rl")]
    #[arg(long, value_delimiter = ',', value_parser = PossibleValuesParser::new(paper_workflow::SETTING_NAMES))]
    paper_settings: Vec<String>,
    /// The paper-workflow section's seed of PPO and the baselines (the targets' draw keeps its own).
    #[cfg(feature = "rl")]
    #[arg(long, default_value_t = 0)]
    paper_seed: u64,
    /// Clouds per condition of the coverage section.
    #[arg(long, default_value_t = coverage::CLOUDS,
          value_parser = clap::value_parser!(u64).range(1..).map(|n| n as usize))]
    coverage_clouds: usize,
    /// Print each figure as one JSON line instead of text.
    #[arg(long)]
    json: bool,
}

/// `--recovery-runs`' values: the bench's names for its searches.
fn recovery_run_parser() -> impl TypedValueParser<Value = RecoveryRun> {
    PossibleValuesParser::new(RecoveryRun::ALL.map(|(name, _)| name)).map(|name| {
        RecoveryRun::ALL.into_iter().find(|(n, _)| *n == name).expect("one of the possible values").1
    })
}

/// `--only`'s values: the sections' names, the one list of them.
fn section_parser() -> impl TypedValueParser<Value = Section> {
    PossibleValuesParser::new(Section::ALL.map(Section::name))
        .map(|name| Section::from_name(&name).expect("one of the possible values"))
}

impl From<Args> for BenchOptions {
    fn from(a: Args) -> Self {
        Self {
            dir: a.dir,
            repeats: a.repeats,
            blender: (!a.skip_twin).then(|| tgv_twin::twin::resolve_blender(a.blender.as_deref())),
            sections: if a.only.is_empty() { Section::default_set() } else { a.only },
            recovery_runs: if a.recovery_runs.is_empty() {
                RecoveryRun::ALL.map(|(_, run)| run).into()
            } else {
                a.recovery_runs
            },
            recovery_search: SearchSetting {
                size: a.recovery_size.map_or(recovery::SEARCH_SIZE, |[w, h]| (w, h)),
                samples: a.recovery_samples,
            },
            recovery_targets: a.recovery_targets,
            predict_targets: a.predict_targets,
            predict_budget: a.predict_budget,
            #[cfg(feature = "rl")]
            paper: paper_workflow::Section {
                targets: a.paper_targets,
                settings: a.paper_settings,
                seed: a.paper_seed,
            },
            coverage_clouds: a.coverage_clouds,
        }
    }
}

// The binaries' allocator, so that in-process figures are those of `tgv-twin`.
#[global_allocator]
static ALLOCATOR: tgv_twin::alloc::HugePages = tgv_twin::alloc::HugePages;

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(tgv_twin::progress::log_writer)
        .init();
    let args = Args::parse();
    tgv_twin::interrupt::install();
    let json = args.json;
    match bench(&args.into(), json) {
        Err(e) if tgv_twin::output::is_broken_pipe(&e) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", tgv_twin::output::error_message(&e));
            if tgv_twin::interrupt::requested() {
                ExitCode::from(tgv_twin::interrupt::EXIT_CODE)
            } else {
                ExitCode::FAILURE
            }
        }
        Ok(()) => ExitCode::SUCCESS,
    }
}

/// A section's folder under `dir`, made and absolute, and the paper's via written into it.
fn section_dir(dir: &Path, name: &str) -> Result<(PathBuf, PathBuf)> {
    let dir = dir.join(name);
    std::fs::create_dir_all(&dir)?;
    let dir = dir.canonicalize()?;
    let mesh = dir.join("via.obj");
    tgv_twin::commands::write_paper_via(&mesh)?;
    Ok((dir, mesh))
}

/// The `tgv-twin` binary built beside this one (the sections that run the
/// user's commands as a user would, in a child process).
fn tgv_twin_binary() -> Result<PathBuf> {
    let exe = std::env::current_exe()?;
    let twin = exe.with_file_name("tgv-twin");
    anyhow::ensure!(
        twin.is_file(),
        "{}: no tgv-twin beside tgv-bench: build them (scripts/build, then cargo build --release -p tgv-bench)",
        twin.display()
    );
    Ok(twin)
}

/// One line of the bench: a measured value, its unit, and its target.
#[derive(serde::Serialize)]
pub struct Figure {
    pub name: &'static str,
    pub value: f64,
    pub unit: &'static str,
    pub target: Target,
}

impl Figure {
    pub fn new(name: &'static str, value: f64, unit: &'static str, target: Target) -> Self {
        Self { name, value, unit, target }
    }
}

#[derive(Clone, Copy, serde::Serialize)]
pub enum Target {
    AtMost(f64),
    AtLeast(f64),
    None,
}

impl Figure {
    /// A time in seconds with an upper bound.
    fn seconds(name: &'static str, value: f64, at_most: f64) -> Self {
        Self { name, value, unit: "s", target: Target::AtMost(at_most) }
    }
}

impl std::fmt::Display for Figure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (target, ok) = match self.target {
            Target::AtMost(t) => (format!("target ≤ {t}"), self.value <= t),
            Target::AtLeast(t) => (format!("target ≥ {t}"), self.value >= t),
            Target::None => (String::new(), true),
        };
        let verdict = if ok { "" } else { "OVER TARGET" };
        write!(f, "{:<58} {:>10.4} {:<5} {target:<14} {verdict}", self.name, self.value, self.unit)
    }
}

fn median_of(repeats: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    let mut times = Vec::with_capacity(repeats);
    for _ in 0..repeats {
        let start = Instant::now();
        f()?;
        times.push(start.elapsed().as_secs_f64());
    }
    Ok(median(times))
}

/// A figure name the bench prints (built once per run of the bench).
fn leak(name: String) -> &'static str {
    Box::leak(name.into_boxed_str())
}

/// The median of a sample (the upper one of an even count).
fn median(mut values: Vec<f64>) -> f64 {
    tgv_twin::math::median(&mut values)
}

/// The parts of the bench, in the order they run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Section {
    Geometry,
    Reconstruction,
    Twin,
    /// The given Blender against PyPI's bpy 4.5 on the shipped scene (needs `.venv-bpy`).
    Runtimes,
    Faults,
    Training,
    Landscape,
    /// Inspection datasets: throughput, overhead, fireflies, shards, labels (2–3 minutes).
    Dataset,
    /// What the view identifies under each reward at four render settings (~3 minutes).
    Identify,
    /// Not in the default set: ~3 × 2,000 renders (15–30 minutes on 2 cores).
    Alignment,
    /// Not in the default set: 5 targets × 2 searches × 1,000 renders (~40 minutes on 2 cores).
    Recovery,
    /// Not in the default set: 5 targets, each aligned to one view and to two
    /// (1,000 renders each), then judged in 5 worlds at full size (~90 minutes on 2 cores;
    /// resumes from its log).
    Predict,
    /// Not in the default set: the paper's two stages on 5 drawn targets and
    /// the demo target, each beside random search and CMA-ES at the same
    /// budget (~10 minutes a target on 2 cores; resumes from its log).
    PaperWorkflow,
    /// Not in the default set: writes and reads a 390 MB cloud (about a minute).
    Array,
    /// Not in the default set: a conditioned policy trained (4,096 steps)
    /// against CMA-ES on 3 unseen targets (~9 minutes on 2 cores).
    Conditioned,
    /// Not in the default set: Open3D's normals + Poisson + ring fit beside
    /// our `reconstruct` on one cloud (needs `.venv-open3d`, 600 MB).
    Open3d,
    /// Two workers anywhere (a folder of their own, everything over stdio) against two local ones.
    Workers,
    /// Our PPO on Pendulum-v1, then SB3's with the same settings where `.venv-sb3`
    /// exists (~3 minutes; else SB3's recorded figures, ~1 minute), no Blender.
    Pendulum,
    /// Not in the default set: our PPO and SB3's (through `tgv_twin_gym`) on the
    /// twin, 1,024 renders each (~6 minutes; needs `.venv-sb3`, 5 GB).
    Sb3,
    /// The coverage of Model 2's ±U over 4 × 50 noisy clouds (~1 minute, no Blender).
    Uncertainty,
    /// The coverage of ±U on clouds of an independent generator, 15 conditions (~5 minutes, no Blender).
    Coverage,
    /// Not in the default set: a cloned policy cloned again in the calibrated
    /// scene from a small bank against new ones cloned there (~30 minutes on 2 cores).
    Transfer,
}

impl Section {
    pub const ALL: [Section; 22] = [
        Section::Geometry,
        Section::Reconstruction,
        Section::Twin,
        Section::Runtimes,
        Section::Faults,
        Section::Training,
        Section::Landscape,
        Section::Dataset,
        Section::Identify,
        Section::Alignment,
        Section::Recovery,
        Section::Predict,
        Section::PaperWorkflow,
        Section::Array,
        Section::Workers,
        Section::Pendulum,
        Section::Uncertainty,
        Section::Coverage,
        Section::Open3d,
        Section::Conditioned,
        Section::Sb3,
        Section::Transfer,
    ];

    /// What `bench` runs without `--only`: all but the long sections (and,
    /// in a build without the `rl` feature, those that train).
    pub fn default_set() -> Vec<Section> {
        Self::ALL
            .into_iter()
            .filter(|s| {
                !matches!(
                    s,
                    Section::Alignment
                        | Section::Recovery
                        | Section::Predict
                        | Section::PaperWorkflow
                        | Section::Array
                        | Section::Open3d
                        | Section::Conditioned
                        | Section::Sb3
                        | Section::Transfer
                )
            })
            .filter(|s| cfg!(feature = "rl") || !s.needs_rl())
            .collect()
    }

    /// The name `--only` takes.
    pub fn name(self) -> &'static str {
        match self {
            Section::Geometry => "geometry",
            Section::Reconstruction => "reconstruction",
            Section::Twin => "twin",
            Section::Runtimes => "runtimes",
            Section::Faults => "faults",
            Section::Training => "training",
            Section::Landscape => "landscape",
            Section::Dataset => "dataset",
            Section::Identify => "identify",
            Section::Alignment => "alignment",
            Section::Recovery => "recovery",
            Section::Predict => "predict",
            Section::PaperWorkflow => "paper-workflow",
            Section::Array => "array",
            Section::Workers => "workers",
            Section::Pendulum => "pendulum",
            Section::Uncertainty => "uncertainty",
            Section::Coverage => "coverage",
            Section::Open3d => "open3d",
            Section::Conditioned => "conditioned",
            Section::Sb3 => "sb3",
            Section::Transfer => "transfer",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|s| s.name() == name)
    }

    /// Whether the section trains PPO (so needs the `rl` feature).
    fn needs_rl(self) -> bool {
        matches!(
            self,
            Section::Training
                | Section::Alignment
                | Section::Pendulum
                | Section::Conditioned
                | Section::Sb3
                | Section::Transfer
                | Section::PaperWorkflow
        )
    }

    fn needs_blender(self) -> bool {
        !matches!(
            self,
            Section::Geometry
                | Section::Reconstruction
                | Section::Array
                | Section::Pendulum
                | Section::Uncertainty
                | Section::Coverage
                | Section::Open3d
        )
    }
}

/// What `bench` measures, where, and with which Blender (None: skip the twin).
#[derive(Debug, Clone)]
pub struct BenchOptions {
    pub dir: PathBuf,
    /// Runs per figure; the median is reported.
    pub repeats: usize,
    pub blender: Option<PathBuf>,
    pub sections: Vec<Section>,
    /// The searches of the recovery section.
    pub recovery_runs: Vec<RecoveryRun>,
    /// Where their searches render (the targets get 4× the samples).
    pub recovery_search: SearchSetting,
    /// How many of its targets (the first of the same draw).
    pub recovery_targets: usize,
    /// How many of the predict section's targets.
    pub predict_targets: usize,
    /// Renders per alignment there.
    pub predict_budget: usize,
    /// The paper-workflow section's targets, settings and seed.
    #[cfg(feature = "rl")]
    pub paper: paper_workflow::Section,
    /// Clouds per condition of the coverage section.
    pub coverage_clouds: usize,
}

/// The figures of the chosen sections, printed with the machine as they
/// come (as text, or as one JSON object per line).
fn bench(opts: &BenchOptions, json: bool) -> Result<()> {
    anyhow::ensure!(opts.repeats >= 1, "--repeats must be at least 1");
    if let Some(s) = opts.sections.iter().find(|s| s.needs_rl() && !cfg!(feature = "rl")) {
        anyhow::bail!("bench section {}: {}", s.name(), tgv_twin::commands::NEEDS_RL);
    }
    let (dir, repeats) = (opts.dir.as_path(), opts.repeats);
    let machine = machine_description();
    if json {
        tgv_twin::output::line(serde_json::json!({ "machine": machine }))?;
    } else {
        tgv_twin::output::line(format!("machine: {machine}"))?;
    }
    for &section in &opts.sections {
        let Some(b) = opts.blender.as_deref().or((!section.needs_blender()).then_some(Path::new(""))) else {
            continue;
        };
        let figures = match section {
            Section::Geometry => bench_geometry(dir, repeats)?,
            Section::Reconstruction => bench_reconstruction(dir, repeats)?,
            Section::Twin => bench_twin(b, dir, repeats)?,
            Section::Runtimes => bench_runtimes(b, dir)?,
            Section::Faults => bench_faults(b, dir, repeats)?,
            #[cfg(feature = "rl")]
            Section::Training => bench_training(b, dir)?,
            Section::Landscape => bench_landscape(b, dir)?,
            Section::Dataset => bench_dataset(b, dir)?,
            Section::Identify => bench_identify(b, dir)?,
            #[cfg(feature = "rl")]
            Section::Alignment => bench_alignment(b, dir, ALIGNMENT_BUDGET)?,
            #[cfg(feature = "rl")]
            Section::Conditioned => bench_conditioned(b, dir)?,
            #[cfg(feature = "rl")]
            Section::Sb3 => bench_sb3_twin(b, dir)?,
            #[cfg(feature = "rl")]
            Section::Transfer => bench_transfer(b, dir)?,
            #[cfg(feature = "rl")]
            Section::PaperWorkflow => bench_paper_workflow(b, dir, &opts.paper)?,
            #[cfg(not(feature = "rl"))]
            Section::Training
            | Section::Alignment
            | Section::Pendulum
            | Section::Conditioned
            | Section::Sb3
            | Section::Transfer
            | Section::PaperWorkflow => {
                unreachable!("refused above")
            }
            Section::Recovery => {
                bench_recovery(b, dir, &opts.recovery_runs, opts.recovery_search, opts.recovery_targets)?
            }
            Section::Predict => bench_predict(b, dir, opts.predict_targets, opts.predict_budget)?,
            Section::Array => bench_array(dir)?,
            Section::Uncertainty => bench_uncertainty()?,
            Section::Coverage => bench_coverage(dir, opts.coverage_clouds)?,
            Section::Open3d => bench_open3d(dir, repeats)?,
            Section::Workers => bench_workers(b, dir)?,
            #[cfg(feature = "rl")]
            Section::Pendulum => bench_pendulum(dir)?,
        };
        for f in figures {
            if json {
                tgv_twin::output::line(serde_json::to_string(&f)?)?;
            } else {
                tgv_twin::output::line(&f)?;
            }
        }
    }
    Ok(())
}

/// Renders per method in the alignment section (the 2,000).
#[cfg(feature = "rl")]
const ALIGNMENT_BUDGET: u64 = 2000;
