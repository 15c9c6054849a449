//! What each subcommand does, callable from the binary and from tests. This is
//! the edge of the library: errors are `anyhow`, with the file and value named.

/// Why a command or option that trains PPO is refused by this build.
pub const NEEDS_RL: &str = "needs PPO, and this build has none (no `rl` feature, so no libtorch): \
                            run it with tgv-twin-ppo (scripts/build builds it)";

/// tgv-twin's cache (the warm start's policies, the renders that repeat):
/// `$TGV_TWIN_CACHE`, else `$XDG_CACHE_HOME/tgv-twin`, else `~/.cache/tgv-twin`.
pub fn cache_dir() -> Option<std::path::PathBuf> {
    let var = |name: &str| std::env::var_os(name).filter(|v| !v.is_empty()).map(std::path::PathBuf::from);
    var("TGV_TWIN_CACHE")
        .or_else(|| var("XDG_CACHE_HOME").map(|c| c.join("tgv-twin")))
        .or_else(|| var("HOME").map(|h| h.join(".cache").join("tgv-twin")))
}

mod align;
mod array;
mod capture_sensitivity;
#[cfg(feature = "rl")]
mod compare;
mod dataset;
mod dataset_folder;
mod generate;
#[cfg(feature = "rl")]
mod pipeline;
mod reconstruct;
mod sensitivity;
mod serve_env;
mod synth;
#[cfg(feature = "rl")]
mod train;
mod twin;
mod validate;
mod via;

pub use align::{
    align, align_captures, AlignOptions, AlignReport, JointOptions, JointReport, PolicyStart, DEFAULT_REWARD,
};
pub use array::{ArrayReport, ViaRow};
pub use capture_sensitivity::{capture_sensitivity, CaptureSensitivity};
#[cfg(feature = "rl")]
pub use compare::{compare, CompareOptions, Comparison};
pub use dataset::{merge, MergeOptions, MergeSummary};
pub use generate::{generate, GenerateOptions, GenerateSummary, Shard};
#[cfg(feature = "rl")]
pub use pipeline::{
    calibrated_scene, make_policy, paper_stages, policy_made, run_pipeline, PipelineOptions, PipelineSummary,
    WarmStart,
};
pub use reconstruct::{reconstruct, reconstruct_file, Reconstructed};
pub use sensitivity::{
    sensitivity, RewardAnalysis, SensitivityOptions, SensitivityReport, STEP as SENSITIVITY_STEP,
};
pub use serve_env::{serve_env, ServeEnvOptions};
pub use synth::{synth, template, AnalyticCds, SynthRequest, SynthSummary, TemplateRequest, TemplateSummary};
#[cfg(feature = "rl")]
pub use train::{read_ppo_config, train, twin_ppo, Restage, TrainOptions, TrainSummary};
pub use twin::write_paper_via;
pub use twin::{
    histogram, read_params, render, scene_at_size, search_scene, HistogramRequest, HistogramSummary,
    RenderRequest, RenderSummary,
};
pub use validate::{validate, ValidateOptions, Validation};
pub use via::{ReconstructReport, ReconstructRequest, Units};
