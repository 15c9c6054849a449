//! The digital twin against real Blender: the worker protocol, Cycles smoke
//! renders, the pool's recovery from a killed worker, and both runtimes
//! (Debian's Blender 3.4 and PyPI's bpy 4.5 in .venv-bpy, both installed by
//! scripts/setup; set TGV_SKIP_BPY=1 to run without the bpy venv). Without a
//! runnable Blender each test says so and returns, unless TGV_REQUIRE_BLENDER=1.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use common::small_mesh;
use tgv_twin::twin::{
    self, Histogram, PoolOptions, RenderJob, Renderer, RendererOptions, SceneLoad, SceneSpec, Worker,
    WorkerCommand, WorkerError, WorkerPool,
};

const T: Duration = Duration::from_secs(300);

fn ci_scene(dir: &Path, width: u32, height: u32) -> PathBuf {
    common::ci_scene(dir, width, height, 4)
}

/// Debian's Blender and, where installed, PyPI's bpy.
fn runtimes() -> Vec<PathBuf> {
    common::blender().into_iter().chain(common::bpy()).collect()
}

fn command(blender: &Path, dir: &Path, scene: &Path, mesh: &Path) -> WorkerCommand {
    let load = SceneLoad::new(SceneSpec::load(scene).unwrap(), scene, mesh).unwrap();
    WorkerCommand::blender(blender, &twin::worker_script(), dir, Some(load))
}

fn params(pairs: &[(&str, f64)]) -> BTreeMap<String, f64> {
    pairs.iter().map(|(k, v)| (k.to_string(), *v)).collect()
}

#[tokio::test(flavor = "multi_thread")]
async fn protocol_against_the_real_worker_on_both_runtimes() {
    for blender in runtimes() {
        let dir = tempfile::tempdir().unwrap();
        let (scene, mesh) = (ci_scene(dir.path(), 64, 48), small_mesh(dir.path()));
        let mut w = Worker::spawn(&command(&blender, dir.path(), &scene, &mesh), T).await.unwrap();
        assert_eq!(w.hello.protocol, tgv_twin::twin::worker::PROTOCOL_VERSION);
        assert!(w.hello.scene_loaded);
        let version = w.hello.blender.clone();
        // The build recorded beside aligned parameters names the materials too.
        assert_eq!(w.hello.build(), format!("{version} ({})", w.hello.materials));
        assert!(w.hello.materials.starts_with("surface/"), "{:?}", w.hello.materials);
        println!("{}: Blender {version}, denoiser {}", blender.display(), w.hello.features.denoiser);
        println!("devices found: {:?}; rendering on {:?}", w.hello.devices, w.devices);
        assert_eq!(w.hello.devices.first().map(|d| d.kind.as_str()), Some("CPU"), "{:?}", w.hello.devices);
        assert!(w.hello.cores >= 1);
        assert_eq!(w.devices, w.hello.devices[..1], "the scene's device: the CPU");

        let r = w.render(&RenderJob::new(params(&[("sun_energy", 4.0)]), "a.png", 1), T).await.unwrap();
        assert_eq!(r.applied["sun_energy"], 4.0);
        assert!(r.render_s > 0.0);
        let img = twin::load_rgb(&r.path).unwrap();
        assert_eq!((img.width(), img.height()), (64, 48));

        let bad = w.request_raw("{not json", T).await.unwrap_err();
        assert!(
            matches!(&bad, WorkerError::Refused { message, .. } if message.contains("JSONDecodeError")),
            "{bad}"
        );
        let unknown = w.request_raw(r#"{"cmd": "explode"}"#, T).await.unwrap_err();
        assert!(unknown.to_string().contains("unknown command 'explode'"), "{unknown}");
        let range =
            w.render(&RenderJob::new(params(&[("glass_ior", 9.0)]), "b.png", 1), T).await.unwrap_err();
        assert!(range.to_string().contains("outside [1.4, 1.6]"), "{range}");
        let name = w.render(&RenderJob::new(params(&[]), "../escape.png", 1), T).await.unwrap_err();
        assert!(name.to_string().contains("plain names"), "{name}");
        assert!(!dir.path().parent().unwrap().join("escape.png").exists());

        // Chatter on fd 1 inside Blender goes to stderr, not the protocol.
        w.request(tgv_twin::twin::worker::Request::Chatter { lines: 100 }, T).await.unwrap();
        let again = w.render(&RenderJob::new(params(&[]), "c.png", 2), T).await.unwrap();
        assert!(again.path.is_file(), "{version}: worker stopped serving");
        w.shutdown().await;
    }
}

/// Holes: dark pixels of a 3 × 3 box-blurred image (below 0.6 × the median),
/// counted as connected blobs of at least `min_area` pixels.
fn dark_blobs(img: &image::RgbImage, min_area: usize) -> usize {
    let (w, h) = (img.width() as usize, img.height() as usize);
    let raw: Vec<f64> = img.pixels().map(|p| (p[0] as f64 + p[1] as f64 + p[2] as f64) / 3.0).collect();
    let gray: Vec<f64> = (0..w * h)
        .map(|i| {
            let (x, y) = ((i % w) as isize, (i / w) as isize);
            let mut sum = (0.0, 0);
            for dy in -1..=1 {
                for dx in -1..=1 {
                    let (u, v) = (x + dx, y + dy);
                    if u >= 0 && v >= 0 && (u as usize) < w && (v as usize) < h {
                        sum = (sum.0 + raw[v as usize * w + u as usize], sum.1 + 1);
                    }
                }
            }
            sum.0 / sum.1 as f64
        })
        .collect();
    let mut sorted = gray.clone();
    sorted.sort_by(f64::total_cmp);
    let threshold = 0.6 * sorted[sorted.len() / 2];
    blobs(&gray.iter().map(|g| *g < threshold).collect::<Vec<_>>(), w, min_area)
}

/// Connected blobs (4-neighbour) of set pixels, at least `min_area` large and
/// not touching the border (the stage shows beyond the substrate there).
fn blobs(set: &[bool], w: usize, min_area: usize) -> usize {
    let h = set.len() / w;
    let mut seen = vec![false; set.len()];
    let mut count = 0;
    for start in 0..set.len() {
        if seen[start] || !set[start] {
            continue;
        }
        let (mut stack, mut area, mut border) = (vec![start], 0, false);
        seen[start] = true;
        while let Some(i) = stack.pop() {
            area += 1;
            let (x, y) = (i % w, i / w);
            border |= x == 0 || y == 0 || x + 1 == w || y + 1 == h;
            let neighbours = [
                (x > 0).then(|| i - 1),
                (x + 1 < w).then(|| i + 1),
                (y > 0).then(|| i - w),
                (y + 1 < h).then(|| i + w),
            ];
            for j in neighbours.into_iter().flatten() {
                if !seen[j] && set[j] {
                    seen[j] = true;
                    stack.push(j);
                }
            }
        }
        if area >= min_area && !border {
            count += 1;
        }
    }
    count
}

#[tokio::test(flavor = "multi_thread")]
async fn cycles_smoke_render_shows_48_holes_and_responds_to_the_sun() {
    let Some(blender) = common::blender() else { return };
    let dir = tempfile::tempdir().unwrap();
    let scene = ci_scene(dir.path(), 256, 192);
    let mesh = small_mesh(dir.path());
    let mut w = Worker::spawn(&command(&blender, dir.path(), &scene, &mesh), T).await.unwrap();
    let dim = w.render(&RenderJob::new(params(&[("sun_energy", 1.0)]), "dim.png", 3), T).await.unwrap();
    let bright_job = RenderJob {
        mask: Some("mask.png".into()),
        ..RenderJob::new(params(&[("sun_energy", 9.0)]), "bright.png", 3)
    };
    let bright = w.render(&bright_job, T).await.unwrap();
    w.shutdown().await;
    let img = twin::load_rgb(&bright.path).unwrap();
    assert_eq!((img.width(), img.height()), (256, 192));
    let first = img.get_pixel(0, 0);
    assert!(img.pixels().any(|p| p != first), "uniform image");
    let (hd, hb) = (Histogram::of_file(&dim.path).unwrap(), Histogram::of_file(&bright.path).unwrap());
    assert!(hb.kl_from(&hd) > 0.05, "KL between sun 1 and sun 9 is only {}", hb.kl_from(&hd));
    assert!(hb.channel_means()[0] > hd.channel_means()[0] + 5.0);
    assert_eq!(dark_blobs(&img, 4), 48, "holes found in {}", bright.path.display());
    // The mask is white exactly where the stage shows through a via: 48 blobs.
    let mask = twin::load_rgb(bright.mask.as_ref().unwrap()).unwrap();
    assert_eq!((mask.width(), mask.height()), (256, 192));
    let white: Vec<bool> = mask.pixels().map(|p| p[0] > 127).collect();
    assert_eq!(blobs(&white, 256, 1), 48, "holes in the mask {}", bright.mask.as_ref().unwrap().display());
}

#[tokio::test(flavor = "multi_thread")]
async fn a_killed_worker_gives_a_clear_error_and_the_pool_restarts_it() {
    let Some(blender) = common::blender() else { return };
    let dir = tempfile::tempdir().unwrap();
    let (scene, mesh) = (ci_scene(dir.path(), 128, 96), small_mesh(dir.path()));
    let cmd = command(&blender, dir.path(), &scene, &mesh);

    let mut w = Worker::spawn(&cmd, T).await.unwrap();
    let pid = w.pid();
    let killer = tokio::spawn(async move {
        tokio::time::sleep(Duration::from_millis(300)).await;
        std::process::Command::new("kill").args(["-9", &pid.to_string()]).status().unwrap();
    });
    let err = w
        .render(&RenderJob { samples: Some(64), ..RenderJob::new(params(&[]), "k.png", 1) }, T)
        .await
        .unwrap_err();
    killer.await.unwrap();
    assert!(matches!(err, WorkerError::Died { .. }), "{err}");
    assert!(err.to_string().contains("died") && err.to_string().contains("stderr"), "{err}");

    // A worker that stops answering (here: a render far longer than its
    // timeout) is reported as hung, with its stderr, and killed.
    let mut w = Worker::spawn(&cmd, T).await.unwrap();
    let pid = w.pid();
    let slow = RenderJob { samples: Some(100_000), ..RenderJob::new(params(&[]), "slow.png", 1) };
    let err = w.render(&slow, Duration::from_secs(2)).await.unwrap_err();
    assert!(matches!(err, WorkerError::Hung { .. }), "{err}");
    assert!(err.to_string().contains("did not answer 'render' within 2.0 s"), "{err}");
    // Blender's temp folder is in the worker's own, which goes with the killed worker.
    let temp = w.temp_dir().to_owned();
    let in_temp = |prefix: &str| {
        std::fs::read_dir(&temp)
            .unwrap()
            .flatten()
            .any(|e| e.file_name().to_string_lossy().starts_with(prefix))
    };
    assert!(in_temp("blender_"), "{}", temp.display());
    drop(w);
    tokio::time::sleep(Duration::from_millis(500)).await;
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    assert!(stat.is_empty() || stat.contains(") Z "), "hung worker {pid} still running: {stat}");
    assert!(!temp.exists(), "{} left behind by the killed worker", temp.display());

    let pool = WorkerPool::start(vec![cmd], PoolOptions { retries: 0, ..Default::default() }).await.unwrap();
    let victim = pool.pids().await[0];
    let killer = tokio::spawn(async move {
        tokio::time::sleep(Duration::from_millis(300)).await;
        std::process::Command::new("kill").args(["-9", &victim.to_string()]).status().unwrap();
    });
    let job = |file: &str, samples| RenderJob { samples, ..RenderJob::new(params(&[]), file, 1) };
    let first = pool.render_batch(vec![job("p1.png", Some(64))]).await;
    killer.await.unwrap();
    assert!(matches!(first[0], Err(WorkerError::Died { .. })));
    let second = pool.render_batch(vec![job("p2.png", None), job("p3.png", None)]).await;
    assert!(second.iter().all(|r| r.is_ok()), "{second:?}");
    assert_eq!(pool.restarts(), 1);
    assert_ne!(pool.pids().await[0], victim);
    pool.shutdown().await;
}

/// Cycles renders this colourless scene gray (R = G = B); the camera's noise,
/// added by the renderer after Blender wrote the file, is per channel and seeded.
#[test]
fn the_camera_noise_is_added_to_renders_seeded_by_the_job() {
    let Some(blender) = common::blender() else { return };
    let dir = tempfile::tempdir().unwrap();
    let mesh = small_mesh(dir.path());
    let scene = ci_scene(dir.path(), 64, 48);
    assert_eq!(SceneSpec::load(&scene).unwrap().render.sensor_noise, 4.0, "the shipped scene's noise");
    let quiet = dir.path().join("quiet.json");
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&scene).unwrap()).unwrap();
    v["render"]["sensor_noise"] = 0.0.into();
    std::fs::write(&quiet, v.to_string()).unwrap();
    let render = |scene: &Path, jobs: &[(u64, &str)]| {
        let renderer = Renderer::start(&RendererOptions::new(&blender, scene, &mesh, dir.path())).unwrap();
        let jobs = jobs.iter().map(|&(seed, file)| RenderJob::new(params(&[]), file, seed)).collect();
        let rendered = renderer.render(jobs).unwrap();
        rendered.iter().map(|r| twin::load_rgb(&r.path).unwrap()).collect::<Vec<_>>()
    };
    let clean = render(&quiet, &[(1, "clean.png")]).remove(0);
    let noisy = render(&scene, &[(1, "n1.png"), (1, "n1_again.png"), (2, "n2.png")]);
    assert!(clean.pixels().all(|p| p[0] == p[1] && p[1] == p[2]), "the clean render is gray");
    assert_eq!(noisy[0], noisy[1], "same seed, same noise");
    assert_ne!(noisy[0], noisy[2], "another seed, other noise");
    // The noise on pixels away from the clip: mean 0, standard deviation 4.
    let diffs: Vec<f64> = clean
        .iter()
        .zip(noisy[0].iter())
        .filter(|(c, _)| (20..=235).contains(*c))
        .map(|(&c, &n)| n as f64 - c as f64)
        .collect();
    assert!(diffs.len() > 5000, "{} unclipped values", diffs.len());
    let mean = diffs.iter().sum::<f64>() / diffs.len() as f64;
    let sd = (diffs.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / diffs.len() as f64).sqrt();
    assert!(mean.abs() < 0.3 && (sd - 4.0).abs() < 0.4, "noise mean {mean}, sd {sd}");
}

/// A render cache gives back the image a fresh render gives (the read
/// noise added on the way out by the job's seed), to every renderer of the
/// same scene and mesh, and nothing to another mesh.
#[test]
fn a_render_cache_gives_the_image_a_fresh_render_gives_and_only_for_its_scene_and_mesh() {
    let Some(blender) = common::blender() else { return };
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (scene, mesh) = (ci_scene(d, 64, 48), small_mesh(d));
    let other_mesh = d.join("other.obj");
    let profile = tgv_twin::geometry::TgvProfile::new(Default::default()).unwrap();
    tgv_twin::geometry::template_mesh(&profile, 24, 4).write(&other_mesh).unwrap();
    let (root, out) = (d.join("cache"), d.join("out"));
    let job = |seed: u64, file: &str| RenderJob::new(params(&[("sun_energy", 3.5)]), file, seed);
    let start = |mesh: &Path| Renderer::start(&RendererOptions::new(&blender, &scene, mesh, &out)).unwrap();
    let read = |r: &[twin::Rendered]| r.iter().map(|r| twin::load_rgb(&r.path).unwrap()).collect::<Vec<_>>();

    let mut renderer = start(&mesh);
    let fresh = read(&renderer.render(vec![job(3, "fresh3.png"), job(4, "fresh4.png")]).unwrap());
    renderer.cache_in(&root).unwrap();
    let kept = read(&renderer.render(vec![job(3, "kept3.png")]).unwrap());
    assert_eq!(renderer.stop_caching(), 0, "nothing was kept before");
    assert_eq!(kept[0], fresh[0], "a kept render is the fresh one");

    let mut again = start(&mesh);
    let dir_of = again.cache_in(&root).unwrap().dir().to_owned();
    let taken = again.render(vec![job(4, "taken4.png"), job(3, "taken3.png")]).unwrap();
    assert_eq!(again.stop_caching(), 1, "seed 3 from the cache, seed 4 rendered");
    assert_eq!(taken[1].render_s, 0.0, "no time in Blender");
    assert!(taken[0].render_s > 0.0);
    assert_eq!(read(&taken), vec![fresh[1].clone(), fresh[0].clone()], "the same images, in the jobs' order");
    assert_eq!(std::fs::read_dir(&dir_of).unwrap().count(), 2);

    let mut other = start(&other_mesh);
    assert_ne!(other.cache_in(&root).unwrap().dir(), dir_of.as_path(), "another mesh, another folder");
    other.render(vec![job(3, "other3.png")]).unwrap();
    assert_eq!(other.stop_caching(), 0);
}

#[tokio::test(flavor = "multi_thread")]
async fn a_pool_of_two_renders_a_batch_in_order() {
    let Some(blender) = common::blender() else { return };
    let dir = tempfile::tempdir().unwrap();
    let (scene, mesh) = (ci_scene(dir.path(), 64, 48), small_mesh(dir.path()));
    let cmd = command(&blender, dir.path(), &scene, &mesh);
    let pool = WorkerPool::start(vec![cmd.clone(), cmd], PoolOptions::default()).await.unwrap();
    let jobs: Vec<RenderJob> = (0..4)
        .map(|i| RenderJob::new(params(&[("sun_energy", 1.0 + i as f64)]), format!("j{i}.png"), 1))
        .collect();
    let out = pool.render_batch(jobs).await;
    for (i, r) in out.iter().enumerate() {
        let r = r.as_ref().unwrap();
        assert_eq!(r.applied["sun_energy"], 1.0 + i as f64);
        assert!(r.path.ends_with(format!("j{i}.png")));
    }
    assert_eq!(pool.pids().await.len(), 2);
    pool.shutdown().await;
}

#[tokio::test(flavor = "multi_thread")]
async fn fuzzed_and_truncated_lines_never_kill_the_worker_or_break_sync() {
    let Some(blender) = common::blender() else { return };
    use rand::{Rng, SeedableRng};
    let dir = tempfile::tempdir().unwrap();
    let (scene, mesh) = (ci_scene(dir.path(), 32, 24), small_mesh(dir.path()));
    let mut w = Worker::spawn(&command(&blender, dir.path(), &scene, &mesh), T).await.unwrap();
    let valid = [
        r#"{"id": 900, "cmd": "render", "file": "f.png", "seed": 1, "params": {"sun_energy": 2.0}}"#,
        r#"{"id": 901, "cmd": "hello"}"#,
        r#"{"id": 902, "cmd": "load_scene", "scene": 5}"#,
    ];
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(99);
    let alphabet: Vec<char> = "{}[]\":,0123456789abcdefnulltrue \\".chars().collect();
    for round in 0..60 {
        let line: String = match round % 3 {
            // Random bytes from JSON's alphabet.
            0 => {
                (0..rng.random_range(1..80)).map(|_| alphabet[rng.random_range(0..alphabet.len())]).collect()
            }
            // A valid request cut short.
            1 => {
                let v = valid[rng.random_range(0..valid.len())];
                v[..rng.random_range(1..v.len())].to_string()
            }
            // A valid object of the wrong shape.
            _ => [
                "[]",
                "3",
                "\"render\"",
                "{\"cmd\": null}",
                "{\"cmd\": \"render\", \"file\": 7}",
                "{\"cmd\": \"render\", \"params\": [1]}",
            ][rng.random_range(0..6)]
            .to_string(),
        };
        if line.trim().is_empty() {
            continue;
        }
        match w.request_raw(&line, Duration::from_secs(30)).await {
            Err(WorkerError::Refused { .. }) => {}
            // A truncation can still be valid JSON with its id (e.g. cut after "}" of params): any reply is fine.
            Ok(_) => {}
            Err(e) => panic!("line {line:?}: {e}"),
        }
        // Still in sync: the next real request gets its own reply.
        let hello = w.request(tgv_twin::twin::worker::Request::Hello, Duration::from_secs(30)).await.unwrap();
        assert_eq!(hello["protocol"], tgv_twin::twin::worker::PROTOCOL_VERSION, "after {line:?}");
    }
    let r = w.render(&RenderJob::new(params(&[]), "end.png", 1), T).await.unwrap();
    assert!(r.path.is_file());
    w.shutdown().await;
}

/// Debian's 3.4 and PyPI's 4.5 render the shipped materials alike: the mean
/// grey of the glass and of the stage (where the hole mask is white), at
/// enough samples that the means hold still, without the camera's noise. With
/// the Principled BSDF (4.0 rebuilt it) this test's glass differed by 2.3
/// levels (90.1 on 3.4, 92.4 on 4.5); with `Surface` by 0.1 (BENCHMARKS,
/// "One twin, two runtimes").
#[test]
fn both_runtimes_render_the_materials_alike() {
    let (Some(blender), Some(bpy)) = (common::blender(), common::bpy()) else { return };
    let dir = tempfile::tempdir().unwrap();
    let mesh = small_mesh(dir.path());
    let scene = dir.path().join("quiet.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ci_scene(dir.path(), 128, 96)).unwrap()).unwrap();
    v["render"]["sensor_noise"] = 0.0.into();
    std::fs::write(&scene, v.to_string()).unwrap();
    let job = |file: &str| RenderJob {
        samples: Some(64),
        mask: Some(format!("mask-{file}")),
        ..RenderJob::new(params(&[]), file, 0)
    };
    let means = |runtime: &Path, file: &str| {
        let renderer = Renderer::start(&RendererOptions::new(runtime, &scene, &mesh, dir.path())).unwrap();
        let rendered = renderer.render(vec![job(file)]).unwrap().remove(0);
        let (img, mask) = (
            twin::load_rgb(&rendered.path).unwrap(),
            twin::load_rgb(rendered.mask.as_ref().unwrap()).unwrap(),
        );
        let (mut glass, mut stage) = ((0.0, 0.0), (0.0, 0.0));
        for (p, m) in img.pixels().zip(mask.pixels()) {
            let grey = (p[0] as f64 + p[1] as f64 + p[2] as f64) / 3.0;
            let region = if m[0] > 127 { &mut stage } else { &mut glass };
            *region = (region.0 + grey, region.1 + 1.0);
        }
        (glass.0 / glass.1, stage.0 / stage.1)
    };
    let (old, new) = (means(&blender, "debian.png"), means(&bpy, "pypi.png"));
    println!("glass {:.2} / {:.2}, stage {:.2} / {:.2} (3.4 / 4.5)", old.0, new.0, old.1, new.1);
    assert!((old.0 - new.0).abs() < 1.0, "the glass: {:.2} on 3.4, {:.2} on 4.5", old.0, new.0);
    assert!((old.1 - new.1).abs() < 1.0, "the stage: {:.2} on 3.4, {:.2} on 4.5", old.1, new.1);
}
