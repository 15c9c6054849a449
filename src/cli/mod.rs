//! The command line of both binaries, `tgv-twin` and `tgv-twin-ppo`: the
//! clap definitions, and [`main`], which dispatches. Each subcommand's
//! arguments convert with `From` into the commands' options
//! (`crate::commands`); no clap type crosses into them.
//!
//! `tgv-twin` is built without the `rl` feature, so it starts without loading
//! libtorch; it hands the commands that train PPO to `tgv-twin-ppo`, the same
//! command line built with `rl` (`forward`).

mod align;
mod backend;
mod entry;
#[cfg(not(feature = "rl"))]
mod forward;
#[cfg(feature = "rl")]
mod ppo;
#[cfg(feature = "rl")]
mod train;
mod twin;

use std::path::PathBuf;

use crate::commands;
use crate::geometry::{CloudFormat, SynthOptions, TgvParams};
use crate::reconstruct::{self, Model1Options, Model2Options, ReconstructOptions};
use clap::{Args, Parser, Subcommand, ValueEnum};

pub use align::{AlignArgs, AlignRequest, SensitivityArgs, SensitivityRequest, ValidateArgs};
pub use entry::main;
#[cfg(not(feature = "rl"))]
use forward::{Forwarded as CompareArgs, Forwarded as RunArgs, Forwarded as TrainArgs};
#[cfg(feature = "rl")]
pub use train::{CompareArgs, RunArgs, TrainArgs};
pub use twin::{DatasetCommand, GenerateArgs, RenderArgs, ServeEnvArgs};

/// Metrology of through-glass vias from point clouds, and a Blender digital twin.
///
/// All lengths are micrometres (µm). Logs go to stderr; set RUST_LOG (for
/// example RUST_LOG=debug) to change their level. Ctrl-C or SIGTERM stops a
/// long command after its step in flight (exit code 130); twice exits at once.
#[derive(Parser)]
#[command(name = "tgv-twin", version, propagate_version = true)]
#[cfg_attr(
    not(feature = "rl"),
    command(
        after_help = "train, compare, run and align --method ppo|policy train PPO on libtorch: they run in \
                          tgv-twin-ppo, which must be beside this binary (scripts/build builds both)."
    )
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
    /// Print the result as JSON instead of text (bench: one JSON line per figure).
    #[arg(long, global = true)]
    pub json: bool,
}

// Parsed once per process: the size of its largest variant costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand)]
pub enum Command {
    /// Sample a synthetic point cloud from the TGV template, as the paper does.
    ///
    /// Dual track: 45 equidistant slices from z = 0 (the top slice is lost to
    /// inclusive-start / exclusive-end slicing), the top ring at z = H superposed
    /// back, then random points uniform by area. Caps are not sampled.
    ///
    /// Example: tgv-twin synth --seed 7 --noise 0.5 --out cloud.ply
    #[command(allow_negative_numbers = true)]
    Synth(SynthArgs),
    /// Reconstruct a via, or every via of an array, from a point cloud: meshes, CDs, figures.
    ///
    /// Fits the axis robustly (tilt, offset, noise and outliers allowed), locks
    /// the ends (Z-lock), then builds Model 2 (64 × 45 template fitted by KNN),
    /// Model 1 (Poisson, trimmed and capped), the parametric NURBS fit and the
    /// cylinder and double-cone baselines, with the uncertainty U (k = 2) of
    /// Model 2's CDs (a bootstrap over points). Writes model2.obj/.ply/.stl,
    /// model1.ply, parametric.step (the fit as a CAD solid), profile.png and
    /// report.json into --out, in the via's frame, all or nothing. A cloud with several vias gets a folder per via,
    /// vias.csv, vias.json and array_map.png. A cloud it cannot measure (a
    /// coverage gap, another unit, not one via, not a via's shape) is refused
    /// with the reason; gaps interpolated over are flagged.
    ///
    /// Example: tgv-twin reconstruct cloud.ply --out recon/
    Reconstruct(ReconstructArgs),
    /// Render the digital twin once with real Blender Cycles (headless worker).
    ///
    /// --params is a JSON file of physical values by name ({"sun_energy": 4.2},
    /// others keep the scene's defaults) or an action {"action": [10 values in
    /// [-1, 1]]}.
    ///
    /// Example: tgv-twin render --mesh recon/model2.obj --params p.json --out img.png
    Render(RenderArgs),
    /// The 768-bin RGB histogram of an image; with --target, the KL and reward.
    ///
    /// Images may be PNG, JPEG or TIFF of any size and bit depth; they are
    /// read as 8-bit sRGB RGB.
    ///
    /// Example: tgv-twin histogram img.png --target micrograph.png --plot hist.png
    Histogram(HistogramArgs),
    /// Align the digital twin to a micrograph with PPO (real Blender renders).
    ///
    /// With nothing else given it trains on the embedded default: the shipped
    /// scene, the paper's via and the demo target, into a new runs/train-N
    /// folder. Writes checkpoints, metrics.jsonl, reward.png, best_params.json
    /// and best.png into the run folder.
    ///
    /// The default: tgv-twin train --blender /usr/bin/blender
    ///
    /// A new run: tgv-twin train --scene S --mesh M --target micrograph.png --steps N --workers K --out runs/NAME
    /// (or --target-params p.json: the target is rendered from those first)
    ///
    /// Resume or transfer: tgv-twin train --resume runs/NAME --lr 1e-4 --steps 10000 [--scene calibrated.json]
    ///
    /// One policy for many micrographs (a bank of 1,024 targets rendered at
    /// known parameters, the policy cloned from it): tgv-twin train --conditioned --out runs/cloned,
    /// then tgv-twin align --method policy --policy runs/cloned --reward histogram --budget 32 --target micrograph.png
    ///
    /// The same policy cloned again in another scene: tgv-twin train --resume runs/cloned --scene calibrated.json
    /// --bank 128 --clone-epochs 10 --clone-lr 1e-4 --out runs/cloned-2
    #[command(allow_negative_numbers = true)]
    Train(TrainArgs),
    /// Write the ideal NURBS surface, closed with caps, as a reference mesh
    /// (.obj, .ply, .stl) or as the exact NURBS solid for CAD (.step, .stp).
    ///
    /// Example: tgv-twin template --out template.obj
    ///
    /// For CAD: tgv-twin template --waist-ratio 0.4 --out via.step
    #[command(allow_negative_numbers = true)]
    Template(TemplateArgs),
    /// Compare runs against the target: KL bar chart (Fig. 5), histogram
    /// overlays, an image strip, JSON; optionally random search and CMA-ES at a
    /// render budget, with a best-KL-so-far figure against PPO's.
    ///
    /// Example: tgv-twin compare --target micrograph.png --runs runs/stage1 runs/stage2 --out cmp/
    Compare(CompareArgs),
    /// Render an inspection dataset around aligned parameters: images, hole
    /// masks, ID passes and COCO labels, with defects modelled in 3-D.
    ///
    /// Image i's parameters are the aligned ones (a run's best, or --params)
    /// plus Gaussian jitter (σ = jitter × each range); its vias vary and its
    /// defects are drawn as the --spec says. Image i depends only on (spec,
    /// seed, i): --shard K/N renders every N-th image for a Slurm array or a
    /// Kubernetes Indexed Job; existing images are kept, so an interrupted
    /// run resumes.
    ///
    /// Example: tgv-twin generate --run runs/stage2 --count 100 --spec scenes/inspection_dataset.json --resolution 512x384 --out dataset/
    Generate(GenerateArgs),
    /// Align the twin to a micrograph: the best physical parameters, rendered, and what the view cannot identify.
    ///
    /// One --method (cma-es, random, ppo) minimises one --reward over
    /// --budget renders at the search size, starting from the scene's
    /// defaults; the best is rendered again at the scene's own size. Writes
    /// best_params.json (for `generate --params`), best.png, aligned.png
    /// (target | aligned | 4× difference), convergence.png and align.json,
    /// which names the parameters this view cannot identify at the best point.
    /// With --captures, several micrographs of the same optics (another pitch,
    /// another field, a light set otherwise) are aligned together: each point
    /// is rendered once per capture and the distances add (docs/captures.md).
    ///
    /// Example: tgv-twin align --target micrograph.png --resolution 128x96 --budget 1000 --out aligned/
    Align(AlignArgs),
    /// Which physical parameters a top view can identify, under each reward.
    ///
    /// Renders the scene at --params (twice, with two Cycles seeds: the noise
    /// floor) and at ± --step in each parameter, differentiates each reward's
    /// features and reports, per parameter, the error no render can resolve
    /// (identified when ≤ --tolerance), the singular values and condition
    /// number, the pairs the view cannot tell apart and the combination of
    /// each such pair that it does determine. Writes sensitivity.json and
    /// sensitivity.png. With --captures, the same for a capture set together,
    /// and with --candidates, which extra capture adds the most information
    /// (D-optimal), drawn in captures.png: the micrograph to take next.
    ///
    /// Example: tgv-twin sensitivity --resolution 128x96 --out sens/
    Sensitivity(SensitivityArgs),
    /// Score aligned parameters in captures they were not aligned in, against each capture's noise floor.
    ///
    /// Each capture is rendered at the parameters and compared with its micrograph; the floor is the
    /// truth at another seed (a synthetic micrograph's `truth`) or a second exposure of a real one.
    ///
    /// Example: tgv-twin validate --params aligned/best_params.json --captures heldout.json
    Validate(ValidateArgs),
    /// Serve the twin as one Gymnasium environment over JSON lines on stdin/stdout.
    ///
    /// For Python: `pip install ./python` gives `tgv_twin_gym.TgvTwinEnv`, a
    /// gymnasium.Env that starts this command (README, "The twin from
    /// Python"). Requests: spaces, reset, step, render, close (see
    /// docs/rl.md).
    ///
    /// Example: tgv-twin serve-env --target micrograph.png --reward regions
    ServeEnv(ServeEnvArgs),
    /// Work on generated datasets: merge the shards of `generate --shard K/N`.
    #[command(subcommand)]
    Dataset(DatasetCommand),
    /// Run the paper's whole workflow on the embedded default, and write report.md.
    ///
    /// Synthesize → reconstruct → twin from Model 2 → target (rendered from the
    /// calibrated scene at hidden parameters, or --target) → stage 1 (warm-started
    /// from a conditioned policy, made on the first run and cached; --no-policy: cold) → stage 2
    /// (calibrated pitch, transferred weights, refining stage 1's best) → compare
    /// (with random search and CMA-ES) → align → dataset. Defaults fit 2 cores in
    /// minutes; the paper's stages: --paper-stages; its sizes: --steps-stage2 10000
    /// --resolution 0x0 --samples 0 (the scene's own search samples).
    ///
    /// Example: tgv-twin run --out runs/default
    Run(RunArgs),
}

#[derive(Args)]
pub struct SynthArgs {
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
    /// A whole array, COLUMNSxROWS vias (each the cloud above, seeded apart), e.g. 8x6.
    #[arg(long, value_parser = parse_grid)]
    array: Option<(usize, usize)>,
    /// The array's centre-to-centre spacing, µm.
    #[arg(long, default_value_t = 150.0, requires = "array")]
    pitch: f64,
    /// Change of the waist diameter from the first column to the last, µm.
    #[arg(long, default_value_t = 0.0, requires = "array")]
    waist_drift: f64,
}

fn parse_grid(text: &str) -> Result<(usize, usize), String> {
    text.split_once('x')
        .and_then(|(c, r)| Some((c.parse().ok()?, r.parse().ok()?)))
        .filter(|&(c, r)| c > 0 && r > 0)
        .ok_or_else(|| format!("{text}: expected COLUMNSxROWS, e.g. 8x6"))
}

impl From<SynthArgs> for commands::SynthRequest {
    fn from(a: SynthArgs) -> Self {
        Self {
            params: a.geometry.into(),
            sampling: a.sampling.into(),
            out: a.out,
            format: a.format.map(Into::into),
            array: a.array.map(|(columns, rows)| crate::geometry::ArrayLayout {
                columns,
                rows,
                pitch: a.pitch,
                waist_drift: a.waist_drift,
            }),
        }
    }
}

#[derive(Args)]
pub struct ReconstructArgs {
    /// Point cloud (.ply, with normals if it has nx ny nz; .xyz, .txt, .pts, .csv; .e57, in metres;
    /// .stl: a mesh's vertices), in --units.
    input: PathBuf,
    /// Output folder.
    #[arg(long)]
    out: PathBuf,
    /// Skip Model 1 (Poisson), the slowest step.
    #[arg(long)]
    skip_model1: bool,
    /// Model 1 grid cell, µm.
    #[arg(long, default_value_t = Model1Options::default().cell)]
    cell: f64,
    /// Nearest points per Model 2 vertex.
    #[arg(long, default_value_t = Model2Options::default().neighbours)]
    neighbours: usize,
    /// Laplacian smoothing passes over Model 2's vertex radii.
    #[arg(long, default_value_t = Model2Options::default().smooth_iterations)]
    smooth: usize,
    /// Bootstrap replicates for the uncertainties of Model 2's CDs (u and
    /// U = 2u in the table and report.json); 0 skips them.
    #[arg(long, default_value_t = reconstruct::DEFAULT_BOOTSTRAP)]
    bootstrap: usize,
    /// The cloud file's length unit (everything is converted to µm).
    #[arg(long, default_value = "um", value_parser = units())]
    units: commands::Units,
    /// Fit the whole cloud as one via (a cloud that holds several is then
    /// refused); without it every via found is reconstructed.
    #[arg(long)]
    single: bool,
}

/// `--units`' values: the library's names for them.
fn units() -> impl clap::builder::TypedValueParser<Value = commands::Units> {
    use clap::builder::TypedValueParser as _;
    clap::builder::PossibleValuesParser::new(commands::Units::ALL.map(commands::Units::name))
        .map(|name| commands::Units::from_name(&name).expect("one of the possible values"))
}

impl From<ReconstructArgs> for commands::ReconstructRequest {
    fn from(a: ReconstructArgs) -> Self {
        Self {
            input: a.input,
            out: a.out,
            units: a.units,
            single: a.single,
            options: ReconstructOptions {
                model2: Model2Options {
                    neighbours: a.neighbours,
                    smooth_iterations: a.smooth,
                    ..Default::default()
                },
                model1: Model1Options { cell: a.cell, ..Default::default() },
                skip_model1: a.skip_model1,
                bootstrap: a.bootstrap,
            },
        }
    }
}

#[derive(Args)]
pub struct HistogramArgs {
    image: PathBuf,
    /// Target micrograph Q: prints KL(Q ‖ P) and the reward −KL.
    #[arg(long)]
    target: Option<PathBuf>,
    /// Write a PNG plot of the three channels (and the target's).
    #[arg(long)]
    plot: Option<PathBuf>,
}

impl From<HistogramArgs> for commands::HistogramRequest {
    fn from(a: HistogramArgs) -> Self {
        Self { image: a.image, target: a.target, plot: a.plot }
    }
}

#[derive(Args)]
pub struct TemplateArgs {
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
}

impl From<TemplateArgs> for commands::TemplateRequest {
    fn from(a: TemplateArgs) -> Self {
        Self {
            params: a.geometry.into(),
            around: a.around,
            segments_per_half: a.segments_per_half,
            out: a.out,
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

#[cfg(test)]
mod tests {
    /// clap checks its definitions only when a command is parsed in a debug
    /// build: this checks every subcommand's (unique ids, valid defaults).
    #[test]
    fn every_command_s_flags_are_consistent() {
        use clap::CommandFactory;
        super::Cli::command().debug_assert();
    }
}
