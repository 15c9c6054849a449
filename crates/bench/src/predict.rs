//! The bench's predict section: what the aligned parameters are worth in
//! worlds they were not aligned in. Targets are drawn as the recovery
//! section's (the same seed, the middle 80 % of each range); each is aligned
//! by CMA-ES on `regions` over 1,000 renders in all, once to one micrograph
//! (the calibrated scene, pitch 165) and once to a capture set of two (that
//! and the shipped pitch-150 view, where the stage shows around the array).
//! The aligned parameters and the truth are then rendered at full size in
//! each world; a world's ratio is KL(truth ‖ aligned) over the floor
//! KL(truth ‖ truth at another seed). The middle of every range, which no
//! search found, is judged beside them: the yardstick of both the parameter
//! errors and the worlds' ratios.
//!
//! Each search's best is appended to `predict.jsonl` as it ends (`jsonl`), so
//! that a stopped bench resumes where it stopped (the searches are the long part).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

use super::targets::draw_targets;
use super::{leak, section_dir, Figure, Target};
use tgv_twin::align::driver::{search_views, JointSearch};
use tgv_twin::align::search::View;
use tgv_twin::align::{Objective, Recovery, Reward};
use tgv_twin::commands::scene_at_size;
use tgv_twin::geometry::{template_mesh, TgvParams, TgvProfile};
use tgv_twin::report::figure::GroupedBars;
use tgv_twin::twin::{load_rgb, Histogram, Physical, RenderJob, Renderer, RendererOptions, SceneSpec};

pub const TARGETS: usize = 5;
/// Renders per alignment, for the whole capture set (the 1,000).
pub const BUDGET: usize = 1000;
const SEARCH_SIZE: (u32, u32) = (128, 96);
const SEARCH_SAMPLES: u32 = 16;
/// The micrographs' samples: 4× the search's, so that their noise is not the search's.
const TARGET_SAMPLES: u32 = 64;
/// The worlds are judged at the shipped full size and samples.
const WORLD_SAMPLES: u32 = 64;
const REWARD: Reward = Reward::Regions;
/// The prediction's target: within 2 × the floor's KL in every world.
const RATIO_TARGET: f64 = 2.0;

/// A world the twin renders: a scene (by its array's pitch) and a via.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum World {
    /// The calibrated scene, pitch 165: the array fills the view.
    Calibrated,
    /// The shipped scene, pitch 150: the stage shows around the array.
    Shipped,
    /// Pitch 135: more stage, smaller array.
    Pitch135,
    /// The calibrated scene with a wider, straighter via.
    OtherVia,
    /// Pitch 135 and the other via.
    Both,
}

impl World {
    const ALL: [World; 5] =
        [World::Calibrated, World::Shipped, World::Pitch135, World::OtherVia, World::Both];

    fn name(self) -> &'static str {
        match self {
            World::Calibrated => "pitch 165 (calibrated)",
            World::Shipped => "pitch 150 (shipped)",
            World::Pitch135 => "pitch 135",
            World::OtherVia => "another via, pitch 165",
            World::Both => "another via, pitch 135",
        }
    }

    fn pitch(self) -> f64 {
        match self {
            World::Calibrated | World::OtherVia => 165.0,
            World::Shipped => 150.0,
            World::Pitch135 | World::Both => 135.0,
        }
    }

    fn other_via(self) -> bool {
        matches!(self, World::OtherVia | World::Both)
    }
}

/// The capture sets compared, by the worlds photographed. The empty set is
/// the yardstick: no search, the middle of every range.
const SETS: [(&str, &[World]); 3] = [
    ("one view", &[World::Calibrated]),
    ("two views", &[World::Calibrated, World::Shipped]),
    (NO_SEARCH, &[]),
];
const NO_SEARCH: &str = "no search (the middle of every range)";

/// One search's outcome, as `predict.jsonl` keeps it.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Aligned {
    target: usize,
    set: String,
    budget: usize,
    renders: usize,
    best: Physical,
    mean_error: f64,
    worst_error: f64,
    worst_parameter: String,
}

/// The section's scenes and meshes, written into its folder.
struct Worlds {
    dir: PathBuf,
    paper_via: PathBuf,
    other_via: PathBuf,
}

impl Worlds {
    fn write(dir: &Path, paper_via: PathBuf) -> Result<Self> {
        let other_via = dir.join("other_via.obj");
        // Wider and straighter than the paper's (44.6 / 25.2 / 45.5 µm).
        let wider = TgvParams { d_top: 52.0, d_waist: 38.0, d_bottom: 52.0, ..TgvParams::default() };
        template_mesh(&TgvProfile::new(wider)?, 64, 8).write(&other_via)?;
        Ok(Self { dir: dir.to_owned(), paper_via, other_via })
    }

    /// `world`'s scene at `size` and `samples`: the shipped scene with the
    /// world's pitch (and a half-pitch margin) in the microscope's fixed field.
    fn scene(&self, world: World, size: (u32, u32), samples: u32) -> Result<PathBuf> {
        let folder = self.dir.join(format!("scenes/{}x{}_{samples}/{}", size.0, size.1, world.pitch()));
        std::fs::create_dir_all(&folder)?;
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(tgv_twin::twin::default_scene())?)?;
        v["name"] = format!("pitch_{}", world.pitch()).into();
        v["array"]["pitch_x"] = world.pitch().into();
        v["array"]["pitch_y"] = world.pitch().into();
        v["array"]["margin"] = (world.pitch() / 2.0).into();
        let base = folder.join("base.json");
        std::fs::write(&base, serde_json::to_string_pretty(&v)?)?;
        scene_at_size(&base, &folder, size, samples)
    }

    fn mesh(&self, world: World) -> &Path {
        if world.other_via() {
            &self.other_via
        } else {
            &self.paper_via
        }
    }

    /// A renderer of `world` at `size` and `samples`, with its hole mask.
    fn start(
        &self,
        blender: &Path,
        world: World,
        size: (u32, u32),
        samples: u32,
        workers: usize,
    ) -> Result<(Renderer, image::GrayImage)> {
        let scene = self.scene(world, size, samples)?;
        let out = scene.parent().expect("in its folder").join(if world.other_via() {
            "renders-other-via"
        } else {
            "renders"
        });
        let renderer =
            Renderer::start(&RendererOptions::new(blender, &scene, self.mesh(world), &out).workers(workers))?;
        let mask = renderer.hole_mask()?;
        Ok((renderer, mask))
    }
}

/// The predict section over the first `targets` targets, `budget` renders per alignment.
pub fn bench_predict(blender: &Path, dir: &Path, targets: usize, budget: usize) -> Result<Vec<Figure>> {
    anyhow::ensure!(targets >= 1, "--predict-targets must be at least 1");
    let (dir, paper_via) = section_dir(dir, "predict")?;
    let worlds = Worlds::write(&dir, paper_via)?;
    let spec = SceneSpec::load(&worlds.scene(World::Calibrated, SEARCH_SIZE, SEARCH_SAMPLES)?)?;
    let truths = draw_targets(&spec, targets)?;
    let log = dir.join("predict.jsonl");
    // A log of another budget is another study's: only this budget's searches are reused.
    let mut done: Vec<Aligned> =
        super::jsonl::read::<Aligned>(&log)?.into_iter().filter(|a| a.budget == budget).collect();
    let search = start_searches(blender, &worlds)?;
    for (k, truth) in truths.iter().enumerate() {
        // Each world photographed, at the search's size with 4× its samples (seed 1000 + k).
        let mut micrographs: BTreeMap<World, image::RgbImage> = BTreeMap::new();
        for (s, (name, set)) in SETS.iter().enumerate() {
            if done.iter().any(|a| a.target == k && a.set == *name) {
                continue;
            }
            if set.is_empty() {
                done.push(middle_of_ranges(k, truth, (&spec, budget))?);
                continue;
            }
            for &w in *set {
                if let std::collections::btree_map::Entry::Vacant(slot) = micrographs.entry(w) {
                    let renderer = &search[&(s, w)].0;
                    let job = RenderJob {
                        samples: Some(TARGET_SAMPLES),
                        ..RenderJob::new(truth.clone(), format!("target{k}.png"), 1000 + k as u64)
                    };
                    slot.insert(load_rgb(&renderer.render(vec![job])?.remove(0).path)?);
                }
            }
            let aligned = align_target(&search, s, &micrographs, (k, truth), (&spec, budget))?;
            super::jsonl::append(&log, &aligned)?;
            done.push(aligned);
        }
    }
    drop(search);
    let ratios = judge_worlds(blender, &worlds, &truths, &done)?;
    let figures = summarize(&done, &ratios, targets);
    draw_predict(&dir.join("predict.png"), &ratios, (targets, budget))?;
    Ok(figures)
}

static NOTHING: Physical = Physical::new();

/// The searches' renderers by (set, world) with their hole masks: the one
/// view's with both workers, the two views' sharing the cores.
type Searches = BTreeMap<(usize, World), (Renderer, image::GrayImage)>;

fn start_searches(blender: &Path, worlds: &Worlds) -> Result<Searches> {
    let mut search = Searches::new();
    for (s, (_, set)) in SETS.iter().enumerate() {
        for &w in *set {
            let (renderer, mask) = if set.len() == 1 {
                worlds.start(blender, w, SEARCH_SIZE, SEARCH_SAMPLES, 2)?
            } else {
                let scene = worlds.scene(w, SEARCH_SIZE, SEARCH_SAMPLES)?;
                let out = scene.parent().expect("in its folder").join(format!("renders-set{s}"));
                let r = Renderer::start(
                    &RendererOptions::new(blender, &scene, worlds.mesh(w), &out).sharing(set.len()),
                )?;
                let m = r.hole_mask()?;
                (r, m)
            };
            search.insert((s, w), (renderer, mask));
        }
    }
    Ok(search)
}

/// Target `k` aligned by CMA-ES to set `s`'s micrographs for `budget` renders, and its errors.
fn align_target(
    search: &Searches,
    s: usize,
    micrographs: &BTreeMap<World, image::RgbImage>,
    (k, truth): (usize, &Physical),
    (spec, budget): (&SceneSpec, usize),
) -> Result<Aligned> {
    let (name, set) = SETS[s];
    let objectives: Vec<Objective> = set
        .iter()
        .map(|w| {
            let (renderer, mask) = &search[&(s, *w)];
            Objective::new(REWARD, &micrographs[w], Some(mask.clone()), renderer.size())
        })
        .collect::<Result<_, _>>()?;
    let views: Vec<View> = set
        .iter()
        .zip(&objectives)
        .map(|(w, o)| View { name: w.name(), renderer: &search[&(s, *w)].0, objective: o, set: &NOTHING })
        .collect();
    let found = search_views(JointSearch::CmaEs, &views, budget, k as u64, None)?;
    if found.interrupted {
        bail!("interrupted: target {k}, {name} stopped after {} renders", found.renders);
    }
    let recovery = Recovery::of(spec, truth, &found.best_params, None)?;
    let worst = recovery.parameters.iter().max_by(|a, b| a.error.total_cmp(&b.error));
    let aligned = Aligned {
        target: k,
        set: name.into(),
        budget,
        renders: found.renders,
        best: found.best_params.clone(),
        mean_error: recovery.mean,
        worst_error: recovery.worst,
        worst_parameter: worst.map(|p| p.name.clone()).unwrap_or_default(),
    };
    tracing::info!(
        target = k,
        set = name,
        mean_error = aligned.mean_error,
        worst = aligned.worst_error,
        "aligned"
    );
    Ok(aligned)
}

/// [`NO_SEARCH`]'s entry for target `k`: not logged, as it renders nothing.
fn middle_of_ranges(k: usize, truth: &Physical, (spec, budget): (&SceneSpec, usize)) -> Result<Aligned> {
    let recovery = Recovery::of_middle(spec, truth)?;
    let worst = recovery.worst_parameter().map(|p| p.name.clone()).unwrap_or_default();
    Ok(Aligned {
        target: k,
        set: NO_SEARCH.into(),
        budget,
        renders: 0,
        best: spec.middle(),
        mean_error: recovery.mean,
        worst_error: recovery.worst,
        worst_parameter: worst,
    })
}

/// Every target's aligned parameters (each set's) and its truth rendered in
/// every world at full size: (set, world) → each target's KL ratio to the floor.
fn judge_worlds(
    blender: &Path,
    worlds: &Worlds,
    truths: &[Physical],
    done: &[Aligned],
) -> Result<BTreeMap<(String, World), Vec<f64>>> {
    let mut ratios: BTreeMap<(String, World), Vec<f64>> = BTreeMap::new();
    for world in World::ALL {
        let (renderer, _) = worlds.start(blender, world, (0, 0), WORLD_SAMPLES, 2)?;
        for (k, truth) in truths.iter().enumerate() {
            let aligned: Vec<&Aligned> = SETS
                .iter()
                .filter_map(|(name, _)| done.iter().find(|a| a.target == k && a.set == *name))
                .collect();
            let mut jobs = vec![
                RenderJob::new(truth.clone(), format!("truth{k}.png"), 2000 + k as u64),
                RenderJob::new(truth.clone(), format!("floor{k}.png"), 3000 + k as u64),
            ];
            jobs.extend(aligned.iter().enumerate().map(|(i, a)| {
                RenderJob::new(a.best.clone(), format!("aligned{k}_{i}.png"), 4000 + k as u64)
            }));
            let images = renderer
                .render(jobs)?
                .iter()
                .map(|r| Ok(Histogram::of_rgb(&load_rgb(&r.path)?)))
                .collect::<Result<Vec<_>>>()?;
            let floor = images[0].kl_from(&images[1]);
            for (a, h) in aligned.iter().zip(&images[2..]) {
                let ratio = images[0].kl_from(h) / floor;
                tracing::info!(target = k, set = %a.set, world = world.name(), ratio, "predicted");
                ratios.entry((a.set.clone(), world)).or_default().push(ratio);
            }
        }
    }
    Ok(ratios)
}

fn summarize(done: &[Aligned], ratios: &BTreeMap<(String, World), Vec<f64>>, targets: usize) -> Vec<Figure> {
    let mut figures = Vec::new();
    for (name, set) in SETS {
        let of: Vec<&Aligned> = done.iter().filter(|a| a.set == name && a.target < targets).collect();
        let n = of.len().max(1) as f64;
        // The yardstick is measured against nothing.
        let target = |t: Target| if set.is_empty() { Target::None } else { t };
        figures.push(Figure::new(
            leak(format!("predict, {name}: mean parameter error, {} targets", of.len())),
            of.iter().map(|a| a.mean_error).sum::<f64>() / n,
            "",
            target(Target::AtMost(0.05)),
        ));
        figures.push(Figure::new(
            leak(format!("predict, {name}: worst parameter error")),
            of.iter().map(|a| a.worst_error).fold(0.0, f64::max),
            "",
            target(Target::AtMost(0.10)),
        ));
        for world in World::ALL {
            let Some(r) = ratios.get(&(name.to_string(), world)) else { continue };
            let seen = if set.contains(&world) { "aligned in" } else { "held out" };
            let mut sorted = r.clone();
            sorted.sort_by(f64::total_cmp);
            figures.push(Figure::new(
                leak(format!("predict, {name}: {} ({seen}), median KL / floor", world.name())),
                sorted[sorted.len() / 2],
                "×",
                Target::None,
            ));
            figures.push(Figure::new(
                leak(format!("predict, {name}: {} ({seen}), worst KL / floor", world.name())),
                *sorted.last().expect("a target"),
                "×",
                target(Target::AtMost(RATIO_TARGET)),
            ));
        }
    }
    figures
}

/// The worst KL ratio per world, one bar per capture set, against 2 ×.
fn draw_predict(
    path: &Path,
    ratios: &BTreeMap<(String, World), Vec<f64>>,
    (targets, budget): (usize, usize),
) -> Result<()> {
    let worst = |set: &str, w: World| {
        ratios.get(&(set.to_string(), w)).map_or(f64::NAN, |r| r.iter().copied().fold(0.0, f64::max))
    };
    GroupedBars {
        title: format!("Each world's KL from the truth over its noise floor, worst of {targets} targets, aligned by CMA-ES over {budget} renders"),
        y_label: "KL(truth ‖ aligned) / KL(truth ‖ truth at another seed), log".into(),
        groups: World::ALL.iter().map(|w| w.name().to_string()).collect(),
        series: SETS.iter().map(|(name, set)| {
            let label = match set {
                [] => name.to_string(),
                _ => format!("{name}: {}", set.iter().map(|w| w.name()).collect::<Vec<_>>().join(" + ")),
            };
            (label, World::ALL.iter().map(|w| worst(name, *w)).collect())
        }).collect(),
        threshold: Some(("2 × the floor".into(), RATIO_TARGET)),
        range: (0.5, 50000.0),
    }
    .write_png(path, (1300, 700))?;
    Ok(())
}
