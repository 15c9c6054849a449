//! Noise matching: how noisy an image is, as a function of its level and
//! region, measured from two images of one field, and the Gaussian blur that
//! brings one side's histograms up to a reference noise. A micrograph has its
//! camera's noise, a path trace far more; compared as they are, noise stands
//! in for a wrong scene (docs/twin.md, "Noise matching").

/// Width in 8-bit levels of a [`NoiseCurve`]'s bins: 16 bins.
pub const NOISE_CURVE_LEVELS: usize = 16;
/// Fewest values a bin of a [`NoiseCurve`] is measured from; the others are
/// interpolated from their neighbours.
const NOISE_CURVE_MIN_COUNT: usize = 50;

/// The standard deviation of one image's noise as a function of its level
/// (a noise-level function), in 8-bit levels: a path tracer's noise grows
/// with the light a pixel gathers and differs between direct and indirect
/// light, so one number per region matches it badly (BENCHMARKS, "Recovery").
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct NoiseCurve {
    /// Over all the pixels measured.
    pub mean: f64,
    /// Per bin of [`NOISE_CURVE_LEVELS`] levels of the two images' mean.
    pub by_level: Vec<f64>,
}

impl NoiseCurve {
    /// The noise at an 8-bit level.
    pub fn at(&self, level: usize) -> f64 {
        self.by_level[(level / NOISE_CURVE_LEVELS).min(self.by_level.len() - 1)]
    }
}

/// The [`NoiseCurve`] of one image, from two images of the same field (two
/// exposures, or two renders with other seeds), over the pixels `keep`
/// selects: the differences over √2, by the two images' mean level.
pub fn noise_curve(a: &image::RgbImage, b: &image::RgbImage, keep: impl Fn(u32, u32) -> bool) -> NoiseCurve {
    let samples = a
        .enumerate_pixels()
        .filter(|(x, y, _)| keep(*x, *y))
        .flat_map(|(x, y, p)| {
            let q = b.get_pixel(x, y);
            (0..3).map(move |c| {
                (
                    (p[c] as usize + q[c] as usize) / 2,
                    (p[c] as f64 - q[c] as f64) * std::f64::consts::FRAC_1_SQRT_2,
                )
            })
        })
        .collect();
    curve_of(samples)
}

/// The [`NoiseCurve`] of one image from itself, for a micrograph without a
/// second exposure: Immerkær's 3 × 3 mask (1996), which cancels flat and
/// linearly varying regions, over the pixels `keep` selects that lie off
/// edges, by the level of their 3 × 3 mean. A rim's curvature would read as
/// noise, so a pixel is left out where the 3 × 3 means either side of it
/// differ by more than [`EDGE_SIGMAS`] × what noise of the image's own level
/// ([`estimate_noise`]) gives them. Noise correlated between neighbours (a
/// path tracer's pixel filter) reads low; BENCHMARKS.md, "Noise from one
/// image", compares it with two exposures.
pub fn noise_curve_of_one(image: &image::RgbImage, keep: impl Fn(u32, u32) -> bool) -> NoiseCurve {
    let (w, h) = (image.width(), image.height());
    if w < 5 || h < 5 {
        return curve_of(Vec::new());
    }
    let mean = |x: u32, y: u32, c: usize| {
        let mut sum = 0.0;
        for yy in y - 1..=y + 1 {
            for xx in x - 1..=x + 1 {
                sum += image.get_pixel(xx, yy)[c] as f64;
            }
        }
        sum / 9.0
    };
    // Two 3 × 3 means two apart share 3 of their 9 pixels: their difference
    // has 12 pixels' noise over 9, √12 / 9 σ.
    let threshold = EDGE_SIGMAS * 12f64.sqrt() / 9.0 * estimate_noise(image);
    let mut samples = Vec::new();
    for y in 2..h - 2 {
        for x in 2..w - 2 {
            if !keep(x, y) {
                continue;
            }
            let edge = (0..3).any(|c| {
                (mean(x + 1, y, c) - mean(x - 1, y, c)).abs() > threshold
                    || (mean(x, y + 1, c) - mean(x, y - 1, c)).abs() > threshold
            });
            if edge {
                continue;
            }
            // For Gaussian noise of σ the mask's response has σ · ‖mask‖₂ = 6σ.
            samples.extend((0..3).map(|c| (mean(x, y, c) as usize, immerkaer(image, x, y, c) / 6.0)));
        }
    }
    curve_of(samples)
}

/// How many σ of noise two 3 × 3 means may differ by before
/// [`noise_curve_of_one`] takes the pixel between them for an edge.
pub const EDGE_SIGMAS: f64 = 5.0;

/// The response of channel `c` at (x, y), not on the border, to Immerkær's
/// mask: 0 on flat and linearly varying regions.
fn immerkaer(image: &image::RgbImage, x: u32, y: u32, c: usize) -> f64 {
    const MASK: [[f64; 3]; 3] = [[1.0, -2.0, 1.0], [-2.0, 4.0, -2.0], [1.0, -2.0, 1.0]];
    let mut response = 0.0;
    for (dy, row) in MASK.iter().enumerate() {
        for (dx, m) in row.iter().enumerate() {
            response += m * image.get_pixel(x + dx as u32 - 1, y + dy as u32 - 1)[c] as f64;
        }
    }
    response
}

/// The standard deviation of an image's noise in 8-bit levels, all channels
/// together: the response to Immerkær's mask, read robustly by its median
/// absolute value, so that edges (the holes' rims) and a path tracer's
/// sparse fireflies do not count. A clean render, flat where it is directly
/// lit, reads about 0; a micrograph of a via array reads its camera's noise,
/// to set `render.sensor_noise` from. NaN for an image smaller than 3 × 3.
pub fn estimate_noise(image: &image::RgbImage) -> f64 {
    let (w, h) = (image.width(), image.height());
    if w < 3 || h < 3 {
        return f64::NAN;
    }
    let mut responses = Vec::with_capacity(3 * (w as usize - 2) * (h as usize - 2));
    for c in 0..3 {
        for y in 1..h - 1 {
            for x in 1..w - 1 {
                responses.push(immerkaer(image, x, y, c).abs());
            }
        }
    }
    let median = crate::math::median(&mut responses);
    // The response is Gaussian of 6σ, the median of its absolute value 0.6745 of that.
    median / (6.0 * 0.674_489_75)
}

/// A [`NoiseCurve`] from samples (level, value) whose values have the noise's
/// σ: their RMS per bin of levels, leaving out those past 5 robust σ (a path
/// tracer's fireflies, which would otherwise set the width of the whole
/// bulk). NaN everywhere without samples.
fn curve_of(samples: Vec<(usize, f64)>) -> NoiseCurve {
    let bins = 256 / NOISE_CURVE_LEVELS;
    if samples.is_empty() {
        return NoiseCurve { mean: f64::NAN, by_level: vec![f64::NAN; bins] };
    }
    let values: Vec<f64> = samples.iter().map(|p| p.1).collect();
    let robust = crate::math::mad_sigma(&values, 0.0);
    let kept = |d: f64| robust == 0.0 || d.abs() <= 5.0 * robust;
    let (mut sums, mut counts) = (vec![0.0; bins], vec![0usize; bins]);
    for &(level, d) in samples.iter().filter(|p| kept(p.1)) {
        sums[level / NOISE_CURVE_LEVELS] += d * d;
        counts[level / NOISE_CURVE_LEVELS] += 1;
    }
    let total: usize = counts.iter().sum();
    let mean = (sums.iter().sum::<f64>() / total as f64).sqrt();
    let measured: Vec<(usize, f64)> = (0..bins)
        .filter(|&k| counts[k] >= NOISE_CURVE_MIN_COUNT)
        .map(|k| (k, (sums[k] / counts[k] as f64).sqrt()))
        .collect();
    let by_level = (0..bins)
        .map(|k| match measured.binary_search_by_key(&k, |m| m.0) {
            Ok(i) => measured[i].1,
            Err(_) if measured.is_empty() => mean,
            Err(0) => measured[0].1,
            Err(i) if i == measured.len() => measured[i - 1].1,
            Err(i) => {
                let ((k0, s0), (k1, s1)) = (measured[i - 1], measured[i]);
                s0 + (s1 - s0) * (k - k0) as f64 / (k1 - k0) as f64
            }
        })
        .collect();
    NoiseCurve { mean, by_level }
}

/// The noise of one image as a function of level
/// ([`noise_curve`] of two images of the same field): over all
/// pixels, the glass and the holes (the whole image's again where there is
/// no hole mask).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct NoiseLevels {
    pub whole: NoiseCurve,
    pub glass: NoiseCurve,
    pub holes: NoiseCurve,
}

/// The σ, per level, of the noise that takes one side's noise to the other's:
/// √(other² − own²), or 0 where it has as much already.
#[derive(Debug, Clone)]
pub(crate) struct Blur {
    pub(crate) whole: Vec<f64>,
    pub(crate) glass: Vec<f64>,
    pub(crate) holes: Vec<f64>,
}

impl NoiseLevels {
    /// Per bin, the larger of the two, times `margin`.
    pub(crate) fn above(&self, other: &NoiseLevels, margin: f64) -> Self {
        let f = |a: &NoiseCurve, b: &NoiseCurve| NoiseCurve {
            mean: margin * a.mean.max(b.mean),
            by_level: a.by_level.iter().zip(&b.by_level).map(|(x, y)| margin * x.max(*y)).collect(),
        };
        Self {
            whole: f(&self.whole, &other.whole),
            glass: f(&self.glass, &other.glass),
            holes: f(&self.holes, &other.holes),
        }
    }

    pub(crate) fn scaled(self, factor: f64) -> Self {
        let f = |c: NoiseCurve| NoiseCurve {
            mean: c.mean * factor,
            by_level: c.by_level.iter().map(|s| s * factor).collect(),
        };
        Self { whole: f(self.whole), glass: f(self.glass), holes: f(self.holes) }
    }
}

impl Blur {
    pub(crate) fn none() -> Self {
        Self { whole: vec![0.0; 256], glass: vec![0.0; 256], holes: vec![0.0; 256] }
    }

    /// What brings `own` up to `other`.
    pub(crate) fn between(own: &NoiseLevels, other: &NoiseLevels) -> Self {
        let f = |a: &NoiseCurve, b: &NoiseCurve| -> Vec<f64> {
            (0..256).map(|l| (b.at(l).powi(2) - a.at(l).powi(2)).max(0.0).sqrt()).collect()
        };
        Self {
            whole: f(&own.whole, &other.whole),
            glass: f(&own.glass, &other.glass),
            holes: f(&own.holes, &other.holes),
        }
    }
}

/// A render's noise, the target's, and the reference both are compared at.
/// A histogram is the scene's convolved with its noise, so a target less
/// noisy than the renders (a micrograph against a 16-sample path trace) is
/// matched best by a scene that is wrongly smooth or dark (docs/twin.md,
/// "Noise matching"). A path trace's noise depends on the parameters, so
/// each render's own is measured ([`super::Objective::distance_of_pair`]), and each
/// side's histograms are blurred, per region and level, up to a reference
/// above both: blurring a render only up to its own noise let a noisy
/// render of a wrong scene match a target blurred as much (tried: sun
/// energy 0.7 for 5.5).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct NoiseMatch {
    /// A render's: where the search starts, or of the point reported.
    pub renders: NoiseLevels,
    pub target: NoiseLevels,
    /// [`NOISE_REFERENCE_MARGIN`] × the larger of the target's and the
    /// start's, per level: a render noisier than that is not blurred, and
    /// its histograms are wider than the target's.
    pub reference: NoiseLevels,
}

/// How far above the start's and the target's noise the reference lies: the
/// renders' noise moves with the parameters (glass 11.5 levels at the
/// defaults, 9.8 at one target's truth, 7.4 at a darker best), and a render
/// above the reference is not blurred but penalised.
pub const NOISE_REFERENCE_MARGIN: f64 = 1.25;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::twin::sensor::add_read_noise;

    fn flat(value: u8) -> image::RgbImage {
        image::RgbImage::from_pixel(100, 80, image::Rgb([value; 3]))
    }

    #[test]
    fn the_estimate_reads_the_added_noise_and_ignores_gradients_and_fireflies() {
        let ramp = image::RgbImage::from_fn(160, 120, |x, y| {
            // A firefly every 211th pixel.
            let v = if (x + 160 * y) % 211 == 0 { 250 } else { 40 + x / 2 + y / 3 };
            image::Rgb([v as u8; 3])
        });
        assert!(estimate_noise(&ramp) < 0.3, "{}", estimate_noise(&ramp));
        for sigma in [2.0, 4.0, 8.0] {
            let mut image = ramp.clone();
            add_read_noise(&mut image, sigma, 5);
            let e = estimate_noise(&image);
            // Rounding, the ramp's integer steps and the fireflies add a little.
            assert!((e - sigma).abs() < 0.08 * sigma + 0.1, "σ {sigma}: estimate {e}");
        }
        assert!(estimate_noise(&image::RgbImage::new(2, 2)).is_nan());
    }

    /// One image alone: the noise by level as two exposures give it, the
    /// holes' rims left out rather than read as noise.
    #[test]
    fn one_image_gives_its_noise_by_level_and_leaves_the_rims_out() {
        // Dark holes (level 40, 8 levels of noise) in bright glass (level 200, 3 levels).
        let scene = image::RgbImage::from_fn(160, 120, |x, y| {
            let hole = (x % 40) >= 10 && (x % 40) < 30 && (y % 40) >= 10 && (y % 40) < 30;
            image::Rgb([if hole { 40 } else { 200 }; 3])
        });
        let hole = |x: u32, y: u32| scene.get_pixel(x, y)[0] == 40;
        let exposure = |seed: u64| {
            let (mut dark, mut bright) = (scene.clone(), scene.clone());
            add_read_noise(&mut dark, 8.0, seed);
            add_read_noise(&mut bright, 3.0, seed + 50);
            image::RgbImage::from_fn(160, 120, |x, y| {
                *if hole(x, y) { &dark } else { &bright }.get_pixel(x, y)
            })
        };
        let a = exposure(1);
        let one = noise_curve_of_one(&a, |_, _| true);
        let two = noise_curve(&a, &exposure(2), |_, _| true);
        for level in [40, 200] {
            let (o, t) = (one.at(level), two.at(level));
            assert!((o - t).abs() < 0.1 * t, "level {level}: one image {o}, two {t}");
        }
        // With the rims read as noise the glass would read several times its 3 levels.
        assert!(one.mean < 6.0, "{one:?}");
        assert!(noise_curve_of_one(&image::RgbImage::new(4, 4), |_, _| true).mean.is_nan());
    }

    #[test]
    fn two_exposures_give_each_one_s_noise_by_level_over_the_selected_pixels() {
        // Left: 3 levels of noise at level 60 and 9 at level 180; right: 9 at 60.
        let exposure = |seed: u64| {
            let [mut dark, mut bright, mut loud] = [flat(60), flat(180), flat(60)];
            add_read_noise(&mut dark, 3.0, seed);
            add_read_noise(&mut bright, 9.0, seed + 50);
            add_read_noise(&mut loud, 9.0, seed + 100);
            image::RgbImage::from_fn(100, 80, |x, y| {
                *if x >= 50 {
                    &loud
                } else if y < 40 {
                    &dark
                } else {
                    &bright
                }
                .get_pixel(x, y)
            })
        };
        let (a, mut b) = (exposure(1), exposure(2));
        let left = noise_curve(&a, &b, |x, _| x < 50);
        assert!((left.at(60) - 3.0).abs() < 0.2 && (left.at(180) - 9.0).abs() < 0.4, "{left:?}");
        // Between the two measured levels it is interpolated, beyond them held.
        assert!(left.at(120) > left.at(60) && left.at(120) < left.at(180));
        assert_eq!(left.at(0), left.at(20));
        assert_eq!(left.at(255), left.at(235));
        let right = noise_curve(&a, &b, |x, _| x >= 50);
        assert!((right.at(60) - 9.0).abs() < 0.4 && (right.mean - 9.0).abs() < 0.4, "{right:?}");
        // Fireflies in one exposure do not widen the estimate.
        for k in 0..40 {
            b.put_pixel(k, 2 * k, image::Rgb([255; 3]));
        }
        assert!((noise_curve(&a, &b, |x, _| x < 50).at(60) - left.at(60)).abs() < 0.1);
        assert!(noise_curve(&a, &b, |_, _| false).mean.is_nan());
    }
}
