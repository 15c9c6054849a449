//! The TGV outline r(z) as two degree-2 NURBS segments, its surface of
//! revolution, and the analytic lateral area and enclosed volume.

use std::f64::consts::PI;

use super::nurbs::NurbsCurve;
use super::{GeometryError, TgvParams};

/// The outline (r, z) of a via and its surface of revolution about the z axis.
///
/// Control points P0..P4 as docs/interpretations.md fixes them; the knot vector
/// `[0,0,0,1,1,2,2,2]` makes two clamped parabolic segments, (P0,P1,P2) on
/// u ∈ [0,1] and (P2,P3,P4) on u ∈ [1,2], joined with C0 continuity at the waist.
#[derive(Debug, Clone)]
pub struct TgvProfile {
    params: TgvParams,
    curve: NurbsCurve,
}

/// Eight-point Gauss–Legendre rule on [-1, 1]: exact for polynomials of degree 15.
const GAUSS_8: [(f64, f64); 8] = [
    (-0.960_289_856_497_536_2, 0.101_228_536_290_376_26),
    (-0.796_666_477_413_626_7, 0.222_381_034_453_374_47),
    (-0.525_532_409_916_329, 0.313_706_645_877_887_3),
    (-0.183_434_642_495_649_8, 0.362_683_783_378_362),
    (0.183_434_642_495_649_8, 0.362_683_783_378_362),
    (0.525_532_409_916_329, 0.313_706_645_877_887_3),
    (0.796_666_477_413_626_7, 0.222_381_034_453_374_47),
    (0.960_289_856_497_536_2, 0.101_228_536_290_376_26),
];

/// Integrates `f` over [a, b] with `panels` eight-point Gauss–Legendre panels.
pub(crate) fn integrate(f: impl Fn(f64) -> f64, a: f64, b: f64, panels: usize) -> f64 {
    let h = (b - a) / panels as f64;
    (0..panels)
        .map(|i| {
            let mid = a + (i as f64 + 0.5) * h;
            GAUSS_8.iter().map(|(x, w)| w * f(mid + 0.5 * h * x)).sum::<f64>() * 0.5 * h
        })
        .sum()
}

impl TgvProfile {
    /// The paper's profile: unit weights.
    pub fn new(params: TgvParams) -> Result<Self, GeometryError> {
        Self::with_weights(params, [1.0; 5])
    }

    /// A profile with custom NURBS weights on P0..P4 (rational segments).
    pub fn with_weights(params: TgvParams, weights: [f64; 5]) -> Result<Self, GeometryError> {
        params.validate()?;
        let h = params.height;
        let zw = params.z_waist();
        let control = vec![
            [params.d_bottom / 2.0, 0.0],
            [params.w_lower, zw / 2.0],
            [params.d_waist / 2.0, zw],
            [params.w_upper, (zw + h) / 2.0],
            [params.d_top / 2.0, h],
        ];
        let knots = vec![0.0, 0.0, 0.0, 1.0, 1.0, 2.0, 2.0, 2.0];
        let curve = NurbsCurve::new(2, control, weights.to_vec(), knots)?;
        Ok(Self { params, curve })
    }

    pub fn params(&self) -> &TgvParams {
        &self.params
    }

    pub fn curve(&self) -> &NurbsCurve {
        &self.curve
    }

    /// The parameter range of the outline, u ∈ [0, 2].
    pub fn domain(&self) -> (f64, f64) {
        self.curve.domain()
    }

    /// (r, z) at parameter u.
    pub fn point(&self, u: f64) -> [f64; 2] {
        self.curve.eval(u)
    }

    /// (r, z) and (dr/du, dz/du) at parameter u.
    pub fn point_with_derivative(&self, u: f64) -> ([f64; 2], [f64; 2]) {
        self.curve.eval_with_derivative(u)
    }

    /// The parameter u at which the outline reaches height z (clamped to [0, H]).
    ///
    /// z(u) is strictly increasing on each segment (the control z are increasing
    /// and weights positive), so a safeguarded Newton iteration converges; with
    /// unit weights z is linear in u and one step is exact.
    pub fn param_at_z(&self, z: f64) -> f64 {
        let z = z.clamp(0.0, self.params.height);
        let (mut lo, mut hi) = if z <= self.params.z_waist() { (0.0, 1.0) } else { (1.0, 2.0) };
        let mut u = 0.5 * (lo + hi);
        for _ in 0..100 {
            let ([_, zu], [_, dz]) = self.curve.eval_with_derivative(u);
            let f = zu - z;
            if f.abs() <= 1e-15 * self.params.height {
                break;
            }
            if f > 0.0 {
                hi = u;
            } else {
                lo = u;
            }
            let newton = u - f / dz;
            u = if dz > 0.0 && newton >= lo && newton <= hi { newton } else { 0.5 * (lo + hi) };
        }
        u
    }

    /// The radius of the via at height z, in µm.
    pub fn radius_at(&self, z: f64) -> f64 {
        self.point(self.param_at_z(z))[0]
    }

    /// The point of the surface of revolution at outline parameter u and angle θ.
    pub fn surface_point(&self, u: f64, theta: f64) -> [f64; 3] {
        let [r, z] = self.point(u);
        [r * theta.cos(), r * theta.sin(), z]
    }

    /// Area density of the surface per unit u: 2π r |C'(u)|.
    pub fn area_density(&self, u: f64) -> f64 {
        let ([r, _], [dr, dz]) = self.curve.eval_with_derivative(u);
        2.0 * PI * r * dr.hypot(dz)
    }

    /// Lateral area of the surface of revolution in µm² (caps excluded).
    pub fn lateral_area(&self) -> f64 {
        // The density has a square root: panels make the rule converge to
        // round-off rather than rely on polynomial exactness.
        integrate(|u| self.area_density(u), 0.0, 1.0, 64) + integrate(|u| self.area_density(u), 1.0, 2.0, 64)
    }

    /// Volume enclosed by the surface and the two caps, in µm³: ∫ π r² dz.
    pub fn volume(&self) -> f64 {
        let slab = |u: f64| {
            let ([r, _], [_, dz]) = self.curve.eval_with_derivative(u);
            PI * r * r * dz
        };
        // With unit weights the integrand is a quartic in u: one panel is exact.
        integrate(slab, 0.0, 1.0, 8) + integrate(slab, 1.0, 2.0, 8)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn radii_at_bottom_waist_and_top_are_the_given_ones() {
        let p = TgvParams { waist_ratio: 0.37, ..Default::default() };
        let prof = TgvProfile::new(p).unwrap();
        assert!((prof.radius_at(0.0) - p.d_bottom / 2.0).abs() < 1e-12);
        assert!((prof.radius_at(p.z_waist()) - p.d_waist / 2.0).abs() < 1e-12);
        assert!((prof.radius_at(p.height) - p.d_top / 2.0).abs() < 1e-12);
    }

    #[test]
    fn unit_weight_segments_are_explicit_parabolas_in_z() {
        // Independent closed form: z is linear in u, r the Bernstein quadratic.
        let p = TgvParams::default();
        let prof = TgvProfile::new(p).unwrap();
        let zw = p.z_waist();
        for i in 0..=40 {
            let z = p.height * i as f64 / 40.0;
            let (t, r0, r1, r2) = if z <= zw {
                (z / zw, p.d_bottom / 2.0, p.w_lower, p.d_waist / 2.0)
            } else {
                ((z - zw) / (p.height - zw), p.d_waist / 2.0, p.w_upper, p.d_top / 2.0)
            };
            let r = (1.0 - t).powi(2) * r0 + 2.0 * t * (1.0 - t) * r1 + t * t * r2;
            assert!((prof.radius_at(z) - r).abs() < 1e-10, "z={z}");
        }
    }

    #[test]
    fn rational_profile_inverts_z() {
        let prof = TgvProfile::with_weights(TgvParams::default(), [1.0, 2.0, 1.0, 0.5, 1.0]).unwrap();
        for &z in &[3.0, 100.0, 229.9, 230.0, 231.0, 400.0, 459.0] {
            let u = prof.param_at_z(z);
            assert!((prof.point(u)[1] - z).abs() < 1e-9, "z={z}");
        }
    }

    #[test]
    fn default_volume_is_the_papers_within_one_hundredth_percent() {
        let v = TgvProfile::new(TgvParams::default()).unwrap().volume();
        let paper = 440_555.48;
        assert!(((v - paper) / paper).abs() < 1e-4, "volume {v}");
    }

    #[test]
    fn volume_and_area_match_simple_numeric_integration_in_z() {
        // Independent check: composite Simpson in z on r(z), with dr/dz by
        // central differences, 20,000 intervals per segment.
        let p = TgvParams { waist_ratio: 0.6, d_top: 40.0, ..Default::default() };
        let prof = TgvProfile::new(p).unwrap();
        let simpson = |f: &dyn Fn(f64) -> f64, a: f64, b: f64| {
            let n = 20_000;
            let h = (b - a) / n as f64;
            let s: f64 = (0..=n)
                .map(|i| {
                    let c = if i == 0 || i == n {
                        1.0
                    } else if i % 2 == 1 {
                        4.0
                    } else {
                        2.0
                    };
                    c * f(a + i as f64 * h)
                })
                .sum();
            s * h / 3.0
        };
        let zw = p.z_waist();
        let volume = |z: f64| PI * prof.radius_at(z).powi(2);
        let area = |z: f64| {
            let e = 1e-5;
            let drdz = (prof.radius_at(z + e) - prof.radius_at(z - e)) / (2.0 * e);
            2.0 * PI * prof.radius_at(z) * (1.0 + drdz * drdz).sqrt()
        };
        // Keep the finite differences off the waist's kink.
        let inner =
            |f: &dyn Fn(f64) -> f64| simpson(f, 1e-5, zw - 1e-5) + simpson(f, zw + 1e-5, p.height - 1e-5);
        let v_num = simpson(&volume, 0.0, zw) + simpson(&volume, zw, p.height);
        assert!((prof.volume() - v_num).abs() / v_num < 1e-9);
        let a_num = inner(&area);
        assert!((prof.lateral_area() - a_num).abs() / a_num < 1e-6, "{} vs {a_num}", prof.lateral_area());
    }
}
