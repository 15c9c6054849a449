//! Planar NURBS curves: knots, weights, and de Boor evaluation in homogeneous
//! coordinates. The TGV profile is one of these; nothing here knows about vias.

use super::GeometryError;

/// A planar NURBS curve of any degree, with a clamped or unclamped knot vector.
#[derive(Debug, Clone, PartialEq)]
pub struct NurbsCurve {
    degree: usize,
    control: Vec<[f64; 2]>,
    weights: Vec<f64>,
    knots: Vec<f64>,
}

impl NurbsCurve {
    /// Checks the usual NURBS invariants: `knots.len() == control.len() + degree + 1`,
    /// non-decreasing knots, positive finite weights.
    pub fn new(
        degree: usize,
        control: Vec<[f64; 2]>,
        weights: Vec<f64>,
        knots: Vec<f64>,
    ) -> Result<Self, GeometryError> {
        let invalid = |why: String| Err(GeometryError::InvalidCurve(why));
        if degree == 0 || control.len() <= degree {
            return invalid(format!(
                "degree {degree} needs more than {degree} control points, got {}",
                control.len()
            ));
        }
        if weights.len() != control.len() {
            return invalid(format!("{} weights for {} control points", weights.len(), control.len()));
        }
        if knots.len() != control.len() + degree + 1 {
            return invalid(format!(
                "{} knots, expected control points + degree + 1 = {}",
                knots.len(),
                control.len() + degree + 1
            ));
        }
        if knots.windows(2).any(|w| !(w[0] <= w[1])) || knots.iter().any(|k| !k.is_finite()) {
            return invalid("knots must be finite and non-decreasing".into());
        }
        if weights.iter().any(|w| !(w.is_finite() && *w > 0.0)) {
            return invalid("weights must be positive and finite".into());
        }
        if control.iter().flatten().any(|c| !c.is_finite()) {
            return invalid("control points must be finite".into());
        }
        Ok(Self { degree, control, weights, knots })
    }

    pub fn degree(&self) -> usize {
        self.degree
    }

    pub fn control_points(&self) -> &[[f64; 2]] {
        &self.control
    }

    pub fn weights(&self) -> &[f64] {
        &self.weights
    }

    pub fn knots(&self) -> &[f64] {
        &self.knots
    }

    /// The parameter interval `[u_p, u_{n+1}]` on which the curve is defined.
    pub fn domain(&self) -> (f64, f64) {
        (self.knots[self.degree], self.knots[self.knots.len() - 1 - self.degree])
    }

    /// Index `k` of the knot span with `knots[k] <= u < knots[k + 1]`; the last
    /// non-empty span for `u` at the end of the domain.
    fn span(&self, u: f64) -> usize {
        let (lo, hi) = self.domain();
        let u = u.clamp(lo, hi);
        let last = self.control.len() - 1;
        if u >= hi {
            return (self.degree..=last).rev().find(|&k| self.knots[k] < self.knots[k + 1]).unwrap_or(last);
        }
        // Binary search: the knot vector is sorted.
        let (mut low, mut high) = (self.degree, last + 1);
        while high - low > 1 {
            let mid = (low + high) / 2;
            if u < self.knots[mid] {
                high = mid;
            } else {
                low = mid;
            }
        }
        low
    }

    /// Point and first derivative at `u`, by de Boor's algorithm on the
    /// homogeneous control points (w·x, w·y, w), then the quotient rule.
    pub fn eval_with_derivative(&self, u: f64) -> ([f64; 2], [f64; 2]) {
        let p = self.degree;
        let k = self.span(u);
        let (lo, hi) = self.domain();
        let u = u.clamp(lo, hi);
        let homogeneous = |i: usize| {
            let w = self.weights[i];
            [self.control[i][0] * w, self.control[i][1] * w, w]
        };
        // d holds the p+1 affected homogeneous points; the derivative comes from
        // the second-to-last de Boor level, which is the standard identity
        // C'(u) = p / (t_{k+1} - t_k) * (d^{p-1}_k - d^{p-1}_{k-1}) for B-splines.
        let mut d: Vec<[f64; 3]> = (0..=p).map(|j| homogeneous(j + k - p)).collect();
        let mut derivative = [0.0; 3];
        for r in 1..=p {
            if r == p {
                let span = self.knots[k + 1] - self.knots[k];
                for c in 0..3 {
                    derivative[c] = p as f64 / span * (d[p][c] - d[p - 1][c]);
                }
            }
            for j in (r..=p).rev() {
                let i = j + k - p;
                let denom = self.knots[i + p - r + 1] - self.knots[i];
                let alpha = if denom > 0.0 { (u - self.knots[i]) / denom } else { 0.0 };
                let previous = d[j - 1];
                for (c, v) in d[j].iter_mut().enumerate() {
                    *v = (1.0 - alpha) * previous[c] + alpha * *v;
                }
            }
        }
        let [x, y, w] = d[p];
        let point = [x / w, y / w];
        let tangent =
            [(derivative[0] - point[0] * derivative[2]) / w, (derivative[1] - point[1] * derivative[2]) / w];
        (point, tangent)
    }

    /// The curve point at parameter `u` (clamped to the domain).
    pub fn eval(&self, u: f64) -> [f64; 2] {
        self.eval_with_derivative(u).0
    }

    /// The same curve with the knot `u` inserted once (Boehm's algorithm on
    /// the homogeneous control points): one more control point, no change
    /// of shape.
    pub fn with_knot(&self, u: f64) -> Self {
        let (p, k) = (self.degree, self.span(u));
        let homogeneous = |i: usize| {
            let w = self.weights[i];
            [self.control[i][0] * w, self.control[i][1] * w, w]
        };
        let mut points: Vec<[f64; 3]> = Vec::with_capacity(self.control.len() + 1);
        for i in 0..=self.control.len() {
            points.push(if i + p <= k {
                homogeneous(i)
            } else if i > k {
                homogeneous(i - 1)
            } else {
                let alpha = (u - self.knots[i]) / (self.knots[i + p] - self.knots[i]);
                let (a, b) = (homogeneous(i), homogeneous(i - 1));
                [0, 1, 2].map(|j| alpha * a[j] + (1.0 - alpha) * b[j])
            });
        }
        let mut knots = self.knots.clone();
        knots.insert(k + 1, u);
        Self {
            degree: p,
            control: points.iter().map(|q| [q[0] / q[2], q[1] / q[2]]).collect(),
            weights: points.iter().map(|q| q[2]).collect(),
            knots,
        }
    }

    /// The curve cut in two at the knot `u` inside its domain: `u` is
    /// inserted until its multiplicity is the degree, where the curve passes
    /// through a control point that both halves share. No change of shape.
    pub fn split(&self, u: f64) -> (Self, Self) {
        let p = self.degree;
        let multiplicity = |c: &Self| c.knots.iter().filter(|&&k| k == u).count();
        let mut curve = self.clone();
        while multiplicity(&curve) < p {
            curve = curve.with_knot(u);
        }
        // The first of u's p copies; the left half has that many control points.
        let s = curve.knots.iter().position(|&k| k == u).expect("u is a knot now");
        let left = Self {
            degree: p,
            control: curve.control[..s].to_vec(),
            weights: curve.weights[..s].to_vec(),
            knots: [&curve.knots[..s + p], &[u]].concat(),
        };
        let right = Self {
            degree: p,
            control: curve.control[s - 1..].to_vec(),
            weights: curve.weights[s - 1..].to_vec(),
            knots: [&[u], &curve.knots[s..]].concat(),
        };
        (left, right)
    }

    /// The same curve with each non-empty knot span cut into `pieces` equal
    /// ones: CAD kernels that integrate a rational surface with a fixed
    /// Gauss rule per span are accurate only on short spans.
    pub fn subdivided(&self, pieces: usize) -> Self {
        let (lo, hi) = self.domain();
        let mut spans: Vec<f64> = self.knots.iter().copied().filter(|k| (lo..=hi).contains(k)).collect();
        spans.dedup();
        let inner: Vec<f64> = spans
            .windows(2)
            .flat_map(|w| (1..pieces).map(move |j| w[0] + (w[1] - w[0]) * j as f64 / pieces as f64))
            .collect();
        inner.into_iter().fold(self.clone(), |curve, u| curve.with_knot(u))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bernstein_quadratic(p: [[f64; 2]; 3], w: [f64; 3], t: f64) -> [f64; 2] {
        let b = [(1.0 - t) * (1.0 - t), 2.0 * t * (1.0 - t), t * t];
        let den: f64 = (0..3).map(|i| b[i] * w[i]).sum();
        let num = |c: usize| (0..3).map(|i| b[i] * w[i] * p[i][c]).sum::<f64>() / den;
        [num(0), num(1)]
    }

    #[test]
    fn split_halves_trace_the_curve_and_meet() {
        let cp = vec![[3.0, 0.0], [1.5, 1.0], [1.0, 2.0], [1.2, 3.0], [2.5, 4.0]];
        let w = vec![1.0, 0.7, 1.3, 2.0, 0.9];
        let curve = NurbsCurve::new(2, cp, w, vec![0., 0., 0., 1., 1., 2., 2., 2.]).unwrap();
        for at in [1.0, 0.4] {
            let (left, right) = curve.split(at);
            assert_eq!((left.domain(), right.domain()), ((0.0, at), (at, 2.0)));
            assert_eq!(left.control_points().last(), right.control_points().first());
            for i in 0..=20 {
                let u = 2.0 * i as f64 / 20.0;
                let half = if u <= at { &left } else { &right };
                let (a, b) = (curve.eval(u), half.eval(u));
                assert!((a[0] - b[0]).abs() < 1e-12 && (a[1] - b[1]).abs() < 1e-12, "{u}: {a:?} {b:?}");
            }
        }
    }

    #[test]
    fn rejects_inconsistent_knots_and_weights() {
        let cp = vec![[0.0, 0.0], [1.0, 1.0], [2.0, 0.0]];
        assert!(NurbsCurve::new(2, cp.clone(), vec![1.0; 3], vec![0.0, 0.0, 1.0, 1.0]).is_err());
        assert!(NurbsCurve::new(2, cp.clone(), vec![1.0, -1.0, 1.0], vec![0., 0., 0., 1., 1., 1.]).is_err());
        assert!(NurbsCurve::new(2, cp, vec![1.0; 3], vec![0., 0., 1., 0., 1., 1.]).is_err());
    }

    #[test]
    fn de_boor_matches_rational_bernstein_on_a_two_segment_curve() {
        let cp = [[3.0, 0.0], [1.5, 1.0], [1.0, 2.0], [1.2, 3.0], [2.5, 4.0]];
        let w = [1.0, 0.7, 1.3, 2.0, 0.9];
        let curve =
            NurbsCurve::new(2, cp.to_vec(), w.to_vec(), vec![0., 0., 0., 1., 1., 2., 2., 2.]).unwrap();
        for i in 0..=20 {
            let u = 2.0 * i as f64 / 20.0;
            let (seg, t) = if u <= 1.0 { (0, u) } else { (1, u - 1.0) };
            let s = 2 * seg;
            let expect = bernstein_quadratic([cp[s], cp[s + 1], cp[s + 2]], [w[s], w[s + 1], w[s + 2]], t);
            let got = curve.eval(u);
            assert!((got[0] - expect[0]).abs() < 1e-12 && (got[1] - expect[1]).abs() < 1e-12, "u={u}");
        }
    }

    #[test]
    fn derivative_matches_central_difference() {
        let curve = NurbsCurve::new(
            2,
            vec![[3.0, 0.0], [1.5, 1.0], [1.0, 2.0], [1.2, 3.0], [2.5, 4.0]],
            vec![1.0, 0.7, 1.3, 2.0, 0.9],
            vec![0., 0., 0., 1., 1., 2., 2., 2.],
        )
        .unwrap();
        for &u in &[0.1, 0.5, 0.93, 1.2, 1.77] {
            let h = 1e-6;
            let (a, b) = (curve.eval(u - h), curve.eval(u + h));
            let (_, d) = curve.eval_with_derivative(u);
            for c in 0..2 {
                assert!((d[c] - (b[c] - a[c]) / (2.0 * h)).abs() < 1e-6, "u={u} c={c}");
            }
        }
    }

    #[test]
    fn subdividing_keeps_the_curve() {
        let c = std::f64::consts::FRAC_1_SQRT_2;
        // A quarter circle and a second arc: two rational quadratic spans.
        let curve = NurbsCurve::new(
            2,
            vec![[1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [-1.0, 1.0], [-1.0, 0.0]],
            vec![1.0, c, 1.0, c, 1.0],
            vec![0.0, 0.0, 0.0, 0.5, 0.5, 1.0, 1.0, 1.0],
        )
        .unwrap();
        let fine = curve.subdivided(4);
        assert_eq!(fine.control_points().len(), 5 + 6);
        for i in 0..=100 {
            let u = i as f64 / 100.0;
            let (a, b) = (curve.eval(u), fine.eval(u));
            assert!((a[0] - b[0]).abs() < 1e-12 && (a[1] - b[1]).abs() < 1e-12, "{u}: {a:?} {b:?}");
        }
    }
}
