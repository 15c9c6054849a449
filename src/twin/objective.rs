//! What the alignment minimises: a distance between a render and the target
//! micrograph, 0 when they agree. The paper's is the KL between 768-bin RGB
//! histograms (`histogram`); it throws every spatial cue away, so the twin's
//! parameters can be wrong at a low KL. The others keep some: `regions`
//! compares the glass and the holes apart (by the hole mask, which depends on
//! the geometry only), `blocks` compares a 16 × 12 grid of mean colours,
//! `combined` adds the two, and `vias` compares the mean via (the 48 vias'
//! cells stacked, [`super::mean_via`]) pixel by pixel. `tgv-twin sensitivity` measures what each one
//! identifies; BENCHMARKS records the choice. Given a second exposure of
//! the target, an objective also matches the renders' noise to the
//! target's ([`NoiseMatch`]).
//!
//! Every distance D has a "whitened" feature vector φ with
//! D(render) ≈ ½‖φ(render) − φ(target)‖² near the target, which the
//! sensitivity analysis differentiates (the Gauss–Newton form of D's Hessian).

use std::fmt;
use std::str::FromStr;

use image::{GrayImage, RgbImage};

use super::histogram::Histogram;
use super::mean_via::{exposed, fit_exposure, ExposureFit, MeanVia, MeanViaError, GRID};
use super::noise::{
    noise_curve, noise_curve_of_one, Blur, NoiseCurve, NoiseLevels, NoiseMatch, NOISE_REFERENCE_MARGIN,
};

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
    /// `vias` at the exposure that fits best ([`super::mean_via::fit_exposure`]):
    /// the shading of the mean via, not its brightness. A search on it takes
    /// the exposure up into the light's strengths ([`SceneSpec::exposed`]);
    /// it is refined on `vias`.
    ///
    /// [`SceneSpec::exposed`]: super::SceneSpec::exposed
    ViasExposure,
}

impl Reward {
    pub const ALL: [Reward; 6] = [
        Reward::Histogram,
        Reward::Regions,
        Reward::Blocks,
        Reward::Combined,
        Reward::Vias,
        Reward::ViasExposure,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Reward::Histogram => "histogram",
            Reward::Regions => "regions",
            Reward::Blocks => "blocks",
            Reward::Combined => "combined",
            Reward::Vias => "vias",
            Reward::ViasExposure => "vias-exposure",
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
        matches!(self, Reward::Regions | Reward::Combined | Reward::Vias | Reward::ViasExposure)
    }

    /// Whether it leaves the exposure free, so that a search on it must
    /// take the fitted exposure up into the light's strengths.
    pub fn fits_exposure(self) -> bool {
        self == Reward::ViasExposure
    }

    /// The reward a refinement of its search minimises: the absolute one,
    /// once the search has set the exposure.
    pub fn refined_on(self) -> Reward {
        match self {
            Reward::ViasExposure => Reward::Vias,
            r => r,
        }
    }

    /// Whether it compares histograms, whose width the renders' noise sets,
    /// so that matching the noise changes it (means do not carry the noise).
    pub fn compares_histograms(self) -> bool {
        matches!(self, Reward::Histogram | Reward::Regions | Reward::Combined)
    }

    /// Whether it compares pixels by position (the target is resized to the render).
    pub fn is_spatial(self) -> bool {
        self != Reward::Histogram
    }
}

impl Reward {
    /// The length of the observation [`Objective::observation`] gives.
    pub fn observation_dim(self) -> usize {
        let bins = super::histogram::BINS;
        let blocks = 3 * (BLOCKS_X * BLOCKS_Y) as usize;
        let region_bins = bins / REGION_BIN_LEVELS;
        match self {
            Reward::Histogram => bins,
            Reward::Regions => 2 * region_bins,
            Reward::Blocks => blocks,
            Reward::Combined => 2 * region_bins + blocks,
            Reward::Vias | Reward::ViasExposure => 3 * GRID * GRID,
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
    #[error("the second exposure is {got:?} pixels, the target {want:?}: it must be another image of the same field")]
    SecondExposure { got: (u32, u32), want: (u32, u32) },
    #[error(
        "the target's noise cannot be measured from the target alone (no pixel off an edge): \
         give a second exposure instead"
    )]
    NoiseFromTarget,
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
    /// The target as compared (resized to the render for a spatial reward),
    /// and its size as given.
    target_image: RgbImage,
    given_size: (u32, u32),
    target: Features,
    /// Once matched ([`Self::match_noise`]): the noises, and the target's
    /// features at the reference noise.
    matched: Option<(NoiseMatch, Features)>,
}

/// Where the target's noise is measured from, to match the renders' to it.
#[derive(Debug, Clone)]
pub enum TargetNoise {
    /// Another exposure of the target's field at its size, nothing moved:
    /// the two images' differences are the noise.
    SecondExposure(RgbImage),
    /// The target alone ([`noise_curve_of_one`]): off the rims only, so the
    /// levels found only on rims are held from their neighbours'.
    FromTarget,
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
            (Some(m), Reward::Vias | Reward::ViasExposure) => Some(MeanVia::from_mask(m)?),
            _ => None,
        };
        let mut objective = Self {
            reward,
            size: render_size,
            mask,
            mean_via,
            target_image: RgbImage::new(0, 0),
            given_size: dims(target),
            target: Features::empty(),
            matched: None,
        };
        objective.target_image = objective.as_compared(target)?;
        objective.target = objective.features_of(&objective.target_image, &Blur::none());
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

    /// The noise of each of two images of one field, of the size the
    /// objective compares (two renders, or the target and a second exposure
    /// resized as the target is), per region where there is a mask.
    pub fn noise_levels(&self, a: &RgbImage, b: &RgbImage) -> Result<NoiseLevels, ObjectiveError> {
        if dims(a) != dims(b) {
            return Err(ObjectiveError::SecondExposure { got: dims(b), want: dims(a) });
        }
        Ok(self.levels_by_region(dims(a), |keep| noise_curve(a, b, keep)))
    }

    /// The noise of one image from itself, of the size the objective
    /// compares, per region where there is a mask ([`noise_curve_of_one`]);
    /// a region with no pixel off an edge takes the whole image's.
    pub fn noise_levels_of_one(&self, image: &RgbImage) -> Result<NoiseLevels, ObjectiveError> {
        let NoiseLevels { whole, glass, holes } =
            self.levels_by_region(dims(image), |keep| noise_curve_of_one(image, keep));
        if whole.mean.is_nan() {
            return Err(ObjectiveError::NoiseFromTarget);
        }
        let or_whole = |c: NoiseCurve| if c.mean.is_nan() { whole.clone() } else { c };
        Ok(NoiseLevels { glass: or_whole(glass), holes: or_whole(holes), whole })
    }

    /// `curve` over all the pixels, the glass and the holes (the whole
    /// image's again without a mask of `size`).
    fn levels_by_region(
        &self,
        size: (u32, u32),
        curve: impl Fn(&dyn Fn(u32, u32) -> bool) -> NoiseCurve,
    ) -> NoiseLevels {
        let whole = curve(&|_, _| true);
        let Some(mask) = self.mask.as_ref().filter(|m| dims(*m) == size) else {
            return NoiseLevels { glass: whole.clone(), holes: whole.clone(), whole };
        };
        let region = |white: bool| curve(&|x, y| (mask.get_pixel(x, y)[0] > 127) == white);
        NoiseLevels { whole, glass: region(false), holes: region(true) }
    }

    /// The mean of two renders of one point made with other seeds and half
    /// the samples each (as costly as one render, less the start-up), and
    /// the mean's own noise, per region and level.
    pub fn pair_noise(&self, a: &RgbImage, b: &RgbImage) -> Result<(RgbImage, NoiseLevels), ObjectiveError> {
        self.check(a)?;
        self.check(b)?;
        let noise = self.noise_levels(a, b)?.scaled(std::f64::consts::FRAC_1_SQRT_2);
        // Half-level means rounded up and down alternately, so as not to brighten by ¼ level.
        let mean = RgbImage::from_fn(a.width(), a.height(), |x, y| {
            let (p, q) = (a.get_pixel(x, y), b.get_pixel(x, y));
            image::Rgb(std::array::from_fn(|c| ((p[c] as u32 + q[c] as u32 + (x + y) % 2) / 2) as u8))
        });
        Ok((mean, noise))
    }

    /// Matches the noise from now on ([`Self::distance_of_pair`]): measures
    /// the target's ([`TargetNoise`]) and sets the reference every comparison
    /// is made at from it and `renders`, the noise of a render where the
    /// search starts.
    pub fn match_noise(
        &mut self,
        target: &TargetNoise,
        renders: &NoiseLevels,
    ) -> Result<&NoiseMatch, ObjectiveError> {
        let target = match target {
            TargetNoise::SecondExposure(second) => {
                if dims(second) != self.given_size {
                    return Err(ObjectiveError::SecondExposure { got: dims(second), want: self.given_size });
                }
                self.noise_levels(&self.target_image, &self.as_compared(second)?)?
            }
            TargetNoise::FromTarget => self.noise_levels_of_one(&self.target_image)?,
        };
        let reference = target.above(renders, NOISE_REFERENCE_MARGIN);
        let features = self.features_of(&self.target_image, &Blur::between(&target, &reference));
        let noise = NoiseMatch { renders: renders.clone(), target, reference };
        Ok(&self.matched.insert((noise, features)).0)
    }

    /// The noises once matched ([`Self::match_noise`]).
    pub fn noise_match(&self) -> Option<&NoiseMatch> {
        self.matched.as_ref().map(|m| &m.0)
    }

    /// Whether [`Self::match_noise`] set the noise to match.
    pub fn is_noise_matched(&self) -> bool {
        self.matched.is_some()
    }

    /// The distance of a pair of renders ([`Self::pair_noise`]) to the
    /// target: with the noise matched, the target's histograms and the
    /// mean's are each blurred up to the reference noise, so that neither a
    /// wrong scene nor its noise can stand in for the other; unmatched, the
    /// mean's distance. Also gives the mean, and its noise with the target's.
    pub fn distance_of_pair(
        &self,
        a: &RgbImage,
        b: &RgbImage,
    ) -> Result<(f64, RgbImage, Option<NoiseMatch>), ObjectiveError> {
        let (mean, own) = self.pair_noise(a, b)?;
        let Some((noise, target)) = &self.matched else {
            return Ok((
                self.distance_between(&self.target, &self.features_of(&mean, &Blur::none())),
                mean,
                None,
            ));
        };
        let r = self.features_of(&mean, &Blur::between(&own, &noise.reference));
        let noise = NoiseMatch { renders: own, ..noise.clone() };
        Ok((self.distance_between(target, &r), mean, Some(noise)))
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

    fn features_of(&self, image: &RgbImage, blur: &Blur) -> Features {
        Features {
            global: Histogram::of_rgb(image).blurred_by(|l| blur.whole[l]),
            regions: self
                .mask
                .as_ref()
                .filter(|_| matches!(self.reward, Reward::Regions | Reward::Combined))
                .map(|m| {
                    [(false, &blur.glass), (true, &blur.holes)].map(|(white, sigma)| {
                        coarse(
                            &Histogram::of_pixels(
                                image
                                    .pixels()
                                    .zip(m.pixels())
                                    .filter_map(|(p, w)| ((w[0] > 127) == white).then_some(p)),
                            )
                            .blurred_by(|l| sigma[l]),
                        )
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
        Ok(self.distance_between(&self.target, &self.features_of(render, &Blur::none())))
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
        let via_pair = || match (&t.vias, &r.vias) {
            (Some(tv), Some(rv)) => (tv, rv),
            _ => unreachable!("the mean via is computed whenever the reward needs it"),
        };
        let vias = || {
            let (tv, rv) = via_pair();
            half_mean_square(tv, rv, self.via_levels())
        };
        match self.reward {
            Reward::Histogram => t.global.kl_from(&r.global),
            Reward::Regions => regions(),
            Reward::Blocks => blocks(),
            Reward::Combined => regions() + blocks(),
            Reward::Vias => vias(),
            Reward::ViasExposure => {
                let (tv, rv) = via_pair();
                self.exposure_fit(tv, rv).distance
            }
        }
    }

    /// The mean via `render` fitted to `target` by its exposure.
    fn exposure_fit(&self, target: &[f64], render: &[f64]) -> ExposureFit {
        let levels = self.via_levels();
        fit_exposure(target, render, |t, r| half_mean_square(t, r, levels))
    }

    /// The exposure (a factor on the render's light) that fits the render
    /// to the target best, for a reward that leaves it free; else `None`.
    pub fn exposure(&self, render: &RgbImage) -> Result<Option<f64>, ObjectiveError> {
        self.check(render)?;
        if !self.reward.fits_exposure() {
            return Ok(None);
        }
        let r = self.features_of(render, &Blur::none());
        let (Some(tv), Some(rv)) = (&self.compared_target().vias, &r.vias) else {
            unreachable!("the mean via is computed whenever the reward needs it")
        };
        Ok(Some(self.exposure_fit(tv, rv).gain))
    }

    /// The observation an agent sees: the 768-bin histogram (`histogram`),
    /// the glass's and the holes' (`regions`), the grid's mean colours in
    /// 0..1 (`blocks`), both of the last (`combined`), or the mean via in 0..1 (`vias`).
    pub fn observation(&self, render: &RgbImage) -> Result<Vec<f64>, ObjectiveError> {
        self.check(render)?;
        let f = self.features_of(render, &Blur::none());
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

    /// φ of the target as compared (at the reference noise once matched):
    /// the point the refinement's least squares aim at.
    pub fn whitened_target(&self) -> Vec<f64> {
        self.whitened_features(self.compared_target())
    }

    /// The target's features as every render is compared with them.
    fn compared_target(&self) -> &Features {
        self.matched.as_ref().map_or(&self.target, |m| &m.1)
    }

    /// What brings a render of noise `own` to the reference, once matched.
    fn blur_from(&self, own: Option<&NoiseLevels>) -> Blur {
        match (&self.matched, own) {
            (Some((noise, _)), Some(own)) => Blur::between(own, &noise.reference),
            _ => Blur::none(),
        }
    }

    /// The distance of one render whose noise is known from elsewhere (`own`:
    /// the refinement measures it once per iteration, from two seeds of its
    /// base point), at the reference noise once matched; else [`Self::distance`].
    pub fn distance_at_noise(
        &self,
        render: &RgbImage,
        own: Option<&NoiseLevels>,
    ) -> Result<f64, ObjectiveError> {
        self.check(render)?;
        Ok(self.distance_between(self.compared_target(), &self.features_of(render, &self.blur_from(own))))
    }

    /// [`Self::whitened_features`] of a render of noise `own`, at the reference noise once matched
    /// (`None`: as it is).
    pub fn whitened_at_noise(
        &self,
        render: &RgbImage,
        own: Option<&NoiseLevels>,
    ) -> Result<Vec<f64>, ObjectiveError> {
        self.check(render)?;
        Ok(self.whitened_features(&self.features_of(render, &self.blur_from(own))))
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
            Reward::Blocks | Reward::Vias | Reward::ViasExposure => {}
        }
        if let Some(b) = &f.blocks {
            out.extend(whitened_means(b, BLOCK_LEVELS));
        }
        match (&f.vias, &self.compared_target().vias) {
            // The render at its fitted exposure (the target's own is 1).
            (Some(v), Some(t)) if self.reward.fits_exposure() => {
                out.extend(whitened_means(&exposed(v, self.exposure_fit(t, v).gain), self.via_levels()))
            }
            (Some(v), _) => out.extend(whitened_means(v, self.via_levels())),
            (None, _) => {}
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
fn block_means(image: &RgbImage) -> Vec<f64> {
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
        crate::twin::sensor::add_read_noise(&mut image, sigma, 1);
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
            let (a, b) =
                (o.whitened_at_noise(&target, None).unwrap(), o.whitened_at_noise(&near, None).unwrap());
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
    fn vias_exposure_forgives_a_darker_exposure_and_says_how_much() {
        let (target, mask) = scene(150, 40, 0, 0.0);
        // The same scene at half the light, in linear light, as 8-bit sRGB.
        let half = |v: u8| {
            let l = super::super::mean_via::exposed(&[v as f64 / 255.0], 0.5)[0];
            (l * 255.0).round() as u8
        };
        let darker = RgbImage::from_fn(64, 48, |x, y| image::Rgb(target.get_pixel(x, y).0.map(half)));
        let exposure = Objective::new(Reward::ViasExposure, &target, Some(mask.clone()), (64, 48)).unwrap();
        let vias = Objective::new(Reward::Vias, &target, Some(mask.clone()), (64, 48)).unwrap();
        let (d, d_vias) = (exposure.distance(&darker).unwrap(), vias.distance(&darker).unwrap());
        // What is left is the 8-bit rounding of the darker image.
        assert!(d < 0.2 && d_vias > 100.0, "vias-exposure {d}, vias {d_vias}");
        let gain = exposure.exposure(&darker).unwrap().unwrap();
        assert!((gain - 2.0).abs() < 0.05, "gain {gain}");
        assert_eq!(vias.exposure(&darker).unwrap(), None);
        // Another shading is no exposure: darker holes alone cost as much as under vias.
        let holes = scene(150, 20, 0, 0.0).0;
        let (d, d_vias) = (exposure.distance(&holes).unwrap(), vias.distance(&holes).unwrap());
        assert!(d > 0.3 * d_vias && d_vias > 1.0, "vias-exposure {d}, vias {d_vias}");
    }

    #[test]
    fn matching_the_noise_brings_back_a_texture_that_noise_hides() {
        // The glass has a texture of ±w levels; the target is nearly clean
        // (2 levels), the renders noisy (8): unmatched, the noise stands in
        // for the texture and the best w is too small.
        let textured = |w: i32, sigma: f64, seed: u64| {
            let (mut image, mask) = scene(150, 40, 0, 0.0);
            for (x, y, p) in image.enumerate_pixels_mut() {
                if mask.get_pixel(x, y)[0] == 0 {
                    let v = 150 + ((x + 3 * y) as i32 % (2 * w + 1)) - w;
                    *p = image::Rgb([v as u8; 3]);
                }
            }
            crate::twin::sensor::add_read_noise(&mut image, sigma, seed);
            (image, mask)
        };
        let (target, mask) = textured(12, 2.0, 1);
        let mut o = Objective::new(Reward::Regions, &target, Some(mask), (64, 48)).unwrap();
        // A render is the mean of a pair with 8 √2 levels each: 8 in the mean.
        let pair = |w: i32, seed: u64| {
            (textured(w, 8.0 * 2f64.sqrt(), seed).0, textured(w, 8.0 * 2f64.sqrt(), seed + 1).0)
        };
        let distance = |o: &Objective, w: i32| {
            let (a, b) = pair(w, 3);
            o.distance_of_pair(&a, &b).unwrap()
        };
        let best_w =
            |o: &Objective| (0..=20).min_by(|&a, &b| distance(o, a).0.total_cmp(&distance(o, b).0)).unwrap();
        assert!(best_w(&o) <= 8, "unmatched: w {}", best_w(&o));
        assert!(distance(&o, 12).2.is_none());
        // The search starts at w = 4, its pair's noise sets the reference.
        let (a, b) = pair(4, 7);
        let start = o.pair_noise(&a, &b).unwrap().1;
        let matched =
            o.match_noise(&TargetNoise::SecondExposure(textured(12, 2.0, 2).0), &start).unwrap().clone();
        let (t, r) = (matched.target.glass.mean, matched.renders.glass.mean);
        assert!((t - 2.0).abs() < 0.3 && (r - 8.0).abs() < 0.5, "target {t}, start {r}");
        assert!((matched.reference.glass.mean - NOISE_REFERENCE_MARGIN * r).abs() < 1e-9);
        let (d, mean, noise) = distance(&o, 12);
        assert_eq!(noise.unwrap().target, matched.target);
        assert!((11..=13).contains(&best_w(&o)), "matched: w {}", best_w(&o));
        // The target's own scene at the renders' noise is near 0 once matched.
        assert!(d < 0.02, "{d}");
        // A far noisier render of a wrong scene does not stand in for it.
        let loud = |w| textured(w, 30.0, 11).0;
        assert!(o.distance_of_pair(&loud(0), &loud(0)).unwrap().0 > 2.0 * d, "noise must not pay");
        let (x, y) = (textured(0, 40.0, 11).0, textured(0, 40.0, 12).0);
        assert!(o.distance_of_pair(&x, &y).unwrap().0 > 5.0 * d);
        // The mean is as bright as the pair.
        let brightness = |i: &RgbImage| i.iter().map(|&v| v as f64).sum::<f64>() / i.len() as f64;
        let (a, b) = pair(12, 3);
        assert!((brightness(&mean) - 0.5 * (brightness(&a) + brightness(&b))).abs() < 0.02);
        // One render whose noise is known from elsewhere (the refinement's
        // base pair) is compared as a pair's mean is: the texture comes back,
        // and the whitened features give that distance to second order.
        let single = |w: i32, seed: u64| textured(w, 8.0, seed).0;
        let own = o.noise_levels(&single(4, 21), &single(4, 22)).unwrap();
        let at = |w: i32| o.distance_at_noise(&single(w, 5), Some(&own)).unwrap();
        let best_single = (0..=20).min_by(|&a, &b| at(a).total_cmp(&at(b))).unwrap();
        assert!((11..=13).contains(&best_single), "one render at a known noise: w {best_single}");
        let (phi, target) = (o.whitened_at_noise(&single(14, 5), Some(&own)).unwrap(), o.whitened_target());
        let half_sq: f64 = 0.5 * phi.iter().zip(&target).map(|(x, y)| (x - y).powi(2)).sum::<f64>();
        assert!((half_sq / at(14) - 1.0).abs() < 0.3, "½‖Δφ‖² {half_sq} against D {}", at(14));
        let e = o.match_noise(&TargetNoise::SecondExposure(RgbImage::new(32, 24)), &start).unwrap_err();
        assert!(matches!(e, ObjectiveError::SecondExposure { .. }), "{e}");
        // Without a second exposure, from the target alone: the sawtooth's
        // jumps read as a little more noise than its 2 levels, still below the
        // renders', which set the reference; the texture comes back as well.
        let own = o.match_noise(&TargetNoise::FromTarget, &start).unwrap().target.glass.mean;
        assert!(own > 1.5 && own < 4.0, "{own}");
        assert!((11..=13).contains(&best_w(&o)), "matched from the target alone: w {}", best_w(&o));
        // An image too small to read noise from is refused, not guessed.
        let tiny = RgbImage::new(4, 4);
        let mut o = Objective::new(Reward::Histogram, &tiny, None, (4, 4)).unwrap();
        let e = o.match_noise(&TargetNoise::FromTarget, &start).unwrap_err();
        assert!(matches!(e, ObjectiveError::NoiseFromTarget), "{e}");
    }

    /// Without a second exposure the target's noise is read from the target
    /// itself, per region, as a second exposure would give it.
    #[test]
    fn the_target_alone_gives_its_noise_per_region() {
        // Holes large enough to have pixels off their rims (the estimate reads 5 × 5 pixels).
        let is_hole = |x: u32, y: u32| x % 32 >= 8 && x % 32 < 24 && y % 24 >= 4 && y % 24 < 20;
        let clean = RgbImage::from_fn(64, 48, |x, y| image::Rgb([if is_hole(x, y) { 40 } else { 150 }; 3]));
        let mask = GrayImage::from_fn(64, 48, |x, y| image::Luma([if is_hole(x, y) { 255 } else { 0 }]));
        let exposure = |seed: u64| {
            let (mut glass, mut holes) = (clean.clone(), clean.clone());
            crate::twin::sensor::add_read_noise(&mut glass, 3.0, seed);
            crate::twin::sensor::add_read_noise(&mut holes, 6.0, seed + 9);
            RgbImage::from_fn(64, 48, |x, y| {
                *if mask.get_pixel(x, y)[0] > 127 { &holes } else { &glass }.get_pixel(x, y)
            })
        };
        let target = exposure(1);
        let mut o = Objective::new(Reward::Regions, &target, Some(mask.clone()), (64, 48)).unwrap();
        let renders = o.noise_levels(&exposure(5), &exposure(6)).unwrap();
        let two = o.match_noise(&TargetNoise::SecondExposure(exposure(2)), &renders).unwrap().target.clone();
        let one = o.match_noise(&TargetNoise::FromTarget, &renders).unwrap().target.clone();
        for (region, a, b) in [("glass", &one.glass, &two.glass), ("holes", &one.holes, &two.holes)] {
            assert!(
                (a.mean - b.mean).abs() < 0.15 * b.mean,
                "{region}: one image {}, two {}",
                a.mean,
                b.mean
            );
        }
    }

    #[test]
    fn blurring_a_histogram_is_adding_noise() {
        // Large enough that the noisy image's own sampling adds little to the KL.
        let clean = RgbImage::from_fn(320, 240, |x, _| image::Rgb([if x % 8 < 4 { 40 } else { 150 }; 3]));
        let mut noisy = clean.clone();
        crate::twin::sensor::add_read_noise(&mut noisy, 6.0, 9);
        let blurred = Histogram::of_rgb(&clean).blurred(6.0);
        assert!((blurred.0.iter().sum::<f64>() - 1.0).abs() < 1e-9);
        let kl = Histogram::of_rgb(&noisy).kl_from(&blurred);
        assert!(kl < 0.005, "{kl}");
        assert!(Histogram::of_rgb(&noisy).kl_from(&Histogram::of_rgb(&clean)) > 1.0);
        assert_eq!(Histogram::of_rgb(&clean).blurred(0.0), Histogram::of_rgb(&clean));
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
