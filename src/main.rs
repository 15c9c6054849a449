//! The `tgv-twin` command line: parses arguments and calls `tgv_twin::commands`.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Args, Parser, Subcommand, ValueEnum};
use tgv_twin::commands;
use tgv_twin::geometry::{CloudFormat, SynthOptions, TgvParams};
use tgv_twin::reconstruct::{Model1Options, Model2Options, ReconstructOptions};
use tgv_twin::rl::PpoConfig;

/// Metrology of through-glass vias from point clouds, and a Blender digital twin.
///
/// All lengths are micrometres (µm). Logs go to stderr; set RUST_LOG (for
/// example RUST_LOG=debug) to change their level.
#[derive(Parser)]
#[command(name = "tgv-twin", version, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Sample a synthetic point cloud from the TGV template, as the paper does.
    ///
    /// Dual track: 45 equidistant slices from z = 0 (the top slice is lost to
    /// inclusive-start / exclusive-end slicing), the top ring at z = H superposed
    /// back, then random points uniform by area. Caps are not sampled.
    /// Example: tgv-twin synth --seed 7 --noise 0.5 --out cloud.ply
    #[command(allow_negative_numbers = true)]
    Synth {
        #[command(flatten)]
        geometry: GeometryArgs,
        #[command(flatten)]
        sampling: SamplingArgs,
        /// Output file; the extension picks the format (.ply, .xyz, .csv).
        #[arg(long)]
        out: PathBuf,
        /// Override the format the extension implies.
        #[arg(long, value_enum)]
        format: Option<FormatArg>,
        /// Print the summary as JSON instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Reconstruct a via from a point cloud: meshes, critical dimensions, figure.
    ///
    /// Fits the axis robustly (tilt, offset, noise and outliers allowed), locks
    /// the ends (Z-lock), then builds Model 2 (64 × 45 template fitted by KNN),
    /// Model 1 (Poisson, trimmed and capped), the parametric NURBS fit and the
    /// cylinder and double-cone baselines. Writes model2.obj/.ply/.stl,
    /// model1.ply, profile.png and report.json into --out, in the via's frame.
    /// Example: tgv-twin reconstruct cloud.ply --out recon/
    Reconstruct {
        /// Point cloud (.ply, .xyz, .txt, .pts, .csv), µm.
        input: PathBuf,
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        /// Skip Model 1 (Poisson), the slowest step.
        #[arg(long)]
        skip_model1: bool,
        /// Model 1 grid cell, µm.
        #[arg(long, default_value_t = 0.9)]
        cell: f64,
        /// Nearest points per Model 2 vertex.
        #[arg(long, default_value_t = 48)]
        neighbours: usize,
        /// Laplacian smoothing passes over Model 2's vertex radii.
        #[arg(long, default_value_t = 0)]
        smooth: usize,
        #[arg(long)]
        json: bool,
    },
    /// Render the digital twin once with real Blender Cycles (headless worker).
    ///
    /// --params is a JSON file of physical values by name ({"sun_energy": 4.2},
    /// others keep the scene's defaults) or an action {"action": [10 values in
    /// [-1, 1]]}. Example: tgv-twin render --scene scenes/tgv_array_8x6.json
    /// --mesh recon/model2.obj --params p.json --out img.png
    Render {
        /// A Blender executable or a Python with the bpy module (default: TGV_BLENDER, else `blender`).
        #[arg(long)]
        blender: Option<PathBuf>,
        #[arg(long, default_value = "scenes/tgv_array_8x6.json")]
        scene: PathBuf,
        /// Via mesh (OBJ, µm, via frame), e.g. Model 2 from `reconstruct`.
        #[arg(long)]
        mesh: PathBuf,
        #[arg(long)]
        params: Option<PathBuf>,
        /// Output PNG (8-bit sRGB RGB).
        #[arg(long)]
        out: PathBuf,
        /// Cycles seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Override the scene's sample count.
        #[arg(long)]
        samples: Option<u32>,
        /// Seconds allowed for start-up (scene build) and for the render, each.
        #[arg(long, default_value_t = 600)]
        timeout: u64,
        #[arg(long)]
        json: bool,
    },
    /// The 768-bin RGB histogram of an image; with --target, the KL and reward.
    ///
    /// Images may be PNG, JPEG or TIFF of any size and bit depth; they are
    /// read as 8-bit sRGB RGB. Example: tgv-twin histogram img.png --target
    /// micrograph.png --plot hist.png
    Histogram {
        image: PathBuf,
        /// Target micrograph Q: prints KL(Q ‖ P) and the reward −KL.
        #[arg(long)]
        target: Option<PathBuf>,
        /// Write a PNG plot of the three channels (and the target's).
        #[arg(long)]
        plot: Option<PathBuf>,
        /// Print JSON, with all 768 bins.
        #[arg(long)]
        json: bool,
    },
    /// Align the digital twin to a micrograph with PPO (real Blender renders).
    ///
    /// New run: tgv-twin train --blender /usr/bin/blender --scene S --mesh M
    /// --target micrograph.png --steps N --workers K --out runs/NAME
    /// (or --target-params p.json: the target is rendered from those first).
    /// Resume / transfer: tgv-twin train --resume runs/NAME --lr 1e-4 --steps 10000
    /// [--scene calibrated.json]. Writes checkpoints, metrics.jsonl, reward.png,
    /// best_params.json and best.png into the run folder.
    #[command(allow_negative_numbers = true)]
    Train {
        #[arg(long)]
        blender: Option<PathBuf>,
        #[arg(long)]
        scene: Option<PathBuf>,
        #[arg(long)]
        mesh: Option<PathBuf>,
        /// Target micrograph (PNG, JPEG, TIFF).
        #[arg(long, conflicts_with = "target_params")]
        target: Option<PathBuf>,
        /// Physical parameters (JSON) to render the target from.
        #[arg(long)]
        target_params: Option<PathBuf>,
        /// Run folder (default when resuming: the checkpoint's run).
        #[arg(long)]
        out: Option<PathBuf>,
        /// A run folder, its ckpt/ folder or one checkpoint to continue from.
        #[arg(long)]
        resume: Option<PathBuf>,
        /// Environment steps (renders) to train for.
        #[arg(long, default_value_t = 10_000)]
        steps: u64,
        /// Blender workers = parallel environments.
        #[arg(long)]
        workers: Option<usize>,
        /// Adam's learning rate (a resumed run keeps its own unless given).
        #[arg(long = "lr", alias = "learning-rate")]
        lr: Option<f64>,
        #[command(flatten)]
        ppo: PpoArgs,
        /// Steps per episode (truncated there).
        #[arg(long)]
        episode_length: Option<usize>,
        /// Samples per pixel for the training renders (default: the scene's).
        #[arg(long)]
        samples: Option<u32>,
        /// Checkpoint every N PPO updates (also at the end and on Ctrl-C).
        #[arg(long, default_value_t = 1)]
        checkpoint_every: usize,
        /// Label of this stage in logs and figures (default "stage 1", "stage 2", …).
        #[arg(long)]
        stage: Option<String>,
        /// Seconds a worker may take to start or to render before it is restarted.
        #[arg(long, default_value_t = 600)]
        render_timeout: u64,
        #[arg(long)]
        json: bool,
    },
    /// Write the ideal NURBS surface, closed with caps, as a reference mesh.
    ///
    /// Example: tgv-twin template --out template.obj
    #[command(allow_negative_numbers = true)]
    Template {
        #[command(flatten)]
        geometry: GeometryArgs,
        /// Vertices around each ring.
        #[arg(long, default_value_t = 128)]
        around: usize,
        /// Ring intervals on each of the two parabolas (the waist is always a ring).
        #[arg(long, default_value_t = 115)]
        segments_per_half: usize,
        /// Output mesh (.obj keeps quads; .ply and .stl are triangulated).
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Measure the figures of BENCHMARKS.md and print them with the machine.
    ///
    /// Build with --release first (scripts/bench does). Example: tgv-twin bench --repeats 5
    Bench {
        /// Runs per figure; the median is reported.
        #[arg(long, default_value_t = 5)]
        repeats: usize,
        /// Scratch folder for the files it writes and reads.
        #[arg(long, default_value = "target/bench")]
        dir: PathBuf,
        /// Blender for the digital-twin figures (default: TGV_BLENDER, else `blender`).
        #[arg(long)]
        blender: Option<PathBuf>,
        /// Leave out the figures that need Blender.
        #[arg(long)]
        skip_twin: bool,
        /// Sections to run (default: all but alignment, which takes 15–30 minutes).
        #[arg(long, value_enum, value_delimiter = ',')]
        only: Vec<commands::BenchSection>,
    },
    /// Compare runs against the target: KL bar chart (Fig. 5), histogram
    /// overlays, an image strip, JSON; optionally random search and CMA-ES at a
    /// render budget, with a best-KL-so-far figure against PPO's.
    ///
    /// Example: tgv-twin compare --target micrograph.png --runs runs/stage1 runs/stage2 --out cmp/
    Compare {
        #[arg(long)]
        target: PathBuf,
        #[arg(long, num_args = 1.., required = true)]
        runs: Vec<PathBuf>,
        #[arg(long)]
        out: PathBuf,
        /// Renders for each baseline, random search and CMA-ES, in the last
        /// run's scene (0: none).
        #[arg(long, alias = "random-budget", default_value_t = 0)]
        baseline_budget: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        blender: Option<PathBuf>,
        #[arg(long, default_value_t = 1)]
        workers: usize,
        #[arg(long)]
        json: bool,
    },
    /// Render a synthetic dataset around a run's best parameters, with hole masks.
    ///
    /// Image i's parameters are the best ones plus Gaussian jitter (σ = jitter ×
    /// each range), seeded by --seed and i; existing images are kept, so an
    /// interrupted run resumes. Example: tgv-twin generate --run runs/stage2
    /// --count 100 --jitter 0.05 --out dataset/
    Generate {
        #[arg(long)]
        run: PathBuf,
        #[arg(long)]
        count: usize,
        #[arg(long, default_value_t = 0.05)]
        jitter: f64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 1)]
        workers: usize,
        /// Samples per pixel (default: the scene's).
        #[arg(long)]
        samples: Option<u32>,
        #[arg(long)]
        blender: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Run the paper's whole workflow on the embedded default, and write report.md.
    ///
    /// Synthesize → reconstruct → twin from Model 2 → target (rendered from the
    /// calibrated scene at hidden parameters, or --target) → stage 1 → stage 2
    /// (calibrated pitch, transferred weights, lr 1e-4) → compare (with random
    /// search) → dataset. Defaults fit 2 cores in minutes; the paper's sizes:
    /// --steps-stage2 10000 --resolution 0x0 --samples 0 (the scene's own).
    /// Example: tgv-twin run --out runs/default
    Run(commands::PipelineOptions),
}

/// PPO hyperparameters, with Stable-Baselines3's names and defaults.
#[derive(Args)]
struct PpoArgs {
    #[arg(long, default_value_t = PpoConfig::default().n_steps)]
    n_steps: usize,
    #[arg(long, default_value_t = PpoConfig::default().batch_size)]
    batch_size: usize,
    #[arg(long, default_value_t = PpoConfig::default().n_epochs)]
    n_epochs: usize,
    #[arg(long, default_value_t = PpoConfig::default().gamma)]
    gamma: f64,
    #[arg(long, default_value_t = PpoConfig::default().gae_lambda)]
    gae_lambda: f64,
    #[arg(long, default_value_t = PpoConfig::default().clip_range)]
    clip_range: f64,
    #[arg(long)]
    clip_range_vf: Option<f64>,
    #[arg(long, default_value_t = PpoConfig::default().ent_coef)]
    ent_coef: f64,
    #[arg(long, default_value_t = PpoConfig::default().vf_coef)]
    vf_coef: f64,
    #[arg(long, default_value_t = PpoConfig::default().max_grad_norm)]
    max_grad_norm: f64,
    #[arg(long)]
    target_kl: Option<f64>,
    /// `constant` or `linear`.
    #[arg(long, default_value = "constant")]
    lr_schedule: String,
    #[arg(long)]
    normalize_observations: bool,
    #[arg(long, default_value_t = PpoConfig::default().log_std_init)]
    log_std_init: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

impl PpoArgs {
    fn config(self, lr: Option<f64>) -> PpoConfig {
        PpoConfig {
            learning_rate: lr.unwrap_or(PpoConfig::default().learning_rate),
            lr_schedule: self.lr_schedule,
            n_steps: self.n_steps,
            batch_size: self.batch_size,
            n_epochs: self.n_epochs,
            gamma: self.gamma,
            gae_lambda: self.gae_lambda,
            clip_range: self.clip_range,
            clip_range_vf: self.clip_range_vf,
            ent_coef: self.ent_coef,
            vf_coef: self.vf_coef,
            max_grad_norm: self.max_grad_norm,
            target_kl: self.target_kl,
            normalize_observations: self.normalize_observations,
            log_std_init: self.log_std_init,
            seed: self.seed,
            ..PpoConfig::default()
        }
    }
}

/// The seven template parameters; defaults are the paper's.
#[derive(Args)]
struct GeometryArgs {
    /// Top diameter, µm.
    #[arg(long, default_value_t = TgvParams::default().d_top)]
    d_top: f64,
    /// Waist diameter, µm.
    #[arg(long, default_value_t = TgvParams::default().d_waist)]
    d_waist: f64,
    /// Bottom diameter, µm.
    #[arg(long, default_value_t = TgvParams::default().d_bottom)]
    d_bottom: f64,
    /// Total height H, µm.
    #[arg(long, default_value_t = TgvParams::default().height)]
    height: f64,
    /// Waist height as a fraction of H, in (0, 1).
    #[arg(long, default_value_t = TgvParams::default().waist_ratio)]
    waist_ratio: f64,
    /// Lower width: radius of the lower parabola's middle control point, µm.
    #[arg(long, default_value_t = TgvParams::default().w_lower)]
    w_lower: f64,
    /// Upper width: radius of the upper parabola's middle control point, µm.
    #[arg(long, default_value_t = TgvParams::default().w_upper)]
    w_upper: f64,
}

impl From<GeometryArgs> for TgvParams {
    fn from(g: GeometryArgs) -> Self {
        Self {
            d_top: g.d_top,
            d_waist: g.d_waist,
            d_bottom: g.d_bottom,
            height: g.height,
            waist_ratio: g.waist_ratio,
            w_lower: g.w_lower,
            w_upper: g.w_upper,
        }
    }
}

/// Sampling and scanner-defect options; defaults give the paper's cloud.
#[derive(Args)]
struct SamplingArgs {
    /// Points per slice ring and on the top ring, uniform in angle.
    #[arg(long, default_value_t = SynthOptions::default().points_per_layer)]
    points_per_layer: usize,
    /// Layers after the top-ring repair.
    #[arg(long, default_value_t = SynthOptions::default().layers)]
    layers: usize,
    /// Random points, uniform by area on the lateral surface.
    #[arg(long, default_value_t = SynthOptions::default().random_points)]
    random_points: usize,
    /// Seed of the random track, the noise and the outliers.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Gaussian noise σ added to every surface point, µm.
    #[arg(long, default_value_t = 0.0)]
    noise: f64,
    /// Outliers added, as a fraction of the surface points.
    #[arg(long, default_value_t = 0.0)]
    outliers: f64,
    /// Tilt of the via's axis from +z, degrees.
    #[arg(long, default_value_t = 0.0)]
    tilt: f64,
    /// Direction of the tilt in the xy plane, degrees from +x.
    #[arg(long, default_value_t = 0.0)]
    tilt_azimuth: f64,
    /// Offset of the via's bottom centre, µm, as x,y,z.
    #[arg(long, value_delimiter = ',', num_args = 3, default_values_t = [0.0, 0.0, 0.0])]
    offset: Vec<f64>,
}

impl From<SamplingArgs> for SynthOptions {
    fn from(s: SamplingArgs) -> Self {
        Self {
            points_per_layer: s.points_per_layer,
            layers: s.layers,
            random_points: s.random_points,
            seed: s.seed,
            noise_sigma: s.noise,
            outlier_fraction: s.outliers,
            tilt_deg: s.tilt,
            tilt_azimuth_deg: s.tilt_azimuth,
            offset: [s.offset[0], s.offset[1], s.offset[2]],
        }
    }
}

#[derive(Clone, Copy, ValueEnum)]
enum FormatArg {
    Ply,
    PlyAscii,
    Xyz,
    Csv,
}

impl From<FormatArg> for CloudFormat {
    fn from(f: FormatArg) -> Self {
        match f {
            FormatArg::Ply => Self::PlyBinary,
            FormatArg::PlyAscii => Self::PlyAscii,
            FormatArg::Xyz => Self::Xyz,
            FormatArg::Csv => Self::Csv,
        }
    }
}

fn print(summary: &(impl std::fmt::Display + serde::Serialize), json: bool) -> anyhow::Result<()> {
    if json {
        println!("{}", serde_json::to_string_pretty(summary)?);
    } else {
        println!("{summary}");
    }
    Ok(())
}

fn block_on<F: std::future::Future>(future: F) -> F::Output {
    tokio::runtime::Builder::new_multi_thread().enable_all().build().expect("tokio runtime").block_on(future)
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Synth { geometry, sampling, out, format, json } => {
            print(&commands::synth(geometry.into(), sampling.into(), &out, format.map(Into::into))?, json)
        }
        Command::Template { geometry, around, segments_per_half, out, json } => {
            print(&commands::template(geometry.into(), around, segments_per_half, &out)?, json)
        }
        Command::Reconstruct { input, out, skip_model1, cell, neighbours, smooth, json } => {
            let opts = ReconstructOptions {
                model2: Model2Options { neighbours, smooth_iterations: smooth, ..Default::default() },
                model1: Model1Options { cell, ..Default::default() },
                skip_model1,
            };
            print(&commands::reconstruct_file(&input, &out, &opts)?, json)
        }
        Command::Render { blender, scene, mesh, params, out, seed, samples, timeout, json } => {
            let blender = tgv_twin::twin::resolve_blender(blender.as_deref());
            let request = commands::RenderRequest {
                blender: &blender,
                scene: &scene,
                mesh: &mesh,
                params: params.as_deref(),
                out: &out,
                seed,
                samples,
                timeout: std::time::Duration::from_secs(timeout),
            };
            print(&block_on(commands::render(request))?, json)
        }
        Command::Histogram { image, target, plot, json } => {
            print(&commands::histogram(&image, target.as_deref(), plot.as_deref())?, json)
        }
        Command::Train {
            blender,
            scene,
            mesh,
            target,
            target_params,
            out,
            resume,
            steps,
            workers,
            lr,
            ppo,
            episode_length,
            samples,
            checkpoint_every,
            stage,
            render_timeout,
            json,
        } => {
            let opts = commands::TrainOptions {
                blender,
                scene,
                mesh,
                target,
                target_params,
                out,
                resume,
                steps,
                workers,
                learning_rate: lr,
                ppo: ppo.config(lr),
                episode_length,
                samples,
                checkpoint_every,
                stage,
                render_timeout: std::time::Duration::from_secs(render_timeout),
            };
            print(&commands::train(&opts)?, json)
        }
        Command::Bench { repeats, dir, blender, skip_twin, only } => {
            let blender = (!skip_twin).then(|| tgv_twin::twin::resolve_blender(blender.as_deref()));
            let sections = if only.is_empty() { commands::BenchSection::DEFAULT.to_vec() } else { only };
            block_on(commands::bench(&dir, repeats, blender.as_deref(), &sections))
        }
        Command::Compare { target, runs, out, baseline_budget, seed, blender, workers, json } => {
            let opts =
                commands::CompareOptions { target, runs, out, baseline_budget, seed, blender, workers };
            print(&commands::compare(&opts)?, json)
        }
        Command::Generate { run, count, jitter, seed, out, workers, samples, blender, json } => {
            let opts = commands::GenerateOptions {
                run,
                count,
                jitter,
                seed,
                out,
                workers,
                samples,
                blender,
                timeout: std::time::Duration::from_secs(600),
            };
            print(&commands::generate(&opts)?, json)
        }
        Command::Run(opts) => print(&commands::run_pipeline(&opts)?, false),
    }
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match run(Cli::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
