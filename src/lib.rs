//! tgv-twin: metrology of through-glass vias (TGVs) from point clouds, and a
//! Blender Cycles digital twin of the substrate aligned to micrographs by PPO.
//!
//! Data flows one way: [`geometry`] (template, synthetic clouds, cloud files)
//! → reconstruction → [`mesh`] files → twin (Blender) → RL → reports.
//! All lengths are micrometres.

pub mod commands;
pub mod dataset;
pub mod geometry;
pub mod interrupt;
mod io_util;
pub mod math;
pub mod mesh;
pub mod output;
mod parallel;
pub mod progress;
pub mod reconstruct;
pub mod refine;
pub mod report;
pub mod rl;
mod runtime;
pub mod search;
pub mod twin;
