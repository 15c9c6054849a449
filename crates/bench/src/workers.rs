//! Workers anywhere: two workers started by `--worker` lines in a folder of
//! their own (the scripts copied there, no path of the client's given: scene,
//! mesh and images over stdin/stdout) against two local workers, in renders,
//! `generate` images and training steps per second, both with one Cycles
//! thread each (the local pool's split of 2 cores). Each is measured twice,
//! interleaved, against the machine's drift. And what the inline images cost.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Result;
use base64::Engine;

use super::twin::fixture;
use super::{Figure, Target};
use tgv_twin::commands;
use tgv_twin::twin::{Backend, RenderJob, Renderer, RendererOptions, SceneSpec, WorkerLine};

/// Two worker lines that start `blender` in `dir/host/home`, with a copy of
/// this install's worker scripts, one Cycles thread each.
fn private_host(blender: &Path, dir: &Path) -> Result<Backend> {
    let host = dir.join("host");
    let scripts = host.join("blender_scripts");
    std::fs::create_dir_all(&scripts)?;
    std::fs::create_dir_all(host.join("home"))?;
    let shipped = tgv_twin::twin::worker_script().parent().map(Path::to_path_buf).unwrap_or_default();
    for entry in std::fs::read_dir(&shipped)? {
        let path = entry?.path();
        if path.extension().is_some_and(|e| e == "py") {
            std::fs::copy(&path, scripts.join(path.file_name().unwrap_or_default()))?;
        }
    }
    let quote =
        |p: &Path| shlex::try_quote(&p.display().to_string()).map(|q| q.into_owned()).unwrap_or_default();
    let line = format!(
        "threads=1 scripts={} sh -c 'cd \"$0\" && exec \"$@\"' {} {}",
        quote(&scripts),
        quote(&host.join("home")),
        quote(blender)
    );
    let line: WorkerLine = line.parse()?;
    Ok(Backend { workers: vec![line.clone(), line], device: None })
}

/// Per second of `measure`'s (count, seconds), local and remote, each run
/// twice, interleaved.
fn rates(
    mut measure: impl FnMut(&Backend, usize) -> Result<(f64, f64)>,
    remote: &Backend,
) -> Result<[f64; 2]> {
    let (mut local, mut far) = ((0.0, 0.0), (0.0, 0.0));
    for round in 0..2 {
        for (backend, total) in [(&Backend::default(), &mut local), (remote, &mut far)] {
            let (count, seconds) = measure(backend, round)?;
            *total = (total.0 + count, total.1 + seconds);
        }
    }
    Ok([local.0 / local.1, far.0 / far.1])
}

fn pair(what: &'static [&'static str; 3], rates: [f64; 2], unit: &'static str) -> Vec<Figure> {
    vec![
        Figure { name: what[0], value: rates[0], unit, target: Target::None },
        Figure { name: what[1], value: rates[1], unit, target: Target::None },
        Figure {
            name: what[2],
            value: 100.0 * rates[1] / rates[0],
            unit: "%",
            target: Target::AtLeast(95.0),
        },
    ]
}

pub fn bench_workers(blender: &Path, dir: &Path) -> Result<Vec<Figure>> {
    let _ = std::fs::remove_dir_all(dir.join("workers"));
    let (dir, mesh, scene_default, scene_ci) = fixture(&dir.join("workers"))?;
    let remote = private_host(blender, &dir)?;
    let params = SceneSpec::load(&scene_ci)?.defaults();
    let mut figures = Vec::new();

    // Renders at the CI size, through the renderer as training makes them.
    let mut sizes = Vec::new();
    let renders = rates(
        |backend, round| {
            let out = dir.join(format!("renders-{}-{round}", backend.workers.len()));
            let renderer = Renderer::start(
                &RendererOptions::new(blender, &scene_ci, &mesh, &out).workers(2).backend(backend.clone()),
            )?;
            let jobs: Vec<RenderJob> =
                (0..32).map(|i| RenderJob::new(params.clone(), format!("r{i}.png"), i as u64)).collect();
            let start = Instant::now();
            let done = renderer.render(jobs)?;
            let seconds = start.elapsed().as_secs_f64();
            sizes.extend(done.iter().filter_map(|r| std::fs::metadata(&r.path).ok()).map(|m| m.len()));
            Ok((32.0, seconds))
        },
        &remote,
    )?;
    figures.extend(pair(
        &[
            "renders/s, 2 local workers (CI size)",
            "renders/s, 2 workers anywhere (CI size)",
            "workers anywhere / local, renders",
        ],
        renders,
        "1/s",
    ));

    // `generate` at the shipped scene's size, with masks and ID passes.
    let spec = tgv_twin::twin::shipped("scenes/inspection_dataset.json");
    let defaults = dir.join("params.json");
    std::fs::write(&defaults, "{}")?;
    // The scene's search samples, not a dataset's default: the figures are of the workers.
    let samples = Some(tgv_twin::twin::SceneSpec::load(&scene_default)?.render.search_samples());
    let images = rates(
        |backend, round| {
            let s = commands::generate(&commands::GenerateOptions {
                samples,
                params: Some(defaults.clone()),
                scene: Some(scene_default.clone()),
                mesh: Some(mesh.clone()),
                spec: Some(spec.clone()),
                count: 8,
                out: dir.join(format!("dataset-{}-{round}", backend.workers.len())),
                workers: 2,
                blender: Some(blender.to_owned()),
                backend: backend.clone(),
                ..Default::default()
            })?;
            Ok((s.rendered as f64, s.wall_seconds))
        },
        &remote,
    )?;
    figures.extend(pair(
        &[
            "generate images/s, 2 local workers",
            "generate images/s, 2 workers anywhere",
            "workers anywhere / local, generate",
        ],
        images,
        "1/s",
    ));
    #[cfg(feature = "rl")]
    figures.extend(training(blender, &dir, &mesh, &scene_ci, &remote)?);
    figures.extend(inline_cost(&sizes, &dir)?);
    Ok(figures)
}

/// Training steps per second at the CI size (128 steps, SB3's defaults but n_steps 32).
#[cfg(feature = "rl")]
fn training(blender: &Path, dir: &Path, mesh: &Path, scene: &Path, remote: &Backend) -> Result<Vec<Figure>> {
    let target = dir.join("target.json");
    std::fs::write(&target, r#"{"sun_energy": 6.0, "stage_base_gray": 0.5}"#)?;
    let steps = rates(
        |backend, round| {
            let s = commands::train(&commands::TrainOptions {
                blender: Some(blender.to_owned()),
                backend: backend.clone(),
                scene: Some(scene.to_owned()),
                mesh: Some(mesh.to_owned()),
                target_params: Some(target.clone()),
                out: Some(dir.join(format!("train-{}-{round}", backend.workers.len()))),
                steps: 128,
                workers: Some(2),
                ppo: tgv_twin::rl::PpoConfig { n_steps: 32, ..Default::default() },
                ..Default::default()
            })?;
            Ok((s.steps_this_stage as f64, s.wall_seconds))
        },
        remote,
    )?;
    Ok(pair(
        &[
            "training steps/s, 2 local workers (CI size)",
            "training steps/s, 2 workers anywhere",
            "workers anywhere / local, training",
        ],
        steps,
        "1/s",
    ))
}

/// Bytes per inline render, and the client's seconds to decode one and write it.
fn inline_cost(sizes: &[u64], dir: &Path) -> Result<Vec<Figure>> {
    let mean = sizes.iter().sum::<u64>() as f64 / sizes.len().max(1) as f64;
    let bytes = vec![7u8; mean as usize];
    let text = base64::engine::general_purpose::STANDARD.encode(&bytes);
    let path: PathBuf = dir.join("inline.png");
    let n = 200;
    let start = Instant::now();
    for _ in 0..n {
        let decoded = base64::engine::general_purpose::STANDARD.decode(&text)?;
        tgv_metrology::io_util::write_atomically(&path, |w| std::io::Write::write_all(w, &decoded))?;
    }
    Ok(vec![
        Figure {
            name: "inline image, bytes per render (CI size, base64: ×4/3)",
            value: mean,
            unit: "B",
            target: Target::None,
        },
        Figure {
            name: "inline image, client's decode + write per render",
            value: 1e3 * start.elapsed().as_secs_f64() / n as f64,
            unit: "ms",
            target: Target::None,
        },
    ])
}
