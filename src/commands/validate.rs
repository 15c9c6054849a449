//! `tgv-twin validate`: what aligned parameters predict in captures they
//! were not aligned in. Each capture is rendered at the parameters (with
//! what its microscope set) and scored against its micrograph beside the
//! noise floor, what a perfect twin would score: the truth rendered at
//! another seed where the micrograph is synthetic (`truth`), a second
//! exposure of the same field where it is real (`second_exposure`).

use std::fmt;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde::Serialize;

use super::twin::{mesh_or_paper_via, read_params, scene_at_size, strip_images};
use crate::align::captures::{Capture, CaptureSet};
use crate::align::search::View;
use crate::align::{Objective, Reward};
use crate::twin::{self, load_rgb, Histogram, Physical, RenderJob, Renderer, RendererOptions, Timeouts};

/// The seeds of the prediction's render and of the truth's floor render:
/// apart from each other, and from the seeds targets and searches use.
const PREDICTION_SEED: u64 = 700_001;
const FLOOR_SEED: u64 = 700_002;

#[derive(Debug, Clone)]
pub struct ValidateOptions {
    pub blender: Option<PathBuf>,
    pub backend: twin::Backend,
    /// The parameters to judge (`align`'s best_params.json).
    pub params: PathBuf,
    pub captures: PathBuf,
    pub out: PathBuf,
    /// The distance reported beside the paper's KL.
    pub reward: Reward,
    /// Render size (0×0: each scene's own) and samples (0: each scene's).
    pub resolution: (u32, u32),
    pub samples: u32,
    pub workers: usize,
    pub timeouts: Timeouts,
}

/// A distance and its floor.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct AgainstFloor {
    pub distance: f64,
    /// None where the capture gives neither a truth nor a second exposure.
    pub floor: Option<f64>,
    /// `distance / floor`: 1 is as good as the noise allows.
    pub ratio: Option<f64>,
}

impl AgainstFloor {
    fn new(distance: f64, floor: Option<f64>) -> Self {
        let ratio = floor.filter(|f| *f > 0.0).map(|f| distance / f);
        Self { distance, floor, ratio }
    }
}

#[derive(Debug, Serialize)]
pub struct CapturePrediction {
    pub name: String,
    pub micrograph: PathBuf,
    /// Where the floor comes from: "truth at another seed", "second exposure" or "none".
    pub floor_from: &'static str,
    /// The paper's KL of the 768-bin histograms.
    pub kl: AgainstFloor,
    /// The `reward`'s distance.
    pub distance: AgainstFloor,
    pub render: PathBuf,
    pub figure: PathBuf,
}

#[derive(Debug, Serialize)]
pub struct Validation {
    pub params: PathBuf,
    pub captures_file: PathBuf,
    pub reward: Reward,
    pub captures: Vec<CapturePrediction>,
    /// The largest KL ratio over the captures that have a floor.
    pub worst_kl_ratio: Option<f64>,
    pub files: Vec<PathBuf>,
}

pub fn validate(opts: &ValidateOptions) -> Result<Validation> {
    let set = CaptureSet::load(&opts.captures)?;
    let params = read_params(&opts.params, &set.spec)?;
    std::fs::create_dir_all(&opts.out).with_context(|| format!("creating {}", opts.out.display()))?;
    let blender = twin::resolve_blender(opts.blender.as_deref());
    let mut captures = Vec::new();
    for capture in &set.captures {
        captures.push(predict(opts, &blender, capture, &params)?);
    }
    let worst_kl_ratio = captures.iter().filter_map(|c| c.kl.ratio).reduce(f64::max);
    let mut files: Vec<PathBuf> =
        captures.iter().flat_map(|c| [c.render.clone(), c.figure.clone()]).collect();
    let json = opts.out.join("validate.json");
    files.push(json.clone());
    let report = Validation {
        params: opts.params.clone(),
        captures_file: opts.captures.clone(),
        reward: opts.reward,
        captures,
        worst_kl_ratio,
        files,
    };
    crate::io_util::write_json(&json, &report)?;
    Ok(report)
}

/// One capture rendered at `params` and, for its floor, at its truth.
fn predict(
    opts: &ValidateOptions,
    blender: &Path,
    capture: &Capture,
    params: &Physical,
) -> Result<CapturePrediction> {
    let stem = capture.folder();
    let dir = opts.out.join("renders").join(&stem);
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let scene = scene_at_size(&capture.scene, &dir, opts.resolution, opts.samples)?;
    let mesh = mesh_or_paper_via(capture.mesh.as_deref(), &opts.out)?;
    let renderer = Renderer::start(
        &RendererOptions::new(blender, &scene, &mesh, &dir)
            .workers(opts.workers)
            .timeouts(opts.timeouts)
            .backend(opts.backend.clone()),
    )?;
    let objective = Objective::for_renderer(&renderer, opts.reward, &capture.micrograph, None)?;
    let micrograph = Histogram::of_file(&capture.micrograph)?;
    let mut jobs =
        vec![RenderJob::new(View::params_of(&capture.set, params), "predicted.png", PREDICTION_SEED)];
    if let Some(truth) = &capture.truth {
        jobs.push(RenderJob::new(View::params_of(&capture.set, truth), "truth.png", FLOOR_SEED));
    }
    let rendered = renderer.render(jobs)?;
    renderer.shutdown();
    let images = rendered.iter().map(|r| load_rgb(&r.path)).collect::<Result<Vec<_>, _>>()?;
    let score = |image: &image::RgbImage| -> Result<(f64, f64)> {
        Ok((micrograph.kl_from(&Histogram::of_rgb(image)), objective.distance(image)?))
    };
    let (kl, distance) = score(&images[0])?;
    let (floor_from, floor) = match (&capture.truth, &capture.second_exposure) {
        (Some(_), _) => ("truth at another seed", Some(score(&images[1])?)),
        (None, Some(second)) => {
            let (w, h) = (images[0].width(), images[0].height());
            let other =
                image::imageops::resize(&load_rgb(second)?, w, h, image::imageops::FilterType::Triangle);
            let kl = micrograph.kl_from(&Histogram::of_file(second)?);
            ("second exposure", Some((kl, objective.distance(&other)?)))
        }
        (None, None) => ("none", None),
    };
    let render = opts.out.join(format!("{stem}-predicted.png"));
    std::fs::copy(&rendered[0].path, &render).with_context(|| format!("writing {}", render.display()))?;
    let figure = opts.out.join(format!("{stem}.png"));
    let shown = image::imageops::resize(
        &load_rgb(&capture.micrograph)?,
        images[0].width(),
        images[0].height(),
        image::imageops::FilterType::Triangle,
    );
    strip_images(&[vec![shown], images].concat(), &figure)?;
    Ok(CapturePrediction {
        name: capture.name.clone(),
        micrograph: capture.micrograph.clone(),
        floor_from,
        kl: AgainstFloor::new(kl, floor.map(|f| f.0)),
        distance: AgainstFloor::new(distance, floor.map(|f| f.1)),
        render,
        figure,
    })
}

impl fmt::Display for Validation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "{} in {} captures (distance / floor: 1 is as good as the noise allows)",
            self.params.display(),
            self.captures.len()
        )?;
        let d = self.reward.distance_name();
        writeln!(
            f,
            "  {:<16} {:>9} {:>9} {:>7}   {:>9} {:>9} {:>7}   floor from",
            "capture", "KL", "floor", "ratio", d, "floor", "ratio"
        )?;
        let cell = |v: Option<f64>, digits: usize| v.map_or("—".into(), |v| format!("{v:.digits$}"));
        for c in &self.captures {
            writeln!(
                f,
                "  {:<16} {:>9.5} {:>9} {:>7}   {:>9.5} {:>9} {:>7}   {}",
                c.name,
                c.kl.distance,
                cell(c.kl.floor, 5),
                cell(c.kl.ratio, 2),
                c.distance.distance,
                cell(c.distance.floor, 5),
                cell(c.distance.ratio, 2),
                c.floor_from
            )?;
        }
        write!(
            f,
            "wrote {}",
            self.files.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
        )
    }
}
