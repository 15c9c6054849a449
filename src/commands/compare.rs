//! `tgv-twin compare`: how close each run's best render came to the target
//! (the paper's Fig. 5), per-channel histogram overlays, an image strip, and
//! black-box baselines (random search, CMA-ES) at a given render budget with
//! their best-so-far curves against the runs'.

use std::fmt;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde::Serialize;

use super::align::search;
use crate::align::search::SearchResult;
use crate::align::Method;
use crate::report::figure::{BarChart, LineChart, Mark, Series};
use crate::rl::run::{sha256_file, RunDir};
use crate::twin::{self, Histogram, Physical, Renderer, RendererOptions};

#[derive(Debug, Clone)]
pub struct CompareOptions {
    pub target: PathBuf,
    pub runs: Vec<PathBuf>,
    pub out: PathBuf,
    /// Renders for each baseline (0: none), in the last run's scene.
    pub baseline_budget: usize,
    pub seed: u64,
    pub blender: Option<PathBuf>,
    /// Where and on what the workers render (default: local, the scene's device).
    pub backend: crate::twin::Backend,
    pub workers: usize,
}

#[derive(Debug, Serialize)]
pub struct RunResult {
    pub run: PathBuf,
    pub stage: String,
    pub kl: f64,
    pub params: Physical,
    pub image: PathBuf,
}

#[derive(Debug, Serialize)]
pub struct Comparison {
    pub target: PathBuf,
    pub runs: Vec<RunResult>,
    pub baselines: Vec<SearchResult>,
    /// The paper's KL of each baseline's best render (its `best_kl` is the
    /// distance of the reward it minimised).
    pub baseline_kls: Vec<f64>,
    pub noise: NoiseCheck,
    /// Random search's renders taken from the render cache, and where it is.
    pub cached: Option<CachedRenders>,
    pub files: Vec<PathBuf>,
}

/// Random search's points and seeds do not depend on the target, so its
/// renders in one scene and mesh are kept (`twin::RenderCache`) and the next
/// micrograph's random search takes them from there.
#[derive(Debug, Serialize)]
pub struct CachedRenders {
    pub dir: PathBuf,
    pub renders: usize,
}

/// Renders this much noisier than the target are flagged.
const NOISIER: f64 = 1.25;

/// The target's noise and the runs' best renders' (mean), standard deviation
/// in 8-bit levels (`twin::noise::estimate_noise`). A histogram's width is
/// mostly noise where the glass is flat, so against a less noisy target the KL
/// is lowest at scenes that render less noisy, not at the truth: at `run`'s 4
/// samples the truth scores 2.4–12 × the best KL found (BENCHMARKS.md, "The
/// paper's two stages").
#[derive(Debug, Serialize)]
pub struct NoiseCheck {
    pub target: f64,
    pub renders: f64,
}

impl NoiseCheck {
    fn of(target: &Path, renders: &[PathBuf]) -> Result<Self> {
        let noise = |p: &Path| -> Result<f64> { Ok(twin::noise::estimate_noise(&twin::load_rgb(p)?)) };
        let levels: Vec<f64> = renders.iter().map(|p| noise(p)).collect::<Result<_>>()?;
        Ok(Self { target: noise(target)?, renders: levels.iter().sum::<f64>() / levels.len().max(1) as f64 })
    }

    pub fn renders_noisier(&self) -> bool {
        self.renders > NOISIER * self.target
    }
}

impl fmt::Display for NoiseCheck {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "noise: target {:.1} levels, the best renders {:.1}", self.target, self.renders)?;
        if self.renders_noisier() {
            write!(
                f,
                ". The renders are noisier than the target, so the KL is lowest where a scene renders \
                 less noisy, not at the target's parameters: the parameters found are biased \
                 (more --samples lessen it, at their cost; BENCHMARKS.md, \"The paper's two stages\")"
            )?;
        }
        Ok(())
    }
}

impl fmt::Display for Comparison {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "KL(target ‖ best render) against {}:", self.target.display())?;
        for r in &self.runs {
            writeln!(f, "  {:<30} {:<10} {:.5}", r.run.display(), r.stage, r.kl)?;
        }
        for (b, kl) in self.baselines.iter().zip(&self.baseline_kls) {
            let minimised = match b.reward {
                crate::align::Reward::Histogram => String::new(),
                r => format!(", minimising {r}: {:.5}", b.best_kl),
            };
            writeln!(f, "  {:<30} {:<10} {kl:.5}  ({} renders{minimised})", b.method, "", b.renders)?;
        }
        if let Some(c) = self.cached.as_ref().filter(|c| c.renders > 0) {
            writeln!(
                f,
                "  (random search took {} of its renders from {}: its points do not depend on the target)",
                c.renders,
                c.dir.display()
            )?;
        }
        writeln!(f, "{}", self.noise)?;
        write!(
            f,
            "wrote {}",
            self.files.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
        )
    }
}

/// The images side by side at the smallest one's height.
pub(crate) fn strip(images: &[PathBuf], out: &Path) -> Result<()> {
    let loaded: Vec<image::RgbImage> = images.iter().map(|p| twin::load_rgb(p)).collect::<Result<_, _>>()?;
    super::twin::strip_images(&loaded, out)
}

/// A run's name in figures: its folder's name.
fn run_label(run: &Path) -> String {
    run.file_name().map_or_else(|| run.display().to_string(), |n| n.to_string_lossy().into_owned())
}

/// Best KL so far against renders: each training stage (from the runs'
/// metrics, where they were trained against this target) and each baseline.
/// Returns false, drawing nothing, when there is no curve.
fn convergence(opts: &CompareOptions, baselines: &[SearchResult], out: &Path) -> Result<bool> {
    let target_sha = sha256_file(&opts.target)?;
    let mut series: Vec<Series> = Vec::new();
    for run in &opts.runs {
        let dir = RunDir::at(run);
        if !dir.read_info().is_ok_and(|i| i.target_sha256 == target_sha) {
            continue;
        }
        let mut stages: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
        for line in dir.read_metrics()? {
            if !line.best_kl.is_finite() {
                continue;
            }
            let point = (line.stats.total_steps as f64, line.best_kl);
            match stages.iter_mut().find(|(name, _)| *name == line.stage) {
                Some((_, points)) => points.push(point),
                None => stages.push((line.stage.clone(), vec![point])),
            }
        }
        let label = run_label(run);
        for (stage, points) in stages {
            // A stage-2 run folder starts as a copy of stage 1's: draw that history once.
            if !series.iter().any(|s| s.points == points) {
                series.push(Series {
                    name: format!("PPO {stage} ({label})"),
                    points,
                    mark: Mark::LineAndDots,
                });
            }
        }
    }
    for b in baselines {
        let points = b.best_so_far.iter().map(|&(n, kl)| (n as f64, kl)).collect();
        series.push(Series { name: b.method.clone(), points, mark: Mark::Line });
    }
    series.retain(|s| !s.points.is_empty());
    if series.is_empty() {
        return Ok(false);
    }
    LineChart {
        title: "Best KL so far against the render budget".into(),
        x_label: "renders (environment steps; stage 2 continues stage 1's count)".into(),
        y_label: "best KL(target ‖ render) so far".into(),
        series,
    }
    .write_png(out, (1000, 600))?;
    Ok(true)
}

/// Random search and CMA-ES, `baseline_budget` renders each, in the last
/// run's scene; random search's renders kept in and taken from the cache.
fn run_baselines(opts: &CompareOptions) -> Result<(Vec<SearchResult>, Option<CachedRenders>)> {
    let last = opts.runs.last().context("give at least one run")?;
    let info = RunDir::at(last).read_info()?;
    let blender = opts.blender.clone().unwrap_or(info.blender.clone());
    let mut renderer = Renderer::start(
        &RendererOptions::new(&blender, &info.scene, &info.mesh, &opts.out.join("renders"))
            .workers(opts.workers)
            .backend(opts.backend.clone()),
    )?;
    // The baselines minimise what the run's agent did.
    let objective =
        crate::align::Objective::for_renderer(&renderer, info.reward, &opts.target, info.mask.as_deref())?;
    let (mut baselines, mut cached) = (Vec::new(), None);
    for method in [Method::Random, Method::CmaEs] {
        tracing::info!("{} over {} renders", method.name(), opts.baseline_budget);
        let mut cache = crate::commands::cache_dir().filter(|_| method == Method::Random);
        if let Some(root) = &cache {
            // The cache saves time only: where it cannot be used, random search renders.
            match renderer.cache_in(root) {
                Ok(c) => cached = Some(CachedRenders { dir: c.dir().to_owned(), renders: 0 }),
                Err(e) => {
                    tracing::warn!(
                        "the render cache in {} cannot be used ({e}): rendering without it",
                        root.display()
                    );
                    cache = None;
                }
            }
        }
        let (found, mut back) = search(method, renderer, &objective, opts.baseline_budget, opts.seed, None)?;
        if let Some(c) = cached.as_mut().filter(|_| cache.is_some()) {
            c.renders = back.stop_caching();
            tracing::info!(cache = %c.dir.display(), "random search took {} of its renders from the cache", c.renders);
        }
        // A baseline cut short would compare fewer renders than it says.
        if found.interrupted {
            bail!(
                "interrupted: {} stopped after {} of {} renders",
                found.method,
                found.renders,
                opts.baseline_budget
            );
        }
        baselines.push(found);
        renderer = back;
    }
    Ok((baselines, cached))
}

/// A trained run's best (its `best.json` and `best.png`) and its KL to `target`.
fn run_result(run: &Path, target: &Histogram) -> Result<RunResult> {
    let best_path = run.join("best.json");
    let best: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&best_path)
            .with_context(|| format!("{}: no best.json: train it first", run.display()))?,
    )
    .with_context(|| format!("{}", best_path.display()))?;
    let image = run.join("best.png");
    let kl = target.kl_from(&Histogram::of_file(&image)?);
    Ok(RunResult {
        run: run.to_owned(),
        stage: best["stage"].as_str().unwrap_or("").to_string(),
        kl,
        params: serde_json::from_value(best["params"].clone()).unwrap_or_default(),
        image,
    })
}

/// `histograms_<run>.png` in `out`: the target's histogram and a run's best's, per channel.
fn histograms_figure(target: &Histogram, r: &RunResult, out: &Path) -> Result<PathBuf> {
    let label = run_label(&r.run);
    let h = Histogram::of_file(&r.image)?;
    let mut series: Vec<Series> = Vec::new();
    for (c, name) in ["red", "green", "blue"].iter().enumerate() {
        let pts = |hist: &Histogram| (0..256).map(|i| (i as f64, hist.0[256 * c + i])).collect();
        series.push(Series { name: format!("{name}: target"), points: pts(target), mark: Mark::Dots });
        series.push(Series { name: format!("{name}: {label}"), points: pts(&h), mark: Mark::Line });
    }
    let path = out.join(format!("histograms_{label}.png"));
    LineChart {
        title: format!("Per-channel histograms, target against {label} (KL {:.4})", r.kl),
        x_label: "8-bit value".into(),
        y_label: "fraction of the 3·pixels values".into(),
        series,
    }
    .write_png(&path, (1000, 600))?;
    Ok(path)
}

/// `tgv-twin compare`: each run's best against the target beside random
/// search and CMA-ES at the same budget, with the figures and `compare.json`.
pub fn compare(opts: &CompareOptions) -> Result<Comparison> {
    let target = Histogram::of_file(&opts.target)?;
    std::fs::create_dir_all(&opts.out).with_context(|| format!("creating {}", opts.out.display()))?;
    let runs: Vec<RunResult> = opts.runs.iter().map(|run| run_result(run, &target)).collect::<Result<_>>()?;
    let (baselines, cached) =
        if opts.baseline_budget > 0 { run_baselines(opts)? } else { (Vec::new(), None) };
    // Fig. 5 compares the paper's KL, whatever the baselines minimised.
    let baseline_kls: Vec<f64> = baselines
        .iter()
        .map(|b| Ok(target.kl_from(&Histogram::of_file(&b.best_image)?)))
        .collect::<Result<_>>()?;

    let mut files = Vec::new();
    let label = |r: &RunResult| run_label(&r.run);
    let mut bars: Vec<(String, f64)> = runs.iter().map(|r| (label(r), r.kl)).collect();
    bars.extend(baselines.iter().zip(&baseline_kls).map(|(b, &kl)| (b.method.clone(), kl)));
    let kl_png = opts.out.join("kl.png");
    BarChart {
        title: "KL divergence between the target micrograph and the best render".into(),
        y_label: "KL(target ‖ render)".into(),
        bars,
    }
    .write_png(&kl_png, (900, 600))?;
    files.push(kl_png);
    for r in &runs {
        files.push(histograms_figure(&target, r, &opts.out)?);
    }
    let convergence_png = opts.out.join("convergence.png");
    if convergence(opts, &baselines, &convergence_png)? {
        files.push(convergence_png);
    }
    let strip_png = opts.out.join("strip.png");
    let mut images = vec![opts.target.clone()];
    images.extend(runs.iter().map(|r| r.image.clone()));
    strip(&images, &strip_png)?;
    files.push(strip_png);
    let json = opts.out.join("compare.json");
    files.push(json.clone());
    let noise = NoiseCheck::of(&opts.target, &runs.iter().map(|r| r.image.clone()).collect::<Vec<_>>())?;
    if noise.renders_noisier() {
        tracing::warn!(
            target = noise.target,
            renders = noise.renders,
            "the renders are noisier than the target: the KL's minimum is biased"
        );
    }
    let comparison =
        Comparison { target: opts.target.clone(), runs, baselines, baseline_kls, noise, cached, files };
    crate::io_util::write_json(&json, &comparison)?;
    Ok(comparison)
}

#[cfg(test)]
mod tests {
    use super::NoiseCheck;

    #[test]
    fn renders_noisier_than_the_target_are_named_as_a_bias() {
        let noisier = NoiseCheck { target: 7.4, renders: 12.0 };
        assert!(noisier.renders_noisier());
        assert!(noisier.to_string().contains("the parameters found are biased"), "{noisier}");
        let alike = NoiseCheck { target: 7.4, renders: 8.0 };
        assert!(!alike.renders_noisier());
        assert_eq!(alike.to_string(), "noise: target 7.4 levels, the best renders 8.0");
    }
}
