//! The microscope camera's read noise, added to every render on the Rust side
//! of the twin. At a few samples per pixel many pixels of a path-traced render
//! get exactly the same value, so its histogram has one-bin spikes; a real
//! micrograph's peaks are as wide as its camera's noise. Without the noise a
//! 2.5 % change of one light moves a spike into bins the target leaves empty
//! and, at 4 samples, the KL jumps from its floor to 35–72 % of its value at
//! the defaults (`tgv-bench --only landscape`), a needle no optimiser finds.

use std::path::Path;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::histogram::{load_rgb, ImageError};
use tgv_metrology::io_util::write_atomically;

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
