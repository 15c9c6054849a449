//! Flags of the commands that fit the twin's parameters to a micrograph and
//! ask what a view can identify: `align` and `sensitivity`.

use std::path::PathBuf;
use std::time::Duration;

use clap::Args;
use tgv_twin::commands::{self, Method, PolicyStart};
use tgv_twin::twin::{Pin, Reward, Timeouts};

use super::backend::BackendArgs;
use super::twin::parse_resolution;

#[derive(Args)]
pub struct SensitivityArgs {
    #[command(flatten)]
    backend: BackendArgs,
    /// Scene file (default: the shipped scenes/tgv_array_8x6.json).
    #[arg(long)]
    scene: Option<PathBuf>,
    /// Via mesh (default: the paper's via, written to OUT/via.obj).
    #[arg(long)]
    mesh: Option<PathBuf>,
    /// Where to differentiate: physical parameters (JSON; default: the scene's defaults).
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
    #[arg(long, default_value_t = tgv_twin::twin::identify::TOLERANCE)]
    tolerance: f64,
    /// Analyse only these rewards (default: all of them, on the same renders).
    #[arg(long, value_delimiter = ',', value_parser = super::twin::parse_reward)]
    reward: Vec<Reward>,
    /// Check each parameter the analysis identifies on its profile: held
    /// --tolerance off on each side while Levenberg–Marquardt moves the others,
    /// this many renders a side (0: no profiles; at least 30 with 10
    /// parameters). A curved valley the linearisation misses shows here.
    #[arg(long, default_value_t = 0)]
    profile_budget: usize,
    /// Hold a parameter at a known value (repeatable, as `align --pin`): the
    /// analysis is then of the others, with the pinned ones known.
    #[arg(long, value_name = "NAME=VALUE")]
    pin: Vec<Pin>,
    /// Blender workers rendering in parallel.
    #[arg(long, default_value_t = 1)]
    workers: usize,
    /// Seconds a worker may take to start or to render.
    #[arg(long, default_value_t = Timeouts::RENDER.as_secs())]
    timeout: u64,
}

impl From<SensitivityArgs> for commands::SensitivityOptions {
    fn from(a: SensitivityArgs) -> Self {
        let [w, h] = a.resolution.unwrap_or([0, 0]);
        Self {
            blender: a.backend.blender.clone(),
            backend: a.backend.into(),
            scene: a.scene,
            mesh: a.mesh,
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
            timeouts: Timeouts::both(Duration::from_secs(a.timeout)),
        }
    }
}

#[derive(Args)]
pub struct AlignArgs {
    #[command(flatten)]
    backend: BackendArgs,
    /// Scene file (default: the shipped scenes/tgv_array_8x6.json).
    #[arg(long)]
    scene: Option<PathBuf>,
    /// Via mesh (default: the paper's via, written to OUT/via.obj), e.g. Model 2 from `reconstruct`.
    #[arg(long)]
    mesh: Option<PathBuf>,
    /// The micrograph to align to (PNG, JPEG, TIFF; cropped to the scene's field of view).
    #[arg(long)]
    target: PathBuf,
    /// Where the target is synthetic: the parameters it was rendered from (a
    /// name → value JSON map, as `render --params` reads; `bench --only
    /// recovery` writes them as search/target{k}_params.json). The summary
    /// and align.json's `recovery` then give each parameter's error as a
    /// fraction of its range, over what the view identifies too.
    #[arg(long, value_name = "PARAMS.json")]
    target_params: Option<PathBuf>,
    /// Folder for best_params.json, best.png, aligned.png, convergence.png and align.json.
    #[arg(long)]
    out: PathBuf,
    /// Search method: cma-es (from the scene's defaults), multistart (CMA-ES
    /// from the best of 100 spread renders, docs/twin.md "A global stage"),
    /// random, lm (Levenberg–Marquardt from the scene's defaults on the
    /// reward's features; on `combined` it gets lower than CMA-ES, BENCHMARKS
    /// "Levenberg–Marquardt from the defaults"), ppo (from scratch) or policy
    /// (a trained one, --policy).
    #[arg(long, default_value = "cma-es", value_parser = parse_method)]
    method: Method,
    /// With --method policy: a run of `train --conditioned` (its folder, ckpt/
    /// or one checkpoint), whose policy is rolled on the target.
    #[arg(long)]
    policy: Option<PathBuf>,
    /// With --method policy: where its first episode starts. nearest-bank:
    /// at the target of the run's bank whose render (in the run folder,
    /// no render more) is nearest the micrograph, where the bank is of this
    /// scene and size, else at the defaults; defaults: at the scene's
    /// defaults, as training started.
    #[arg(long, value_enum, default_value = "nearest-bank", requires = "policy")]
    policy_start: PolicyStartArg,
    /// Distance to the target: histogram (the paper's), regions, blocks,
    /// combined, vias (the mean via; with --refine, see docs/twin.md) or
    /// vias-exposure (the mean via at the exposure that fits it best, taken
    /// up into the light's strengths; refined on vias; cma-es, multistart and
    /// random only) (see `sensitivity`; default regions).
    #[arg(long, value_parser = super::twin::parse_reward)]
    reward: Option<Reward>,
    /// Hole mask at the search size (default: rendered from the scene and mesh).
    #[arg(long)]
    mask: Option<PathBuf>,
    /// A second micrograph of the target's field (another exposure, nothing
    /// moved): the search then matches its renders' noise to the target's,
    /// rendering each point twice at half the samples (about one render's
    /// cost) and twice more at the defaults; cma-es and random only
    /// (docs/twin.md, "Noise matching").
    #[arg(long, conflicts_with = "noise_from_target")]
    second_exposure: Option<PathBuf>,
    /// Match the noise without a second exposure: the target's is read from
    /// the target itself, off the holes' rims (Immerkær's mask by level):
    /// within 12 % in the glass, unreliable in holes a few pixels wide
    /// (BENCHMARKS.md, "Noise from one image"); cma-es and random only.
    #[arg(long)]
    noise_from_target: bool,
    /// Renders the search may make.
    #[arg(long, default_value_t = 1000)]
    budget: usize,
    /// Search render size, as 128x96 (default: the scene's); the best
    /// is rendered again at the scene's own size.
    #[arg(long, value_parser = parse_resolution)]
    resolution: Option<[u32; 2]>,
    /// Search samples per pixel (default: the scene's search_samples, else its
    /// samples; the shipped scenes search at 16 and show the best at 64). At 64 the objective
    /// ranks the truth first on the recovery targets where at 16 it prefers
    /// other scenes, for 4× the time (BENCHMARKS.md, "Recovery at 64 samples").
    #[arg(long, value_parser = clap::value_parser!(u32).range(1..))]
    samples: Option<u32>,
    /// Then refine the search's best at the scene's own size for up to N
    /// Levenberg–Marquardt iterations (where the view identifies more
    /// parameters than at a small search size, see `sensitivity`): 4 renders
    /// each, and 2n + 2 more for finite differences in the first and after a
    /// step from a Broyden-updated Jacobian fails. Its renders come on top of
    /// --budget; with --second-exposure it matches the noise too.
    #[arg(long, default_value_t = 0, value_name = "N")]
    refine: usize,
    /// Samples per pixel of the refinement (default: the scene's; 64 removes
    /// the fireflies and identifies the most, BENCHMARKS.md).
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
    /// Hold a parameter at a known value, out of the search (repeatable):
    /// the glass's datasheet values, say `--pin glass_ior=1.47`. The search,
    /// the refinement and the analysis then see the others only;
    /// best_params.json keeps the pinned values, and OUT holds the scene
    /// searched (the given one with the pins) (BENCHMARKS.md, "Pinned").
    #[arg(long, value_name = "NAME=VALUE")]
    pin: Vec<Pin>,
    /// Seconds a worker may take to start or to render.
    #[arg(long, default_value_t = Timeouts::RENDER.as_secs())]
    timeout: u64,
}

fn parse_method(s: &str) -> Result<Method, String> {
    s.parse()
}

impl From<AlignArgs> for commands::AlignOptions {
    fn from(a: AlignArgs) -> Self {
        let [w, h] = a.resolution.unwrap_or([0, 0]);
        Self {
            blender: a.backend.blender.clone(),
            backend: a.backend.into(),
            scene: a.scene,
            mesh: a.mesh,
            target: a.target,
            target_params: a.target_params,
            out: a.out,
            method: a.method,
            reward: a.reward.unwrap_or(commands::DEFAULT_REWARD),
            mask: a.mask,
            match_noise: match (a.second_exposure, a.noise_from_target) {
                (Some(path), _) => commands::MatchNoise::SecondExposure(path),
                (None, true) => commands::MatchNoise::FromTarget,
                (None, false) => commands::MatchNoise::No,
            },
            budget: a.budget,
            resolution: (w, h),
            samples: a.samples.unwrap_or(0),
            refine: a.refine,
            refine_samples: a.refine_samples.unwrap_or(0),
            seed: a.seed,
            workers: a.workers,
            identify: !a.no_identify,
            pins: a.pin,
            timeouts: Timeouts::both(Duration::from_secs(a.timeout)),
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
