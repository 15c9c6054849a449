//! 768-bin RGB histograms of images and the KL divergence between them, as
//! docs/interpretations.md fixes them: 8-bit sRGB RGB, 256 bins per channel, P = counts /
//! (3 · pixels); KL(Q‖P) = Σ Q ln(Q / (P + 1e-8)) over bins with Q > 0.

use std::path::{Path, PathBuf};

pub const BINS: usize = 768;
pub const EPSILON: f64 = 1e-8;

#[derive(Debug, thiserror::Error)]
#[error("{}: {message}", path.display())]
pub struct ImageError {
    pub path: PathBuf,
    pub message: String,
}

/// Normalised histogram: R bins 0..256, then G, then B; sums to 1.
#[derive(Debug, Clone, PartialEq)]
pub struct Histogram(pub Vec<f64>);

impl Histogram {
    /// Of an 8-bit RGB image.
    pub fn of_rgb(image: &image::RgbImage) -> Self {
        Self::of_pixels(image.pixels())
    }

    /// Of some pixels (a region of an image); all zeros when there are none.
    pub fn of_pixels<'a>(pixels: impl Iterator<Item = &'a image::Rgb<u8>>) -> Self {
        let mut counts = vec![0u64; BINS];
        let mut n = 0u64;
        for p in pixels {
            counts[p[0] as usize] += 1;
            counts[256 + p[1] as usize] += 1;
            counts[512 + p[2] as usize] += 1;
            n += 1;
        }
        let total = (3 * n).max(1) as f64;
        Self(counts.into_iter().map(|c| c as f64 / total).collect())
    }

    /// Of an image file (PNG, JPEG or TIFF, any size, any bit depth or
    /// colour type): converted to 8-bit RGB first, alpha dropped.
    pub fn of_file(path: &Path) -> Result<Self, ImageError> {
        Ok(Self::of_rgb(&load_rgb(path)?))
    }

    /// KL(self ‖ p) with self the target Q and `p` the render P.
    pub fn kl_from(&self, p: &Histogram) -> f64 {
        self.0.iter().zip(&p.0).filter(|(q, _)| **q > 0.0).map(|(q, p)| q * (q / (p + EPSILON)).ln()).sum()
    }

    /// Mean 8-bit value of each channel.
    pub fn channel_means(&self) -> [f64; 3] {
        std::array::from_fn(|c| (0..256).map(|i| i as f64 * self.0[256 * c + i]).sum::<f64>() * 3.0)
    }
}

/// Loads any supported image as 8-bit RGB; refuses empty images.
pub fn load_rgb(path: &Path) -> Result<image::RgbImage, ImageError> {
    let err = |message: String| ImageError { path: path.to_owned(), message };
    if std::fs::metadata(path).map_err(|e| err(e.to_string()))?.len() == 0 {
        return Err(err("the file is empty".into()));
    }
    let reader = image::ImageReader::open(path).map_err(|e| err(e.to_string()))?;
    let reader = reader.with_guessed_format().map_err(|e| err(e.to_string()))?;
    if reader.format().is_none() {
        return Err(err("not an image this tool reads (PNG, JPEG, TIFF)".into()));
    }
    let image = reader.decode().map_err(|e| err(format!("cannot decode: {e}")))?;
    if image.width() == 0 || image.height() == 0 {
        return Err(err("the image has no pixels".into()));
    }
    Ok(image.to_rgb8())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_sums_to_one_and_kl_is_zero_for_itself() {
        let img = image::RgbImage::from_fn(8, 4, |x, y| image::Rgb([x as u8 * 30, y as u8 * 60, 7]));
        let h = Histogram::of_rgb(&img);
        assert_eq!(h.0.len(), 768);
        assert!((h.0.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert!(h.kl_from(&h).abs() < 1e-6);
        let other = Histogram::of_rgb(&image::RgbImage::from_pixel(8, 4, image::Rgb([0, 0, 0])));
        assert!(h.kl_from(&other) > 1.0);
        assert!((h.channel_means()[2] - 7.0).abs() < 1e-12);
    }

    #[test]
    fn kl_follows_the_formula_with_epsilon() {
        let mut q = vec![0.0; 768];
        let mut p = vec![0.0; 768];
        q[0] = 0.5;
        q[1] = 0.5;
        p[0] = 1.0;
        let expect = 0.5 * (0.5f64 / (1.0 + EPSILON)).ln() + 0.5 * (0.5f64 / EPSILON).ln();
        assert!((Histogram(q).kl_from(&Histogram(p)) - expect).abs() < 1e-9);
    }
}
