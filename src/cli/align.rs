//! Flags of the commands that fit the twin's parameters to a micrograph and
//! ask what a view can identify: `align` and `sensitivity`.

use std::path::PathBuf;

use crate::align::Method;
use crate::align::Reward;
use crate::commands::{self, PolicyStart};
use crate::twin::Pin;
use clap::Args;

use super::backend::{BackendArgs, SceneArgs};
use super::twin::parse_resolution;

#[derive(Args)]
pub struct SensitivityArgs {
    #[command(flatten)]
    backend: BackendArgs,
    #[command(flatten)]
    scene: SceneArgs,
    /// Where to differentiate: a parameters JSON file (default: the scene's defaults).
    #[arg(long)]
    params: Option<PathBuf>,
    /// Folder for sensitivity.json, sensitivity.png and the renders.
    #[arg(long, default_value = "sensitivity")]
    out: PathBuf,
    /// Render size, as 128x96 (default: the scene's).
    #[arg(long, value_parser = parse_resolution)]
    resolution: Option<[u32; 2]>,
    /// Samples per pixel (default: the scene's search_samples, else its samples).
    #[arg(long)]
    samples: Option<u32>,
    /// Finite-difference step, as a fraction of each parameter's range.
    #[arg(long, default_value_t = commands::SENSITIVITY_STEP)]
    step: f64,
    /// Largest unresolvable error, as a fraction of the range, that counts as identified.
    #[arg(long, default_value_t = crate::align::identify::TOLERANCE)]
    tolerance: f64,
    /// Analyse only these rewards, comma-separated (default: all, on the same renders).
    #[arg(long, value_delimiter = ',', value_parser = super::twin::parse_reward)]
    reward: Vec<Reward>,
    /// Renders per side of each identified parameter's profile (0: none; at least 30).
    #[arg(long, default_value_t = 0)]
    profile_budget: usize,
    /// Hold a parameter at a known value (repeatable), as `align --pin`.
    #[arg(long, value_name = "NAME=VALUE")]
    pin: Vec<Pin>,
    /// Blender workers rendering in parallel.
    #[arg(long, default_value_t = 1)]
    workers: usize,
    /// A capture set (as `align --captures`): what its captures identify together.
    #[arg(long, value_name = "CAPTURES.json", conflicts_with_all = ["scene", "mesh", "profile_budget"])]
    captures: Option<PathBuf>,
    /// Candidate captures (a capture set) ranked by the information each adds to --captures.
    #[arg(long, value_name = "CANDIDATES.json", requires = "captures")]
    candidates: Option<PathBuf>,
}

/// What `sensitivity` was asked: one view, or a capture set (and candidates).
pub enum SensitivityRequest {
    One(commands::SensitivityOptions),
    Captures { opts: commands::SensitivityOptions, captures: PathBuf, candidates: Option<PathBuf> },
}

impl From<SensitivityArgs> for SensitivityRequest {
    fn from(mut a: SensitivityArgs) -> Self {
        match a.captures.take() {
            Some(captures) => {
                let candidates = a.candidates.take();
                SensitivityRequest::Captures { opts: a.into(), captures, candidates }
            }
            None => SensitivityRequest::One(a.into()),
        }
    }
}

impl From<SensitivityArgs> for commands::SensitivityOptions {
    fn from(a: SensitivityArgs) -> Self {
        let [w, h] = a.resolution.unwrap_or([0, 0]);
        Self {
            blender: a.backend.blender.clone(),
            backend: (&a.backend).into(),
            scene: a.scene.scene,
            mesh: a.scene.mesh,
            params: a.params,
            out: a.out,
            resolution: (w, h),
            samples: a.samples.unwrap_or(0),
            step: a.step,
            tolerance: a.tolerance,
            rewards: a.reward,
            profile_budget: a.profile_budget,
            pins: a.pin,
            workers: a.workers,
            timeouts: a.backend.timeouts(),
        }
    }
}

#[derive(Args)]
#[command(group(clap::ArgGroup::new("source").required(true).args(["target", "captures"])))]
pub struct AlignArgs {
    #[command(flatten)]
    backend: BackendArgs,
    #[command(flatten)]
    scene: SceneArgs,
    /// The micrograph to align to (PNG, JPEG, TIFF), cropped to the scene's field of view.
    #[arg(long)]
    target: Option<PathBuf>,
    /// A capture set (JSON: micrographs, each with its scene, mesh and known settings), aligned together.
    #[arg(long, value_name = "CAPTURES.json", conflicts_with_all = ["scene", "mesh", "mask", "refine", "policy"])]
    captures: Option<PathBuf>,
    /// A synthetic target's true parameters (JSON): the report then gives each parameter's error.
    #[arg(long, value_name = "PARAMS.json")]
    target_params: Option<PathBuf>,
    /// Folder for best_params.json, best.png, aligned.png, convergence.png and align.json.
    #[arg(long)]
    out: PathBuf,
    /// Search method: cma-es, random, lm (Levenberg–Marquardt), ppo or policy (with --policy).
    #[arg(long, default_value = "cma-es", value_parser = parse_method)]
    method: Method,
    /// With --method policy: a run of `train --conditioned` (its folder or a checkpoint).
    #[arg(long)]
    policy: Option<PathBuf>,
    /// With --method policy: start at the bank's target nearest the micrograph, or at the defaults.
    #[arg(long, value_enum, default_value = "nearest-bank", requires = "policy")]
    policy_start: PolicyStartArg,
    /// Distance to the target: histogram (the paper's), regions (default), blocks, combined or vias.
    #[arg(long, value_parser = super::twin::parse_reward)]
    reward: Option<Reward>,
    /// Hole mask at the search size (default: rendered from the scene and mesh).
    #[arg(long)]
    mask: Option<PathBuf>,
    /// Renders the search may make.
    #[arg(long, default_value_t = 1000)]
    budget: usize,
    /// Search render size, as 128x96 (default: the scene's); the best is shown at the scene's.
    #[arg(long, value_parser = parse_resolution)]
    resolution: Option<[u32; 2]>,
    /// Search samples per pixel (default: the scene's search_samples, else its samples).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    samples: Option<u32>,
    /// Then refine the best at the scene's own size for up to N Levenberg–Marquardt iterations.
    #[arg(long, default_value_t = 0, value_name = "N")]
    refine: usize,
    /// Samples per pixel of the refinement (default: the scene's).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    refine_samples: Option<u32>,
    /// Seed of the search.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Blender workers rendering in parallel.
    #[arg(long, default_value_t = 1)]
    workers: usize,
    /// Skip the identifiability analysis at the best point (saves 2n + 2 renders).
    #[arg(long)]
    no_identify: bool,
    /// Hold a parameter at a known value, out of the search (repeatable), e.g. glass_ior=1.47.
    #[arg(long, value_name = "NAME=VALUE")]
    pin: Vec<Pin>,
}

fn parse_method(s: &str) -> Result<Method, String> {
    s.parse()
}

/// What `align` was asked: one micrograph, or a capture set.
pub enum AlignRequest {
    One(commands::AlignOptions),
    Captures(commands::JointOptions),
}

impl From<AlignArgs> for AlignRequest {
    fn from(a: AlignArgs) -> Self {
        match a.captures.clone() {
            Some(captures) => AlignRequest::Captures(a.joint(captures)),
            None => AlignRequest::One(a.into()),
        }
    }
}

impl AlignArgs {
    /// Whether its method trains or rolls a PPO policy (libtorch).
    #[cfg(not(feature = "rl"))]
    pub fn needs_ppo(&self) -> bool {
        self.method.needs_rl()
    }

    fn joint(self, captures: PathBuf) -> commands::JointOptions {
        let [w, h] = self.resolution.unwrap_or([0, 0]);
        commands::JointOptions {
            blender: self.backend.blender.clone(),
            backend: (&self.backend).into(),
            captures,
            target_params: self.target_params,
            out: self.out,
            method: self.method,
            reward: self.reward.unwrap_or(commands::DEFAULT_REWARD),
            budget: self.budget,
            resolution: (w, h),
            samples: self.samples.unwrap_or(0),
            seed: self.seed,
            workers: self.workers,
            pins: self.pin,
            timeouts: self.backend.timeouts(),
        }
    }
}

impl From<AlignArgs> for commands::AlignOptions {
    fn from(a: AlignArgs) -> Self {
        let [w, h] = a.resolution.unwrap_or([0, 0]);
        Self {
            blender: a.backend.blender.clone(),
            backend: (&a.backend).into(),
            scene: a.scene.scene,
            mesh: a.scene.mesh,
            // The group requires --target where --captures is not given.
            target: a.target.unwrap_or_default(),
            target_params: a.target_params,
            out: a.out,
            method: a.method,
            reward: a.reward.unwrap_or(commands::DEFAULT_REWARD),
            mask: a.mask,
            budget: a.budget,
            resolution: (w, h),
            samples: a.samples.unwrap_or(0),
            refine: a.refine,
            refine_samples: a.refine_samples.unwrap_or(0),
            seed: a.seed,
            workers: a.workers,
            identify: !a.no_identify,
            pins: a.pin,
            timeouts: a.backend.timeouts(),
            policy: a.policy,
            policy_start: match a.policy_start {
                PolicyStartArg::NearestBank => PolicyStart::NearestBank,
                PolicyStartArg::Defaults => PolicyStart::Defaults,
            },
        }
    }
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum PolicyStartArg {
    NearestBank,
    Defaults,
}

#[derive(Args)]
pub struct ValidateArgs {
    #[command(flatten)]
    backend: BackendArgs,
    /// The parameters to judge, e.g. align's best_params.json.
    #[arg(long, value_name = "PARAMS.json")]
    params: PathBuf,
    /// The held-out captures (a capture set: each micrograph with its scene, and its truth or second exposure).
    #[arg(long, value_name = "CAPTURES.json")]
    captures: PathBuf,
    /// Folder for validate.json, each capture's predicted render and its figure.
    #[arg(long, default_value = "validate")]
    out: PathBuf,
    /// The distance reported beside the paper's KL.
    #[arg(long, default_value = "regions", value_parser = super::twin::parse_reward)]
    reward: Reward,
    /// Render size, as 256x192 (default: each scene's).
    #[arg(long, value_parser = parse_resolution)]
    resolution: Option<[u32; 2]>,
    /// Samples per pixel (default: each scene's).
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    samples: Option<u32>,
    /// Blender workers rendering in parallel.
    #[arg(long, default_value_t = 1)]
    workers: usize,
}

impl From<ValidateArgs> for commands::ValidateOptions {
    fn from(a: ValidateArgs) -> Self {
        let [w, h] = a.resolution.unwrap_or([0, 0]);
        Self {
            blender: a.backend.blender.clone(),
            backend: (&a.backend).into(),
            params: a.params,
            captures: a.captures,
            out: a.out,
            reward: a.reward,
            resolution: (w, h),
            samples: a.samples.unwrap_or(0),
            workers: a.workers,
            timeouts: a.backend.timeouts(),
        }
    }
}
