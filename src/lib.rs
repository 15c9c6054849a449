//! tgv-twin: metrology of through-glass vias (TGVs) from point clouds, and a
//! Blender Cycles digital twin of the substrate aligned to micrographs by PPO.
//!
//! This crate is the command line ([`cli`], the binaries `tgv-twin` and
//! `tgv-twin-ppo`) and its commands; each layer below is a crate of the
//! workspace (docs/architecture.md), re-exported here under its module name.
//! Data flows one way: the metrology (`tgv-metrology`: [`geometry`],
//! [`reconstruct`], [`mesh`]) → the twin ([`twin`], Blender) → alignment to
//! micrographs ([`align`], [`rl`]) → datasets ([`dataset`]). All lengths are
//! micrometres.

pub use tgv_align as align;
pub use tgv_dataset as dataset;
pub use tgv_metrology::{alloc, geometry, math, mesh, reconstruct};
use tgv_metrology::{io_util, parallel};
pub use tgv_render as twin;
pub use tgv_report as report;
pub use tgv_rl as rl;
pub use tgv_runtime::{interrupt, progress, scratch};

pub mod cli;
pub mod commands;
pub mod machine;
pub mod output;
