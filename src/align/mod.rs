//! Alignment: fitting the twin's physical parameters to a micrograph.
//!
//! - [`objective`]: what is minimised, a distance between a render and the
//!   target (the rewards and their whitened features), and scoring renders by it;
//! - [`optimizer`]: the pure ask/tell optimisers (random search, CMA-ES);
//! - [`search`]: the one loop that renders for an optimiser, and the
//!   re-scoring of its last bests at other seeds;
//! - [`refine`]: Levenberg–Marquardt on the features (`--method lm`, `--refine`);
//! - [`jacobian`], [`identify`], [`recovery`]: finite differences, what a view
//!   identifies, and the errors against a known truth.
//!
//! It renders through [`crate::twin::Renderer`] and knows nothing of PPO: the
//! learned methods (`rl`) score renders with these objectives.

pub mod identify;
pub mod jacobian;
pub mod mean_via;
pub mod objective;
pub mod optimizer;
pub mod recovery;
pub mod refine;
pub mod search;

pub use objective::{score, Objective, ObjectiveError, Reward, Scored};
pub use recovery::Recovery;
