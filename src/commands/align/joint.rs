//! `align --captures`: one search over a capture set. The optics and
//! materials are shared; each point is rendered once per capture, in that
//! capture's scene and mesh with what its microscope set, and its distance is
//! the sum of the captures'. The best is then rendered at each scene's own
//! size and samples, beside its micrograph.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde::Serialize;

use super::report::AgainstTruth;
use super::{
    mesh_or_paper_via, search_scene, write_best_params, write_comparison, write_pinned, FullSize,
    FullSizeSetting,
};
use crate::align::captures::{Capture, CaptureSet};
use crate::align::journal::Journal;
use crate::align::search::{SearchResult, Verified, View};
use crate::align::{Method, Objective, Reward};
use crate::report::figure::{LineChart, Mark, Series};
use crate::twin::{self, Physical, Renderer, RendererOptions, Timeouts};

/// What `align --captures` resolves into.
#[derive(Debug, Clone)]
pub struct JointOptions {
    pub blender: Option<PathBuf>,
    pub backend: twin::Backend,
    pub captures: PathBuf,
    /// The parameters every synthetic micrograph was rendered from, where
    /// known (default: the captures' `truth` where all give the same).
    pub target_params: Option<PathBuf>,
    pub out: PathBuf,
    pub method: Method,
    pub reward: Reward,
    /// Renders for the whole set: a point costs one per capture.
    pub budget: usize,
    pub resolution: (u32, u32),
    pub samples: u32,
    pub seed: u64,
    /// Workers per capture.
    pub workers: usize,
    pub pins: Vec<twin::Pin>,
    pub timeouts: Timeouts,
}

/// `align.json` of a capture set.
#[derive(Debug, Serialize)]
pub struct JointReport {
    pub captures_file: PathBuf,
    pub method: Method,
    pub reward: Reward,
    pub budget: usize,
    pub renders: usize,
    /// Of them, renders of a stopped run replayed from `journal.jsonl` (not made again).
    pub resumed_renders: usize,
    pub search_resolution: (u32, u32),
    pub search_samples: u32,
    /// The sum over the captures of the reward's distance at the best point.
    pub best_distance: f64,
    pub verification: Vec<Verified>,
    pub best_params: Physical,
    /// The parameters held at known values (`--pin`) in every capture.
    pub pinned: Physical,
    pub captures: Vec<CaptureOutcome>,
    pub recovery: Option<AgainstTruth>,
    pub convergence: Vec<(usize, f64)>,
    pub seconds: f64,
    pub interrupted: bool,
    pub files: Vec<PathBuf>,
}

/// One capture's share of the result.
#[derive(Debug, Serialize)]
pub struct CaptureOutcome {
    pub name: String,
    pub micrograph: PathBuf,
    pub scene: PathBuf,
    pub set: Physical,
    /// Its share of `best_distance`, at the search's setting.
    pub search_distance: Option<f64>,
    /// The best rendered at the capture scene's own size and samples: the
    /// reward's distance and the paper's KL (None when a stop came first).
    pub full_size_distance: Option<f64>,
    pub full_size_kl: Option<f64>,
    /// Whether the best render explains the micrograph (None: another aspect ratio).
    pub fit: Option<crate::align::Fit>,
}

/// Refuses what cannot be searched, before anything is written.
fn check(opts: &JointOptions, set: &CaptureSet) -> Result<twin::SceneSpec> {
    let Some(_) = opts.method.joint() else {
        bail!(
            "--method {} aligns one micrograph: a capture set is searched by cma-es or random",
            opts.method.name()
        );
    };
    let per_point = set.captures.len();
    if opts.budget < per_point {
        bail!(
            "--budget {}: each point is rendered once in each of the set's {per_point} captures; give at least {per_point}",
            opts.budget
        );
    }
    let spec = set.spec.pinning(&opts.pins).with_context(|| format!("{}: --pin", set.file.display()))?;
    for c in &set.captures {
        twin::SceneSpec::load(&c.scene)?
            .pinning(&opts.pins)
            .with_context(|| format!("{}: capture {:?}: --pin", set.file.display(), c.name))?;
    }
    Ok(spec)
}

/// The truth to report errors against: `--target-params`, or the truth every capture gives.
fn truth_of(opts: &JointOptions, set: &CaptureSet) -> Result<Option<(PathBuf, Physical)>> {
    if let Some(path) = &opts.target_params {
        return Ok(Some((path.clone(), super::read_params(path, &set.spec)?)));
    }
    let truths: Vec<&Physical> = set.captures.iter().filter_map(|c| c.truth.as_ref()).collect();
    match truths.first() {
        Some(first) if truths.len() == set.captures.len() && truths.iter().all(|t| t == first) => {
            Ok(Some((set.file.clone(), (*first).clone())))
        }
        _ => Ok(None),
    }
}

/// One capture's search renderer and objective.
struct Rig {
    capture: Capture,
    /// The capture's scene with the pins held (its full size).
    scene: PathBuf,
    /// That scene at the search's size and samples.
    searched: PathBuf,
    mesh: PathBuf,
    renderer: Renderer,
    objective: Objective,
}

pub fn align_captures(opts: &JointOptions) -> Result<JointReport> {
    let started = Instant::now();
    let set = CaptureSet::load(&opts.captures)?;
    let spec = check(opts, &set)?;
    let truth = truth_of(opts, &set)?;
    std::fs::create_dir_all(&opts.out).with_context(|| format!("creating {}", opts.out.display()))?;
    let blender = twin::resolve_blender(opts.blender.as_deref());
    let rigs = set
        .captures
        .iter()
        .map(|c| start_rig(opts, &blender, c, set.captures.len()))
        .collect::<Result<Vec<_>>>()?;
    let views: Vec<View> = rigs
        .iter()
        .map(|r| View {
            name: &r.capture.name,
            renderer: &r.renderer,
            objective: &r.objective,
            set: &r.capture.set,
        })
        .collect();
    let method = opts.method.joint().expect("checked");
    let mut journal = open_joint_journal(opts, &rigs)?;
    let found =
        crate::align::driver::search_views(method, &views, opts.budget, opts.seed, Some(&mut journal))?;
    if found.interrupted {
        tracing::warn!("the search was stopped: the same command resumes it from journal.jsonl");
    }
    if found.best_kl.is_infinite() {
        bail!("interrupted before the first point was scored: nothing to keep");
    }
    let (search_resolution, search_samples) =
        (rigs[0].renderer.size(), rigs[0].renderer.scene().render.samples);
    drop(views);
    let mut files = vec![write_best_params(&opts.out, &found.best_params)?];
    let mut captures = Vec::new();
    for rig in rigs {
        let (outcome, written) = finish_capture(opts, &blender, rig, &found)?;
        captures.push(outcome);
        files.extend(written);
    }
    files.push(write_convergence(opts, &found, search_resolution)?);
    let recovery =
        truth.map(|(path, truth)| AgainstTruth::of(&path, truth, &spec, &found, None, None)).transpose()?;
    let report = JointReport {
        captures_file: opts.captures.clone(),
        method: opts.method,
        reward: opts.reward,
        budget: opts.budget,
        renders: found.renders,
        resumed_renders: found.replayed,
        search_resolution,
        search_samples,
        best_distance: found.best_kl,
        verification: found.verification.clone(),
        best_params: found.best_params.clone(),
        pinned: spec.pinned_values(),
        captures,
        recovery,
        convergence: found.best_so_far.clone(),
        seconds: started.elapsed().as_secs_f64(),
        interrupted: crate::interrupt::requested(),
        files,
    };
    let json = opts.out.join("align.json");
    crate::io_util::write_json(&json, &report)?;
    Ok(JointReport { files: [report.files.clone(), vec![json]].concat(), ..report })
}

/// The journal of a capture set's search: each capture's micrograph, scene
/// as searched and mesh, and the set's file, make the search.
fn open_joint_journal(opts: &JointOptions, rigs: &[Rig]) -> Result<Journal> {
    let names: Vec<[String; 3]> =
        (0..rigs.len()).map(|k| ["micrograph", "scene", "mesh"].map(|f| format!("{f} {k}"))).collect();
    let mut files: Vec<(&str, &Path)> = vec![("captures", opts.captures.as_path())];
    files.extend(rigs.iter().zip(&names).flat_map(|(r, [m, s, v])| {
        [
            (m.as_str(), r.capture.micrograph.as_path()),
            (s.as_str(), r.searched.as_path()),
            (v.as_str(), r.mesh.as_path()),
        ]
    }));
    super::open_journal(&opts.out.join("journal.jsonl"), opts, &files)
}

/// A capture after the search: its renderer shut down, the best rendered
/// at its scene's own size (unless a stop came first), and its outcome.
fn finish_capture(
    opts: &JointOptions,
    blender: &Path,
    rig: Rig,
    found: &SearchResult,
) -> Result<(CaptureOutcome, Vec<PathBuf>)> {
    let Rig { capture, scene, mesh, renderer, .. } = rig;
    renderer.shutdown();
    let search_distance = found.per_capture.iter().find(|d| d.capture == capture.name).map(|d| d.distance);
    let full = match crate::interrupt::requested() {
        false => super::unless_interrupted(render_full(opts, blender, &capture, (&scene, &mesh), found))?,
        true => None,
    };
    let files = full.as_ref().map_or(Vec::new(), |(f, figure)| vec![f.image.clone(), figure.clone()]);
    let outcome = CaptureOutcome {
        full_size_distance: full.as_ref().map(|(f, _)| f.distance),
        full_size_kl: full.as_ref().map(|(f, _)| f.kl),
        fit: full.as_ref().and_then(|(f, _)| f.fit),
        name: capture.name,
        micrograph: capture.micrograph,
        scene: capture.scene,
        set: capture.set,
        search_distance,
    };
    Ok((outcome, files))
}

/// A capture's folder, its pinned scene at the search's setting, its
/// renderer (sharing the machine with the others') and its objective.
fn start_rig(opts: &JointOptions, blender: &Path, capture: &Capture, captures: usize) -> Result<Rig> {
    let dir = opts.out.join("captures").join(capture.folder());
    std::fs::create_dir_all(dir.join("search")).with_context(|| format!("creating {}", dir.display()))?;
    let spec = twin::SceneSpec::load(&capture.scene)?.pinning(&opts.pins)?;
    let scene = write_pinned(&spec, &capture.scene, &dir)?;
    let searched = search_scene(&scene, &dir.join("search"), opts.resolution, opts.samples)?;
    let mesh = mesh_or_paper_via(capture.mesh.as_deref(), &opts.out)?;
    let renderer = Renderer::start(
        &RendererOptions::new(blender, &searched, &mesh, &dir.join("search/renders"))
            .workers(opts.workers)
            .sharing(captures)
            .timeouts(opts.timeouts)
            .backend(opts.backend.clone()),
    )?;
    let objective = Objective::for_renderer(&renderer, opts.reward, &capture.micrograph, None)?;
    Ok(Rig { capture: capture.clone(), scene, searched, mesh, renderer, objective })
}

/// The best at the capture scene's own size and samples, in the capture's
/// folder, and the figure micrograph | aligned | 4× difference there.
fn render_full(
    opts: &JointOptions,
    blender: &Path,
    capture: &Capture,
    (scene, mesh): (&Path, &Path),
    found: &SearchResult,
) -> Result<(FullSize, PathBuf)> {
    let dir = opts.out.join("captures").join(capture.folder());
    let setting = FullSizeSetting {
        blender,
        backend: &opts.backend,
        timeouts: opts.timeouts,
        reward: opts.reward,
        target: &capture.micrograph,
        out: &dir,
    };
    let params = View::params_of(&capture.set, &found.best_params);
    let full = FullSize::render(&setting, scene, mesh, &params)?;
    let (figure, _) = write_comparison(&capture.micrograph, &full.image, &dir)?;
    Ok((full, figure))
}

/// `convergence.png`: the best total distance against renders.
fn write_convergence(opts: &JointOptions, found: &SearchResult, size: (u32, u32)) -> Result<PathBuf> {
    let convergence = opts.out.join("convergence.png");
    LineChart {
        title: format!(
            "{} on the {} reward over {} captures: the best point against renders{}",
            opts.method.name(),
            opts.reward,
            found.per_capture.len().max(1),
            if crate::interrupt::requested() { " (interrupted)" } else { "" }
        ),
        x_label: "renders (all captures)".into(),
        y_label: format!("{}, summed over the captures", opts.reward.distance_name()),
        series: vec![Series {
            name: format!("{} at {}×{}", opts.method.name(), size.0, size.1),
            points: found.best_so_far.iter().map(|&(n, d)| (n as f64, d)).collect(),
            mark: Mark::LineAndDots,
        }],
    }
    .write_png(&convergence, (900, 550))?;
    Ok(convergence)
}

impl std::fmt::Display for JointReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let d = self.reward.distance_name();
        writeln!(
            f,
            "{} over {} renders ({} captures): best {d} {:.5} in all, at {}×{}, {} spp",
            self.method.name(),
            self.renders,
            self.captures.len(),
            self.best_distance,
            self.search_resolution.0,
            self.search_resolution.1,
            self.search_samples
        )?;
        if self.resumed_renders > 0 {
            writeln!(
                f,
                "resumed: {} renders of the stopped search replayed from its journal",
                self.resumed_renders
            )?;
        }
        if self.interrupted {
            writeln!(
                f,
                "interrupted: the best of the renders made is kept; the full-size renders were not made \
                 (the same command resumes the search)"
            )?;
        }
        writeln!(
            f,
            "  {:<16} {:>12} {:>14} {:>10} {:>9}",
            "capture", "search", "full size", "KL", "explained"
        )?;
        let or_dash = |v: Option<f64>| v.map_or("—".to_string(), |v| format!("{v:.5}"));
        for c in &self.captures {
            writeln!(
                f,
                "  {:<16} {:>12} {:>14} {:>10} {:>9}",
                c.name,
                or_dash(c.search_distance),
                or_dash(c.full_size_distance),
                or_dash(c.full_size_kl),
                c.fit.map_or("—".to_string(), |fit| fit.share())
            )?;
        }
        for c in self.captures.iter().filter(|c| c.fit.is_some_and(|fit| !fit.explains)) {
            writeln!(
                f,
                "WARNING: capture {:?}: the twin does not explain its micrograph (under {:.0} % of its structure): \
                 check that it shows the capture scene's field of view at its exposure",
                c.name,
                100.0 * crate::align::Fit::EXPLAINS
            )?;
        }
        let errors = self.recovery.as_ref().map(AgainstTruth::best);
        for (name, value) in &self.best_params {
            let truth = errors.and_then(|r| r.parameters.iter().find(|p| &p.name == name));
            let truth = truth.map_or(String::new(), |p| {
                format!("  truth {:>9.4}, {:>5.1} % of its range off", p.truth, 100.0 * p.error)
            });
            writeln!(f, "  {name:<20} {value:>10.4}{truth}")?;
        }
        if let Some(r) = &self.recovery {
            writeln!(f, "  against the truth ({}): {}", r.target_params.display(), r.search)?;
        }
        let expected = match self.captures.len() {
            1 => crate::align::captures::MeasuredPrediction::ONE_VIEW,
            _ => crate::align::captures::MeasuredPrediction::TWO_VIEWS,
        };
        writeln!(f, "  ({})", expected.line())?;
        write!(
            f,
            "wrote {}",
            self.files.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
        )
    }
}

impl super::JournalKey for JointOptions {
    fn method(&self) -> Method {
        self.method
    }
    fn reward(&self) -> Reward {
        self.reward
    }
    fn seed(&self) -> u64 {
        self.seed
    }
}
