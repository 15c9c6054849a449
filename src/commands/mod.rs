//! What each subcommand does, callable from the binary and from tests. This is
//! the edge of the library: errors are `anyhow`, with the file and value named.

mod align;
mod array;
mod bench;
mod compare;
mod dataset;
mod generate;
mod pipeline;
mod reconstruct;
mod sensitivity;
mod synth;
mod train;
mod twin;

pub use align::{align, AlignOptions, AlignReport, Method, DEFAULT_REWARD};
pub use array::{ArrayReport, ViaRow};
pub use bench::{bench, machine_description, BenchOptions, Figure, Section as BenchSection, Target};
pub use compare::{compare, CompareOptions, Comparison};
pub use dataset::{merge, MergeOptions, MergeSummary};
pub use generate::{generate, GenerateOptions, GenerateSummary, Shard};
pub use pipeline::{run_pipeline, scene_at_size, PipelineOptions, PipelineSummary};
pub use reconstruct::{
    reconstruct, reconstruct_file, ReconstructReport, ReconstructRequest, Reconstructed, Units,
};
pub use sensitivity::{
    sensitivity, RewardAnalysis, SensitivityOptions, SensitivityReport, STEP as SENSITIVITY_STEP,
};
pub use synth::{synth, template, AnalyticCds, SynthRequest, SynthSummary, TemplateRequest, TemplateSummary};
pub use train::{train, twin_ppo, TrainOptions, TrainSummary};
pub use twin::{
    histogram, read_params, render, HistogramRequest, HistogramSummary, RenderRequest, RenderSummary,
};
