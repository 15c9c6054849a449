//! The bench's digital-twin sections: the worker client and pool, faults,
//! the KL landscape and the runtimes (real Blender). Training and alignment
//! quality, which need PPO, are in `training.rs`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};

use super::{leak, median, Figure, Target};
use tgv_twin::commands;
use tgv_twin::geometry::{TgvParams, TgvProfile};

/// A scratch folder with a 64-around via mesh, the default scene, and the
/// default scene at the CI size (128 × 96, 4 samples).
pub(super) fn fixture(dir: &Path) -> Result<(PathBuf, PathBuf, PathBuf, PathBuf)> {
    std::fs::create_dir_all(dir.join("scenes"))?;
    let dir = dir.canonicalize()?;
    let mesh = dir.join("via.obj");
    tgv_twin::geometry::template_mesh(&TgvProfile::new(TgvParams::default())?, 64, 8).write(&mesh)?;
    let scene_default = tgv_twin::twin::default_scene();
    let scene_ci = commands::scene_at_size(&scene_default, &dir.join("scenes"), (128, 96), 4)?;
    Ok((dir, mesh, scene_default, scene_ci))
}

/// The digital-twin figures: the client's overhead per render at the default
/// scene size, a persistent worker against one Blender start per render at
/// the CI size, and renders per second for pools of 1 and 2 workers.
pub fn bench_twin(blender: &Path, dir: &Path, repeats: usize) -> Result<Vec<Figure>> {
    use tgv_twin::twin::{RenderJob, Renderer, RendererOptions, SceneSpec};
    let (dir, mesh, scene_default, scene_ci) = fixture(&dir.join("twin"))?;
    let opts = |scene: &Path| RendererOptions::new(blender, scene, &mesh, &dir);
    let params = SceneSpec::load(&scene_default)?.defaults();
    let job = |name: String, seed: usize| RenderJob::new(params.clone(), name, seed as u64);

    let renderer = Renderer::start(&opts(&scene_default))?;
    // At the scene's search samples, the renders a search makes by the thousand.
    let samples = Some(renderer.scene().render.search_samples());
    let (mut wall, mut inside) = (0.0, 0.0);
    for i in 0..repeats {
        let start = Instant::now();
        let r = renderer.render(vec![RenderJob { samples, ..job(format!("o{i}.png"), i) }])?.remove(0);
        wall += start.elapsed().as_secs_f64();
        inside += r.render_s;
    }
    drop(renderer);
    let overhead = 100.0 * (wall - inside) / inside;

    let renders = repeats.max(4);
    let renderer = Renderer::start(&opts(&scene_ci))?;
    let start = Instant::now();
    for i in 0..renders {
        renderer.render(vec![job(format!("p{i}.png"), i)])?;
    }
    let persistent = renders as f64 / start.elapsed().as_secs_f64();
    drop(renderer);
    let start = Instant::now();
    for i in 0..renders {
        Renderer::render_once(&opts(&scene_ci), job(format!("s{i}.png"), i))?;
    }
    let spawned = renders as f64 / start.elapsed().as_secs_f64();

    let mut pool_rate = Vec::new();
    for workers in [1, 2] {
        let renderer = Renderer::start(&opts(&scene_ci).workers(workers))?;
        let jobs: Vec<RenderJob> = (0..4 * renders).map(|i| job(format!("q{workers}_{i}.png"), i)).collect();
        let n = jobs.len();
        let start = Instant::now();
        renderer.render(jobs)?;
        pool_rate.push(n as f64 / start.elapsed().as_secs_f64());
    }
    Ok(vec![
        Figure::new("client overhead per render over Blender's own time", overhead, "%", Target::AtMost(2.0)),
        Figure::new(
            "persistent worker, renders/s (CI size 128 × 96, 4 spp)",
            persistent,
            "1/s",
            Target::None,
        ),
        Figure::new("one Blender start per render, renders/s (CI size)", spawned, "1/s", Target::None),
        Figure::new("persistent / spawn-per-render", persistent / spawned, "×", Target::AtLeast(5.0)),
        Figure::new("pool of 1 worker, renders/s (CI size)", pool_rate[0], "1/s", Target::None),
        Figure::new("pool of 2 workers, renders/s (CI size)", pool_rate[1], "1/s", Target::None),
    ])
}

/// Faults: what a killed or hung worker costs. A pool of one worker at the CI
/// size renders a job normally, then after SIGKILL, then after SIGSTOP (with
/// a 2 s render timeout); the figures are the extra seconds each fault adds
/// and the renders it repeats, medians over `repeats`.
pub fn bench_faults(blender: &Path, dir: &Path, repeats: usize) -> Result<Vec<Figure>> {
    use tgv_twin::twin::{RenderJob, Renderer, RendererOptions, SceneSpec, Timeouts};
    let (dir, mesh, _, scene_ci) = fixture(&dir.join("faults"))?;
    let timeouts = Timeouts { render: std::time::Duration::from_secs(2), ..Timeouts::default() };
    let renderer =
        Renderer::start(&RendererOptions::new(blender, &scene_ci, &mesh, &dir).timeouts(timeouts))?;
    let params = SceneSpec::load(&scene_ci)?.defaults();
    let mut n = 0;
    let mut render = || -> Result<f64> {
        n += 1;
        let start = Instant::now();
        renderer.render(vec![RenderJob::new(params.clone(), format!("f{n}.png"), 0)])?;
        Ok(start.elapsed().as_secs_f64())
    };
    let signal = |pid: u32, sig: &str| {
        std::process::Command::new("kill").args([sig, &pid.to_string()]).status().context("running kill")
    };
    let (mut normal, mut killed, mut hung) = (Vec::new(), Vec::new(), Vec::new());
    for _ in 0..repeats {
        normal.push(render()?);
        signal(renderer.pids()[0], "-KILL")?;
        killed.push(render()?);
        signal(renderer.pids()[0], "-STOP")?;
        hung.push(render()?);
    }
    let repeated = renderer.repeats() as f64 / (2 * repeats) as f64;
    drop(renderer);
    let base = median(normal);
    Ok(vec![
        Figure {
            name: "SIGKILLed worker: extra s (detect, restart, rebuild)",
            value: median(killed) - base,
            unit: "s",
            target: Target::None,
        },
        Figure {
            name: "hung worker (2 s timeout): extra s (wait, kill, restart)",
            value: median(hung) - base,
            unit: "s",
            target: Target::None,
        },
        Figure {
            name: "renders repeated per fault (the one in flight)",
            value: repeated,
            unit: "",
            target: Target::AtMost(1.0),
        },
    ])
}

/// The landscape's figure names, without and with the camera's noise.
const LANDSCAPE_FIGURES: [[&str; 3]; 2] = [
    [
        "no camera noise: KL at the defaults",
        "no camera noise: floor / initial KL",
        "no camera noise: worst 2.5 % one-parameter miss / initial",
    ],
    [
        "camera noise: KL at the defaults",
        "camera noise: floor / initial KL",
        "camera noise: worst 2.5 % one-parameter miss / initial",
    ],
];

/// The KL landscape around the alignment target, without and with the
/// camera's noise (`render.sensor_noise`), at the CI size: the floor (the
/// target's parameters rendered with another seed) and the worst KL with one
/// parameter off by 2.5 % of its range (±0.05 of its action component), both
/// as shares of the KL at the scene's defaults.
pub fn bench_landscape(blender: &Path, dir: &Path) -> Result<Vec<Figure>> {
    use tgv_twin::twin::{RenderJob, Renderer, RendererOptions, SceneSpec};
    let (dir, mesh, _, scene_ci) = fixture(&dir.join("landscape"))?;
    let mut quiet: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&scene_ci)?)?;
    quiet["render"]["sensor_noise"] = 0.0.into();
    let scene_quiet = dir.join("scenes/quiet.json");
    std::fs::write(&scene_quiet, quiet.to_string())?;
    let target_params = tgv_twin::twin::shipped("scenes/demo_target_params.json");
    let mut figures = Vec::new();
    for (scene_path, noisy) in [(scene_quiet, false), (scene_ci, true)] {
        let scene = SceneSpec::load(&scene_path)?;
        let target = scene.action_from_physical(&commands::read_params(&target_params, &scene)?)?;
        let mut points = vec![(target.clone(), 12_345), (target.clone(), 0)];
        points.push((scene.action_from_physical(&scene.defaults())?, 0));
        for i in 0..target.len() {
            for step in [-0.05, 0.05] {
                let mut off = target.clone();
                off[i] = (off[i] + step).clamp(-1.0, 1.0);
                points.push((off, 0));
            }
        }
        let renderer = Renderer::start(&RendererOptions::new(blender, &scene_path, &mesh, &dir).workers(2))?;
        let jobs = points
            .iter()
            .enumerate()
            .map(|(i, (action, seed))| {
                Ok(RenderJob::new(scene.physical_from_action(action)?, format!("l{i}.png"), *seed))
            })
            .collect::<Result<Vec<_>>>()?;
        let histograms: Vec<_> = renderer.observe(jobs)?.into_iter().map(|o| o.histogram).collect();
        let kl: Vec<f64> = histograms[1..].iter().map(|h| histograms[0].kl_from(h)).collect();
        let (floor, initial) = (kl[0], kl[1]);
        let worst = kl[2..].iter().copied().fold(0.0, f64::max);
        let [defaults, floor_share, worst_share] = LANDSCAPE_FIGURES[noisy as usize];
        let share =
            |name, kl: f64| Figure { name, value: 100.0 * kl / initial, unit: "%", target: Target::None };
        figures.push(Figure { name: defaults, value: initial, unit: "", target: Target::None });
        figures.push(share(floor_share, floor));
        figures.push(share(worst_share, worst));
    }
    Ok(figures)
}

/// One twin, two runtimes: the shipped scene at its defaults rendered by the
/// given Blender and by PyPI's bpy (`.venv-bpy`), two Cycles seeds each, at
/// the scene's samples and at its search samples; the KL between seeds on each and between
/// the runtimes, that over the seeds' (issue 13: at most 3), with the scene's
/// denoising as shipped (off) and on (denoised where OpenImageDenoise exists:
/// bpy, not Debian's 3.4), and each runtime's noise (the path tracer's with
/// the camera's), where what is left of the difference lies. None where the
/// bpy venv is missing.
pub fn bench_runtimes(blender: &Path, dir: &Path) -> Result<Vec<Figure>> {
    use tgv_twin::twin::{Histogram, RenderJob, Renderer, RendererOptions, SceneSpec};
    let bpy = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv-bpy/bin/python");
    if !bpy.is_file() {
        tracing::warn!(
            "{} is missing (scripts/setup with TGV_WITH_BPY=1): no runtime figures",
            bpy.display()
        );
        return Ok(Vec::new());
    }
    let (dir, mesh, scene, _) = fixture(&dir.join("runtimes"))?;
    let mut denoised: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&scene)?)?;
    denoised["render"]["denoise"] = true.into();
    let denoised_scene = dir.join("scenes/denoised.json");
    std::fs::write(&denoised_scene, denoised.to_string())?;
    let spec = SceneSpec::load(&scene)?;
    let (params, search) = (spec.defaults(), spec.render.search_samples());
    /// Seeds 0 and 1 at the scene's samples (what it shows), then at its
    /// search samples (what a search sees); the noise of the first.
    struct Renders {
        shipped: [Histogram; 2],
        search: [Histogram; 2],
        noise: f64,
    }
    let renders = |runtime: &Path, scene: &Path| -> Result<Renders> {
        let renderer = Renderer::start(&RendererOptions::new(runtime, scene, &mesh, &dir))?;
        let job = |samples: Option<u32>, seed| RenderJob {
            samples,
            ..RenderJob::new(params.clone(), format!("rt{}-{seed}.png", samples.unwrap_or(0)), seed)
        };
        let jobs = vec![job(None, 0), job(None, 1), job(Some(search), 0), job(Some(search), 1)];
        let observed = renderer.observe(jobs)?;
        let noise =
            tgv_twin::twin::noise::estimate_noise(&tgv_twin::twin::load_rgb(&observed[0].rendered.path)?);
        let mut h = observed.into_iter().map(|o| o.histogram);
        let mut next = || h.next().expect("four renders");
        Ok(Renders { shipped: [next(), next()], search: [next(), next()], noise })
    };
    let (debian, pypi, pypi_denoised) =
        (renders(blender, &scene)?, renders(&bpy, &scene)?, renders(&bpy, &denoised_scene)?);
    let figure = |name, value| Figure { name, value, unit: "", target: Target::None };
    let noise = |name, value| Figure { name, value, unit: "levels", target: Target::None };
    // The runtimes' KL at seed 0, and over the mean of the seed-to-seed KLs.
    let apart = |a: &[Histogram; 2], b: &[Histogram; 2]| {
        let between = a[0].kl_from(&b[0]);
        (between, between / ((a[0].kl_from(&a[1]) + b[0].kl_from(&b[1])) / 2.0))
    };
    let (shipped, shipped_ratio) = apart(&debian.shipped, &pypi.shipped);
    let (at_search, search_ratio) = apart(&debian.search, &pypi.search);
    let ratio = |name, value| Figure { name, value, unit: "×", target: Target::AtMost(3.0) };
    Ok(vec![
        noise("noise of a render, the given Blender (Immerkær's estimate)", debian.noise),
        noise("noise of a render, bpy 4.5", pypi.noise),
        figure(
            "KL between seeds, the given Blender (shipped scene, defaults)",
            debian.shipped[0].kl_from(&debian.shipped[1]),
        ),
        figure("KL between seeds, bpy 4.5", pypi.shipped[0].kl_from(&pypi.shipped[1])),
        figure("KL between the given Blender and bpy 4.5, same seed", shipped),
        ratio("  over the seed-to-seed KL", shipped_ratio),
        figure(
            "the same, denoising on (denoised by bpy only; before)",
            debian.shipped[0].kl_from(&pypi_denoised.shipped[0]),
        ),
        figure(
            leak(format!("KL between seeds at the search's {search} samples, the given Blender")),
            debian.search[0].kl_from(&debian.search[1]),
        ),
        figure(
            leak(format!("KL between seeds at {search} samples, bpy 4.5")),
            pypi.search[0].kl_from(&pypi.search[1]),
        ),
        figure(leak(format!("KL between the runtimes at {search} samples, same seed")), at_search),
        Figure { target: Target::None, ..ratio("  over the seed-to-seed KL", search_ratio) },
    ])
}
