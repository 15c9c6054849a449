//! `tgv-twin generate`: a synthetic inspection dataset rendered around a
//! run's aligned parameters: images, hole masks, ID passes and COCO labels,
//! with the vias' variation and defects drawn from a dataset spec. Image `i`
//! depends only on (spec, seed, i): shards (`--shard K/N`) split the work,
//! and an interrupted run resumes, keeping every image already written.

use std::collections::BTreeMap;
use std::fmt;
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use rand_distr::{Distribution, Normal};
use serde::Serialize;

use super::dataset_folder::{claim_folder, read_samples, write_labels, write_manifest, Identity};
pub use super::dataset_folder::{Sample, Shard};
use crate::dataset::draw::{draw_layout, image_rng, is_val};
use crate::dataset::measured::{self, MeasuredSite, ViaRadii};
use crate::dataset::DatasetSpec;
use crate::io_util::FolderLock;
use crate::rl::run::RunDir;
use crate::twin::{Physical, RenderJob, Renderer, RendererOptions, SceneSpec, Timeouts};

#[derive(Debug, Clone, Default)]
pub struct GenerateOptions {
    /// A training run: its scene, mesh, Blender and best parameters.
    pub run: Option<PathBuf>,
    /// Or a parameters file (a run's `best_params.json`, `align`'s output)
    /// with a scene (default: the shipped one) and a mesh (default: the paper's via).
    pub params: Option<PathBuf>,
    pub scene: Option<PathBuf>,
    pub mesh: Option<PathBuf>,
    /// The dataset spec (default: ideal vias, no defects).
    pub spec: Option<PathBuf>,
    pub count: usize,
    /// σ of the Gaussian jitter of each parameter, as a fraction of its range.
    pub jitter: f64,
    pub seed: u64,
    pub out: PathBuf,
    pub workers: usize,
    /// Samples per pixel (default: the scene's, at least [`DATASET_SAMPLES`]).
    pub samples: Option<u32>,
    /// Width and height (default: the scene's).
    pub resolution: Option<[u32; 2]>,
    /// An array reconstruction's `vias.json`: its measured vias replace the
    /// spec's variation, site by site.
    pub vias: Option<PathBuf>,
    pub shard: Shard,
    pub blender: Option<PathBuf>,
    /// Where and on what the workers render (default: local, the scene's device).
    pub backend: crate::twin::Backend,
    pub timeouts: Timeouts,
}

/// The fewest samples per pixel a dataset gets unless `samples` says
/// otherwise: a dataset is what its users keep, and at 16 (the shipped
/// scenes' search samples) a 512 × 384 image has 4,527 fireflies per megapixel, at 64 it has 56
/// (the benchmarks diary (docs/notebook), "Inspection datasets"), for 3.5 × the render time.
pub const DATASET_SAMPLES: u32 = 64;

#[derive(Debug, Serialize)]
pub struct GenerateSummary {
    pub out: PathBuf,
    pub rendered: usize,
    pub kept: usize,
    /// Images in this folder (this shard's).
    pub images: usize,
    pub annotations: usize,
    /// Instances drawn but not seen (hidden under debris): none, normally.
    pub hidden: usize,
    /// Seconds of this call; of starting the workers; and, measured inside
    /// Blender, of Cycles' renders, of the label passes (mask and ID) and of
    /// building each image's geometry.
    pub wall_seconds: f64,
    pub startup_seconds: f64,
    pub cycles_seconds: f64,
    pub label_seconds: f64,
    pub build_seconds: f64,
}

/// Seconds inside Blender: the renders, the label passes, the geometry.
#[derive(Debug, Clone, Copy, Default)]
struct BlenderTime {
    cycles: f64,
    labels: f64,
    build: f64,
}

impl fmt::Display for GenerateSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}: {} images with masks, ID passes and {} COCO annotations ({} rendered now, {} kept from before)",
            self.out.display(),
            self.images,
            self.annotations,
            self.rendered,
            self.kept
        )?;
        if self.hidden > 0 {
            write!(f, "; {} drawn instances are hidden and not annotated", self.hidden)?;
        }
        Ok(())
    }
}

/// Parameters of image `index`: the base values jittered, clipped to range.
fn jittered(scene: &SceneSpec, base: &Physical, jitter: f64, seed: u64, index: usize) -> Physical {
    let mut rng = image_rng(seed, index, 0);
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

/// What every image is drawn from besides the identity: the scene and the
/// radius of the mesh's top opening.
struct Plan {
    scene: SceneSpec,
    top_radius: f64,
    measured: Option<Vec<MeasuredSite>>,
}

/// What image `index` is: its files, parameters and geometry.
fn sample(opts: &GenerateOptions, id: &Identity, plan: &Plan, index: usize) -> (Sample, RenderJob) {
    let (layout, instances) =
        draw_layout(&id.spec, &plan.scene.array, plan.top_radius, plan.measured.as_deref(), id.seed, index);
    let s = Sample {
        index,
        image: format!("images/{index:06}.png"),
        mask: format!("masks/{index:06}.png"),
        ids: format!("ids/{index:06}.png"),
        seed: id.seed.wrapping_add(index as u64),
        split: if is_val(id.seed, index, id.spec.val_fraction) { "val" } else { "train" }.into(),
        params: jittered(&plan.scene, &id.base_params, opts.jitter, id.seed, index),
        instances,
    };
    let job = RenderJob {
        samples: id.samples,
        mask: Some(format!("{index:06}_mask.png")),
        ids: Some(format!("{index:06}_ids.png")),
        resolution: opts.resolution,
        layout: Some(layout),
        ..RenderJob::new(s.params.clone(), format!("{index:06}.png"), s.seed)
    };
    (s, job)
}

/// Renders images `todo` in batches, each moved into place and logged in
/// `params.jsonl` as soon as it exists: an interrupted run loses at most a batch.
fn render_images(
    opts: &GenerateOptions,
    id: &Identity,
    plan: &Plan,
    todo: &[usize],
    renderer: &Renderer,
    done: &mut BTreeMap<usize, Sample>,
) -> Result<BlenderTime> {
    let mut t = BlenderTime::default();
    let bar = crate::progress::bar(todo.len() as u64, "images");
    let mut log =
        std::fs::OpenOptions::new().create(true).append(true).open(opts.out.join("params.jsonl"))?;
    for batch in todo.chunks(opts.workers.max(1) * 4) {
        let (samples, jobs): (Vec<Sample>, Vec<RenderJob>) =
            batch.iter().map(|&i| sample(opts, id, plan, i)).unzip();
        for (s, r) in samples.into_iter().zip(renderer.render(jobs)?) {
            (t.cycles, t.labels, t.build) =
                (t.cycles + r.render_s, t.labels + r.labels_s, t.build + r.build_s);
            reencode(r.mask.as_ref().context("the worker rendered no mask")?, &opts.out.join(&s.mask))?;
            reencode(r.ids.as_ref().context("the worker rendered no ID pass")?, &opts.out.join(&s.ids))?;
            // The image last: it is what marks the sample done.
            std::fs::rename(&r.path, opts.out.join(&s.image))?;
            writeln!(log, "{}", serde_json::to_string(&s)?)?;
            done.insert(s.index, s);
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    Ok(t)
}

/// Moves a label pass into place as a plain RGB PNG: without the render
/// times Cycles writes into its PNGs, the same labels are the same bytes.
fn reencode(from: &Path, to: &Path) -> Result<()> {
    let img = crate::twin::load_rgb(from)?;
    img.save(to).with_context(|| format!("writing {}", to.display()))?;
    std::fs::remove_file(from)?;
    Ok(())
}

/// Adds the renderer's Blender build to the folder's builds, warning when
/// another one rendered its images so far or aligned its parameters.
fn note_build(out: &Path, builds: &mut Vec<String>, aligned: Option<&str>, renderer: &Renderer) {
    let build = &renderer.hello().build();
    if let Some(a) = aligned.filter(|a| a != build) {
        tracing::warn!(
            "the parameters were aligned with Blender {a}, these images are rendered by {build}: the two render \
             the same parameters differently (BENCHMARKS.md, \"One twin, two runtimes\"; a build without \"(surface/…)\" had \
             the Principled materials)"
        );
    }
    if !builds.is_empty() && !builds.contains(build) {
        tracing::warn!(
            "{}: its images so far were rendered by Blender {}, these by {build}: the two render the same scene \
             differently (BENCHMARKS.md, \"One twin, two runtimes\")",
            out.display(),
            builds.join(", ")
        );
    }
    if !builds.contains(build) {
        builds.push(build.clone());
    }
}

/// How far a via may sit from its grid place: the substrate's spokes run
/// from each via's ring to its cell's edge as seen from the nominal centre,
/// which must stay inside the via, and the via inside its cell.
fn max_offset(scene: &SceneSpec, radii: ViaRadii) -> f64 {
    (0.3 * scene.array.pitch_x.min(scene.array.pitch_y) / 2.0).min(0.9 * radii.top)
}

/// Checks the spec against the scene and the via: a misplaced via must stay
/// in its cell and around its nominal centre.
fn check_spec(spec: &DatasetSpec, scene: &SceneSpec, radii: ViaRadii, path: &Path) -> Result<()> {
    let limit = max_offset(scene, radii);
    if let Some(o) = &spec.defects.misplaced_via {
        if o.offset_um[1] > limit {
            bail!(
                "{}: defects.misplaced_via.offset_um up to {} µm would push a via out of its cell or off its \
                 nominal centre (this scene and via allow {limit:.1} µm)",
                path.display(),
                o.offset_um[1],
            );
        }
    }
    Ok(())
}

/// Where the aligned parameters, the scene and the mesh come from.
struct Aligned {
    scene: PathBuf,
    mesh: PathBuf,
    /// The mesh is the paper's via, to be written to `mesh` (nothing is
    /// written before the inputs are checked).
    paper_via: bool,
    params: Physical,
    blender: PathBuf,
    /// The Blender build the parameters were aligned with, where known.
    aligned_build: Option<String>,
}

/// The Blender build `align` recorded beside a `best_params.json` it wrote
/// (its `align.json`), if any.
fn align_build_beside(params: &Path) -> Option<String> {
    let text = std::fs::read_to_string(params.parent()?.join("align.json")).ok()?;
    let report: serde_json::Value = serde_json::from_str(&text).ok()?;
    report["blender_build"].as_str().filter(|b| !b.is_empty()).map(str::to_owned)
}

fn aligned(opts: &GenerateOptions) -> Result<Aligned> {
    match (&opts.run, &opts.params) {
        (Some(run), None) => {
            if opts.scene.is_some() || opts.mesh.is_some() {
                bail!("--scene and --mesh come from the run: give them with --params, not --run");
            }
            let run = RunDir::at(run);
            let info = run.read_info()?;
            let blender = opts.blender.clone().unwrap_or(info.blender);
            let params = run.read_best()?.params;
            let aligned_build = info.stages.last().map(|s| s.blender_build.clone()).filter(|b| !b.is_empty());
            Ok(Aligned {
                scene: info.scene,
                mesh: info.mesh,
                paper_via: false,
                params,
                blender,
                aligned_build,
            })
        }
        (None, Some(params_file)) => {
            let scene = opts.scene.clone().unwrap_or_else(crate::twin::default_scene);
            let params = super::read_params(params_file, &SceneSpec::load(&scene)?)?;
            let (mesh, paper_via) = match &opts.mesh {
                Some(m) => {
                    (m.canonicalize().with_context(|| format!("{}: no such mesh", m.display()))?, false)
                }
                None => (std::path::absolute(opts.out.join("via.obj"))?, true),
            };
            let blender = crate::twin::resolve_blender(opts.blender.as_deref());
            Ok(Aligned {
                scene,
                mesh,
                paper_via,
                params,
                blender,
                aligned_build: align_build_beside(params_file),
            })
        }
        _ => bail!("give --run RUN (a training run's folder) or --params PARAMS.json (the parameters to vary around)"),
    }
}

/// Checks every input and says what the dataset is and how its images are
/// drawn; writes nothing.
fn prepare(opts: &GenerateOptions, source: &Aligned) -> Result<(Identity, Plan)> {
    let scene = SceneSpec::load(&source.scene)?;
    let radii = if source.paper_via {
        let paper = crate::geometry::TgvParams::default();
        ViaRadii { top: paper.d_top / 2.0, waist: paper.d_waist / 2.0 }
    } else {
        crate::mesh::Mesh::obj_via_radii(&source.mesh)
            .with_context(|| format!("reading {}", source.mesh.display()))?
    };
    let spec = match &opts.spec {
        Some(p) => {
            let spec = DatasetSpec::load(p)?;
            check_spec(&spec, &scene, radii, p)?;
            spec
        }
        None => DatasetSpec::default(),
    };
    let (measured, vias) = match &opts.vias {
        Some(p) => {
            let sites = measured::read(p, &scene.array, radii, max_offset(&scene, radii))
                .map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
            (Some(sites), Some((p.clone(), crate::rl::run::sha256_file(p)?)))
        }
        None => (None, None),
    };
    let [width, height] = opts.resolution.unwrap_or([scene.render.resolution_x, scene.render.resolution_y]);
    if opts.samples == Some(0) {
        bail!("--samples 0: an image needs at least 1 sample per pixel");
    }
    let id = Identity {
        scene: source.scene.clone(),
        mesh: source.mesh.clone(),
        base_params: source.params.clone(),
        spec,
        vias,
        jitter: opts.jitter,
        seed: opts.seed,
        width,
        height,
        samples: Some(opts.samples.unwrap_or(scene.render.samples.max(DATASET_SAMPLES))),
        shard: opts.shard,
    };
    Ok((id, Plan { scene, top_radius: radii.top, measured }))
}

pub fn generate(opts: &GenerateOptions) -> Result<GenerateSummary> {
    let started = std::time::Instant::now();
    if !(opts.jitter.is_finite() && opts.jitter >= 0.0) {
        bail!("--jitter {} must be a finite fraction ≥ 0", opts.jitter);
    }
    let source = aligned(opts)?;
    let (id, plan) = prepare(opts, &source)?;
    // One generator per dataset folder: two would interleave params.jsonl.
    let _lock = FolderLock::acquire(&opts.out)?;
    let (count, mut builds) = claim_folder(&opts.out, &id, opts.count)?;
    for dir in ["images", "masks", "ids", "partial"] {
        std::fs::create_dir_all(opts.out.join(dir))
            .with_context(|| format!("creating {}", opts.out.join(dir).display()))?;
    }
    if source.paper_via && !source.mesh.is_file() {
        super::twin::write_paper_via(&source.mesh)?;
        tracing::info!("no --mesh: the paper's via, written to {}", source.mesh.display());
    }
    let partial = opts.out.join("partial").canonicalize()?;
    let mut done = read_samples(&opts.out);
    done.retain(|&i, _| i < count && opts.shard.holds(i));
    let kept = done.len();
    let todo: Vec<usize> = (0..count).filter(|&i| opts.shard.holds(i) && !done.contains_key(&i)).collect();

    let (mut t, mut startup_seconds) = (BlenderTime::default(), 0.0);
    if !todo.is_empty() {
        let start = std::time::Instant::now();
        let renderer = Renderer::start(
            &RendererOptions::new(&source.blender, &source.scene, &source.mesh, &partial)
                .workers(opts.workers)
                .timeouts(opts.timeouts)
                .backend(opts.backend.clone()),
        )?;
        startup_seconds = start.elapsed().as_secs_f64();
        note_build(&opts.out, &mut builds, source.aligned_build.as_deref(), &renderer);
        write_manifest(&opts.out, &id, count, &builds)?;
        t = render_images(opts, &id, &plan, &todo, &renderer, &mut done)?;
    }
    let (annotations, hidden) = write_labels(&opts.out, &done)?;
    let _ = std::fs::remove_dir(opts.out.join("partial"));
    Ok(GenerateSummary {
        out: opts.out.clone(),
        rendered: todo.len(),
        kept,
        images: done.len(),
        annotations,
        hidden,
        wall_seconds: started.elapsed().as_secs_f64(),
        startup_seconds,
        cycles_seconds: t.cycles,
        label_seconds: t.labels,
        build_seconds: t.build,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The samples a dataset records and renders: `--samples` when given,
    /// else the scene's but never fewer than DATASET_SAMPLES.
    #[test]
    fn a_dataset_renders_at_least_the_dataset_samples_unless_told() {
        let dir = tempfile::tempdir().unwrap();
        let params = dir.path().join("p.json");
        std::fs::write(&params, "{}").unwrap();
        let scene = |samples| {
            super::super::scene_at_size(&crate::twin::default_scene(), dir.path(), (64, 48), samples).unwrap()
        };
        let samples_of = |scene: PathBuf, samples| {
            let opts = GenerateOptions {
                params: Some(params.clone()),
                scene: Some(scene),
                count: 1,
                out: dir.path().join("out"),
                samples,
                ..Default::default()
            };
            prepare(&opts, &aligned(&opts).unwrap()).unwrap().0.samples
        };
        assert_eq!(samples_of(scene(16), None), Some(DATASET_SAMPLES));
        assert_eq!(samples_of(scene(16), Some(8)), Some(8));
        assert_eq!(samples_of(scene(128), None), Some(128));
    }
}
