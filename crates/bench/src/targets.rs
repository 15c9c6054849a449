//! The targets the recovery, predict and paper-workflow sections share:
//! drawn with a fixed seed from the middle 80 % of each range, and the
//! yardstick of no search at all.

use anyhow::Result;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{leak, Figure, Target};
use tgv_twin::align::Recovery;
use tgv_twin::twin::{Physical, SceneSpec};

/// The targets' draw seed: every section draws the same first targets.
const TARGET_DRAW_SEED: u64 = 2026;

/// The first `count` targets' parameters: uniform in the middle 80 % of each
/// range (a smaller count draws the same first targets).
pub(crate) fn draw_targets(spec: &SceneSpec, count: usize) -> Result<Vec<Physical>> {
    let mut rng = ChaCha8Rng::seed_from_u64(TARGET_DRAW_SEED);
    (0..count)
        .map(|_| {
            let action: Vec<f64> =
                (0..spec.action_dim()).map(|_| 2.0 * rng.random_range(0.1..0.9) - 1.0).collect();
            Ok(spec.physical_from_action(&action)?)
        })
        .collect()
}

/// The mean parameter error of guessing the middle of every range, over
/// `truths`: what an alignment scores that learned nothing from the image
/// (20 % expected for truths drawn uniformly from the middle 80 %). A search
/// is worth its renders only below it.
pub(crate) fn uninformed_error(spec: &SceneSpec, truths: &[Physical]) -> Result<f64> {
    let mut sum = 0.0;
    for truth in truths {
        sum += Recovery::of_middle(spec, truth)?.mean;
    }
    Ok(sum / truths.len().max(1) as f64)
}

/// The figure of [`uninformed_error`] for a section's targets.
pub(crate) fn uninformed_figure(section: &str, spec: &SceneSpec, truths: &[Physical]) -> Result<Figure> {
    Ok(Figure::new(
        leak(format!(
            "{section}: mean parameter error of the middle of every range (no search), {} targets",
            truths.len()
        )),
        uninformed_error(spec, truths)?,
        "",
        Target::None,
    ))
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::*;

    #[test]
    fn the_middle_of_every_range_scores_a_fifth_of_the_ranges_on_the_drawn_targets() {
        let scene = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenes/tgv_array_8x6_calibrated.json");
        let spec = SceneSpec::load(&scene).unwrap();
        assert_eq!(uninformed_error(&spec, &[spec.middle()]).unwrap(), 0.0);
        // E|u − ½| for u uniform on [0.1, 0.9] is 0.2; 200 targets' mean is within 0.01 of it.
        let error = uninformed_error(&spec, &draw_targets(&spec, 200).unwrap()).unwrap();
        assert!((error - 0.2).abs() < 0.01, "{error}");
    }
}
