//! tgv-twin: metrology of through-glass vias (TGVs) from point clouds, and a
//! Blender Cycles digital twin of the substrate aligned to micrographs by PPO.
//!
//! Data flows one way: the metrology crate (`tgv-metrology`: [`geometry`],
//! [`reconstruct`], [`mesh`]) → the twin (Blender) → alignment to micrographs
//! → datasets. All lengths are micrometres.

pub use tgv_metrology::{geometry, math, mesh, reconstruct};
use tgv_metrology::{io_util, parallel};

pub mod align;
pub mod commands;
pub mod dataset;
pub mod interrupt;
pub mod machine;
pub mod output;
pub mod progress;
pub mod report;
pub mod rl;
mod runtime;
pub mod twin;
