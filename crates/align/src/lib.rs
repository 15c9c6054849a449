//! Alignment: fitting the twin's physical parameters to a micrograph.
//!
//! - [`objective`]: what is minimised, a distance between a render and the
//!   target (the rewards and their whitened features), and scoring renders by it;
//! - [`optimizer`]: the pure ask/tell optimisers (random search, CMA-ES);
//! - [`search`]: the one loop that renders for an optimiser, and the
//!   re-scoring of its last bests at other seeds;
//! - [`journal`]: a search's scored batches, so that a stopped search resumes;
//! - [`refine`]: Levenberg–Marquardt on the features (`--method lm`, `--refine`);
//! - [`jacobian`], [`identify`], [`analysis`], [`recovery`]: finite
//!   differences, what a view identifies (and its profiles), and the errors
//!   against a known truth;
//! - [`driver`]: the black-box methods (CMA-ES, random search, LM) run for a budget;
//! - [`fit`]: whether the best render explains the micrograph at all;
//! - [`captures`]: capture sets, several micrographs of the same optics
//!   searched together (each point rendered once per capture, [`search::View`]);
//! - [`design`]: what a capture set identifies, and which capture to add
//!   (Fisher information, D-optimal).
//!
//! It renders through [`tgv_render::Renderer`] and knows nothing of PPO: the
//! learned methods (`rl`) score renders with these objectives.

pub mod analysis;
pub mod captures;
pub mod design;
pub mod driver;
pub mod fit;
pub mod identify;
pub mod jacobian;
pub mod journal;
pub mod mean_via;
pub mod objective;
pub mod optimizer;
pub mod recovery;
pub mod refine;
pub mod search;

pub use captures::{Capture, CaptureError, CaptureSet};
pub use driver::{BlackBox, JointSearch, Method};
pub use fit::Fit;
pub use objective::{score, Objective, ObjectiveError, Reward, Scored};
pub use recovery::Recovery;

use tgv_render::{ImageError, ParamError, TwinError};

/// Why an alignment step failed: a render, an objective, or a parameter.
#[derive(Debug, thiserror::Error)]
pub enum AlignError {
    #[error(transparent)]
    Twin(#[from] TwinError),
    #[error(transparent)]
    Objective(#[from] ObjectiveError),
    #[error(transparent)]
    Param(#[from] ParamError),
    #[error(transparent)]
    Image(#[from] ImageError),
}
