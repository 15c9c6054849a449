//! What the alignment minimises: a distance between a render and the target
//! micrograph, 0 when they agree. The paper's is the KL between 768-bin RGB
//! histograms (`histogram`); it throws every spatial cue away, so the twin's
//! parameters can be wrong at a low KL. The others keep some: `regions`
//! compares the glass and the holes apart (by the hole mask, which depends on
//! the geometry only), `blocks` compares a 16 × 12 grid of mean colours,
//! `combined` adds the two, and `vias` compares the mean via (the 48 vias'
//! cells stacked, [`super::mean_via`]) pixel by pixel. `tgv-twin sensitivity` measures what each one
//! identifies.
//!
//! Every distance D has a "whitened" feature vector φ with
//! D(render) ≈ ½‖φ(render) − φ(target)‖² near the target, which the
//! sensitivity analysis differentiates (the Gauss–Newton form of D's Hessian).

use std::fmt;
use std::str::FromStr;

use std::path::{Path, PathBuf};

use image::{GrayImage, RgbImage};

use super::mean_via::{MeanVia, MeanViaError, GRID};
use tgv_render::{load_rgb, Histogram, RenderJob, Rendered, Renderer, TwinError};

/// The choice of distance (`--reward`; the reward is its negative).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Reward {
    /// The paper's: KL(target ‖ render) of the 768-bin RGB histograms.
    #[default]
    Histogram,
    /// ½ (KL of the glass's histograms + KL of the holes' histograms).
    Regions,
    /// Squared differences of a 16 × 12 grid of mean colours, in units of
    /// [`BLOCK_LEVELS`] 8-bit levels, halved and averaged.
    Blocks,
    /// `regions` + `blocks`.
    Combined,
    /// Squared differences of the mean via ([`MeanVia`]: the vias' cells of
    /// the array stacked at their centres from the hole mask, in linear
    /// light), in units of [`BLOCK_LEVELS`] / √vias 8-bit levels (the read
    /// noise of a mean of that many pixels), halved and averaged.
    Vias,
}

impl Reward {
    pub const ALL: [Reward; 5] =
        [Reward::Histogram, Reward::Regions, Reward::Blocks, Reward::Combined, Reward::Vias];

    pub fn name(self) -> &'static str {
        match self {
            Reward::Histogram => "histogram",
            Reward::Regions => "regions",
            Reward::Blocks => "blocks",
            Reward::Combined => "combined",
            Reward::Vias => "vias",
        }
    }

    /// What its distance is called in reports: "KL" for the paper's histogram.
    pub fn distance_name(self) -> String {
        match self {
            Reward::Histogram => "KL".into(),
            r => format!("{r} distance"),
        }
    }

    /// Whether it needs the hole mask.
    pub fn needs_mask(self) -> bool {
        matches!(self, Reward::Regions | Reward::Combined | Reward::Vias)
    }

    /// Whether it compares pixels by position (the target is resized to the render).
    pub fn is_spatial(self) -> bool {
        self != Reward::Histogram
    }
}

impl Reward {
    /// The length of the observation [`Objective::observation`] gives.
    pub fn observation_dim(self) -> usize {
        let bins = tgv_render::histogram::BINS;
        let blocks = 3 * (BLOCKS_X * BLOCKS_Y) as usize;
        let region_bins = bins / REGION_BIN_LEVELS;
        match self {
            Reward::Histogram => bins,
            Reward::Regions => 2 * region_bins,
            Reward::Blocks => blocks,
            Reward::Combined => 2 * region_bins + blocks,
            Reward::Vias => 3 * GRID * GRID,
        }
    }
}

impl fmt::Display for Reward {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Reward {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL.into_iter().find(|r| r.name() == s).ok_or_else(|| {
            let known: Vec<&str> = Self::ALL.iter().map(|r| r.name()).collect();
            format!("unknown reward {s:?}: one of {}", known.join(", "))
        })
    }
}

/// The mean-colour grid of `blocks`: 16 × 12 blocks, the shipped scenes' 4:3.
pub const BLOCKS_X: u32 = 16;
pub const BLOCKS_Y: u32 = 12;
/// A block's colour difference counts in units of this many 8-bit levels
/// (the shipped camera's read noise), so that `blocks` is of the same order
/// as the KL: a histogram peak of width σ shifted by σ gives KL ≈ ½.
pub const BLOCK_LEVELS: f64 = 4.0;
/// Width of a region histogram's bins in 8-bit levels (twice the shipped
/// camera noise): 32 bins per channel.
pub const REGION_BIN_LEVELS: usize = 8;
/// Largest relative difference of aspect ratio between target and render
/// that a spatial reward accepts (it resizes the target to the render).
const ASPECT_TOLERANCE: f64 = 0.02;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum ObjectiveError {
    #[error(
        "the hole mask is {mask:?} pixels but the render is {render:?}: render the mask at the render's size"
    )]
    MaskSize { mask: (u32, u32), render: (u32, u32) },
    #[error("reward {0} needs a hole mask")]
    NoMask(Reward),
    #[error("the hole mask has no {0} pixels: it is not this scene's mask")]
    EmptyRegion(&'static str),
    #[error(
        "the target is {target:?} pixels, the render {render:?}: reward {reward} compares by position and the aspect \
         ratios differ; crop the target to the field of view or use --reward histogram"
    )]
    Aspect { target: (u32, u32), render: (u32, u32), reward: Reward },
    #[error("a render of {got:?} pixels, the objective was made for {want:?}")]
    RenderSize { got: (u32, u32), want: (u32, u32) },
    #[error("reward vias: {0}")]
    MeanVia(#[from] MeanViaError),
}

/// A distance to one target, ready to score renders of one size.
#[derive(Debug, Clone)]
pub struct Objective {
    reward: Reward,
    size: (u32, u32),
    /// White (> 127) where the stage shows through a via; spatial rewards only.
    mask: Option<GrayImage>,
    /// The vias' cells, from the mask (`vias` only).
    mean_via: Option<MeanVia>,
    /// The target as compared (resized to the render for a spatial reward).
    target_image: RgbImage,
    target: Features,
}

/// What a distance compares, of one image.
#[derive(Debug, Clone)]
struct Features {
    global: Histogram,
    /// Glass, then holes.
    regions: Option<[Histogram; 2]>,
    blocks: Option<Vec<f64>>,
    /// The mean via, sRGB / 255.
    vias: Option<Vec<f64>>,
}

fn dims<I: image::GenericImageView>(image: &I) -> (u32, u32) {
    (image.width(), image.height())
}

impl Objective {
    /// The objective for renders of `render_size`. A spatial reward resizes
    /// the target to that size (refusing another aspect ratio); `regions` and
    /// `combined` need the hole mask at that size.
    pub fn new(
        reward: Reward,
        target: &RgbImage,
        mask: Option<GrayImage>,
        render_size: (u32, u32),
    ) -> Result<Self, ObjectiveError> {
        if let Some(m) = &mask {
            if dims(m) != render_size {
                return Err(ObjectiveError::MaskSize { mask: dims(m), render: render_size });
            }
            for (white, name) in [(false, "glass"), (true, "hole")] {
                if !m.pixels().any(|p| (p[0] > 127) == white) {
                    return Err(ObjectiveError::EmptyRegion(name));
                }
            }
        }
        let mask = if reward.needs_mask() { Some(mask.ok_or(ObjectiveError::NoMask(reward))?) } else { None };
        let mean_via = match (&mask, reward) {
            (Some(m), Reward::Vias) => Some(MeanVia::from_mask(m)?),
            _ => None,
        };
        let mut objective = Self {
            reward,
            size: render_size,
            mask,
            mean_via,
            target_image: RgbImage::new(0, 0),
            target: Features::empty(),
        };
        objective.target_image = objective.as_compared(target)?;
        objective.target = objective.features_of(&objective.target_image);
        Ok(objective)
    }

    /// A target-sized image as the objective compares it: resized to the
    /// render for a spatial reward (refusing another aspect ratio).
    fn as_compared(&self, image: &RgbImage) -> Result<RgbImage, ObjectiveError> {
        if !self.reward.is_spatial() || dims(image) == self.size {
            return Ok(image.clone());
        }
        let aspect = |(w, h): (u32, u32)| w as f64 / h as f64;
        if (aspect(dims(image)) / aspect(self.size) - 1.0).abs() > ASPECT_TOLERANCE {
            return Err(ObjectiveError::Aspect {
                target: dims(image),
                render: self.size,
                reward: self.reward,
            });
        }
        let (w, h) = self.size;
        Ok(image::imageops::resize(image, w, h, image::imageops::FilterType::Triangle))
    }

    pub fn reward(&self) -> Reward {
        self.reward
    }

    /// The hole mask it compares regions by, when its reward needs one.
    pub fn mask(&self) -> Option<&GrayImage> {
        self.mask.as_ref()
    }

    /// The render size it scores.
    pub fn size(&self) -> (u32, u32) {
        self.size
    }

    fn features_of(&self, image: &RgbImage) -> Features {
        Features {
            global: Histogram::of_rgb(image),
            regions: self
                .mask
                .as_ref()
                .filter(|_| matches!(self.reward, Reward::Regions | Reward::Combined))
                .map(|m| {
                    [false, true].map(|white| {
                        coarse(&Histogram::of_pixels(
                            image
                                .pixels()
                                .zip(m.pixels())
                                .filter_map(|(p, w)| ((w[0] > 127) == white).then_some(p)),
                        ))
                    })
                }),
            blocks: matches!(self.reward, Reward::Blocks | Reward::Combined).then(|| block_means(image)),
            vias: self.mean_via.as_ref().map(|m| m.of(image)),
        }
    }

    fn check(&self, render: &RgbImage) -> Result<(), ObjectiveError> {
        if self.reward.is_spatial() && dims(render) != self.size {
            return Err(ObjectiveError::RenderSize { got: dims(render), want: self.size });
        }
        Ok(())
    }

    /// The distance of a render to the target (≥ 0; the reward is −distance).
    pub fn distance(&self, render: &RgbImage) -> Result<f64, ObjectiveError> {
        self.check(render)?;
        Ok(self.distance_between(&self.target, &self.features_of(render)))
    }

    fn distance_between(&self, t: &Features, r: &Features) -> f64 {
        let regions = || match (&t.regions, &r.regions) {
            (Some([tg, th]), Some([rg, rh])) => 0.5 * (tg.kl_from(rg) + th.kl_from(rh)),
            _ => unreachable!("regions are computed whenever the reward needs them"),
        };
        let blocks = || match (&t.blocks, &r.blocks) {
            (Some(tb), Some(rb)) => half_mean_square(tb, rb, BLOCK_LEVELS),
            _ => unreachable!("blocks are computed whenever the reward needs them"),
        };
        let vias = || match (&t.vias, &r.vias) {
            (Some(tv), Some(rv)) => half_mean_square(tv, rv, self.via_levels()),
            _ => unreachable!("the mean via is computed whenever the reward needs it"),
        };
        match self.reward {
            Reward::Histogram => t.global.kl_from(&r.global),
            Reward::Regions => regions(),
            Reward::Blocks => blocks(),
            Reward::Combined => regions() + blocks(),
            Reward::Vias => vias(),
        }
    }

    /// The observation an agent sees: the 768-bin histogram (`histogram`),
    /// the glass's and the holes' (`regions`), the grid's mean colours in
    /// 0..1 (`blocks`), both of the last (`combined`), or the mean via in 0..1 (`vias`).
    pub fn observation(&self, render: &RgbImage) -> Result<Vec<f64>, ObjectiveError> {
        self.check(render)?;
        let f = self.features_of(render);
        let mut out = Vec::with_capacity(self.observation_dim());
        if self.reward == Reward::Histogram {
            out.extend(&f.global.0);
        }
        f.regions.iter().flatten().for_each(|h| out.extend(&h.0));
        out.extend(f.blocks.iter().flatten());
        out.extend(f.vias.iter().flatten());
        Ok(out)
    }

    pub fn observation_dim(&self) -> usize {
        self.reward.observation_dim()
    }

    /// φ of the target: the point the refinement's least squares aim at.
    pub fn whitened_target(&self) -> Vec<f64> {
        self.whitened_features(&self.target)
    }

    /// φ of a render ([`Self::whitened_features`]).
    pub fn whitened(&self, render: &RgbImage) -> Result<Vec<f64>, ObjectiveError> {
        self.check(render)?;
        Ok(self.whitened_features(&self.features_of(render)))
    }

    /// φ(render) with distance ≈ ½‖φ(render) − φ(target)‖² near the target:
    /// 2√p per histogram bin (KL ≈ twice the squared Hellinger distance),
    /// √½ of that per region, and the block means and the mean via in units of their scales.
    fn whitened_features(&self, f: &Features) -> Vec<f64> {
        let hellinger =
            |h: &Histogram, weight: f64| h.0.iter().map(|p| weight * 2.0 * p.sqrt()).collect::<Vec<_>>();
        let mut out = Vec::new();
        match self.reward {
            Reward::Histogram => out.extend(hellinger(&f.global, 1.0)),
            Reward::Regions | Reward::Combined => {
                for h in f.regions.iter().flatten() {
                    out.extend(hellinger(h, 0.5f64.sqrt()));
                }
            }
            Reward::Blocks | Reward::Vias => {}
        }
        if let Some(b) = &f.blocks {
            out.extend(whitened_means(b, BLOCK_LEVELS));
        }
        if let Some(v) = &f.vias {
            out.extend(whitened_means(v, self.via_levels()));
        }
        out
    }

    /// The mean via's unit, in 8-bit levels: the camera's read noise of a
    /// mean of as many pixels as vias are averaged.
    fn via_levels(&self) -> f64 {
        let vias = self.mean_via.as_ref().expect("the mean via is made whenever the reward needs it").vias();
        BLOCK_LEVELS / (vias as f64).sqrt()
    }
}

impl ObjectiveError {
    /// This error as a renderer's, about the image file at `path`.
    pub fn at(self, path: impl Into<PathBuf>) -> TwinError {
        TwinError::Objective { path: path.into(), source: Box::new(self) }
    }
}

/// A render scored by an [`Objective`].
#[derive(Debug, Clone)]
pub struct Scored {
    pub rendered: Rendered,
    /// The objective's distance to the target (the KL for the paper's histogram).
    pub distance: f64,
    /// What an agent observes of it.
    pub observation: Vec<f64>,
}

/// Renders every job on `renderer` and scores each image against the objective's target.
pub fn score(
    renderer: &Renderer,
    objective: &Objective,
    jobs: Vec<RenderJob>,
) -> Result<Vec<Scored>, TwinError> {
    renderer
        .render(jobs)?
        .into_iter()
        .map(|rendered| {
            let image = load_rgb(&rendered.path)?;
            let distance = objective.distance(&image).map_err(|e| e.at(&rendered.path))?;
            let observation = objective.observation(&image).map_err(|e| e.at(&rendered.path))?;
            Ok(Scored { rendered, distance, observation })
        })
        .collect()
}

impl Objective {
    /// The objective of `reward` against the target image at `target`, for
    /// `renderer`'s size; the hole mask is read from `mask_file` (which must
    /// be of the render's size) or, when the reward needs one, rendered.
    pub fn for_renderer(
        renderer: &Renderer,
        reward: Reward,
        target: &Path,
        mask_file: Option<&Path>,
    ) -> Result<Self, TwinError> {
        let image = load_rgb(target)?;
        let mask = match mask_file {
            Some(path) => Some(image::DynamicImage::ImageRgb8(load_rgb(path)?).to_luma8()),
            None if reward.needs_mask() => Some(renderer.hole_mask()?),
            None => None,
        };
        Objective::new(reward, &image, mask, renderer.size()).map_err(|source| {
            let about_mask = matches!(
                source,
                ObjectiveError::MaskSize { .. } | ObjectiveError::EmptyRegion(_) | ObjectiveError::MeanVia(_)
            );
            match mask_file {
                Some(m) if about_mask => source.at(m),
                _ => source.at(target),
            }
        })
    }
}

/// ½ the mean squared difference of two vectors of means (0..1), in units of `levels` 8-bit levels.
fn half_mean_square(t: &[f64], r: &[f64], levels: f64) -> f64 {
    let scale = 255.0 / levels;
    0.5 * t.iter().zip(r).map(|(a, b)| ((a - b) * scale).powi(2)).sum::<f64>() / t.len() as f64
}

/// Means (0..1) whitened for [`half_mean_square`]: in units of `levels`, over √length.
fn whitened_means(v: &[f64], levels: f64) -> impl Iterator<Item = f64> + '_ {
    let scale = 255.0 / levels / (v.len() as f64).sqrt();
    v.iter().map(move |x| x * scale)
}

impl Features {
    fn empty() -> Self {
        Self { global: Histogram(Vec::new()), regions: None, blocks: None, vias: None }
    }
}

/// A region's histogram in bins of [`REGION_BIN_LEVELS`] levels: the holes
/// are a few hundred pixels at the training sizes, too few to fill 256 bins
/// per channel, and an empty bin where the target has counts costs ln(1/ε).
fn coarse(h: &Histogram) -> Histogram {
    Histogram(h.0.chunks(REGION_BIN_LEVELS).map(|c| c.iter().sum()).collect())
}

/// Mean R, G, B (0..1) of each block of the 16 × 12 grid, row by row.
/// The 16 × 12 grid's mean colours (0..1), block by block, R, G, B.
pub fn block_means(image: &RgbImage) -> Vec<f64> {
    let (w, h) = dims(image);
    let n = (BLOCKS_X * BLOCKS_Y) as usize;
    let mut sums = vec![[0.0f64; 3]; n];
    let mut counts = vec![0u32; n];
    for (x, y, p) in image.enumerate_pixels() {
        let k = ((y * BLOCKS_Y / h) * BLOCKS_X + x * BLOCKS_X / w) as usize;
        counts[k] += 1;
        for c in 0..3 {
            sums[k][c] += p[c] as f64;
        }
    }
    sums.iter()
        .zip(&counts)
        .flat_map(|(s, &n)| s.map(|v| if n == 0 { 0.0 } else { v / (255.0 * n as f64) }))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 64 × 48 "array": dark holes on a grid in lighter glass, its mask;
    /// with camera noise of `sigma` levels, so that histograms are smooth.
    fn scene(glass: u8, hole: u8, shift: u32, sigma: f64) -> (RgbImage, GrayImage) {
        let is_hole = |x: u32, y: u32| (x + shift) % 8 < 4 && y % 8 < 4;
        let mut image =
            RgbImage::from_fn(64, 48, |x, y| image::Rgb([if is_hole(x, y) { hole } else { glass }; 3]));
        tgv_render::sensor::add_read_noise(&mut image, sigma, 1);
        let mask = GrayImage::from_fn(64, 48, |x, y| image::Luma([if is_hole(x, y) { 255 } else { 0 }]));
        (image, mask)
    }

    #[test]
    fn every_reward_is_zero_at_the_target_and_grows_away_from_it() {
        let (target, mask) = scene(150, 40, 0, 6.0);
        for reward in Reward::ALL {
            let o = Objective::new(reward, &target, Some(mask.clone()), (64, 48)).unwrap();
            // The KL's ε leaves −768 · 1e-8 at most.
            assert!(o.distance(&target).unwrap().abs() < 1e-5, "{reward}");
            let d: Vec<f64> = [2u8, 6, 14]
                .iter()
                .map(|&k| o.distance(&scene(150 + k, 40 + k, 0, 6.0).0).unwrap())
                .collect();
            assert!(d[0] > 0.0 && d[0] < d[1] && d[1] < d[2], "{reward}: {d:?}");
            assert_eq!(o.observation(&target).unwrap().len(), o.observation_dim(), "{reward}");
        }
    }

    #[test]
    fn the_whitened_features_give_the_distance_to_second_order() {
        let (target, mask) = scene(150, 40, 0, 8.0);
        let near = scene(151, 41, 0, 8.0).0;
        for reward in Reward::ALL {
            let o = Objective::new(reward, &target, Some(mask.clone()), (64, 48)).unwrap();
            let (a, b) = (o.whitened(&target).unwrap(), o.whitened(&near).unwrap());
            let half_sq: f64 = 0.5 * a.iter().zip(&b).map(|(x, y)| (x - y).powi(2)).sum::<f64>();
            let d = o.distance(&near).unwrap();
            assert!((half_sq / d - 1.0).abs() < 0.3, "{reward}: ½‖Δφ‖² {half_sq} against D {d}");
        }
    }

    #[test]
    fn spatial_rewards_see_what_the_histogram_cannot() {
        // The same pixels, the holes moved: the same histogram.
        let (target, mask) = scene(150, 40, 0, 0.0);
        let moved = scene(150, 40, 4, 0.0).0;
        let histogram = Objective::new(Reward::Histogram, &target, None, (64, 48)).unwrap();
        assert!(histogram.distance(&moved).unwrap() < 1e-9);
        let regions = Objective::new(Reward::Regions, &target, Some(mask), (64, 48)).unwrap();
        assert!(regions.distance(&moved).unwrap() > 1.0);
    }

    #[test]
    fn bad_masks_targets_and_names_are_refused() {
        let (target, mask) = scene(150, 40, 0, 6.0);
        let small = GrayImage::new(32, 24);
        assert!(matches!(
            Objective::new(Reward::Regions, &target, Some(small), (64, 48)),
            Err(ObjectiveError::MaskSize { .. })
        ));
        assert_eq!(
            Objective::new(Reward::Combined, &target, None, (64, 48)).unwrap_err(),
            ObjectiveError::NoMask(Reward::Combined)
        );
        assert_eq!(
            Objective::new(Reward::Regions, &target, Some(GrayImage::new(64, 48)), (64, 48)).unwrap_err(),
            ObjectiveError::EmptyRegion("hole")
        );
        let wide = RgbImage::new(100, 40);
        assert!(matches!(
            Objective::new(Reward::Blocks, &wide, None, (64, 48)),
            Err(ObjectiveError::Aspect { .. })
        ));
        // The histogram takes a target of any size; a spatial reward a resized one.
        assert!(Objective::new(Reward::Histogram, &wide, None, (64, 48)).is_ok());
        let big = image::imageops::resize(&target, 128, 96, image::imageops::FilterType::Triangle);
        let o = Objective::new(Reward::Regions, &big, Some(mask), (64, 48)).unwrap();
        assert!(o.distance(&target).unwrap() < o.distance(&scene(160, 50, 0, 6.0).0).unwrap());
        assert!(matches!(o.distance(&big), Err(ObjectiveError::RenderSize { .. })));
        assert!("hist".parse::<Reward>().unwrap_err().contains("histogram, regions, blocks, combined, vias"));
    }
}
