//! The bench's dataset section: images per second at 512 × 384 and at the
//! scene's full size with 32 and 64 samples, the tool's overhead against
//! Cycles' time, fireflies before and after the clamp, shards against the
//! whole, and pycocotools' verdict on the labels (real Blender).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use super::{Figure, Target};
use tgv_twin::commands::{self, GenerateOptions, GenerateSummary, MergeOptions, Shard};
use tgv_twin::geometry::{TgvParams, TgvProfile};
use tgv_twin::twin::{load_rgb, RenderJob, Renderer, RendererOptions};

/// Images per measured dataset.
const IMAGES: usize = 3;

/// Pixels brighter than their 5 × 5 neighbourhood's median by over 40
/// levels (10 σ of the camera's noise), per megapixel: fireflies.
fn fireflies_per_mpx(path: &Path) -> Result<f64> {
    let img = load_rgb(path)?;
    let (w, h) = img.dimensions();
    let luma = |x: u32, y: u32| {
        let p = img.get_pixel(x, y).0;
        (u32::from(p[0]) + u32::from(p[1]) + u32::from(p[2])) / 3
    };
    let mut count = 0usize;
    let mut window = Vec::with_capacity(25);
    for y in 2..h.saturating_sub(2) {
        for x in 2..w.saturating_sub(2) {
            window.clear();
            window.extend((0..25).map(|k| luma(x + k % 5 - 2, y + k / 5 - 2)));
            window.sort_unstable();
            if luma(x, y) > window[12] + 40 {
                count += 1;
            }
        }
    }
    Ok(count as f64 / (f64::from(w) * f64::from(h)) * 1e6)
}

/// Files of a dataset that differ from another's (images, masks, ID
/// passes, params.jsonl, annotations.json), compared byte for byte.
fn differing_files(a: &Path, b: &Path) -> Result<usize> {
    let mut names = vec!["params.jsonl".to_string(), "annotations.json".to_string()];
    for sub in ["images", "masks", "ids"] {
        for e in std::fs::read_dir(a.join(sub))?.flatten() {
            names.push(format!("{sub}/{}", e.file_name().to_string_lossy()));
        }
    }
    Ok(names.iter().filter(|n| std::fs::read(a.join(n)).ok() != std::fs::read(b.join(n)).ok()).count())
}

/// pycocotools' count of label mismatches (scripts/check_coco.py in
/// `.venv-coco`), or None where that venv is missing.
fn coco_mismatches(dataset: &Path) -> Result<Option<f64>> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let python = root.join(".venv-coco/bin/python");
    if !python.is_file() {
        tracing::warn!(
            "{} is missing (scripts/setup with TGV_WITH_COCO=1): no pycocotools figure",
            python.display()
        );
        return Ok(None);
    }
    let o =
        std::process::Command::new(&python).arg(root.join("scripts/check_coco.py")).arg(dataset).output()?;
    let line = String::from_utf8_lossy(&o.stdout).lines().last().unwrap_or("").to_owned();
    let verdict: serde_json::Value =
        serde_json::from_str(&line).with_context(|| format!("check_coco.py printed {line:?}"))?;
    Ok(verdict["mismatches"].as_array().map(|m| m.len() as f64))
}

pub fn bench_dataset(blender: &Path, dir: &Path) -> Result<Vec<Figure>> {
    let dir = dir.join("dataset");
    std::fs::create_dir_all(&dir)?;
    let dir = dir.canonicalize()?;
    let mesh = dir.join("via.obj");
    tgv_twin::geometry::template_mesh(&TgvProfile::new(TgvParams::default())?, 64, 8).write(&mesh)?;
    let params = dir.join("params.json");
    std::fs::write(&params, r#"{"sun_energy": 6.0}"#)?;
    let base = GenerateOptions {
        params: Some(params),
        mesh: Some(mesh.clone()),
        spec: Some(tgv_twin::twin::shipped("scenes/inspection_dataset.json")),
        count: IMAGES,
        jitter: 0.05,
        workers: 1,
        blender: Some(blender.to_owned()),
        ..Default::default()
    };
    let mut figures = Vec::new();
    let mut first: Option<PathBuf> = None;
    for (resolution, label) in [(Some([512, 384]), "512 × 384"), (None, "full size 256 × 192")] {
        for samples in [32, 64] {
            let out = dir.join(format!("{}-{samples}", label.replace([' ', '×'], "")));
            let _ = std::fs::remove_dir_all(&out);
            let s: GenerateSummary = commands::generate(&GenerateOptions {
                out: out.clone(),
                resolution,
                samples: Some(samples),
                ..base.clone()
            })?;
            figures.extend(setting_figures(&format!("dataset {label}, {samples} spp"), &s, &out)?);
            first.get_or_insert(out);
        }
    }
    figures.extend(firefly_before_after(blender, &dir, &mesh)?);
    let first = first.expect("a dataset was made");
    if let Some(m) = coco_mismatches(&first)? {
        figures.push(Figure {
            name: "dataset: pycocotools label mismatches",
            value: m,
            unit: "",
            target: Target::AtMost(0.0),
        });
    }
    figures.push(shards_against_whole(&base, &dir)?);
    Ok(figures)
}

/// The figures of one dataset setting, named `setting: …`.
fn setting_figures(setting: &str, s: &GenerateSummary, out: &Path) -> Result<Vec<Figure>> {
    // Figure names are &'static (most are literals); these few, built once
    // per bench run, are leaked.
    let name = |what: &str| -> &'static str { format!("{setting}: {what}").leak() };
    // Per image: what the tool adds around Blender's work, once the workers
    // are up (their start is paid once per run, given apart).
    let outside = s.wall_seconds - s.startup_seconds - s.cycles_seconds - s.label_seconds - s.build_seconds;
    let share = |seconds: f64| 100.0 * seconds / s.cycles_seconds;
    let figure = |what, value, unit| Figure { name: name(what), value, unit, target: Target::None };
    Ok(vec![
        figure("images / s", s.images as f64 / s.wall_seconds, "1/s"),
        Figure {
            target: Target::AtMost(2.0),
            ..figure("tool overhead per image, % of Cycles", share(outside), "%")
        },
        figure("mask + ID passes, % of Cycles", share(s.label_seconds), "%"),
        figure("geometry build, % of Cycles", share(s.build_seconds), "%"),
        figure("worker start (once per run)", s.startup_seconds, "s"),
        figure("fireflies per Mpx", fireflies_per_mpx(&out.join("images/000000.png"))?, ""),
    ])
}

/// Fireflies per Mpx of a 512 × 384 render at the scene's search samples
/// (16), with indirect light clamped at 5 (the shipped scenes' former
/// setting) and as shipped now.
fn firefly_before_after(blender: &Path, dir: &Path, mesh: &Path) -> Result<Vec<Figure>> {
    let scene = tgv_twin::twin::default_scene();
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&scene)?)?;
    let now = v["render"]["clamp_indirect"].as_f64().unwrap_or(f64::NAN);
    v["render"]["clamp_indirect"] = 5.0.into();
    let old = dir.join("scene_clamp5.json");
    std::fs::write(&old, v.to_string())?;
    let mut figures = Vec::new();
    for (scene, name) in [
        (old.as_path(), "fireflies per Mpx, 512 × 384, 16 spp, clamp 5 (before)"),
        (scene.as_path(), "fireflies per Mpx, 512 × 384, 16 spp, clamp as shipped"),
    ] {
        let renderer = Renderer::start(&RendererOptions::new(blender, scene, mesh, &dir.join("renders")))?;
        let job = RenderJob {
            resolution: Some([512, 384]),
            samples: Some(renderer.scene().render.search_samples()),
            ..RenderJob::new([("sun_energy".to_string(), 6.0)].into(), "fireflies.png", 0)
        };
        let r = renderer.render(vec![job])?.remove(0);
        figures.push(Figure { name, value: fireflies_per_mpx(&r.path)?, unit: "", target: Target::None });
    }
    tracing::info!("indirect light is clamped at {now} in the shipped scene");
    Ok(figures)
}

/// Files that differ between 4 images rendered whole and as 2 shards merged.
fn shards_against_whole(base: &GenerateOptions, dir: &Path) -> Result<Figure> {
    let small = GenerateOptions { count: 4, resolution: Some([128, 96]), samples: Some(4), ..base.clone() };
    let whole = dir.join("whole");
    let _ = std::fs::remove_dir_all(&whole);
    commands::generate(&GenerateOptions { out: whole.clone(), ..small.clone() })?;
    let mut shards = Vec::new();
    for k in 1..=2 {
        let out = dir.join(format!("shard-{k}"));
        let _ = std::fs::remove_dir_all(&out);
        commands::generate(&GenerateOptions {
            out: out.clone(),
            shard: Shard { index: k, count: 2 },
            ..small.clone()
        })?;
        shards.push(out);
    }
    let merged = dir.join("merged");
    commands::merge(&MergeOptions { shards, out: merged.clone() })?;
    Ok(Figure {
        name: "dataset: files differing, 2 shards merged vs whole (bytes)",
        value: differing_files(&whole, &merged)? as f64,
        unit: "",
        target: Target::AtMost(0.0),
    })
}
