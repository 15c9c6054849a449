//! Flags of the commands that drive the digital twin.

use std::path::PathBuf;

use super::backend::{BackendArgs, SceneArgs};
use crate::align::Reward;
use crate::commands;
use clap::{Args, Subcommand};

#[derive(Args)]
pub struct RenderArgs {
    #[command(flatten)]
    backend: BackendArgs,
    /// Scene file (default: the shipped scenes/tgv_array_8x6.json, wherever tgv-twin is installed).
    #[arg(long)]
    scene: Option<PathBuf>,
    /// Via mesh (OBJ, µm, via frame), e.g. Model 2 from `reconstruct`.
    #[arg(long)]
    mesh: PathBuf,
    /// Physical parameters (JSON, a name → value map; default: the scene's defaults).
    #[arg(long)]
    params: Option<PathBuf>,
    /// Output PNG (8-bit sRGB RGB).
    #[arg(long)]
    out: PathBuf,
    /// Cycles seed (also the camera noise's).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Override the scene's sample count.
    #[arg(long)]
    samples: Option<u32>,
}

impl From<RenderArgs> for commands::RenderRequest {
    fn from(a: RenderArgs) -> Self {
        Self {
            blender: a.backend.blender.clone(),
            backend: (&a.backend).into(),
            scene: a.scene,
            mesh: a.mesh,
            params: a.params,
            out: a.out,
            seed: a.seed,
            samples: a.samples,
            timeouts: a.backend.timeouts(),
        }
    }
}

/// What the alignment minimises, shared by `train` and `align`.
#[derive(Args)]
pub struct ObjectiveArgs {
    /// Distance to the target: histogram (the paper's), regions, blocks, combined or vias.
    ///
    /// A resumed run keeps its own (docs/commands.md, `align`, "The rewards").
    #[arg(long, value_parser = parse_reward)]
    pub(super) reward: Option<Reward>,
    /// Hole mask (white where the stage shows through a via) at the render
    /// size (default: rendered from the scene and mesh when the reward needs one).
    #[arg(long)]
    pub(super) mask: Option<PathBuf>,
}

pub(super) fn parse_reward(s: &str) -> Result<Reward, String> {
    s.parse()
}

#[derive(Args)]
pub struct GenerateArgs {
    /// The training run whose best parameters the images vary around.
    #[arg(long, conflicts_with_all = ["params", "scene", "mesh"])]
    run: Option<PathBuf>,
    /// Or a parameters file to vary around ({"name": value, ...}, as a
    /// run's best_params.json), with --scene and --mesh.
    #[arg(long)]
    params: Option<PathBuf>,
    /// With --params: the scene (default: the shipped 8 × 6 array).
    #[arg(long)]
    scene: Option<PathBuf>,
    /// With --params: the via mesh (default: the paper's via, written to OUT/via.obj).
    #[arg(long)]
    mesh: Option<PathBuf>,
    /// Images in the dataset.
    #[arg(long)]
    count: usize,
    /// σ of each parameter's Gaussian jitter, as a fraction of its range.
    #[arg(long, default_value_t = 0.05)]
    jitter: f64,
    /// Seed of the dataset: image i's parameters, geometry, Cycles seed and
    /// split depend only on it, the spec and i.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The dataset's folder (resumed if it holds this same dataset; refused
    /// if it holds another).
    #[arg(long)]
    out: PathBuf,
    /// Blender workers rendering in parallel.
    #[arg(long, default_value_t = 1)]
    workers: usize,
    /// Samples per pixel (default: the scene's, at least 64: fewer leave
    /// fireflies).
    #[arg(long)]
    samples: Option<u32>,
    /// Image size, as 512x384 (default, or 0x0: the scene's).
    #[arg(long, value_parser = parse_resolution)]
    resolution: Option<[u32; 2]>,
    /// Dataset spec: the vias' variation and the defects drawn, with their
    /// probabilities (default: ideal vias, no defects). Example:
    /// scenes/inspection_dataset.json.
    #[arg(long)]
    spec: Option<PathBuf>,
    /// An array reconstruction's vias.json (reconstruct's output for a cloud
    /// of the whole array): each site gets its measured via (offset, top and
    /// waist diameters) instead of the spec's variation; defects still apply.
    #[arg(long)]
    vias: Option<PathBuf>,
    /// Render only shard K of N: the images i with i mod N = K - 1 (merge
    /// the shards' folders with `tgv-twin dataset merge`).
    #[arg(long, default_value = "1/1")]
    shard: commands::Shard,
    #[command(flatten)]
    backend: BackendArgs,
}

#[derive(Subcommand)]
pub enum DatasetCommand {
    /// Join the folders of `generate --shard K/N` (all N of them) into one
    /// dataset, as if rendered unsharded: images, masks, ID passes,
    /// params.jsonl and one annotations.json. All or nothing.
    ///
    /// Example: tgv-twin dataset merge --out dataset/ shard-1/ shard-2/
    Merge(MergeArgs),
}

#[derive(Args)]
pub struct MergeArgs {
    /// The shards' folders.
    #[arg(required = true)]
    shards: Vec<PathBuf>,
    /// The merged dataset's folder (replaced as a whole).
    #[arg(long)]
    out: PathBuf,
}

impl From<MergeArgs> for commands::MergeOptions {
    fn from(a: MergeArgs) -> Self {
        Self { shards: a.shards, out: a.out }
    }
}

/// "WxH" (or W×H) in pixels; 0x0 is the scene's own size.
pub(super) fn parse_resolution(s: &str) -> Result<[u32; 2], String> {
    crate::twin::parse_render_size(s, true)
}

impl From<GenerateArgs> for commands::GenerateOptions {
    fn from(a: GenerateArgs) -> Self {
        Self {
            run: a.run,
            params: a.params,
            scene: a.scene,
            mesh: a.mesh,
            spec: a.spec,
            count: a.count,
            jitter: a.jitter,
            seed: a.seed,
            out: a.out,
            workers: a.workers,
            samples: a.samples,
            resolution: a.resolution.filter(|&r| r != [0, 0]),
            vias: a.vias,
            shard: a.shard,
            blender: a.backend.blender.clone(),
            backend: (&a.backend).into(),
            timeouts: a.backend.timeouts(),
        }
    }
}

#[derive(Args)]
pub struct ServeEnvArgs {
    #[command(flatten)]
    backend: BackendArgs,
    #[command(flatten)]
    scene: SceneArgs,
    /// Target micrograph (PNG, JPEG, TIFF).
    #[arg(long)]
    target: PathBuf,
    #[command(flatten)]
    objective: ObjectiveArgs,
    /// Steps per episode (truncated there).
    #[arg(long, default_value_t = 16)]
    episode_length: usize,
    /// Render size WxH (default, or 0x0: the scene's).
    #[arg(long, value_parser = parse_resolution)]
    resolution: Option<[u32; 2]>,
    /// Samples per pixel of the renders (default: the scene's search_samples, else its samples).
    #[arg(long)]
    samples: Option<u32>,
    /// The workers' folder: renders, and the paper's via when --mesh is not given.
    #[arg(long, default_value = "serve-env")]
    dir: PathBuf,
}

impl From<ServeEnvArgs> for commands::ServeEnvOptions {
    fn from(a: ServeEnvArgs) -> Self {
        Self {
            blender: a.backend.blender.clone(),
            backend: (&a.backend).into(),
            scene: a.scene.scene,
            mesh: a.scene.mesh,
            target: a.target,
            reward: a.objective.reward.unwrap_or_default(),
            mask: a.objective.mask,
            episode_length: a.episode_length,
            resolution: a.resolution.map_or((0, 0), |[w, h]| (w, h)),
            samples: a.samples,
            dir: a.dir,
            timeouts: a.backend.timeouts(),
        }
    }
}
