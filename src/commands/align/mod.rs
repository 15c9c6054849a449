//! `tgv-twin align`: fit the twin's physical parameters to a micrograph, the
//! command a user runs on their own image. One method (CMA-ES, random search
//! or PPO) minimises one reward over a budget of renders at the search size;
//! the best parameters are rendered again at the scene's full size, the
//! parameters the view cannot identify there are named (the sensitivity
//! analysis at the best point), and every figure and number is written.

mod joint;
mod learned;
mod options;
mod report;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};

pub use joint::{align_captures, JointOptions, JointReport};
use learned::check_policy;
#[cfg(feature = "rl")]
use learned::{policy_search, ppo_search};
pub use options::{AlignOptions, PolicyStart, DEFAULT_REWARD};
use report::AgainstTruth;
pub use report::AlignReport;

use super::sensitivity::{analyse_at, RewardAnalysis, STEP};
use super::twin::{
    mesh_or_paper_via, pinned_spec, read_params, scene_at_size, search_scene, strip_images, write_pinned,
};
use crate::align::identify::TOLERANCE;
use crate::align::journal::{fingerprint, Journal};
use crate::align::refine::{Limits, Refinement};
use crate::align::search::SearchResult;
use crate::align::Method;
use crate::align::Objective;
use crate::io_util::write_atomically;
use crate::report::figure::{LineChart, Mark, Series};
use crate::twin::{self, load_rgb, Histogram, Physical, RenderJob, Renderer, RendererOptions};

/// Refuses bad input before Blender starts and before anything is written.
/// `spec` is the scene with the pins held: the parameters searched.
fn check(opts: &AlignOptions, scene: &Path, spec: &twin::SceneSpec) -> Result<()> {
    if opts.budget == 0 {
        bail!("--budget 0: give the number of renders the search may make (at least 1)");
    }
    let first = opts.method.min_budget(spec.parameters.len());
    if opts.budget < first {
        bail!(
            "--method {} --budget {}: its first iteration takes up to {first} renders with {} parameters \
             (2n + 2 finite differences and its candidates); give at least {first}",
            opts.method.name(),
            opts.budget,
            spec.parameters.len()
        );
    }
    if opts.refine_samples > 0 && opts.refine == 0 {
        bail!(
            "--refine-samples {} sets the refinement's samples: give --refine N iterations too",
            opts.refine_samples
        );
    }
    if opts.method.needs_rl() && !cfg!(feature = "rl") {
        bail!("--method {} {}", opts.method.name(), super::NEEDS_RL);
    }
    match (opts.method, &opts.policy) {
        (Method::Policy, None) => {
            bail!("--method policy needs --policy RUN (a run of `train --conditioned`)")
        }
        (Method::Policy, Some(run)) => check_policy(opts, run, scene, spec)?,
        (m, Some(_)) => bail!("--policy is for --method policy, not {}", m.name()),
        _ => {}
    }
    load_rgb(&opts.target).context("reading the target micrograph")?;
    if let Some(m) = &opts.mask {
        let mask = load_rgb(m).context("reading the hole mask")?;
        let size = match opts.resolution {
            (0, _) | (_, 0) => (spec.render.resolution_x, spec.render.resolution_y),
            size => size,
        };
        if (mask.width(), mask.height()) != size {
            let source =
                crate::align::ObjectiveError::MaskSize { mask: (mask.width(), mask.height()), render: size };
            return Err(source.at(m.clone()).into());
        }
        if opts.reward == crate::align::Reward::Vias {
            let luma = image::DynamicImage::ImageRgb8(mask).to_luma8();
            if let Err(e) = crate::align::mean_via::MeanVia::from_mask(&luma) {
                let source = crate::align::ObjectiveError::MeanVia(e);
                return Err(source.at(m.clone()).into());
            }
        }
    }
    Ok(())
}

pub fn align(opts: &AlignOptions) -> Result<AlignReport> {
    let started = Instant::now();
    let given_scene = opts.scene.clone().unwrap_or_else(twin::default_scene);
    // A bad scene or pin is refused here, before `align` makes its folders.
    let spec = pinned_spec(&given_scene, &opts.pins)?;
    check(opts, &given_scene, &spec)?;
    // Read before anything is written, so that a bad file leaves no folder
    // behind; in the scene as given, since a pin need not be the truth.
    let as_given = twin::SceneSpec::load(&given_scene)?;
    let truth = opts.target_params.as_ref().map(|p| read_params(p, &as_given).map(|t| (p, t))).transpose()?;
    let Searching { scene, search_scene, mesh, blender, renderer } = start_search(opts, &spec, &given_scene)?;
    let objective =
        crate::align::Objective::for_renderer(&renderer, opts.reward, &opts.target, opts.mask.as_deref())?;
    warn_if_averaged_down(opts, renderer.size())?;
    let (found, renderer, policy_start) =
        run_method(opts, renderer, &objective, (&scene, &search_scene, &mesh))?;
    if found.best_kl.is_infinite() {
        bail!("interrupted before the first render was scored: nothing to keep");
    }
    // Refined, the analysis is made where the refinement ends, at its setting.
    let identifiability = if opts.identify && opts.refine == 0 && !found.interrupted {
        analyse_at(&renderer, &found.best_params, &[opts.reward], objective.mask(), STEP, TOLERANCE)?.0.pop()
    } else {
        None
    };
    let (search_size, search_samples) = (renderer.size(), renderer.scene().render.samples);
    let (blender_build, device) = (renderer.hello().build(), renderer.scene().render.device);
    renderer.shutdown();
    let refined = match opts.refine > 0 && !found.interrupted {
        true => unless_interrupted(refine_at_full_size(opts, (&blender, &scene, &mesh), &found.best_params))?,
        false => None,
    };
    let (refinement, identifiability) = refined.map_or((None, identifiability), |(r, a)| (Some(r), a));
    let best_params = refinement.as_ref().map_or(&found.best_params, |r| &r.best_params).clone();
    // Written first, so that a stop in the full-size render keeps it.
    let params_file = write_best_params(&opts.out, &best_params)?;
    let setting = FullSizeSetting::of(opts, &blender);
    let full = match crate::interrupt::requested() {
        false => unless_interrupted(FullSize::render(&setting, &scene, &mesh, &best_params))?,
        true => None,
    };
    let files =
        [vec![params_file], write_figures(opts, (&found, search_size), refinement.as_ref(), full.as_ref())?]
            .concat();
    let recovery = truth
        .map(|(path, truth)| {
            AgainstTruth::of(path, truth, &spec, &found, refinement.as_ref(), identifiability.as_ref())
        })
        .transpose()?;
    let report = AlignReport {
        target: opts.target.clone(),
        pinned: spec.pinned_values(),
        scene,
        mesh,
        method: opts.method,
        reward: opts.reward,
        budget: opts.budget,
        renders: found.renders,
        resumed_renders: found.replayed,
        search_resolution: search_size,
        search_samples,
        best_distance: found.best_kl,
        verification: found.verification.clone(),
        full_size_distance: full.as_ref().map(|f| f.distance),
        full_size_kl: full.as_ref().map(|f| f.kl),
        fit: full.as_ref().and_then(|f| f.fit),
        best_params,
        recovery,
        convergence: found.best_so_far.clone(),
        refinement,
        identifiability,
        policy_start,
        blender_build,
        device,
        seconds: started.elapsed().as_secs_f64(),
        interrupted: crate::interrupt::requested(),
        files,
    };
    write_report(&opts.out, report)
}

/// `align.json` in `out`, listed among the report's files.
fn write_report(out: &Path, report: AlignReport) -> Result<AlignReport> {
    let json = out.join("align.json");
    crate::io_util::write_json(&json, &report)?;
    Ok(AlignReport { files: [report.files.clone(), vec![json]].concat(), ..report })
}

/// What the search runs in: the scene as pinned (written into the output
/// folder), the via mesh, Blender, and the renderer at the search's size.
struct Searching {
    scene: PathBuf,
    /// The scene at the search's size and samples.
    search_scene: PathBuf,
    mesh: PathBuf,
    blender: PathBuf,
    renderer: Renderer,
}

fn start_search(opts: &AlignOptions, spec: &twin::SceneSpec, given_scene: &Path) -> Result<Searching> {
    std::fs::create_dir_all(opts.out.join("search"))
        .with_context(|| format!("creating {}", opts.out.display()))?;
    let scene = write_pinned(spec, given_scene, &opts.out)?;
    let search_scene = search_scene(&scene, &opts.out.join("search"), opts.resolution, opts.samples)?;
    let mesh = mesh_or_paper_via(opts.mesh.as_deref(), &opts.out)?;
    let blender = twin::resolve_blender(opts.blender.as_deref());
    let renderer = Renderer::start(
        &RendererOptions::new(&blender, &search_scene, &mesh, &opts.out.join("search/renders"))
            .workers(opts.workers)
            .timeouts(opts.timeouts)
            .backend(opts.backend.clone()),
    )?;
    Ok(Searching { scene, search_scene, mesh, blender, renderer })
}

/// The search of `opts.method` on `renderer`; hands the renderer back, and
/// where a policy's first episode started. (`scene` is the policy's, which
/// a build without PPO does not roll.) CMA-ES and random search keep a
/// journal in `search/`, so that a stopped search resumes when run again.
#[cfg_attr(not(feature = "rl"), allow(unused_variables))]
fn run_method(
    opts: &AlignOptions,
    renderer: Renderer,
    objective: &Objective,
    (scene, search_scene, mesh): (&Path, &Path, &Path),
) -> Result<(SearchResult, Renderer, Option<report::PolicyStarted>)> {
    match (opts.method, &opts.policy) {
        #[cfg(feature = "rl")]
        (Method::Policy, Some(run)) => {
            let (found, renderer, started) = policy_search(renderer, objective, opts, scene, run)?;
            Ok((found, renderer, Some(started)))
        }
        (method, _) => {
            let mut journal = match method.joint() {
                Some(_) => {
                    let mut files =
                        vec![("target", opts.target.as_path()), ("scene", search_scene), ("mesh", mesh)];
                    files.extend(opts.mask.as_deref().map(|m| ("mask", m)));
                    Some(open_journal(&opts.out.join("search/journal.jsonl"), opts, &files)?)
                }
                None => None,
            };
            let (found, renderer) =
                search(method, renderer, objective, opts.budget, opts.seed, journal.as_mut())?;
            if found.interrupted && journal.is_some() {
                tracing::warn!(
                    "the search was stopped: the same command resumes it from search/journal.jsonl"
                );
            }
            Ok((found, renderer, None))
        }
    }
}

/// A search's journal at `path`, resumed where it is of this very search:
/// the same method, reward and seed, and the same contents of `files` (the
/// budget may grow: a resumed search then goes on).
fn open_journal(path: &Path, opts: &impl JournalKey, files: &[(&str, &Path)]) -> Result<Journal> {
    let mut header = serde_json::json!({
        "format": "tgv-twin-journal/1",
        "method": opts.method(),
        "reward": opts.reward(),
        "seed": opts.seed(),
    });
    for (name, file) in files {
        header[*name] = fingerprint(file).with_context(|| format!("reading {}", file.display()))?.into();
    }
    Ok(Journal::open(path, &header)?)
}

/// What makes two searches the same, beside their files.
trait JournalKey {
    fn method(&self) -> Method;
    fn reward(&self) -> crate::align::Reward;
    fn seed(&self) -> u64;
}

impl JournalKey for AlignOptions {
    fn method(&self) -> Method {
        self.method
    }
    fn reward(&self) -> crate::align::Reward {
        self.reward
    }
    fn seed(&self) -> u64 {
        self.seed
    }
}

/// A spatial reward averages a target larger than the search's renders
/// down to their size, which lowers its noise (by about the ratio of the
/// sizes) and not the renders': the search then prefers a scene
/// that is too smooth or too dark (by hand: a 256 × 192, 256-sample target
/// searched at 128 × 96 ended at a regions distance of 0.91 after 300
/// renders, 41 % of the ranges off on average).
fn warn_if_averaged_down(opts: &AlignOptions, search: (u32, u32)) -> Result<()> {
    if !opts.reward.is_spatial() {
        return Ok(());
    }
    let target = image::image_dimensions(&opts.target)
        .with_context(|| format!("reading the size of {}", opts.target.display()))?;
    if target.0 > search.0 {
        tracing::warn!(
            target = %format!("{}×{}", target.0, target.1),
            search = %format!("{}×{}", search.0, search.1),
            "the target is averaged down to the search's size, which lowers its noise and not the renders': \
             search at the target's size (--resolution) where the time allows"
        );
    }
    Ok(())
}

/// Runs `method` for `budget` renders; hands the renderer back. The
/// black-box methods are alignment's; the learned ones PPO's.
pub(crate) fn search(
    method: Method,
    renderer: Renderer,
    objective: &Objective,
    budget: usize,
    seed: u64,
    journal: Option<&mut Journal>,
) -> Result<(SearchResult, Renderer)> {
    match method.black_box() {
        Some(b) => Ok(crate::align::driver::search(b, renderer, objective, budget, seed, journal)?),
        #[cfg(feature = "rl")]
        None if method == Method::Ppo => ppo_search(renderer, objective, budget, seed),
        #[cfg(not(feature = "rl"))]
        None if method == Method::Ppo => bail!("--method ppo {}", super::NEEDS_RL),
        None => bail!("--method policy rolls a trained policy: `align --policy RUN`"),
    }
}

/// PPO from scratch with `run`'s settings for the twin, for `budget` renders.
/// The search's best refined at the scene's own size with the refinement's
/// samples ([`crate::align::refine`]), and the analysis at the refined point when asked for.
fn refine_at_full_size(
    opts: &AlignOptions,
    (blender, scene, mesh): (&Path, &Path, &Path),
    start: &Physical,
) -> Result<(Refinement, Option<RewardAnalysis>)> {
    let dir = opts.out.join("search/refine");
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let refine_scene = scene_at_size(scene, &dir, (0, 0), opts.refine_samples)?;
    let renderer = Renderer::start(
        &RendererOptions::new(blender, &refine_scene, mesh, &dir.join("renders"))
            .workers(opts.workers)
            .timeouts(opts.timeouts)
            .backend(opts.backend.clone()),
    )?;
    // The search's mask is of the search's size: this size's is rendered.
    let reward = opts.reward;
    let objective = crate::align::Objective::for_renderer(&renderer, reward, &opts.target, None)?;
    let refined =
        crate::align::refine::refine(&renderer, &objective, start, Limits::iterations(opts.refine, STEP))?;
    // Stopped, the refinement's best so far is kept and not analysed.
    let analysis = if opts.identify && !refined.interrupted {
        analyse_at(&renderer, &refined.best_params, &[reward], objective.mask(), STEP, TOLERANCE)?.0.pop()
    } else {
        None
    };
    Ok((refined, analysis))
}

/// The best parameters rendered at the scene's own size and samples, and
/// again at another seed: how far apart two renders of one scene are.
struct FullSize {
    image: PathBuf,
    distance: f64,
    kl: f64,
    fit: Option<crate::align::Fit>,
}

/// How a best is rendered at full size and compared with its micrograph.
struct FullSizeSetting<'a> {
    blender: &'a Path,
    backend: &'a twin::Backend,
    timeouts: twin::Timeouts,
    reward: crate::align::Reward,
    target: &'a Path,
    /// Where `best.png` is written (the renders go into its `search/full`).
    out: &'a Path,
}

impl<'a> FullSizeSetting<'a> {
    /// `align`'s: its target, reward and output folder.
    fn of(opts: &'a AlignOptions, blender: &'a Path) -> Self {
        Self {
            blender,
            backend: &opts.backend,
            timeouts: opts.timeouts,
            reward: opts.reward,
            target: &opts.target,
            out: &opts.out,
        }
    }
}

impl FullSize {
    fn render(setting: &FullSizeSetting, scene: &Path, mesh: &Path, params: &Physical) -> Result<Self> {
        let renderer = Renderer::start(
            &RendererOptions::new(setting.blender, scene, mesh, &setting.out.join("search/full"))
                .timeouts(setting.timeouts)
                .backend(setting.backend.clone()),
        )?;
        let jobs = vec![
            RenderJob::new(params.clone(), "best.png", 0),
            RenderJob::new(params.clone(), "best-other-seed.png", 1),
        ];
        let mut rendered = renderer.render(jobs)?;
        let image = setting.out.join("best.png");
        std::fs::copy(&rendered[0].path, &image).with_context(|| format!("writing {}", image.display()))?;
        let objective =
            crate::align::Objective::for_renderer(&renderer, setting.reward, setting.target, None)?;
        let aligned = load_rgb(&image)?;
        let distance = objective.distance(&aligned)?;
        let micrograph = load_rgb(setting.target)?;
        let kl = Histogram::of_rgb(&micrograph).kl_from(&Histogram::of_rgb(&aligned));
        let fit = crate::align::Fit::of(&micrograph, &aligned, &load_rgb(&rendered.remove(1).path)?);
        Ok(Self { image, distance, kl, fit })
    }
}

/// A step of several renders that a stop request cut (every render fails
/// once one is requested) as None, so that what came before it is written:
/// [`twin::unless_stopped`] for the steps that start renderers of their own.
fn unless_interrupted<T>(step: Result<T>) -> Result<Option<T>> {
    match step {
        Err(e) if crate::interrupt::requested() => {
            tracing::warn!("stopped: {e:#}");
            Ok(None)
        }
        r => r.map(Some),
    }
}

fn write_best_params(out: &Path, best_params: &Physical) -> Result<PathBuf> {
    let params = out.join("best_params.json");
    crate::io_util::write_json(&params, best_params)?;
    Ok(params)
}

/// `aligned.png` (micrograph | aligned | 4× difference) and `difference.png`
/// in `out`, of the micrograph `target` and the full-size render `aligned`.
fn write_comparison(target: &Path, aligned: &Path, out: &Path) -> Result<(PathBuf, PathBuf)> {
    let aligned = load_rgb(aligned)?;
    let (w, h) = (aligned.width(), aligned.height());
    let target = image::imageops::resize(&load_rgb(target)?, w, h, image::imageops::FilterType::Triangle);
    // The difference, four times amplified, so that a few levels show.
    let difference = image::RgbImage::from_fn(w, h, |x, y| {
        let (a, b) = (target.get_pixel(x, y), aligned.get_pixel(x, y));
        image::Rgb(std::array::from_fn(|c| ((a[c] as i32 - b[c] as i32).unsigned_abs() * 4).min(255) as u8))
    });
    let difference_png = out.join("difference.png");
    write_atomically(&difference_png, |o| {
        difference.write_to(o, image::ImageFormat::Png).map_err(std::io::Error::other)
    })?;
    let figure = out.join("aligned.png");
    strip_images(&[target, aligned, difference], &figure)?;
    Ok((figure, difference_png))
}

/// The target | aligned | difference figure (when the full-size render was
/// made) and the convergence figure.
fn write_figures(
    opts: &AlignOptions,
    (found, search_size): (&SearchResult, (u32, u32)),
    refinement: Option<&Refinement>,
    full: Option<&FullSize>,
) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    if let Some(full) = full {
        let (figure, difference) = write_comparison(&opts.target, &full.image, &opts.out)?;
        files.extend([full.image.clone(), figure, difference]);
    }
    let convergence = opts.out.join("convergence.png");
    let mut series = vec![Series {
        name: format!("{} at {}×{}", opts.method.name(), search_size.0, search_size.1),
        points: found.best_so_far.iter().map(|&(n, d)| (n as f64, d)).collect(),
        mark: Mark::LineAndDots,
    }];
    // The refinement's distances are of another render setting: its own series, after the search's renders.
    if let Some(r) = refinement {
        let after = |n: usize| (found.renders + n) as f64;
        let mut points = vec![(after(0), r.start_distance)];
        points.extend(r.iterations.iter().map(|i| (after(i.renders), i.distance)));
        let name = format!("refined at {}×{}, {} spp", r.resolution.0, r.resolution.1, r.samples);
        series.push(Series { name, points, mark: Mark::LineAndDots });
    }
    LineChart {
        title: format!(
            "{} on the {} reward: the best point against renders{}",
            opts.method.name(),
            opts.reward,
            if crate::interrupt::requested() { " (interrupted)" } else { "" }
        ),
        x_label: "renders".into(),
        // Not monotone where the best point is re-scored at a new seed (lm, the refinement).
        y_label: format!("{} of the best point", opts.reward.distance_name()),
        series,
    }
    .write_png(&convergence, (900, 550))?;
    files.push(convergence);
    Ok(files)
}
