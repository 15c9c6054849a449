//! `align`'s options: what the command line resolves into.

use std::path::PathBuf;

use crate::align::{Method, Reward};
use crate::twin::{self, Timeouts};

/// The reward `align` uses unless told: the one that identifies the most
/// parameters in `tgv-twin sensitivity` (the benchmarks diary (docs/notebook), "What a top view identifies").
pub const DEFAULT_REWARD: Reward = Reward::Regions;

#[derive(Debug, Clone)]
pub struct AlignOptions {
    pub blender: Option<PathBuf>,
    /// Where and on what the workers render (default: local, the scene's device).
    pub backend: crate::twin::Backend,
    /// Default: the shipped scenes/tgv_array_8x6.json.
    pub scene: Option<PathBuf>,
    /// Default: the paper's via, written into `out`.
    pub mesh: Option<PathBuf>,
    pub target: PathBuf,
    /// The parameters the target was rendered from, where known (a synthetic
    /// target): the report then gives each parameter's error.
    pub target_params: Option<PathBuf>,
    pub out: PathBuf,
    pub method: Method,
    pub reward: Reward,
    /// A hole mask at the search size (default: rendered).
    pub mask: Option<PathBuf>,
    /// Renders the search may make.
    pub budget: usize,
    /// Search render size (0×0: the scene's); the best is re-rendered at the scene's.
    pub resolution: (u32, u32),
    /// Search samples per pixel (0: the scene's).
    pub samples: u32,
    /// Levenberg–Marquardt iterations refining the search's best at the
    /// scene's full size (0: none; [`crate::align::refine`]).
    pub refine: usize,
    /// Samples per pixel of the refinement (0: the scene's).
    pub refine_samples: u32,
    pub seed: u64,
    pub workers: usize,
    /// Run the identifiability analysis at the best point (2n + 2 renders).
    pub identify: bool,
    /// Parameters held at known values (a datasheet's), out of the search.
    pub pins: Vec<twin::Pin>,
    pub timeouts: Timeouts,
    /// With `Method::Policy`: a run of `train --conditioned`, its ckpt/
    /// folder or one checkpoint.
    pub policy: Option<PathBuf>,
    /// With `Method::Policy`: where the policy's first episode starts.
    pub policy_start: PolicyStart,
}

impl AlignOptions {
    /// CMA-ES on the default reward over 1,000 renders at the scene's own
    /// size and samples, one worker, seed 0, nothing pinned: `align`'s
    /// defaults, with the shipped scene and the paper's via unless set.
    pub fn new(target: PathBuf, out: PathBuf) -> Self {
        Self {
            blender: None,
            backend: Default::default(),
            scene: None,
            mesh: None,
            target,
            target_params: None,
            out,
            method: Method::CmaEs,
            reward: DEFAULT_REWARD,
            mask: None,
            budget: 1000,
            resolution: (0, 0),
            samples: 0,
            refine: 0,
            refine_samples: 0,
            seed: 0,
            workers: 1,
            identify: false,
            pins: Vec::new(),
            timeouts: Timeouts::default(),
            policy: None,
            policy_start: PolicyStart::default(),
        }
    }
}

/// Where `align --method policy` starts the policy's first episode.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum PolicyStart {
    /// At the bank target of the policy's run whose render is nearest the
    /// micrograph (no render: the bank's are in the run folder), where the
    /// run's bank is of this scene and size; otherwise at the defaults.
    #[default]
    NearestBank,
    /// At the scene's defaults, where every training episode started.
    Defaults,
}
