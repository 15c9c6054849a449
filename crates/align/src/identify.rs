//! Which parameters a top view identifies, from the Jacobian J of an
//! objective's whitened features φ with respect to the parameters in
//! fractions of their ranges (see [`super::objective`]). Near the truth the
//! distance is ½ ΔuᵀHΔu with H = JᵀJ, and a render at the truth with another
//! Cycles seed sits at the noise floor D₀. No render tells apart the
//! parameters inside the ellipsoid ½ ΔuᵀHΔu ≤ D₀: its half-width along
//! parameter i, √(2 D₀ (H⁻¹)ᵢᵢ), is the error that the observation cannot
//! resolve. A parameter is identifiable when that is within the tolerance
//! (5 % of its range); the others are named with the partner they trade
//! against and the combination of the two that is determined.

use ndarray::Array2;
use serde::Serialize;

use tgv_metrology::math::symmetric_eigen;

/// The largest unresolvable error, as a fraction of the range, that counts
/// as identified (the 5 %; `sensitivity --tolerance`).
pub const TOLERANCE: f64 = 0.05;
/// |correlation| above which two parameters are reported as a degenerate pair.
pub const PAIR_CORRELATION: f64 = 0.9;
/// An unidentifiable parameter's combination with its partner is reported
/// only above this |correlation|: below it the partner is determined on its
/// own and the pair says nothing about the first (it is simply not seen).
pub const PARTNER_CORRELATION: f64 = 0.5;

/// Two parameters the observation trades against each other.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Pair {
    pub a: String,
    pub b: String,
    /// Correlation of their errors inside the indistinguishable ellipsoid.
    pub correlation: f64,
}

/// The best-determined combination `weights · (u_a, u_b)` of an
/// unidentifiable parameter and its partner (u in fractions of the ranges).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Combination {
    pub parameters: [String; 2],
    pub weights: [f64; 2],
    /// Its unresolvable half-width, in fractions of the ranges.
    pub resolvable: f64,
    pub identifiable: bool,
}

impl Combination {
    /// The combination's value at a point (parameters in fractions of the ranges).
    pub fn value(&self, fraction_of: impl Fn(&str) -> f64) -> f64 {
        self.weights[0] * fraction_of(&self.parameters[0])
            + self.weights[1] * fraction_of(&self.parameters[1])
    }

    /// "0.71·sun_energy + 0.70·sun_angle".
    pub fn formula(&self) -> String {
        let [a, b] = &self.parameters;
        let [wa, wb] = self.weights;
        format!("{wa:.2}·{a} {} {:.2}·{b}", if wb < 0.0 { "−" } else { "+" }, wb.abs())
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Identifiability {
    pub parameters: Vec<String>,
    /// Of J, descending (per unit fraction of range).
    pub singular_values: Vec<f64>,
    /// σ_max / σ_min, at most 10⁷ (a direction the renders do not see at all).
    pub condition_number: f64,
    /// The distance of the truth rendered with another seed.
    pub noise_floor: f64,
    pub tolerance: f64,
    /// Per parameter: the largest error, as a fraction of its range, that no
    /// render can tell from the noise.
    pub resolvable: Vec<f64>,
    pub identifiable: Vec<bool>,
    /// Pairs with |correlation| above [`PAIR_CORRELATION`].
    pub pairs: Vec<Pair>,
    /// One per unidentifiable parameter that trades against a partner (its
    /// most correlated one, above [`PARTNER_CORRELATION`]).
    pub combinations: Vec<Combination>,
    /// Unidentifiable parameters with no such partner: the view barely sees them.
    pub unseen: Vec<String>,
    /// The least determined direction (J's last right singular vector),
    /// as (parameter, component), largest components first.
    pub weakest_direction: Vec<(String, f64)>,
}

impl Identifiability {
    /// Analyses `jacobian` (features × parameters) at a noise floor `floor`.
    pub fn analyse(names: &[String], jacobian: &Array2<f64>, floor: f64, tolerance: f64) -> Self {
        let n = names.len();
        assert_eq!(jacobian.ncols(), n, "one Jacobian column per parameter");
        let (values, vectors) = symmetric_eigen(&jacobian.t().dot(jacobian));
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by(|&a, &b| values[b].total_cmp(&values[a]));
        let top = values[order[0]].max(f64::MIN_POSITIVE);
        // Directions the renders do not see at all still get a finite inverse.
        let clamped: Vec<f64> = values.iter().map(|&v| v.max(top * 1e-14)).collect();
        let mut inverse = Array2::<f64>::zeros((n, n));
        for (k, &l) in clamped.iter().enumerate() {
            let v = vectors.column(k);
            for i in 0..n {
                for j in 0..n {
                    inverse[[i, j]] += v[i] * v[j] / l;
                }
            }
        }
        let resolvable: Vec<f64> = (0..n).map(|i| (2.0 * floor * inverse[[i, i]]).sqrt()).collect();
        let identifiable: Vec<bool> = resolvable.iter().map(|&r| r <= tolerance).collect();
        let corr = |i: usize, j: usize| inverse[[i, j]] / (inverse[[i, i]] * inverse[[j, j]]).sqrt();
        let pairs = (0..n)
            .flat_map(|i| (i + 1..n).map(move |j| (i, j)))
            .filter(|&(i, j)| corr(i, j).abs() > PAIR_CORRELATION)
            .map(|(i, j)| Pair { a: names[i].clone(), b: names[j].clone(), correlation: corr(i, j) })
            .collect();
        let partner = |i: usize| {
            (0..n)
                .filter(|&j| j != i)
                .max_by(|&a, &b| corr(i, a).abs().total_cmp(&corr(i, b).abs()))
                .filter(|&j| corr(i, j).abs() > PARTNER_CORRELATION)
        };
        let unseen =
            (0..n).filter(|&i| !identifiable[i] && partner(i).is_none()).map(|i| names[i].clone()).collect();
        let combinations = (0..n)
            .filter(|&i| !identifiable[i])
            .filter_map(|i| Some((i, partner(i)?)))
            // A pair whose both members are unidentifiable partners is reported once.
            .filter(|&(i, j)| !(j < i && !identifiable[j] && partner(j) == Some(i)))
            .map(|(i, j)| {
                let block =
                    ndarray::arr2(&[[inverse[[i, i]], inverse[[i, j]]], [inverse[[j, i]], inverse[[j, j]]]]);
                let (l, w) = symmetric_eigen(&block);
                let k = if l[0] <= l[1] { 0 } else { 1 };
                // The sign that makes the first weight positive reads best.
                let s = if w[[0, k]] < 0.0 { -1.0 } else { 1.0 };
                let resolvable = (2.0 * floor * l[k].max(0.0)).sqrt();
                Combination {
                    parameters: [names[i].clone(), names[j].clone()],
                    weights: [s * w[[0, k]], s * w[[1, k]]],
                    resolvable,
                    identifiable: resolvable <= tolerance,
                }
            })
            .collect();
        let weakest = vectors.column(*order.last().expect("at least one parameter")).to_vec();
        let mut weakest_direction: Vec<(String, f64)> = names.iter().cloned().zip(weakest).collect();
        weakest_direction.sort_by(|a, b| b.1.abs().total_cmp(&a.1.abs()));
        let singular_values: Vec<f64> = order.iter().map(|&k| values[k].max(0.0).sqrt()).collect();
        let condition_number = (top / clamped[*order.last().expect("at least one parameter")]).sqrt();
        Self {
            parameters: names.to_vec(),
            singular_values,
            condition_number,
            noise_floor: floor,
            tolerance,
            resolvable,
            identifiable,
            pairs,
            combinations,
            unseen,
            weakest_direction,
        }
    }

    /// The identifiable parameters' names.
    pub fn identified(&self) -> Vec<&str> {
        self.parameters
            .iter()
            .zip(&self.identifiable)
            .filter(|(_, &ok)| ok)
            .map(|(p, _)| p.as_str())
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(n: usize) -> Vec<String> {
        (0..n).map(|i| format!("p{i}")).collect()
    }

    #[test]
    fn an_observation_that_sees_only_a_sum_names_the_degenerate_pair() {
        // Six features; parameters 0 and 1 act only through their sum (like
        // a sun's energy and cos of its angle on a flat top view), 2 alone.
        let mut j = Array2::<f64>::zeros((6, 3));
        for r in 0..3 {
            j[[r, 0]] = 1.0 + r as f64;
            j[[r, 1]] = 1.0 + r as f64;
        }
        for r in 3..6 {
            j[[r, 2]] = 2.0;
        }
        // A hair of independent signal keeps H invertible, as render noise does.
        j[[5, 0]] = 1e-3;
        let a = Identifiability::analyse(&names(3), &j, 1e-4, 0.05);
        assert_eq!(a.identified(), vec!["p2"]);
        assert!(a.condition_number > 1e3, "{}", a.condition_number);
        assert_eq!(a.pairs.len(), 1);
        assert_eq!((a.pairs[0].a.as_str(), a.pairs[0].b.as_str()), ("p0", "p1"));
        assert!(a.pairs[0].correlation < -0.99, "{}", a.pairs[0].correlation);
        // The determined combination is the sum; it is resolved to ~√(2·1e-4/28).
        assert_eq!(a.combinations.len(), 1, "the pair once");
        let c = &a.combinations[0];
        assert!((c.weights[0] - c.weights[1]).abs() < 1e-3, "{c:?}");
        assert!(c.identifiable && c.resolvable < 0.01, "{c:?}");
        // The weakest direction is their difference.
        let mut top: Vec<&str> = a.weakest_direction.iter().take(2).map(|(n, _)| n.as_str()).collect();
        top.sort();
        assert_eq!(top, ["p0", "p1"]);
        assert!((a.weakest_direction[0].1 + a.weakest_direction[1].1).abs() < 1e-3);
    }

    #[test]
    fn independent_parameters_are_each_resolved_to_the_noise_over_their_gain() {
        let j = ndarray::arr2(&[[10.0, 0.0], [0.0, 0.5]]);
        let a = Identifiability::analyse(&names(2), &j, 0.02, 0.05);
        // √(2 · 0.02) / gain.
        assert!((a.resolvable[0] - 0.02).abs() < 1e-9 && (a.resolvable[1] - 0.4).abs() < 1e-9);
        assert_eq!(a.identifiable, vec![true, false]);
        assert!(a.pairs.is_empty());
        assert!((a.condition_number - 20.0).abs() < 1e-9);
        // p1 trades against nothing: it is just not seen well enough.
        assert!(a.combinations.is_empty());
        assert_eq!(a.unseen, vec!["p1"]);
    }
}
