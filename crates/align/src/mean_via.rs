//! The mean via: every via's cell of the array (one pitch square around its
//! centre) sampled on a [`GRID`] × [`GRID`] grid and averaged over the vias.
//! A top view holds 48 copies of one via; their mean carries the shading
//! inside and around it (the shadow of the wall, which side the sun lights,
//! the stage's grey through the hole) with √48 × less noise than any one of
//! them, where a histogram keeps no position and a block mean blurs the via
//! into the glass around it. The centres come from the hole mask (the
//! geometry only), to a fraction of a pixel, so the cells are stacked at the
//! same sub-pixel place in the target and in every render.
//!
//! The mean is taken in linear light and given back in 8-bit sRGB levels:
//! Monte-Carlo noise is unbiased in linear light, so a 16-sample render and
//! a converged micrograph of one scene have the same mean via, where their
//! mean sRGB levels differ (the sRGB curve is concave: the benchmarks diary (docs/notebook), "Fireflies
//! at 16 samples").

use image::{GrayImage, RgbImage};

/// Samples per side of a cell: 16 × 16 × 3 = 768 values, the paper's
/// observation length; about one per pixel at 128 × 96 (a pitch of 15 px).
pub const GRID: usize = 16;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MeanViaError {
    #[error("the hole mask shows {0} via(s): the mean via needs at least 2, to measure the pitch")]
    TooFewVias(usize),
    #[error("no via of the hole mask has its whole cell ({pitch:.1} px square) inside the image")]
    NoCellInView { pitch: f64 },
}

/// Where the vias' cells lie in images of the mask's size.
#[derive(Debug, Clone)]
pub struct MeanVia {
    /// Centres (x, y) in pixels, (0, 0) the top-left pixel's corner, of the
    /// vias whose cell lies wholly in view.
    centres: Vec<(f64, f64)>,
    /// The cell's side: the median distance from a via to its nearest one, px.
    pitch: f64,
}

impl MeanVia {
    /// The cells of the vias of `mask` (white where a hole shows).
    pub fn from_mask(mask: &GrayImage) -> Result<Self, MeanViaError> {
        let (w, h) = (mask.width() as usize, mask.height() as usize);
        let holes: Vec<u32> = mask.pixels().map(|p| u32::from(p[0] > 127)).collect();
        let label = tgv_metrology::math::components(&holes, [w, h], 1);
        let count = label.iter().copied().max().unwrap_or(0) as usize;
        let mut sums = vec![(0.0, 0.0, 0.0); count];
        for (i, &l) in label.iter().enumerate().filter(|(_, &l)| l > 0) {
            let s = &mut sums[l as usize - 1];
            *s = (s.0 + (i % w) as f64 + 0.5, s.1 + (i / w) as f64 + 0.5, s.2 + 1.0);
        }
        let all: Vec<(f64, f64)> = sums.iter().map(|&(x, y, n)| (x / n, y / n)).collect();
        if all.len() < 2 {
            return Err(MeanViaError::TooFewVias(all.len()));
        }
        let mut nearest: Vec<f64> = all
            .iter()
            .enumerate()
            .map(|(i, a)| {
                all.iter()
                    .enumerate()
                    .filter(|&(j, _)| j != i)
                    .map(|(_, b)| (a.0 - b.0).hypot(a.1 - b.1))
                    .fold(f64::INFINITY, f64::min)
            })
            .collect();
        let pitch = tgv_metrology::math::median(&mut nearest);
        // Bilinear samples need a pixel centre on each side of them.
        let half = 0.5 * pitch;
        let inside = |c: f64, size: usize| c - half >= 0.5 && c + half <= size as f64 - 0.5;
        let centres: Vec<(f64, f64)> =
            all.into_iter().filter(|&(x, y)| inside(x, w) && inside(y, h)).collect();
        if centres.is_empty() {
            return Err(MeanViaError::NoCellInView { pitch });
        }
        Ok(Self { centres, pitch })
    }

    /// How many vias are averaged.
    pub fn vias(&self) -> usize {
        self.centres.len()
    }

    /// The mean via of `image` (the mask's size), row by row of the grid,
    /// R, G, B per sample, in sRGB levels / 255.
    pub fn of(&self, image: &RgbImage) -> Vec<f64> {
        let at = |x: u32, y: u32, c: usize| SRGB_TO_LINEAR[image.get_pixel(x, y)[c] as usize];
        let step = self.pitch / GRID as f64;
        let mut sums = vec![0.0f64; 3 * GRID * GRID];
        for &(cx, cy) in &self.centres {
            for j in 0..GRID {
                // Continuous coordinates of the sample, in pixel centres.
                let y = cy + (j as f64 + 0.5) * step - 0.5 * self.pitch - 0.5;
                let (y0, fy) = (y.floor(), y - y.floor());
                for i in 0..GRID {
                    let x = cx + (i as f64 + 0.5) * step - 0.5 * self.pitch - 0.5;
                    let (x0, fx) = (x.floor(), x - x.floor());
                    let (x0, y0) = (x0 as u32, y0 as u32);
                    let (x1, y1) = ((x0 + 1).min(image.width() - 1), (y0 + 1).min(image.height() - 1));
                    for c in 0..3 {
                        let top = at(x0, y0, c) * (1.0 - fx) + at(x1, y0, c) * fx;
                        let bottom = at(x0, y1, c) * (1.0 - fx) + at(x1, y1, c) * fx;
                        sums[3 * (j * GRID + i) + c] += top * (1.0 - fy) + bottom * fy;
                    }
                }
            }
        }
        let n = self.centres.len() as f64;
        sums.into_iter().map(|s| linear_to_srgb(s / n)).collect()
    }
}

/// sRGB in 0..1 → linear light (IEC 61966-2-1).
fn srgb_to_linear(c: f64) -> f64 {
    if c <= 0.04045 {
        c / 12.92
    } else {
        ((c + 0.055) / 1.055).powf(2.4)
    }
}

/// 8-bit sRGB level → linear light, made once.
static SRGB_TO_LINEAR: std::sync::LazyLock<[f64; 256]> =
    std::sync::LazyLock::new(|| std::array::from_fn(|v| srgb_to_linear(v as f64 / 255.0)));

/// Linear light → sRGB in 0..1.
fn linear_to_srgb(l: f64) -> f64 {
    if l <= 0.003_130_8 {
        12.92 * l
    } else {
        1.055 * l.powf(1.0 / 2.4) - 0.055
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 6 × 4 array of round holes (radius 2 px) at a pitch of 15.3 px, so
    /// that the centres fall at every sub-pixel phase.
    fn mask() -> GrayImage {
        GrayImage::from_fn(96, 64, |x, y| {
            let (u, v) = ((x as f64 + 0.5 - 5.0) / 15.3, (y as f64 + 0.5 - 4.0) / 15.3);
            let (du, dv) = (u - u.round(), v - v.round());
            let inside = u.round() < 6.0 && v.round() < 4.0 && (du * du + dv * dv).sqrt() * 15.3 <= 2.0;
            image::Luma([if inside { 255 } else { 0 }])
        })
    }

    #[test]
    fn the_centres_and_pitch_come_from_the_mask() {
        let m = MeanVia::from_mask(&mask()).unwrap();
        assert!((m.pitch - 15.3).abs() < 0.3, "pitch {}", m.pitch);
        // The first column (x = 5) and row (y = 4) lie closer to the edge than half a pitch.
        assert_eq!(m.vias(), 5 * 3);
        for &(x, y) in &m.centres {
            let (u, v) = ((x - 5.0) / 15.3, (y - 4.0) / 15.3);
            assert!((u - u.round()).abs() < 0.02 && (v - v.round()).abs() < 0.02, "centre {x}, {y}");
        }
    }

    #[test]
    fn a_flat_image_gives_its_level_and_a_dark_hole_shows_in_the_middle() {
        let m = MeanVia::from_mask(&mask()).unwrap();
        let flat = RgbImage::from_pixel(96, 64, image::Rgb([180, 90, 20]));
        for (k, v) in m.of(&flat).iter().enumerate() {
            let want = [180.0, 90.0, 20.0][k % 3] / 255.0;
            assert!((v - want).abs() < 1e-9, "sample {k}: {v} against {want}");
        }
        let mask = mask();
        let holes = RgbImage::from_fn(96, 64, |x, y| {
            image::Rgb([if mask.get_pixel(x, y)[0] > 127 { 30 } else { 200 }; 3])
        });
        let mean = m.of(&holes);
        let centre = mean[3 * ((GRID / 2) * GRID + GRID / 2)];
        let corner = mean[0];
        assert!(centre < 0.5 && (corner - 200.0 / 255.0).abs() < 1e-9, "centre {centre}, corner {corner}");
    }

    #[test]
    fn noise_averages_out_in_linear_light() {
        // Zero-mean noise in linear light leaves the mean via where it was,
        // though the mean sRGB level darkens.
        let m = MeanVia::from_mask(&mask()).unwrap();
        let level = 0.2f64; // linear
        let mut rng = 12345u64;
        let mut next = || {
            rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (rng >> 11) as f64 / (1u64 << 53) as f64
        };
        let encode = |l: f64| (linear_to_srgb(l.clamp(0.0, 1.0)) * 255.0).round() as u8;
        let noisy = RgbImage::from_fn(96, 64, |_, _| image::Rgb([encode(level + 0.15 * (next() - 0.5)); 3]));
        let want = linear_to_srgb(level) * 255.0;
        let mean_via = m.of(&noisy).iter().sum::<f64>() / (3 * GRID * GRID) as f64 * 255.0;
        let srgb_mean = noisy.pixels().map(|p| p[0] as f64).sum::<f64>() / (96.0 * 64.0);
        assert!((mean_via - want).abs() < 0.15, "mean via {mean_via} against {want}");
        assert!(want - srgb_mean > 0.6, "the sRGB mean darkens: {srgb_mean} against {want}");
    }

    #[test]
    fn masks_without_two_vias_in_view_are_refused() {
        assert_eq!(MeanVia::from_mask(&GrayImage::new(32, 24)).unwrap_err(), MeanViaError::TooFewVias(0));
        // Two vias so near the edge that neither cell fits.
        let edge = GrayImage::from_fn(32, 24, |x, y| {
            image::Luma([if y < 2 && (x < 2 || (16..18).contains(&x)) { 255 } else { 0 }])
        });
        assert!(matches!(MeanVia::from_mask(&edge), Err(MeanViaError::NoCellInView { .. })));
    }
}
