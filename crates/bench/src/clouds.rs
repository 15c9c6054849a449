//! Clouds from a generator written apart from the reconstruction (issue 47):
//! its own hourglass, its own sampling and its own noise, sharing no code with
//! the fit or with `tgv-metrology`'s template, so that the coverage of ±U is
//! measured on clouds the method was not tuned to. Every cloud has sharp ends
//! (its surface stops at z = 0 and z = H), as a scan of a cut via does.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;

/// An hourglass of revolution: radius `r_waist` at `z_waist`, widening as
/// |Δz|^`power` to `r_bottom` at z = 0 and `r_top` at z = `height` (µm).
#[derive(Debug, Clone, Copy)]
pub struct Hourglass {
    pub r_bottom: f64,
    pub r_waist: f64,
    pub r_top: f64,
    pub z_waist: f64,
    pub height: f64,
    pub power: f64,
}

impl Hourglass {
    pub fn radius(&self, z: f64) -> f64 {
        let (end, reach) = if z < self.z_waist {
            (self.r_bottom, (self.z_waist - z) / self.z_waist)
        } else {
            (self.r_top, (z - self.z_waist) / (self.height - self.z_waist))
        };
        self.r_waist + (end - self.r_waist) * reach.clamp(0.0, 1.0).powf(self.power)
    }

    /// dr/dz, by a central difference (the generator needs it for the area only).
    fn slope(&self, z: f64) -> f64 {
        let h = 1e-4;
        (self.radius((z + h).min(self.height)) - self.radius((z - h).max(0.0))) / (2.0 * h)
    }

    /// The enclosed volume, µm³, by Simpson's rule on 20,000 intervals.
    pub fn volume(&self) -> f64 {
        let n = 20_000;
        let dz = self.height / n as f64;
        let area = |z: f64| PI * self.radius(z).powi(2);
        let inner: f64 =
            (1..n).map(|i| if i % 2 == 1 { 4.0 } else { 2.0 } * area(i as f64 * dz)).sum::<f64>();
        (area(0.0) + inner + area(self.height)) * dz / 3.0
    }

    /// The truth of each CD the bench scores: d_top, d_waist, d_bottom, height, volume.
    pub fn truth(&self) -> [f64; 5] {
        [2.0 * self.r_top, 2.0 * self.r_waist, 2.0 * self.r_bottom, self.height, self.volume()]
    }

    /// A TGV-like hourglass drawn from `rng`: ends 34–46 µm, waist 22–30 µm,
    /// 440–480 µm tall, the waist at 40–60 % of the height, symmetric or not.
    pub fn draw(rng: &mut ChaCha8Rng, asymmetric: bool) -> Self {
        let height = rng.random_range(440.0..480.0);
        let r_waist = 0.5 * rng.random_range(22.0..30.0);
        let r_top = 0.5 * rng.random_range(38.0..46.0);
        let (r_bottom, z_waist) = if asymmetric {
            (0.5 * rng.random_range(32.0..38.0), height * rng.random_range(0.38..0.45))
        } else {
            (r_top + rng.random_range(-0.3..0.3), height * rng.random_range(0.48..0.52))
        };
        Self { r_bottom, r_waist, r_top, z_waist, height, power: rng.random_range(1.7..2.5) }
    }
}

/// Which way the noise moves a point.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoiseDirection {
    /// Along the radius (a scanner that measures depth into the hole).
    Radial,
    /// Along the axis.
    Axial,
    /// All three directions alike.
    Isotropic,
}

impl NoiseDirection {
    pub fn name(self) -> &'static str {
        match self {
            Self::Radial => "radial",
            Self::Axial => "axial",
            Self::Isotropic => "isotropic",
        }
    }
}

/// How a cloud is scanned: its points, noise, pose and what it misses.
#[derive(Debug, Clone, Copy)]
pub struct Scan {
    pub points: usize,
    pub noise: f64,
    pub direction: NoiseDirection,
    pub tilt_deg: f64,
    /// Each coordinate of the via's bottom centre is moved by up to this, µm.
    pub offset: f64,
    /// Outliers as a fraction of the surface points.
    pub outliers: f64,
    /// An angular sector with no point, degrees (0: none).
    pub wedge_deg: f64,
    /// A band of the height with no point, as a fraction of it (0: none).
    pub band: f64,
}

impl Default for Scan {
    fn default() -> Self {
        Self {
            points: 250_000,
            noise: 0.0,
            direction: NoiseDirection::Isotropic,
            tilt_deg: 0.0,
            offset: 0.0,
            outliers: 0.0,
            wedge_deg: 0.0,
            band: 0.0,
        }
    }
}

fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    // Box–Muller: the generator keeps even its normal deviates to itself.
    let (u, v): (f64, f64) = (rng.random_range(f64::EPSILON..1.0), rng.random());
    (-2.0 * u.ln()).sqrt() * (2.0 * PI * v).cos()
}

/// Rotates `p` by `tilt` radians about the horizontal axis at azimuth `azimuth`.
fn tilted(p: [f64; 3], tilt: f64, azimuth: f64) -> [f64; 3] {
    let k = [azimuth.cos(), azimuth.sin(), 0.0];
    let (c, s) = (tilt.cos(), tilt.sin());
    let dot = k[0] * p[0] + k[1] * p[1];
    let cross = [k[1] * p[2], -k[0] * p[2], k[0] * p[1] - k[1] * p[0]];
    [0, 1, 2].map(|i| p[i] * c + cross[i] * s + k[i] * dot * (1.0 - c))
}

/// A cloud of `via` as `scan` sees it, drawn by `seed`: points uniform by area
/// on the lateral surface between z = 0 and z = H exactly, then noise, the
/// missing wedge and band, the outliers, and the pose.
pub fn cloud(via: &Hourglass, scan: &Scan, seed: u64) -> Vec<[f64; 3]> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let r_max = via.r_bottom.max(via.r_top);
    // The largest area density per unit height, for rejection sampling.
    let density = |z: f64| via.radius(z) * (1.0 + via.slope(z).powi(2)).sqrt();
    let peak = (0..=2000).map(|i| density(via.height * i as f64 / 2000.0)).fold(0.0, f64::max) * 1.01;
    let wedge_from = rng.random_range(0.0..2.0 * PI);
    let band_from = rng.random_range(0.05..(0.95 - scan.band).max(0.05)) * via.height;
    let in_gap = |z: f64, theta: f64| {
        let wedge = (theta - wedge_from).rem_euclid(2.0 * PI) < scan.wedge_deg.to_radians();
        let band = scan.band > 0.0 && (band_from..band_from + scan.band * via.height).contains(&z);
        wedge || band
    };
    let mut points = Vec::with_capacity(scan.points);
    while points.len() < scan.points {
        let z = rng.random_range(0.0..=via.height);
        if rng.random_range(0.0..peak) > density(z) {
            continue;
        }
        let theta = rng.random_range(0.0..2.0 * PI);
        if in_gap(z, theta) {
            continue;
        }
        let (r, mut dz) = (via.radius(z), 0.0);
        let (mut dr, mut dt) = (0.0, 0.0);
        match scan.direction {
            NoiseDirection::Radial => dr = scan.noise * gaussian(&mut rng),
            NoiseDirection::Axial => dz = scan.noise * gaussian(&mut rng),
            NoiseDirection::Isotropic => {
                dr = scan.noise * gaussian(&mut rng);
                dt = scan.noise * gaussian(&mut rng);
                dz = scan.noise * gaussian(&mut rng);
            }
        }
        let (c, s) = (theta.cos(), theta.sin());
        points.push([(r + dr) * c - dt * s, (r + dr) * s + dt * c, z + dz]);
    }
    let strays = (scan.outliers * scan.points as f64).round() as usize;
    for _ in 0..strays {
        let (rho, theta) = (1.3 * r_max * rng.random::<f64>().sqrt(), rng.random_range(0.0..2.0 * PI));
        let z = rng.random_range(-0.05 * via.height..1.05 * via.height);
        points.push([rho * theta.cos(), rho * theta.sin(), z]);
    }
    let (tilt, azimuth) = (scan.tilt_deg.to_radians(), rng.random_range(0.0..2.0 * PI));
    let shift: [f64; 3] = [(); 3].map(|_| rng.random_range(-1.0..=1.0) * scan.offset);
    for p in &mut points {
        let q = tilted(*p, tilt, azimuth);
        *p = [q[0] + shift[0], q[1] + shift[1], q[2] + shift[2]];
    }
    points
}

#[cfg(test)]
mod tests {
    use super::*;

    fn via() -> Hourglass {
        Hourglass { r_bottom: 20.0, r_waist: 12.5, r_top: 21.0, z_waist: 230.0, height: 460.0, power: 2.0 }
    }

    #[test]
    fn the_volume_is_the_closed_form_of_a_parabolic_hourglass() {
        // ∫ π (a + b u²)² over each half, u = Δz / reach: π L (a² + 2ab/3 + b²/5).
        let v = via();
        let half = |end: f64| {
            let (a, b) = (v.r_waist, end - v.r_waist);
            PI * 230.0 * (a * a + 2.0 * a * b / 3.0 + b * b / 5.0)
        };
        let exact = half(v.r_bottom) + half(v.r_top);
        assert!((v.volume() - exact).abs() < 1e-6 * exact, "{} vs {exact}", v.volume());
    }

    #[test]
    fn a_clean_cloud_lies_on_the_surface_and_stops_at_its_ends() {
        let v = via();
        let points = cloud(&v, &Scan { points: 20_000, ..Scan::default() }, 1);
        assert_eq!(points.len(), 20_000);
        for p in &points {
            assert!((0.0..=v.height).contains(&p[2]), "{p:?}");
            assert!(((p[0] * p[0] + p[1] * p[1]).sqrt() - v.radius(p[2])).abs() < 1e-9, "{p:?}");
        }
        let lowest = points.iter().map(|p| p[2]).fold(f64::INFINITY, f64::min);
        assert!(lowest < 0.2, "the ends are sampled: {lowest}");
    }

    #[test]
    fn a_wedge_and_a_band_leave_no_point_and_tilt_moves_the_top() {
        let v = via();
        let scan = Scan { points: 20_000, wedge_deg: 90.0, band: 0.1, ..Scan::default() };
        let points = cloud(&v, &scan, 2);
        let mut angles: Vec<f64> = points.iter().map(|p| p[1].atan2(p[0]).rem_euclid(2.0 * PI)).collect();
        angles.sort_unstable_by(f64::total_cmp);
        let widest = angles
            .windows(2)
            .map(|w| w[1] - w[0])
            .fold(2.0 * PI - angles[angles.len() - 1] + angles[0], f64::max);
        assert!((widest.to_degrees() - 90.0).abs() < 2.0, "{}", widest.to_degrees());
        let tilted = cloud(&v, &Scan { points: 2000, tilt_deg: 3.0, ..Scan::default() }, 3);
        let top: Vec<&[f64; 3]> = tilted.iter().filter(|p| p[2] > 400.0).collect();
        let mean = |i: usize| top.iter().map(|p| p[i]).sum::<f64>() / top.len() as f64;
        // 3° over the top's ~430 µm above the bottom centre: about 22 µm.
        assert!(
            mean(0).hypot(mean(1)) > 15.0,
            "the top's centre moves off the axis: {}",
            mean(0).hypot(mean(1))
        );
    }
}
