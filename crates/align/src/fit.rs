//! Whether the twin explains a micrograph at all. A search always returns a
//! best; this says when that best is only the nearest of scenes that all
//! look unlike the micrograph (another field of view, another pitch, an
//! image without the array).
//!
//! It compares the 16 × 12 grid of mean colours of `blocks`, not the
//! histograms: a block's mean is the same at any noise, so a micrograph
//! noisier or cleaner than the renders (a real camera, other samples) does
//! not read as a misfit, as it does in the KL (the truth itself at 4
//! samples scores 2–12 × a search's best against a 32-sample micrograph).

use image::RgbImage;
use serde::Serialize;

use crate::objective::block_means;

/// How much of the micrograph's structure the best render explains.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Fit {
    /// The share of the micrograph's structure the best reproduces, over
    /// the block means and beyond the noise: 1 − (misfit² − floor²) /
    /// (structure² − floor² / 2), the floor being what two renders of one
    /// scene differ by (2σ² of a block's mean: a perfect fit's misfit where
    /// the micrograph is as noisy as the renders). 1 where the best reproduces
    /// every block, 0 where it does no better than one grey, below 0 where its
    /// blocks lie elsewhere; −∞ (null in JSON) where the micrograph has no
    /// structure above the noise.
    pub explained: f64,
    /// RMS of the block means' differences, micrograph against best, in 8-bit levels.
    pub misfit_levels: f64,
    /// The same between two renders of the best at different seeds: the noise floor.
    pub floor_levels: f64,
    /// The micrograph's own spread of block means about their mean, in 8-bit levels.
    pub structure_levels: f64,
    /// Whether `explained` is at least [`Fit::EXPLAINS`] and the micrograph
    /// has structure above the floor.
    pub explains: bool,
}

impl Fit {
    /// Below this share of its structure explained, the twin does not explain
    /// the micrograph (measured in docs/commands.md, `align`: 0.82–0.98 where
    /// the micrograph is a render of the scene, below 0 for a scene of the
    /// wrong pitch or an image without the array).
    pub const EXPLAINS: f64 = 0.5;
    /// A micrograph whose block means spread less than this many floors
    /// has no structure at the scale of the array for a fit to explain.
    const STRUCTURE_FLOORS: f64 = 2.0;

    /// The fit of `best` (and `other_seed`, the same parameters at another
    /// seed) to `micrograph`; None where their aspect ratios differ, so
    /// that the blocks do not cover the same field.
    pub fn of(micrograph: &RgbImage, best: &RgbImage, other_seed: &RgbImage) -> Option<Self> {
        let aspect = |i: &RgbImage| i.width() as f64 / i.height() as f64;
        if (aspect(micrograph) / aspect(best) - 1.0).abs() > 0.01 {
            return None;
        }
        let (t, b, o) = (block_means(micrograph), block_means(best), block_means(other_seed));
        let rms = |a: &[f64], c: &[f64]| {
            255.0 * (a.iter().zip(c).map(|(x, y)| (x - y).powi(2)).sum::<f64>() / a.len() as f64).sqrt()
        };
        let mean = t.iter().sum::<f64>() / t.len() as f64;
        let (misfit, floor) = (rms(&t, &b), rms(&b, &o));
        let structure = rms(&t, &vec![mean; t.len()]);
        let beyond_noise = (misfit.powi(2) - floor.powi(2)).max(0.0);
        let signal = structure.powi(2) - floor.powi(2) / 2.0;
        // No structure above the noise: nothing to explain (null in JSON).
        let explained = if signal > 0.0 { 1.0 - beyond_noise / signal } else { f64::NEG_INFINITY };
        let explains = explained >= Self::EXPLAINS && structure >= Self::STRUCTURE_FLOORS * floor;
        Some(Self {
            explained,
            misfit_levels: misfit,
            floor_levels: floor,
            structure_levels: structure,
            explains,
        })
    }

    /// The share explained as a percentage, "none" at or below 0.
    pub fn share(&self) -> String {
        match self.explained > 0.0 {
            true => format!("{:.0} %", 100.0 * self.explained),
            false => "none".to_owned(),
        }
    }

    /// One line, and a warning where the twin does not explain the micrograph.
    pub fn describe(&self) -> String {
        let share = self.share();
        let line = format!(
            "fit: the best render explains {share} of the micrograph's structure (its 16 × 12 block means: \
             {:.1} levels RMS off, {:.1} between two renders of the best, the micrograph's own spread {:.1})",
            self.misfit_levels, self.floor_levels, self.structure_levels
        );
        if self.explains {
            return line;
        }
        let why = if self.structure_levels < Self::STRUCTURE_FLOORS * self.floor_levels {
            "the micrograph shows no structure at the scale of the array's cells".to_owned()
        } else {
            format!("under {:.0} % of its structure explained", 100.0 * Self::EXPLAINS)
        };
        format!(
            "{line}\nWARNING: the twin does not explain this micrograph ({why}): the parameters are those of \
             the nearest scene searched, not a measurement. Check that it shows the scene's field of view \
             (the array, its pitch and via) at its exposure"
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Dark holes on a grid in lighter glass, with a pixel's noise from `seed`.
    fn array(pitch: u32, seed: u32) -> RgbImage {
        RgbImage::from_fn(128, 96, |x, y| {
            let hole = x % pitch < pitch / 2 && y % pitch < pitch / 2;
            let noise = ((x * 7919 + y * 104_729 + seed * 15_485_863) % 9) as u8;
            let v = if hole { 60 } else { 150 } + noise;
            image::Rgb([v, v, v])
        })
    }

    #[test]
    fn a_render_of_the_same_array_explains_it_and_another_pitch_or_a_grey_image_does_not() {
        let micrograph = array(32, 0);
        let same = Fit::of(&micrograph, &array(32, 1), &array(32, 2)).unwrap();
        assert!(same.explains && same.explained > 0.95, "{same:?}");
        let other_pitch = Fit::of(&micrograph, &array(24, 1), &array(24, 2)).unwrap();
        assert!(!other_pitch.explains && other_pitch.explained < 0.5, "{other_pitch:?}");
        assert!(other_pitch.describe().contains("WARNING"));
        let grey = RgbImage::from_pixel(128, 96, image::Rgb([128, 128, 128]));
        let flat = Fit::of(&grey, &array(32, 1), &array(32, 2)).unwrap();
        assert!(!flat.explains, "{flat:?}");
        assert!(flat.describe().contains("no structure"), "{}", flat.describe());
    }

    #[test]
    fn another_aspect_ratio_is_not_judged() {
        let square = RgbImage::from_pixel(96, 96, image::Rgb([128, 128, 128]));
        assert!(Fit::of(&square, &array(32, 1), &array(32, 2)).is_none());
    }
}
