//! Which captures to take: what a capture set tells of the shared
//! parameters, and which extra capture adds the most (D-optimal design).
//!
//! A capture's distance near the truth is ½ ΔuᵀJᵀJΔu (J its whitened
//! features' Jacobian, u the parameters in fractions of their ranges), and a
//! render of the truth at another seed scores its noise floor D₀. Scaled as
//! J/√(2D₀), the capture's Fisher information is F = JᵀJ / (2D₀): the
//! ellipsoid ΔuᵀFΔu ≤ 1 is what it cannot tell apart, as in
//! [`Identifiability`]. Captures add their information, each at its own
//! floor; a parameter a capture sets (`set`) is a zero column of its J.
//!
//! A candidate is ranked by the D-optimal gain ½ [log det(F + F_c + P) −
//! log det(F + P)], the log of how much it shrinks the ellipsoid's volume.
//! P = 12 I is the range itself as a prior (a uniform's variance is 1/12 of
//! its width²), which keeps a set that sees nothing of a parameter finite.

use ndarray::{concatenate, Array2, Axis};
use serde::Serialize;

use super::identify::Identifiability;
use tgv_metrology::math::symmetric_eigen;

/// The prior information of a parameter known only to lie in its range.
const RANGE_PRIOR: f64 = 12.0;

/// One capture's information: its whitened Jacobian J/√(2D₀), one column per shared parameter.
#[derive(Debug, Clone)]
pub struct CaptureInformation {
    pub capture: String,
    rows: Array2<f64>,
}

impl CaptureInformation {
    /// From a capture's Jacobian over its `free` parameters (the others set
    /// or pinned) at its noise floor, laid out over the `shared` ones.
    pub fn new(
        capture: &str,
        shared: &[String],
        free: &[String],
        jacobian: &Array2<f64>,
        floor: f64,
    ) -> Self {
        assert_eq!(jacobian.ncols(), free.len(), "one Jacobian column per free parameter");
        let scale = 1.0 / (2.0 * floor.max(f64::MIN_POSITIVE)).sqrt();
        let mut rows = Array2::zeros((jacobian.nrows(), shared.len()));
        for (j, name) in free.iter().enumerate() {
            if let Some(i) = shared.iter().position(|s| s == name) {
                rows.column_mut(i).assign(&(&jacobian.column(j) * scale));
            }
        }
        Self { capture: capture.into(), rows }
    }

    fn fisher(&self) -> Array2<f64> {
        self.rows.t().dot(&self.rows)
    }
}

/// What a set of captures identifies together: the analysis of their
/// stacked whitened Jacobians (at the unit floor they are scaled to).
pub fn analyse_set(names: &[String], set: &[&CaptureInformation], tolerance: f64) -> Identifiability {
    let views: Vec<_> = set.iter().map(|c| c.rows.view()).collect();
    let stacked = concatenate(Axis(0), &views).expect("every capture has a column per shared parameter");
    // ½ ΔuᵀJᵀJΔu ≤ ½ is ΔuᵀFΔu ≤ 1.
    Identifiability::analyse(names, &stacked, 0.5, tolerance)
}

/// log det(F + P) of a set's information with the range prior.
fn log_det(set: &[&CaptureInformation], n: usize) -> f64 {
    let mut f = Array2::<f64>::eye(n) * RANGE_PRIOR;
    for c in set {
        f += &c.fisher();
    }
    symmetric_eigen(&f).0.iter().map(|l| l.max(RANGE_PRIOR * 1e-12).ln()).sum()
}

/// A candidate capture added to the set.
#[derive(Debug, Clone, Serialize)]
pub struct Ranked {
    pub capture: String,
    /// ½ Δ log det: the log of the factor by which it shrinks the volume of
    /// what the set cannot tell apart (0: it adds nothing).
    pub gain: f64,
    /// With it, per parameter: the error no render resolves (fraction of the range).
    pub resolvable: Vec<f64>,
    pub identified: Vec<String>,
}

/// Each candidate added to `set` alone, the most informative first.
pub fn rank(
    names: &[String],
    set: &[&CaptureInformation],
    candidates: &[CaptureInformation],
    tolerance: f64,
) -> Vec<Ranked> {
    let n = names.len();
    let before = log_det(set, n);
    let mut ranked: Vec<Ranked> = candidates
        .iter()
        .map(|c| {
            let with: Vec<&CaptureInformation> = set.iter().copied().chain(std::iter::once(c)).collect();
            let analysis = analyse_set(names, &with, tolerance);
            Ranked {
                capture: c.capture.clone(),
                gain: 0.5 * (log_det(&with, n) - before),
                identified: analysis.identified().into_iter().map(String::from).collect(),
                resolvable: analysis.resolvable,
            }
        })
        .collect();
    ranked.sort_by(|a, b| b.gain.total_cmp(&a.gain));
    ranked
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(n: usize) -> Vec<String> {
        (0..n).map(|i| format!("p{i}")).collect()
    }

    #[test]
    fn one_capture_resolves_what_its_own_analysis_resolves() {
        let j = ndarray::arr2(&[[3.0, 0.5], [0.2, 0.1], [1.0, -0.4]]);
        let floor = 0.02;
        let alone = Identifiability::analyse(&names(2), &j, floor, 0.05);
        let info = CaptureInformation::new("a", &names(2), &names(2), &j, floor);
        let set = analyse_set(&names(2), &[&info], 0.05);
        for (a, b) in alone.resolvable.iter().zip(&set.resolvable) {
            assert!((a - b).abs() < 1e-9 * a, "{a} vs {b}");
        }
    }

    #[test]
    fn a_capture_that_sees_what_the_set_lacks_ranks_first_and_a_set_parameter_adds_nothing() {
        let shared = names(2);
        // The set sees only p0.
        let set = CaptureInformation::new("set", &shared, &shared, &ndarray::arr2(&[[10.0, 0.0]]), 0.01);
        // One candidate sees p1 well, one sees p0 again, one sets p1 and sees p0.
        let sees_p1 = CaptureInformation::new("p1", &shared, &shared, &ndarray::arr2(&[[0.0, 10.0]]), 0.01);
        let again = CaptureInformation::new("again", &shared, &shared, &ndarray::arr2(&[[10.0, 0.0]]), 0.01);
        let sets_p1 =
            CaptureInformation::new("sets p1", &shared, &shared[..1], &ndarray::arr2(&[[10.0]]), 0.01);
        let ranked = rank(&shared, &[&set], &[again, sees_p1, sets_p1], 0.05);
        assert_eq!(ranked[0].capture, "p1");
        assert_eq!(ranked[0].identified, ["p0", "p1"]);
        assert!(ranked[0].gain > ranked[1].gain);
        // Seeing p0 again (or with p1 set) halves p0's variance: ½ ln 2 at most.
        assert!(ranked[1].gain <= 0.5 * 2f64.ln() + 1e-9 && ranked[1].gain > 0.0);
        assert!((ranked[1].gain - ranked[2].gain).abs() < 1e-12, "the set column is zero");
    }
}
