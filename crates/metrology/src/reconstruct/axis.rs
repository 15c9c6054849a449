//! Robust estimation of the via's axis from a tilted, offset, noisy cloud with
//! outliers, and the via's own frame (z along the axis) that every model uses.
//!
//! Start from the principal direction, then iterate: cut slabs across the
//! current axis, fit a circle to each with outlier trimming, and fit a line
//! through the circle centres. For a surface of revolution the centres lie on
//! the axis whatever the radius does, so the iteration converges to it.

use serde::Serialize;

use super::linalg::{self, add, cross, dot, normalize, scale, sub, V3};
use super::ReconstructError;

/// The via's frame: `origin` is where the axis crosses the world plane z = 0,
/// `axis` points towards world +z, `x_dir` is world x made perpendicular to it.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct ViaFrame {
    pub origin: V3,
    pub axis: V3,
    pub x_dir: V3,
    pub y_dir: V3,
}

/// A point in the via's frame: height along the axis and distance from it.
#[derive(Debug, Clone, Copy)]
pub struct Cylindrical {
    pub h: f64,
    pub rho: f64,
}

impl ViaFrame {
    fn new(point_on_axis: V3, axis: V3) -> Self {
        let axis = if axis[2] < 0.0 { scale(axis, -1.0) } else { axis };
        let axis = normalize(axis);
        // Slide the reference point along the axis to world z = 0.
        let origin = sub(point_on_axis, scale(axis, point_on_axis[2] / axis[2]));
        let reference = if axis[0].abs() < 0.9 { [1.0, 0.0, 0.0] } else { [0.0, 1.0, 0.0] };
        let x_dir = normalize(sub(reference, scale(axis, dot(reference, axis))));
        let y_dir = cross(axis, x_dir);
        Self { origin, axis, x_dir, y_dir }
    }

    /// World point → via frame (x, y, z).
    pub fn to_local(&self, p: V3) -> V3 {
        let d = sub(p, self.origin);
        [dot(d, self.x_dir), dot(d, self.y_dir), dot(d, self.axis)]
    }

    /// A world direction (a normal) in the via frame: rotated, not moved.
    pub fn direction_to_local(&self, d: V3) -> V3 {
        [dot(d, self.x_dir), dot(d, self.y_dir), dot(d, self.axis)]
    }

    /// Via-frame point → world.
    pub fn to_world(&self, q: V3) -> V3 {
        add(self.origin, add(scale(self.x_dir, q[0]), add(scale(self.y_dir, q[1]), scale(self.axis, q[2]))))
    }

    pub fn cylindrical(&self, p: V3) -> Cylindrical {
        let [x, y, h] = self.to_local(p);
        Cylindrical { h, rho: linalg::radius(x, y) }
    }

    /// Angle between the axis and world +z, degrees.
    pub fn tilt_deg(&self) -> f64 {
        self.axis[2].clamp(-1.0, 1.0).acos().to_degrees()
    }

    /// Direction of the tilt in the world xy plane, degrees from +x.
    pub fn tilt_azimuth_deg(&self) -> f64 {
        self.axis[1].atan2(self.axis[0]).to_degrees()
    }
}

/// Circle fit (Kåsa) to 2D points: centre and radius; `None` if degenerate.
fn fit_circle(points: &[[f64; 2]]) -> Option<([f64; 2], f64)> {
    // x² + y² + D x + E y + F = 0, linear in (D, E, F). Centred first for conditioning.
    let n = points.len() as f64;
    let (mx, my) = points.iter().fold((0.0, 0.0), |(a, b), p| (a + p[0] / n, b + p[1] / n));
    let rows = points.iter().map(|p| {
        let (x, y) = (p[0] - mx, p[1] - my);
        ([x, y, 1.0], -(x * x + y * y), 1.0)
    });
    let [d, e, f] = linalg::least_squares(rows)?;
    let (cx, cy) = (-d / 2.0, -e / 2.0);
    let r2 = cx * cx + cy * cy - f;
    (r2 > 0.0).then(|| ([cx + mx, cy + my], r2.sqrt()))
}

/// The circle nearest `points` in their distances, by Gauss–Newton from
/// `start` (Kåsa's). Kåsa's algebraic fit weighs each point by its distance
/// and, on a partial arc (a blind wedge) with noise, pulls the centre towards
/// the points by about σ²/r: every distance from the axis then comes out
/// short (0.005 µm at σ = 0.3 µm with 120° unseen, −300 µm³ of volume). The
/// geometric fit is free of that to first order for noise along the radius.
fn geometric_circle(points: &[[f64; 2]], start: ([f64; 2], f64)) -> ([f64; 2], f64) {
    let (mut c, mut r) = start;
    for _ in 0..20 {
        let rows = points.iter().map(|p| {
            let (dx, dy) = (p[0] - c[0], p[1] - c[1]);
            let d = dx.hypot(dy).max(1e-12);
            ([dx / d, dy / d, 1.0], d - r, 1.0)
        });
        let Some([a, b, dr]) = linalg::least_squares(rows) else { break };
        c = [c[0] + a, c[1] + b];
        r += dr;
        if a.hypot(b) + dr.abs() < 1e-10 {
            break;
        }
    }
    // A short arc can leave Gauss–Newton adrift: keep Kåsa's circle then.
    let drifted = !(r > 0.0 && (c[0] - start.0[0]).hypot(c[1] - start.0[1]) < 0.1 * start.1);
    if drifted {
        start
    } else {
        (c, r)
    }
}

/// Circle fit with outlier trimming: points whose radial residual exceeds
/// 3.5 robust σ (and a floor) are dropped, twice.
fn fit_circle_robust(points: &mut Vec<[f64; 2]>) -> Option<([f64; 2], f64)> {
    let mut fit = fit_circle(points)?;
    for _ in 0..3 {
        let (c, r) = fit;
        let residuals: Vec<f64> =
            points.iter().map(|p| linalg::radius(p[0] - c[0], p[1] - c[1]) - r).collect();
        let sigma = linalg::mad_sigma(&residuals, 0.0);
        let limit = (3.5 * sigma).max(1e-3 * r);
        let before = points.len();
        let mut i = 0;
        points.retain(|_| {
            i += 1;
            residuals[i - 1].abs() <= limit
        });
        if points.len() < 8 {
            return None;
        }
        fit = fit_circle(points)?;
        if points.len() == before {
            break;
        }
    }
    Some(geometric_circle(points, fit))
}

/// What the axis fit found.
#[derive(Debug, Clone, Copy)]
pub struct AxisFit {
    pub frame: ViaFrame,
    pub iterations: usize,
    pub spread: AxisSpread,
}

/// How well the slabs' centres fix the axis: their scatter about the fitted
/// line, per coordinate (µm), and the slabs' heights, which give the
/// standard uncertainties of the line's offset at `mean_height` and of its
/// slope (`offset_u`, `slope_u`).
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct AxisSpread {
    pub centre_scatter: f64,
    pub slabs: usize,
    pub mean_height: f64,
    /// √Σ(hᵢ − h̄)² over the slabs, µm.
    pub height_spread: f64,
}

impl AxisSpread {
    fn of(centres: &[(f64, [f64; 2])], line: &[[f64; 2]; 2]) -> Self {
        let n = centres.len();
        let mean_height = centres.iter().map(|c| c.0).sum::<f64>() / n as f64;
        let squares: f64 = centres
            .iter()
            .map(|(h, c)| {
                (c[0] - line[0][0] - line[0][1] * h).powi(2) + (c[1] - line[1][0] - line[1][1] * h).powi(2)
            })
            .sum();
        // Two coordinates, each with two parameters fitted.
        let centre_scatter = (squares / (2.0 * (n as f64 - 2.0).max(1.0))).sqrt();
        let height_spread = centres.iter().map(|c| (c.0 - mean_height).powi(2)).sum::<f64>().sqrt();
        Self { centre_scatter, slabs: n, mean_height, height_spread }
    }

    /// The standard uncertainty of the axis's offset at `mean_height`, per coordinate, µm.
    pub fn offset_u(&self) -> f64 {
        self.centre_scatter / (self.slabs.max(1) as f64).sqrt()
    }

    /// The standard uncertainty of the axis's slope, per coordinate.
    pub fn slope_u(&self) -> f64 {
        self.centre_scatter / self.height_spread.max(1e-9)
    }
}

/// The principal direction and centroid; rejects clouds that cannot be a via.
fn principal_axis(points: &[V3]) -> Result<(V3, V3), ReconstructError> {
    let n = points.len() as f64;
    let c = points.iter().fold([0.0; 3], |acc, p| add(acc, scale(*p, 1.0 / n)));
    let mut cov = [[0.0; 3]; 3];
    for p in points {
        let d = sub(*p, c);
        for i in 0..3 {
            for j in 0..3 {
                cov[i][j] += d[i] * d[j] / n;
            }
        }
    }
    let (values, vectors) = linalg::symmetric_eigen(cov);
    if values[2] <= 0.0 || values[0] <= 1e-9 * values[2] {
        return Err(ReconstructError::Degenerate(
            "all points lie in a plane or on a line: a via is a surface around an axis".into(),
        ));
    }
    Ok((c, vectors[2]))
}

/// Fits the axis through 40 slabs across the current axis per iteration.
pub fn fit_axis(all: &[V3]) -> Result<AxisFit, ReconstructError> {
    // 40,000 points fix the axis to hundredths of a micrometre; more only cost time.
    let stride = (all.len() / 40_000).max(1);
    let sample: Vec<V3> = all.iter().step_by(stride).copied().collect();
    let points = &sample[..];
    let (centroid, direction) = principal_axis(points)?;
    let mut frame = ViaFrame::new(centroid, direction);
    let mut last = AxisFit { frame, iterations: 0, spread: AxisSpread::default() };
    for iteration in 1..=8 {
        let mut heights: Vec<f64> = points.iter().map(|p| frame.to_local(*p)[2]).collect();
        let n = heights.len();
        heights.select_nth_unstable_by(n / 200, f64::total_cmp);
        let lo = heights[n / 200];
        heights.select_nth_unstable_by(n - 1 - n / 200, f64::total_cmp);
        let hi = heights[n - 1 - n / 200];
        let slabs = 40;
        let width = (hi - lo) / slabs as f64;
        let mut buckets: Vec<Vec<[f64; 2]>> = vec![Vec::new(); slabs];
        let mut slab_h = vec![0.0; slabs];
        for p in points {
            let [x, y, h] = frame.to_local(*p);
            let k = ((h - lo) / width).floor();
            if k >= 0.0 && (k as usize) < slabs {
                buckets[k as usize].push([x, y]);
                slab_h[k as usize] += h;
            }
        }
        // The slabs' circles are independent: fitted on all cores.
        let filled: Vec<(f64, Vec<[f64; 2]>)> = buckets
            .into_iter()
            .zip(slab_h)
            .filter(|(b, _)| b.len() >= 20)
            .map(|(b, h)| (h / b.len() as f64, b))
            .collect();
        let centres: Vec<(f64, [f64; 2])> = crate::parallel::map(&filled, |(h, bucket)| {
            fit_circle_robust(&mut bucket.clone()).map(|(c, _)| (*h, c))
        })
        .into_iter()
        .flatten()
        .collect();
        if centres.len() < 3 {
            return Err(ReconstructError::NoVia(
                "no circular cross-sections found along the principal axis".into(),
            ));
        }
        // Robust line through the centres: fit, drop slabs off by > 3.5 σ, refit.
        let fit_line = |cs: &[(f64, [f64; 2])]| -> Option<[[f64; 2]; 2]> {
            let ax = linalg::least_squares(cs.iter().map(|(h, c)| ([1.0, *h], c[0], 1.0)))?;
            let ay = linalg::least_squares(cs.iter().map(|(h, c)| ([1.0, *h], c[1], 1.0)))?;
            Some([ax, ay])
        };
        let mut line =
            fit_line(&centres).ok_or_else(|| ReconstructError::NoVia("axis line fit failed".into()))?;
        let off = |line: &[[f64; 2]; 2], (h, c): &(f64, [f64; 2])| {
            (c[0] - line[0][0] - line[0][1] * h).hypot(c[1] - line[1][0] - line[1][1] * h)
        };
        let dists: Vec<f64> = centres.iter().map(|c| off(&line, c)).collect();
        let limit = (3.5 * linalg::mad_sigma(&dists, 0.0)).max(1e-9);
        let kept: Vec<(f64, [f64; 2])> = centres.iter().copied().filter(|c| off(&line, c) <= limit).collect();
        let kept = if kept.len() >= 3 { kept } else { centres };
        line = fit_line(&kept).unwrap_or(line);
        let spread = AxisSpread::of(&kept, &line);
        // The centre line, in the current frame: (a_x + b_x h, a_y + b_y h, h).
        let p0 = frame.to_world([line[0][0], line[1][0], 0.0]);
        let dir_local = [line[0][1], line[1][1], 1.0];
        let dir = sub(frame.to_world(dir_local), frame.to_world([0.0; 3]));
        let change = line[0][1].hypot(line[1][1]) + line[0][0].hypot(line[1][0]);
        frame = ViaFrame::new(p0, dir);
        last = AxisFit { frame, iterations: iteration, spread };
        if change < 1e-7 {
            return Ok(last);
        }
    }
    Ok(last)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn circle_fit_is_exact_on_a_circle_and_robust_to_strays() {
        let mut pts: Vec<[f64; 2]> = (0..100)
            .map(|i| {
                let t = i as f64 * 0.0628;
                [3.0 + 12.5 * t.cos(), -2.0 + 12.5 * t.sin()]
            })
            .collect();
        pts.extend([[40.0, 40.0], [3.0, -2.0], [-30.0, 5.0]]);
        let (c, r) = fit_circle_robust(&mut pts).unwrap();
        assert!((c[0] - 3.0).abs() < 1e-9 && (c[1] + 2.0).abs() < 1e-9 && (r - 12.5).abs() < 1e-9);
    }

    #[test]
    fn a_noisy_partial_arc_keeps_its_centre() {
        // 240° of a circle, noise 0.3 µm along the radius: Kåsa's fit pulls the
        // centre towards the points (issue 47); the geometric fit does not.
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(47);
        let (mut kasa, mut geometric) = (0.0, 0.0);
        let seeds = 20;
        for _ in 0..seeds {
            let mut pts: Vec<[f64; 2]> = (0..10_000)
                .map(|_| {
                    let t: f64 = rng.random_range(0.0..4.0 * std::f64::consts::PI / 3.0);
                    // A sum of uniforms: near-normal noise of σ 0.3 µm.
                    let e = 0.3 * ((0..12).map(|_| rng.random::<f64>()).sum::<f64>() - 6.0);
                    [(17.0 + e) * t.cos(), (17.0 + e) * t.sin()]
                })
                .collect();
            // Towards the arc's middle (at 120°) is where Kåsa's centre moves.
            let towards = |c: [f64; 2]| {
                c[0] * (2.0f64 * std::f64::consts::PI / 3.0).cos()
                    + c[1] * (2.0f64 * std::f64::consts::PI / 3.0).sin()
            };
            kasa += towards(fit_circle(&pts).unwrap().0) / seeds as f64;
            geometric += towards(fit_circle_robust(&mut pts).unwrap().0) / seeds as f64;
        }
        assert!(kasa > 0.006, "Kåsa's centre moved {kasa} µm towards the arc");
        assert!(geometric.abs() < 0.003, "the geometric centre moved {geometric} µm (Kåsa {kasa})");
    }

    #[test]
    fn frame_round_trips_and_reports_tilt() {
        let f = ViaFrame::new([5.0, 6.0, 7.0], [0.1, 0.0, 1.0]);
        let p = [1.0, -2.0, 3.0];
        let back = f.to_world(f.to_local(p));
        assert!(sub(back, p).iter().all(|d| d.abs() < 1e-12));
        assert!((f.tilt_deg() - 0.1f64.atan().to_degrees()).abs() < 1e-9);
        assert!(f.origin[2].abs() < 1e-12);
    }
}
