//! `tgv-twin generate`: a synthetic inspection dataset rendered around a
//! run's aligned parameters, with hole masks. Resumable: images already
//! written are kept, and image i always gets the same parameters.

use std::collections::BTreeMap;
use std::fmt;
use std::io::Write;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::io_util::{write_atomically, FolderLock};
use crate::rl::run::RunDir;
use crate::twin::{Physical, RenderJob, Renderer, RendererOptions, SceneSpec, Timeouts};

#[derive(Debug, Clone)]
pub struct GenerateOptions {
    pub run: PathBuf,
    pub count: usize,
    /// σ of the Gaussian jitter of each parameter, as a fraction of its range.
    pub jitter: f64,
    pub seed: u64,
    pub out: PathBuf,
    pub workers: usize,
    pub samples: Option<u32>,
    pub blender: Option<PathBuf>,
    pub timeouts: Timeouts,
}

/// One line of `params.jsonl`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Sample {
    pub index: usize,
    pub image: String,
    pub mask: String,
    pub seed: u64,
    pub params: Physical,
}

#[derive(Debug, Serialize)]
pub struct Manifest {
    pub format: &'static str,
    pub count: usize,
    pub scene: PathBuf,
    pub mesh: PathBuf,
    pub base_params: Physical,
    pub jitter: f64,
    pub seed: u64,
    pub width: u32,
    pub height: u32,
    pub images: &'static str,
    pub masks: &'static str,
    pub params: &'static str,
}

#[derive(Debug, Serialize)]
pub struct GenerateSummary {
    pub out: PathBuf,
    pub rendered: usize,
    pub kept: usize,
    pub count: usize,
}

impl fmt::Display for GenerateSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}: {} images with masks ({} rendered now, {} kept from before)",
            self.out.display(),
            self.count,
            self.rendered,
            self.kept
        )
    }
}

/// Parameters of image `index`: the base values jittered, clipped to range.
fn jittered(scene: &SceneSpec, base: &Physical, jitter: f64, seed: u64, index: usize) -> Physical {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ (index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    scene
        .parameters
        .iter()
        .map(|p| {
            let v = base.get(&p.name).copied().unwrap_or(p.default);
            let noise = if jitter > 0.0 {
                Normal::new(0.0, jitter * (p.max - p.min)).expect("σ > 0").sample(&mut rng)
            } else {
                0.0
            };
            (p.name.clone(), (v + noise).clamp(p.min, p.max))
        })
        .collect()
}

/// Renders images `todo` in batches, each moved into place and logged in
/// `params.jsonl` as soon as it exists: an interrupted run loses at most a batch.
fn render_images(
    opts: &GenerateOptions,
    scene: &SceneSpec,
    base: &Physical,
    todo: &[usize],
    renderer: &Renderer,
    done: &mut BTreeMap<usize, Sample>,
) -> Result<()> {
    let bar = crate::progress::bar(todo.len() as u64, "images");
    let mut log =
        std::fs::OpenOptions::new().create(true).append(true).open(opts.out.join("params.jsonl"))?;
    for batch in todo.chunks(opts.workers.max(1) * 4) {
        let samples: Vec<Sample> = batch
            .iter()
            .map(|&i| Sample {
                index: i,
                image: format!("images/{i:06}.png"),
                mask: format!("masks/{i:06}.png"),
                seed: opts.seed.wrapping_add(i as u64),
                params: jittered(scene, base, opts.jitter, opts.seed, i),
            })
            .collect();
        let jobs = samples
            .iter()
            .map(|s| RenderJob {
                samples: opts.samples,
                mask: Some(format!("{:06}_mask.png", s.index)),
                ..RenderJob::new(s.params.clone(), format!("{:06}.png", s.index), s.seed)
            })
            .collect();
        for (s, r) in samples.into_iter().zip(renderer.render(jobs)?) {
            std::fs::rename(&r.path, opts.out.join(&s.image))?;
            std::fs::rename(r.mask.as_ref().context("the worker rendered no mask")?, opts.out.join(&s.mask))?;
            writeln!(log, "{}", serde_json::to_string(&s)?)?;
            done.insert(s.index, s);
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    Ok(())
}

pub fn generate(opts: &GenerateOptions) -> Result<GenerateSummary> {
    if !(opts.jitter.is_finite() && opts.jitter >= 0.0) {
        bail!("--jitter {} must be a finite fraction ≥ 0", opts.jitter);
    }
    let run = RunDir::at(&opts.run);
    let info = run.read_info()?;
    let base = run.read_best()?.params;
    let scene = SceneSpec::load(&info.scene)?;
    // One generator per dataset folder: two would interleave params.jsonl.
    let _lock = FolderLock::acquire(&opts.out)?;
    for dir in ["images", "masks", "partial"] {
        std::fs::create_dir_all(opts.out.join(dir))
            .with_context(|| format!("creating {}", opts.out.join(dir).display()))?;
    }
    let partial = opts.out.join("partial").canonicalize()?;
    let params_path = opts.out.join("params.jsonl");
    let mut done: BTreeMap<usize, Sample> = std::fs::read_to_string(&params_path)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str::<Sample>(l).ok())
        .filter(|s| opts.out.join(&s.image).is_file() && opts.out.join(&s.mask).is_file())
        .map(|s| (s.index, s))
        .collect();
    let kept = done.keys().filter(|&&i| i < opts.count).count();
    let todo: Vec<usize> = (0..opts.count).filter(|i| !done.contains_key(i)).collect();

    if !todo.is_empty() {
        let blender = opts.blender.clone().unwrap_or_else(|| info.blender.clone());
        let renderer = Renderer::start(
            &RendererOptions::new(&blender, &info.scene, &info.mesh, &partial)
                .workers(opts.workers)
                .timeouts(opts.timeouts),
        )?;
        render_images(opts, &scene, &base, &todo, &renderer, &mut done)?;
    }
    // Rewrite the parameter log in index order, without stale lines.
    write_atomically(&params_path, |w| {
        for s in done.values().filter(|s| s.index < opts.count) {
            writeln!(w, "{}", serde_json::to_string(s)?)?;
        }
        Ok(())
    })?;
    let manifest = Manifest {
        format: "tgv-twin-dataset/1",
        count: opts.count,
        scene: info.scene.clone(),
        mesh: info.mesh.clone(),
        base_params: base,
        jitter: opts.jitter,
        seed: opts.seed,
        width: scene.render.resolution_x,
        height: scene.render.resolution_y,
        images: "images/NNNNNN.png: 8-bit sRGB RGB renders",
        masks: "masks/NNNNNN.png: white where the stage shows through a via, black elsewhere",
        params: "params.jsonl: one line per image: index, image, mask, Cycles seed, physical parameters",
    };
    write_atomically(&opts.out.join("manifest.json"), |w| {
        serde_json::to_writer_pretty(&mut *w, &manifest)?;
        writeln!(w)
    })?;
    let _ = std::fs::remove_dir(opts.out.join("partial"));
    Ok(GenerateSummary { out: opts.out.clone(), rendered: todo.len(), kept, count: opts.count })
}
