//! How noisy an image is: one number, read from the image itself, to set a
//! scene's `render.sensor_noise` from a micrograph (`render` reports it).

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
    let median = tgv_metrology::math::median(&mut responses);
    // The response is Gaussian of 6σ, the median of its absolute value 0.6745 of that.
    median / (6.0 * 0.674_489_75)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sensor::add_read_noise;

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
}
