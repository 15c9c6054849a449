//! Synthetic point clouds sampled from the template the way the paper's
//! Grasshopper workflow does (dual track), plus the defects of real scanners.
//!
//! Track 1 is the top ring at z = H. Track 2 slices the surface at equidistant
//! heights from z = 0 upward with inclusive-start / exclusive-end logic, which
//! loses the top slice; the top ring is then superposed back. Random points,
//! uniform by area on the lateral surface, follow. Caps are never sampled.

use std::f64::consts::TAU;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use super::profile::integrate;
use super::{GeometryError, TgvProfile};

/// How to sample a cloud. Lengths in µm, angles in degrees.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SynthOptions {
    /// Points on each slice ring and on the top ring, uniform in angle.
    pub points_per_layer: usize,
    /// Layers after the top-ring repair (slices + the top ring).
    pub layers: usize,
    /// Points scattered uniformly by area over the lateral surface.
    pub random_points: usize,
    pub seed: u64,
    /// Standard deviation of isotropic Gaussian noise added to every surface point.
    pub noise_sigma: f64,
    /// Outliers added, as a fraction of the surface points: uniform in a box
    /// 1.5× the via's largest radius around the axis and 5 % beyond each end.
    pub outlier_fraction: f64,
    /// Tilt of the via's axis from +z, and the azimuth of the tilt in the xy plane.
    pub tilt_deg: f64,
    pub tilt_azimuth_deg: f64,
    /// Translation of the via's bottom centre.
    pub offset: [f64; 3],
}

impl Default for SynthOptions {
    /// The paper's 339,892 points: 46 layers of 360 points and 323,332 random ones.
    fn default() -> Self {
        Self {
            points_per_layer: 360,
            layers: 46,
            random_points: 323_332,
            seed: 0,
            noise_sigma: 0.0,
            outlier_fraction: 0.0,
            tilt_deg: 0.0,
            tilt_azimuth_deg: 0.0,
            offset: [0.0; 3],
        }
    }
}

impl SynthOptions {
    pub fn validate(&self) -> Result<(), GeometryError> {
        let bad = |name, value: f64, expected| Err(GeometryError::InvalidParameter { name, value, expected });
        if self.layers < 2 {
            return bad("layers", self.layers as f64, "at least 2 (a slice and the top ring)");
        }
        if self.points_per_layer < 3 {
            return bad("points_per_layer", self.points_per_layer as f64, "at least 3");
        }
        if !(self.noise_sigma.is_finite() && self.noise_sigma >= 0.0) {
            return bad("noise_sigma", self.noise_sigma, "a finite length ≥ 0 in µm");
        }
        if !(0.0..=1.0).contains(&self.outlier_fraction) {
            return bad("outlier_fraction", self.outlier_fraction, "a fraction in [0, 1]");
        }
        if !(self.tilt_deg.is_finite() && self.tilt_deg.abs() < 90.0) {
            return bad("tilt_deg", self.tilt_deg, "an angle in (-90°, 90°)");
        }
        if !self.tilt_azimuth_deg.is_finite() {
            return bad("tilt_azimuth_deg", self.tilt_azimuth_deg, "a finite angle");
        }
        if let Some(o) = self.offset.iter().find(|o| !o.is_finite()) {
            return bad("offset", *o, "finite coordinates in µm");
        }
        Ok(())
    }
}

/// A sampled cloud and what went into it.
#[derive(Debug, Clone)]
pub struct SyntheticCloud {
    pub points: Vec<[f64; 3]>,
    /// Heights of the organised layers in the via's own frame, bottom to top.
    pub layer_heights: Vec<f64>,
    pub ring_points: usize,
    pub random_points: usize,
    pub outliers: usize,
}

/// Heights of the slicing track: `layers - 1` equidistant slices from z = 0,
/// spacing H / (layers - 1). The slice at z = H is excluded, as an
/// inclusive-start / exclusive-end range over [0, H) excludes it.
pub fn slice_heights(height: f64, layers: usize) -> Vec<f64> {
    let spacing = height / (layers - 1) as f64;
    // Integer steps, not repeated float addition, so that no round-off can
    // sneak a slice in at H or drop one below it.
    (0..layers - 1).map(|k| k as f64 * spacing).collect()
}

/// Cumulative lateral area over a grid in u, for inverse-CDF sampling by area.
struct AreaTable {
    u: Vec<f64>,
    cumulative: Vec<f64>,
}

impl AreaTable {
    const PANELS: usize = 4096;

    fn new(profile: &TgvProfile) -> Self {
        let (lo, hi) = profile.domain();
        let du = (hi - lo) / Self::PANELS as f64;
        let u: Vec<f64> = (0..=Self::PANELS).map(|i| lo + i as f64 * du).collect();
        let mut cumulative = Vec::with_capacity(u.len());
        cumulative.push(0.0);
        for w in u.windows(2) {
            let last = *cumulative.last().unwrap();
            cumulative.push(last + integrate(|x| profile.area_density(x), w[0], w[1], 1));
        }
        Self { u, cumulative }
    }

    /// The u below which a fraction `q` of the area lies. Within a panel the
    /// density is taken as linear, so the cumulative area is quadratic in u.
    fn quantile(&self, profile: &TgvProfile, q: f64) -> f64 {
        let target = q * self.cumulative[self.cumulative.len() - 1];
        let i = self.cumulative.partition_point(|&c| c <= target).clamp(1, self.u.len() - 1) - 1;
        let (u0, u1) = (self.u[i], self.u[i + 1]);
        let (a0, a1) = (self.cumulative[i], self.cumulative[i + 1]);
        let (d0, d1) = (profile.area_density(u0), profile.area_density(u1));
        let h = u1 - u0;
        let need = target - a0;
        // Solve d0·s + (d1 - d0)·s²/(2h) = need for s in [0, h], rescaled so the
        // panel's quadratic integrates to the exact panel area.
        let scale = (a1 - a0) / (0.5 * (d0 + d1) * h);
        let (a, b, c) = (scale * (d1 - d0) / (2.0 * h), scale * d0, -need);
        let s = if a.abs() < 1e-12 * b.abs() {
            -c / b
        } else {
            (-b + (b * b - 4.0 * a * c).max(0.0).sqrt()) / (2.0 * a)
        };
        u0 + s.clamp(0.0, h)
    }
}

/// Rotation taking +z to the tilted axis, as rows of a 3 × 3 matrix.
fn tilt_rotation(tilt_deg: f64, azimuth_deg: f64) -> [[f64; 3]; 3] {
    // Rodrigues about the horizontal axis k = (-sin φ, cos φ, 0): tips +z
    // towards azimuth φ by the tilt angle.
    let (t, phi) = (tilt_deg.to_radians(), azimuth_deg.to_radians());
    let k = [-phi.sin(), phi.cos(), 0.0];
    let (s, c) = t.sin_cos();
    let mut m = [[0.0; 3]; 3];
    let cross = [[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]];
    for i in 0..3 {
        for j in 0..3 {
            let identity = if i == j { 1.0 } else { 0.0 };
            m[i][j] = c * identity + s * cross[i][j] + (1.0 - c) * k[i] * k[j];
        }
    }
    m
}

/// Samples the dual-track cloud of `profile`, deterministic for a given seed.
pub fn synthesize(profile: &TgvProfile, opts: &SynthOptions) -> Result<SyntheticCloud, GeometryError> {
    opts.validate()?;
    let params = profile.params();
    let h = params.height;
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let n = opts.points_per_layer;

    let ring = |z: f64, points: &mut Vec<[f64; 3]>| {
        let r = profile.radius_at(z);
        points.extend((0..n).map(|j| {
            let theta = TAU * j as f64 / n as f64;
            [r * theta.cos(), r * theta.sin(), z]
        }));
    };

    let surface_count = opts.layers * n + opts.random_points;
    let outliers = (opts.outlier_fraction * surface_count as f64).round() as usize;
    let mut points = Vec::with_capacity(surface_count + outliers);

    // Track 2 (slices), then the repair: track 1's top ring superposed at z = H.
    let mut layer_heights = slice_heights(h, opts.layers);
    for &z in &layer_heights {
        ring(z, &mut points);
    }
    ring(h, &mut points);
    layer_heights.push(h);

    let table = AreaTable::new(profile);
    for _ in 0..opts.random_points {
        let u = table.quantile(profile, rng.random::<f64>());
        points.push(profile.surface_point(u, TAU * rng.random::<f64>()));
    }

    if opts.noise_sigma > 0.0 {
        let normal = Normal::new(0.0, opts.noise_sigma).expect("sigma checked finite and ≥ 0");
        for p in &mut points {
            for c in p.iter_mut() {
                *c += normal.sample(&mut rng);
            }
        }
    }

    let half_width = 1.5
        * (params.d_top.max(params.d_bottom).max(params.d_waist) / 2.0)
            .max(params.w_lower)
            .max(params.w_upper);
    for _ in 0..outliers {
        points.push([
            rng.random_range(-half_width..half_width),
            rng.random_range(-half_width..half_width),
            rng.random_range(-0.05 * h..1.05 * h),
        ]);
    }

    if opts.tilt_deg != 0.0 || opts.offset != [0.0; 3] {
        let m = tilt_rotation(opts.tilt_deg, opts.tilt_azimuth_deg);
        for p in &mut points {
            let q = *p;
            for (i, row) in m.iter().enumerate() {
                p[i] = row[0] * q[0] + row[1] * q[1] + row[2] * q[2] + opts.offset[i];
            }
        }
    }

    Ok(SyntheticCloud {
        points,
        layer_heights,
        ring_points: opts.layers * n,
        random_points: opts.random_points,
        outliers,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::TgvParams;

    #[test]
    fn slicing_excludes_the_top_and_repair_restores_it() {
        let heights = slice_heights(460.0, 46);
        assert_eq!(heights.len(), 45);
        assert_eq!(heights[0], 0.0);
        assert!(*heights.last().unwrap() < 460.0);
    }

    #[test]
    fn tilt_rotation_moves_z_towards_the_azimuth() {
        let m = tilt_rotation(90.0 - 1e-9, 90.0);
        let z = [m[0][2], m[1][2], m[2][2]];
        assert!(z[0].abs() < 1e-9 && (z[1] - 1.0).abs() < 1e-9 && z[2].abs() < 1e-9);
    }

    #[test]
    fn area_quantiles_are_monotone_and_span_the_domain() {
        let prof = TgvProfile::new(TgvParams::default()).unwrap();
        let table = AreaTable::new(&prof);
        assert!(table.quantile(&prof, 0.0).abs() < 1e-12);
        assert!((table.quantile(&prof, 1.0) - 2.0).abs() < 1e-12);
        let qs: Vec<f64> = (0..=100).map(|i| table.quantile(&prof, i as f64 / 100.0)).collect();
        assert!(qs.windows(2).all(|w| w[0] <= w[1]));
    }
}
