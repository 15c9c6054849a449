//! The microscope camera's read noise, added to every render on the Rust side
//! of the twin. At a few samples per pixel many pixels of a path-traced render
//! get exactly the same value, so its histogram has one-bin spikes; a real
//! micrograph's peaks are as wide as its camera's noise. Without the noise a
//! 2.5 % change of one light moves a spike into bins the target leaves empty
//! and, at 4 samples, the KL jumps from its floor to 35–72 % of its value at
//! the defaults (`tgv-twin bench --only landscape`), a needle no optimiser finds.

use std::path::Path;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::histogram::{load_rgb, ImageError};
use crate::io_util::write_atomically;

/// Adds Gaussian noise of standard deviation `sigma` (in 8-bit levels),
/// independent per pixel and channel, drawn from `seed`, then rounds and clips
/// to 0..=255. The same seed gives the same noise.
pub fn add_read_noise(image: &mut image::RgbImage, sigma: f64, seed: u64) {
    // The scene file's check keeps sigma finite and non-negative.
    let Ok(normal) = Normal::new(0.0, sigma) else { return };
    if sigma == 0.0 {
        return;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for value in image.iter_mut() {
        let noisy: f64 = *value as f64 + normal.sample(&mut rng);
        *value = noisy.round().clamp(0.0, 255.0) as u8;
    }
}

/// The standard deviation of an image's noise in 8-bit levels, all channels
/// together: the response to Immerkær's 3 × 3 mask (1996), which cancels flat
/// and linearly varying regions, read robustly by its median absolute value,
/// so that edges (the holes' rims) and a path tracer's sparse fireflies do not
/// count. A clean render, flat where it is directly lit, reads about 0; a
/// micrograph of a via array reads its camera's noise, to set
/// `render.sensor_noise` from. NaN for an image smaller than 3 × 3.
pub fn estimate_noise(image: &image::RgbImage) -> f64 {
    const MASK: [[f64; 3]; 3] = [[1.0, -2.0, 1.0], [-2.0, 4.0, -2.0], [1.0, -2.0, 1.0]];
    let (w, h) = (image.width(), image.height());
    if w < 3 || h < 3 {
        return f64::NAN;
    }
    let mut responses = Vec::with_capacity(3 * (w as usize - 2) * (h as usize - 2));
    for c in 0..3 {
        for y in 1..h - 1 {
            for x in 1..w - 1 {
                let mut response = 0.0;
                for (dy, row) in MASK.iter().enumerate() {
                    for (dx, m) in row.iter().enumerate() {
                        response += m * image.get_pixel(x + dx as u32 - 1, y + dy as u32 - 1)[c] as f64;
                    }
                }
                responses.push(response.abs());
            }
        }
    }
    let median = crate::math::median(&mut responses);
    // For Gaussian noise of σ the response is Gaussian of σ · ‖mask‖₂ = 6σ,
    // and the median of its absolute value 0.6745 of that.
    median / (6.0 * 0.674_489_75)
}

/// [`add_read_noise`] on an image file, rewritten in place as an 8-bit RGB PNG
/// (atomically: a crash leaves the clean render or the noisy one).
pub fn expose_file(path: &Path, sigma: f64, seed: u64) -> Result<(), ImageError> {
    let mut image = load_rgb(path)?;
    add_read_noise(&mut image, sigma, seed);
    let err = |e: &dyn std::fmt::Display| ImageError { path: path.to_owned(), message: e.to_string() };
    let mut png = Vec::new();
    image.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).map_err(|e| err(&e))?;
    write_atomically(path, |w| std::io::Write::write_all(w, &png)).map_err(|e| err(&e))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn flat(value: u8) -> image::RgbImage {
        image::RgbImage::from_pixel(100, 80, image::Rgb([value; 3]))
    }

    #[test]
    fn the_noise_has_the_asked_spread_and_no_bias() {
        let mut image = flat(120);
        add_read_noise(&mut image, 4.0, 3);
        let values: Vec<f64> = image.iter().map(|&v| v as f64).collect();
        let mean = values.iter().sum::<f64>() / values.len() as f64;
        let sd = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / values.len() as f64).sqrt();
        assert!((mean - 120.0).abs() < 0.1, "mean {mean}");
        // Rounding adds 1/12 level² of variance.
        assert!((sd - (16.0f64 + 1.0 / 12.0).sqrt()).abs() < 0.1, "sd {sd}");
        // Channels are independent: a gray render gets colour noise.
        assert!(image.pixels().any(|p| p[0] != p[1]));
    }

    #[test]
    fn the_same_seed_gives_the_same_image_and_another_seed_another() {
        let noisy = |seed| {
            let mut image = flat(60);
            add_read_noise(&mut image, 3.0, seed);
            image
        };
        assert_eq!(noisy(7), noisy(7));
        assert_ne!(noisy(7), noisy(8));
    }

    #[test]
    fn values_are_clipped_and_zero_noise_changes_nothing() {
        let mut white = flat(255);
        add_read_noise(&mut white, 10.0, 1);
        assert!(white.iter().all(|&v| v >= 200));
        assert!(white.iter().filter(|&&v| v == 255).count() > white.len() / 3);
        let mut image = flat(90);
        add_read_noise(&mut image, 0.0, 1);
        assert_eq!(image, flat(90));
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

    #[test]
    fn a_file_is_rewritten_in_place_and_an_unreadable_one_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("render.png");
        flat(100).save(&path).unwrap();
        expose_file(&path, 5.0, 2).unwrap();
        assert_ne!(load_rgb(&path).unwrap(), flat(100));
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1, "no temporary left");
        let bad = dir.path().join("bad.png");
        std::fs::write(&bad, b"not a png").unwrap();
        let e = expose_file(&bad, 5.0, 2).unwrap_err();
        assert!(e.to_string().contains("bad.png"), "{e}");
    }
}
