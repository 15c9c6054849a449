//! The bench's identify section: what the view identifies at the shipped
//! scene's defaults under each reward and render setting, and the fireflies
//! of each sample count.

use std::path::Path;

use anyhow::Result;

use super::{leak, section_dir, Figure, Target};
use tgv_twin::align::analysis::{analyse_at, STEP};
use tgv_twin::align::identify::TOLERANCE;
use tgv_twin::align::Reward;
use tgv_twin::commands::scene_at_size;
use tgv_twin::twin::{load_rgb, RenderJob, Renderer, RendererOptions, SceneSpec};

/// The render settings compared for what they identify per second.
const SETTINGS: [((u32, u32), u32); 4] =
    [((128, 96), 16), ((128, 96), 64), ((256, 192), 16), ((256, 192), 64)];

/// What the view identifies at the scene's defaults under each reward, at
/// each render size and sample count, and what a render costs there: the
/// identifiability analysis of `tgv-twin sensitivity`.
pub fn bench_identify(blender: &Path, dir: &Path) -> Result<Vec<Figure>> {
    let (dir, mesh) = section_dir(dir, "identify")?;
    let mut figures = firefly_share(blender, &dir, &mesh)?;
    for ((w, h), samples) in SETTINGS {
        let tag = format!("{w}x{h}-{samples}");
        std::fs::create_dir_all(dir.join(&tag))?;
        let scene = scene_at_size(&tgv_twin::twin::default_scene(), &dir.join(&tag), (w, h), samples)?;
        let renderer =
            Renderer::start(&RendererOptions::new(blender, &scene, &mesh, &dir.join(&tag)).workers(2))?;
        let mask = renderer.hole_mask()?;
        let started = std::time::Instant::now();
        let (analyses, renders) =
            analyse_at(&renderer, &renderer.scene().defaults(), &Reward::ALL, Some(&mask), STEP, TOLERANCE)?;
        let per_render = started.elapsed().as_secs_f64() / renders as f64;
        figures.push(Figure {
            name: leak(format!("{w}×{h}, {samples} spp: seconds per render (2 workers)")),
            value: per_render,
            unit: "s",
            target: Target::None,
        });
        for a in &analyses {
            let a_ = &a.analysis;
            let mean = a_.resolvable.iter().map(|r| r.min(1.0)).sum::<f64>() / a_.resolvable.len() as f64;
            figures.push(Figure {
                name: leak(format!("{w}×{h}, {samples} spp, {}: parameters identified (≤ 5 %)", a.reward)),
                value: a_.identified().len() as f64,
                unit: "of 10",
                target: Target::None,
            });
            figures.push(Figure {
                name: leak(format!("{w}×{h}, {samples} spp, {}: mean unresolvable error", a.reward)),
                value: mean,
                unit: "range",
                target: Target::None,
            });
        }
    }
    Ok(figures)
}

/// Samples of the reference the fireflies are measured against: converged
/// enough that its brightest 0.1 % are the scene's, not the path tracer's.
const REFERENCE_SAMPLES: u32 = 512;

/// A pixel this many 8-bit levels above the converged reference is a firefly:
/// 16 spp leave a residual of about 8.5 levels (SD) against 512 spp, so 40 is
/// past 4.5 SD, which Gaussian noise reaches in 1 pixel per 300,000.
const FIREFLY_LEVELS: u32 = 40;

/// The firefly measure: the share of pixels brighter (mean of R, G,
/// B) than the 99.9th percentile of a noise-free reference, for renders at
/// the scene's search samples (16) with indirect light clamped at 5 (the
/// former setting) and as shipped, and at its samples (64) as shipped; the camera noise is off in all, so
/// that only the path tracer counts. Noise alone puts this share above
/// 0.1 % where the brightest part of the view is flat (the stage at the
/// corners), so each render also counts its fireflies proper: pixels
/// `FIREFLY_LEVELS` above the reference, per megapixel.
fn firefly_share(blender: &Path, dir: &Path, mesh: &Path) -> Result<Vec<Figure>> {
    let shipped = tgv_twin::twin::default_scene();
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&shipped)?)?;
    v["render"]["sensor_noise"] = 0.0.into();
    let clean = dir.join("scene_no_camera_noise.json");
    std::fs::write(&clean, v.to_string())?;
    v["render"]["clamp_indirect"] = 5.0.into();
    let clamp5 = dir.join("scene_clamp5_no_camera_noise.json");
    std::fs::write(&clamp5, v.to_string())?;
    let luma = |path: &Path| -> Result<Vec<u32>> {
        Ok(load_rgb(path)?
            .pixels()
            .map(|p| (u32::from(p[0]) + u32::from(p[1]) + u32::from(p[2])) / 3)
            .collect())
    };
    let render = |scene: &Path, samples: u32, name: &str| -> Result<Vec<u32>> {
        let renderer = Renderer::start(&RendererOptions::new(blender, scene, mesh, &dir.join("fireflies")))?;
        let job =
            RenderJob { samples: Some(samples), ..RenderJob::new(renderer.scene().defaults(), name, 3) };
        luma(&renderer.render(vec![job])?.remove(0).path)
    };
    let reference = render(&clean, REFERENCE_SAMPLES, "reference.png")?;
    let mut sorted = reference.clone();
    sorted.sort_unstable();
    let threshold = sorted[(sorted.len() as f64 * 0.999) as usize];
    let render_spec = SceneSpec::load(&shipped)?.render;
    let (search, shown) = (render_spec.search_samples(), render_spec.samples);
    let mut figures = Vec::new();
    for (scene, samples, setting) in [
        (&clamp5, search, format!("{search} spp (the search's), clamp 5 (before)")),
        (&clean, search, format!("{search} spp (the search's), clamp as shipped")),
        (&clean, shown, format!("{shown} spp, as shipped")),
    ] {
        let l = render(scene, samples, "render.png")?;
        let share = l.iter().filter(|&&v| v > threshold).count() as f64 / l.len() as f64;
        figures.push(Figure {
            name: leak(format!("fireflies: share above the reference's 99.9th percentile, {setting}")),
            value: 100.0 * share,
            unit: "%",
            target: Target::None,
        });
        let fireflies = l.iter().zip(&reference).filter(|(&v, &r)| v > r + FIREFLY_LEVELS).count();
        let per_mpx = 1e6 * fireflies as f64 / l.len() as f64;
        figures.push(Figure {
            name: leak(format!("fireflies: pixels 40 levels above the reference per Mpx, {setting}")),
            value: per_mpx,
            unit: "/Mpx",
            target: if samples == shown { Target::AtMost(0.0) } else { Target::None },
        });
    }
    Ok(figures)
}
