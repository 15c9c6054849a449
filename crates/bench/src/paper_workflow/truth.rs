//! What the truth itself scores, and every method's best rendered again at
//! the micrograph's own samples: where the searches' KL is biased.

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use super::{slug, Targets, SETTINGS, TARGET_SAMPLES};
use crate::{jsonl, leak, Figure, Target};
use tgv_twin::commands::PipelineOptions;
use tgv_twin::twin::{Histogram, Physical, RenderJob, Renderer};

/// Seeds of the truth's own renders at the search's samples.
const TRUTH_SEEDS: [u64; 3] = [1, 2, 3];

/// What the truth itself scores against its micrograph: at the searches'
/// samples (where every search renders, so the lowest KL a search can find
/// at the truth) and at the micrograph's own (another seed: the floor).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(super) struct TruthKl {
    pub(super) target: String,
    /// KL at the searches' samples, one per [`TRUTH_SEEDS`].
    at_search_samples: Vec<f64>,
    /// KL at [`TARGET_SAMPLES`], another seed than the micrograph's.
    pub(super) floor: f64,
}

impl TruthKl {
    pub(super) fn at_search(&self) -> f64 {
        self.at_search_samples.iter().sum::<f64>() / self.at_search_samples.len().max(1) as f64
    }
}

/// The truth rendered again, at the searches' samples and at the
/// micrograph's, kept in `truth_kl.jsonl` once measured.
pub(super) fn truths_own_kls(base: &PipelineOptions, targets: &Targets) -> Result<Vec<TruthKl>> {
    let Targets { truths, micrographs, .. } = targets;
    let log = base.out.join("truth_kl.jsonl");
    let mut done: Vec<TruthKl> = jsonl::read(&log)?;
    let todo: Vec<usize> =
        (0..truths.len()).filter(|&k| !done.iter().any(|t| t.target == truths[k].0)).collect();
    if todo.is_empty() {
        return Ok(done);
    }
    let renderer = targets.renderer(base, &base.out.join("truths"))?;
    for k in todo {
        let (name, truth) = &truths[k];
        let mut jobs: Vec<RenderJob> = TRUTH_SEEDS
            .iter()
            .map(|&seed| RenderJob::new(truth.clone(), format!("{}_{seed}.png", slug(name)), seed))
            .collect();
        jobs.push(RenderJob {
            samples: Some(TARGET_SAMPLES),
            ..RenderJob::new(truth.clone(), format!("{}_floor.png", slug(name)), 5_000 + k as u64)
        });
        let target = Histogram::of_file(&micrographs[k])?;
        let kls: Vec<f64> = renderer
            .render(jobs)?
            .iter()
            .map(|r| Ok(target.kl_from(&Histogram::of_file(&r.path)?)))
            .collect::<Result<_>>()?;
        let (search, floor) = kls.split_at(TRUTH_SEEDS.len());
        let record = TruthKl { target: name.clone(), at_search_samples: search.to_vec(), floor: floor[0] };
        tracing::info!(
            target = name.as_str(),
            at_search = record.at_search(),
            floor = record.floor,
            "the truth's own KL"
        );
        jsonl::append(&log, &record)?;
        done.push(record);
    }
    Ok(done)
}

/// One target's bests (each setting's stages, random search, CMA-ES) rendered
/// again at the micrograph's own samples: which scene is nearest once the
/// searches' noise no longer pays for a wrong one.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(super) struct Rescored {
    target: String,
    /// (method, KL at [`TARGET_SAMPLES`], its best KL where it was searched).
    methods: Vec<(String, f64, f64)>,
}

/// The label of a setting's stage in the rescored log.
fn stage_label(stage: &str, setting: &str) -> String {
    format!("{stage}, {setting}")
}

/// Every target's bests, from the settings' `compare.json`, rendered at
/// [`TARGET_SAMPLES`] (one seed per target), kept in `rescored.jsonl`.
pub(super) fn rescore(base: &PipelineOptions, targets: &Targets) -> Result<Vec<Rescored>> {
    let Targets { truths, micrographs, .. } = targets;
    let log = base.out.join("rescored.jsonl");
    let mut done: Vec<Rescored> = jsonl::read(&log)?;
    let mut renderer: Option<Renderer> = None;
    for (k, (name, _)) in truths.iter().enumerate() {
        if done.iter().any(|r| &r.target == name) {
            continue;
        }
        let mut bests: Vec<(String, Physical, f64)> = Vec::new();
        for (setting, _) in SETTINGS {
            let file = base.out.join(slug(name)).join(slug(setting)).join("compare/compare.json");
            let Ok(text) = std::fs::read_to_string(&file) else { continue };
            let cmp: serde_json::Value =
                serde_json::from_str(&text).with_context(|| format!("{}: not JSON", file.display()))?;
            for run in cmp["runs"].as_array().into_iter().flatten() {
                let stage = run["stage"].as_str().unwrap_or("").to_string();
                let params: Physical = serde_json::from_value(run["params"].clone())?;
                bests.push((stage_label(&stage, setting), params, run["kl"].as_f64().unwrap_or(f64::NAN)));
            }
            for (b, kl) in cmp["baselines"]
                .as_array()
                .into_iter()
                .flatten()
                .zip(cmp["baseline_kls"].as_array().into_iter().flatten())
            {
                let params: Physical = serde_json::from_value(b["best_params"].clone())?;
                bests.push((
                    b["method"].as_str().unwrap_or("").to_string(),
                    params,
                    kl.as_f64().unwrap_or(f64::NAN),
                ));
            }
        }
        if bests.is_empty() {
            continue;
        }
        let renderer = match &mut renderer {
            Some(r) => r,
            None => renderer.insert(targets.renderer(base, &base.out.join("rescored"))?),
        };
        let jobs = bests
            .iter()
            .enumerate()
            .map(|(j, (_, params, _))| RenderJob {
                samples: Some(TARGET_SAMPLES),
                ..RenderJob::new(params.clone(), format!("{}_{j}.png", slug(name)), 9_000 + k as u64)
            })
            .collect();
        let target = Histogram::of_file(&micrographs[k])?;
        let rendered = renderer.render(jobs)?;
        let methods = bests
            .iter()
            .zip(&rendered)
            .map(|((method, _, searched), r)| {
                Ok((method.clone(), target.kl_from(&Histogram::of_file(&r.path)?), *searched))
            })
            .collect::<Result<_>>()?;
        let record = Rescored { target: name.clone(), methods };
        jsonl::append(&log, &record)?;
        done.push(record);
    }
    Ok(done)
}

/// The rescored KLs, and on how many targets the warm start's stage 2 is
/// at or below CMA-ES there.
pub(super) fn summarize_rescored(rescored: &[Rescored]) -> Vec<Figure> {
    let mut figures = Vec::new();
    let warm = stage_label("stage 2", SETTINGS[2].0);
    let mut wins = 0;
    for r in rescored {
        for (method, kl, _) in &r.methods {
            figures.push(Figure::new(
                leak(format!("paper-workflow, {}: {method}, KL at the micrograph's samples", r.target)),
                *kl,
                "",
                Target::None,
            ));
        }
        let of = |m: &str| r.methods.iter().find(|(n, _, _)| n == m).map(|(_, kl, _)| *kl);
        if let (Some(w), Some(c)) = (of(&warm), of("CMA-ES")) {
            wins += usize::from(w <= c);
        }
    }
    figures.push(Figure::new(
        leak(format!("paper-workflow, at the micrograph's samples: targets where `run --policy`'s stage 2 ≤ CMA-ES, of {}", rescored.len())),
        wins as f64,
        "",
        Target::None,
    ));
    figures
}
