//! The bench's metrology sections: synthesis and cloud I/O, reconstruction
//! of one via, and a whole 8 × 6 array.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};

use super::{median, median_of, peak_memory_gib, Figure, Target};
use tgv_twin::commands;
use tgv_twin::geometry::{
    read_cloud, synthesize, write_cloud, CloudFormat, SynthOptions, TgvParams, TgvProfile,
};

/// Synthesis and point-cloud I/O on the paper's default cloud, in `dir`.
pub fn bench_geometry(dir: &Path, repeats: usize) -> Result<Vec<Figure>> {
    let ply = dir.join("bench.ply");
    let xyz = dir.join("bench.xyz");
    let profile = TgvProfile::new(TgvParams::default())?;
    let opts = SynthOptions::default();
    let synth_write = median_of(repeats, || {
        let cloud = synthesize(&profile, &opts)?;
        write_cloud(&ply, &cloud.points, CloudFormat::PlyBinary)?;
        Ok(())
    })?;
    let points = read_cloud(&ply)?;
    anyhow::ensure!(points.len() == 339_892, "bench cloud has {} points", points.len());
    write_cloud(&xyz, &points, CloudFormat::Xyz)?;
    let read_ply = median_of(repeats, || read_cloud(&ply).map(drop).context("reading PLY"))?;
    let read_xyz = median_of(repeats, || read_cloud(&xyz).map(drop).context("reading XYZ"))?;
    Ok(vec![
        Figure::seconds("synthesize + write binary PLY (339,892 points)", synth_write, 0.3),
        Figure::seconds("read binary PLY", read_ply, 0.1),
        Figure::seconds("read XYZ text", read_xyz, 0.3),
    ])
}

/// The paper's default cloud as binary PLY in `dir` (written once).
fn default_cloud(dir: &Path) -> Result<PathBuf> {
    let ply = dir.join("bench.ply");
    if !ply.exists() {
        std::fs::create_dir_all(dir)?;
        let cloud = synthesize(&TgvProfile::new(TgvParams::default())?, &SynthOptions::default())?;
        write_cloud(&ply, &cloud.points, CloudFormat::PlyBinary)?;
    }
    Ok(ply)
}

/// Reconstruction of the default cloud: Model 2 with its CDs (file reading
/// excluded), Model 1 alone, and the whole `reconstruct` command in-process.
pub fn bench_reconstruction(dir: &Path, repeats: usize) -> Result<Vec<Figure>> {
    use tgv_twin::reconstruct::{reconstruct, ReconstructOptions};
    let ply = default_cloud(dir)?;
    let points = read_cloud(&ply)?;
    let model2_only = ReconstructOptions { skip_model1: true, ..Default::default() };
    // Model 2 and its CDs: the axis, inliers, Z-lock, profile and waist, and Model 2 itself
    // (the parametric fit and the baselines, which also run, are not counted).
    let mut model2_times = Vec::new();
    for _ in 0..repeats {
        let t = reconstruct(&points, &model2_only).context("Model 2")?.timings;
        model2_times.push(t.axis_and_inliers + t.z_lock_and_profile + t.model2);
    }
    let model2 = median(model2_times);
    // Model 1 alone: without the bootstrap, which would share the cores.
    let mut model1_times = Vec::new();
    for _ in 0..repeats {
        let r = reconstruct(&points, &ReconstructOptions { bootstrap: 0, ..Default::default() })?;
        model1_times.push(r.timings.model1);
    }
    let whole = median_of(repeats, || {
        commands::reconstruct_file(&ply, &dir.join("recon"), &ReconstructOptions::default()).map(drop)
    })?;
    let mut figures = vec![
        Figure::seconds("Model 2 + CDs (axis, Z-lock, k-d tree, KNN fit)", model2, 0.1),
        Figure::seconds("Model 1 (normals, Poisson, trim, caps; 0.9 µm cells)", median(model1_times), 3.0),
        Figure::seconds("whole reconstruct command (read, all models, write)", whole, 4.0),
    ];
    figures.extend(python_against_rust(&ply, &points, repeats)?);
    figures.push(Figure {
        name: "peak memory (of the bench process so far)",
        value: peak_memory_gib(),
        unit: "GiB",
        target: Target::AtMost(2.0),
    });
    Ok(figures)
}

/// `tgv_twin.reconstruct(points)` from Python (`.venv-py`, `TGV_WITH_PY=1
/// scripts/setup`) against the same call in this process, one after the
/// other in each of `repeats` rounds (after one warm-up round each), so that
/// a machine that slows down or speeds up during the bench weighs on both
/// sides alike; medians of each. Nothing where the module is not built.
fn python_against_rust(ply: &Path, points: &[[f64; 3]], repeats: usize) -> Result<Vec<Figure>> {
    use std::io::{BufRead, Write};
    use tgv_twin::reconstruct::{reconstruct, ReconstructOptions};
    let python = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.venv-py/bin/python");
    if !python.is_file() {
        tracing::warn!(
            "{}: no tgv_twin for Python (TGV_WITH_PY=1 scripts/setup): its figure left out",
            python.display()
        );
        return Ok(Vec::new());
    }
    // One call per line read; each call's seconds printed back.
    let script = "import sys, time, tgv_twin\n\
                  pts = tgv_twin.read_cloud(sys.argv[1])\n\
                  for _ in sys.stdin:\n    \
                  t = time.perf_counter(); tgv_twin.reconstruct(pts)\n    \
                  print(time.perf_counter() - t, flush=True)";
    let mut child = std::process::Command::new(&python)
        .args(["-c", script, &ply.display().to_string()])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .spawn()
        .context("running tgv_twin from Python")?;
    let mut to_python = child.stdin.take().context("Python's stdin")?;
    let mut from_python = std::io::BufReader::new(child.stdout.take().context("Python's stdout")?);
    let mut python_call = move || -> Result<f64> {
        writeln!(to_python).context("tgv_twin from Python: it stopped")?;
        let mut line = String::new();
        from_python.read_line(&mut line)?;
        line.trim().parse().with_context(|| format!("tgv_twin from Python printed {line:?}, not seconds"))
    };
    let rust_call = || -> Result<f64> {
        let start = Instant::now();
        reconstruct(points, &ReconstructOptions::default())?;
        Ok(start.elapsed().as_secs_f64())
    };
    let (mut rust, mut from_py) = (Vec::new(), Vec::new());
    for round in 0..=repeats {
        let (r, p) = (rust_call()?, python_call()?);
        // Round 0 warms both up: thread pools, page faults, the module's import.
        if round > 0 {
            rust.push(r);
            from_py.push(p);
        }
    }
    drop(python_call); // closes its stdin: the loop ends
    let status = child.wait().context("waiting for Python")?;
    anyhow::ensure!(status.success(), "tgv_twin from Python exited with {status}");
    let (rust, from_python) = (median(rust), median(from_py));
    Ok(vec![
        Figure::seconds("reconstruct(points) in-process (all models, bootstrap)", rust, 4.0),
        Figure::seconds("the same from Python (tgv_twin.reconstruct on numpy)", from_python, 4.0),
        Figure::new("Python over in-process", from_python / rust, "×", Target::AtMost(1.10)),
    ])
}

/// A whole 8 × 6 array at the paper's density (48 × 339,892 points, its waist
/// drifting 0.5 µm across the columns) through the `reconstruct` command,
/// Model 1 included, in a child process: wall time, the child's peak memory,
/// and the worst error of any via's Model 2 diameter against its truth.
pub fn bench_array(dir: &Path) -> Result<Vec<Figure>> {
    use tgv_twin::geometry::{synthesize_array, ArrayLayout};
    std::fs::create_dir_all(dir)?;
    let cloud = dir.join("array_8x6.ply");
    let layout = ArrayLayout { columns: 8, rows: 6, pitch: 150.0, waist_drift: 0.5 };
    let (points, sites) = synthesize_array(TgvParams::default(), &SynthOptions::default(), &layout)?;
    write_cloud(&cloud, &points, CloudFormat::PlyBinary)?;
    drop(points);
    let out = dir.join("array_recon");
    let start = Instant::now();
    let run = std::process::Command::new(super::tgv_twin_binary()?)
        .args(["reconstruct", &cloud.display().to_string(), "--out", &out.display().to_string(), "--json"])
        .output()
        .context("running tgv-twin reconstruct")?;
    let seconds = start.elapsed().as_secs_f64();
    anyhow::ensure!(run.status.success(), "reconstruct failed: {}", String::from_utf8_lossy(&run.stderr));
    let report: serde_json::Value = serde_json::from_slice(&run.stdout)?;
    let vias = report["vias"].as_array().context("the report's vias")?;
    anyhow::ensure!(vias.len() == sites.len(), "{} vias found of {}", vias.len(), sites.len());
    let mut worst: f64 = 0.0;
    for (via, site) in vias.iter().zip(&sites) {
        for (key, truth) in [
            ("d_top", site.params.d_top),
            ("d_waist", site.params.d_waist),
            ("d_bottom", site.params.d_bottom),
        ] {
            worst = worst.max((via[key].as_f64().unwrap_or(f64::NAN) - truth).abs());
        }
    }
    Ok(vec![
        Figure::seconds("8 × 6 array, 16.3 M points: whole reconstruct (Model 1 too)", seconds, 60.0),
        Figure {
            name: "8 × 6 array: peak memory of the reconstruct process",
            value: report["peak_memory_gib"].as_f64().unwrap_or(f64::NAN),
            unit: "GiB",
            target: Target::AtMost(8.0),
        },
        Figure {
            name: "8 × 6 array: worst Model 2 diameter error of any via",
            value: worst,
            unit: "µm",
            target: Target::AtMost(0.02),
        },
    ])
}

/// Noisy clouds per case in the uncertainty section.
const UNCERTAINTY_SEEDS: u64 = 50;

/// How often the truth falls within ±U (k = 2) of Model 2's CDs over
/// `UNCERTAINTY_SEEDS` noisy clouds of the paper's via per case (three noise
/// levels on the paper's sampling, one on a cloud without its end rings), and
/// what the bootstrap costs.
pub fn bench_uncertainty() -> Result<Vec<Figure>> {
    use tgv_twin::reconstruct::{reconstruct, ReconstructOptions};
    let params = TgvParams::default();
    let profile = TgvProfile::new(params)?;
    let truth =
        [params.d_top, params.d_waist, params.d_bottom, params.height, params.z_waist(), profile.volume()];
    let names = ["d_top", "d_waist", "d_bottom", "height", "z_waist", "volume"];
    let opts = ReconstructOptions { skip_model1: true, ..Default::default() };
    let cases = [
        (0.1, 360, "paper's sampling"),
        (0.25, 360, "paper's sampling"),
        (0.5, 360, "paper's sampling"),
        (0.5, 8, "no end rings"),
    ];
    let (mut figures, mut seconds) = (Vec::new(), Vec::new());
    for (sigma, points_per_layer, sampling) in cases {
        let mut inside = [0usize; 6];
        for seed in 0..UNCERTAINTY_SEEDS {
            let synth = SynthOptions {
                noise_sigma: sigma,
                points_per_layer,
                seed: 1000 + seed,
                ..Default::default()
            };
            let r = reconstruct(&synthesize(&profile, &synth)?.points, &opts)?;
            let (c, u) = (r.model2_cds, r.uncertainty.context("no uncertainty")?.expanded);
            let got = [c.d_top, c.d_waist, c.d_bottom, c.height, c.z_waist, c.volume];
            let expanded = [u.d_top, u.d_waist, u.d_bottom, u.height, u.z_waist, u.volume];
            for k in 0..6 {
                inside[k] += usize::from((got[k] - truth[k]).abs() <= expanded[k]);
            }
            seconds.push(r.timings.uncertainty);
        }
        for k in 0..6 {
            figures.push(Figure {
                name: format!("σ = {sigma} µm, {sampling}: truth within ±U, {}", names[k]).leak(),
                value: 100.0 * inside[k] as f64 / UNCERTAINTY_SEEDS as f64,
                unit: "%",
                target: Target::AtLeast(90.0),
            });
        }
    }
    figures.push(Figure::seconds("bootstrap of Model 2's CDs (40 replicates), median", median(seconds), 0.2));
    Ok(figures)
}

/// Open3D's side of the speed comparison, run by its own Python.
const OPEN3D_BASELINE: &str = include_str!("../../../scripts/open3d_baseline.py");

/// Our whole `reconstruct` (defaults, in-process) and Open3D's normals +
/// Poisson (depth 9) + 64 × 46 ring fit (`scripts/open3d_baseline.py`) on
/// the same default cloud, one after the other in this run; medians of
/// `repeats`. The Python is TGV_OPEN3D_PYTHON, else `.venv-open3d/bin/python`
/// (`TGV_WITH_OPEN3D=1 scripts/setup` installs it).
pub fn bench_open3d(dir: &Path, repeats: usize) -> Result<Vec<Figure>> {
    use tgv_twin::reconstruct::ReconstructOptions;
    let python = std::env::var_os("TGV_OPEN3D_PYTHON")
        .map_or_else(|| PathBuf::from(".venv-open3d/bin/python"), PathBuf::from);
    anyhow::ensure!(
        python.is_file(),
        "bench open3d: {} is missing: run `TGV_WITH_OPEN3D=1 scripts/setup` (or set TGV_OPEN3D_PYTHON)",
        python.display()
    );
    let ply = default_cloud(dir)?;
    let script = dir.join("open3d_baseline.py");
    std::fs::write(&script, OPEN3D_BASELINE).with_context(|| format!("writing {}", script.display()))?;
    let ours = |opts: ReconstructOptions| {
        median_of(repeats, || commands::reconstruct_file(&ply, &dir.join("recon"), &opts).map(drop))
    };
    let whole = ours(ReconstructOptions::default())?;
    let no_bootstrap = ours(ReconstructOptions { bootstrap: 0, ..Default::default() })?;
    let run = std::process::Command::new(&python)
        .arg(&script)
        .arg(&ply)
        .arg(repeats.to_string())
        .output()
        .with_context(|| format!("running {}", python.display()))?;
    anyhow::ensure!(run.status.success(), "Open3D baseline failed: {}", String::from_utf8_lossy(&run.stderr));
    let open3d: serde_json::Value =
        serde_json::from_slice(&run.stdout).context("the Open3D baseline's JSON")?;
    let stage = |key: &str| open3d[key].as_f64().with_context(|| format!("the Open3D baseline's {key}"));
    let total = stage("total")?;
    let (process, open3d_process) = whole_processes(&python, &script, &ply, dir, repeats)?;
    let seconds = |name, value| Figure { name, value, unit: "s", target: Target::None };
    Ok(vec![
        seconds("ours: whole reconstruct (defaults: bootstrap, STEP, figure)", whole),
        seconds("ours: whole reconstruct, --bootstrap 0", no_bootstrap),
        seconds("Open3D: read", stage("read")?),
        seconds("Open3D: PCA normals (12 nearest)", stage("normals")?),
        seconds("Open3D: Poisson, depth 9", stage("poisson")?),
        seconds("Open3D: 64 × 46 nearest-point ring fit", stage("ring_fit")?),
        seconds("Open3D: total", total),
        Figure {
            name: "Open3D total / ours (defaults)",
            value: total / whole,
            unit: "×",
            target: Target::AtLeast(10.0),
        },
        Figure {
            name: "Open3D total / ours (--bootstrap 0)",
            value: total / no_bootstrap,
            unit: "×",
            target: Target::AtLeast(10.0),
        },
        seconds("whole process: `tgv-twin reconstruct cloud.ply` as a user times it", process),
        seconds("whole process: `python open3d_baseline.py cloud.ply` (start, import, work)", open3d_process),
        Figure {
            name: "whole process: Open3D's script / tgv-twin reconstruct",
            value: open3d_process / process,
            unit: "×",
            target: Target::AtLeast(10.0),
        },
    ])
}

/// Wall time of the two whole processes as a user starts them, our binary
/// (beside tgv-bench) and Open3D's script, in turns so that a machine that
/// changes speed weighs on both alike; medians of `repeats` rounds after one
/// that warms the file cache.
fn whole_processes(
    python: &Path,
    script: &Path,
    ply: &Path,
    dir: &Path,
    repeats: usize,
) -> Result<(f64, f64)> {
    let twin = super::tgv_twin_binary()?;
    let out = dir.join("recon_process");
    let time = |command: &mut std::process::Command| -> Result<f64> {
        let start = Instant::now();
        let run = command.stdout(std::process::Stdio::null()).output()?;
        anyhow::ensure!(run.status.success(), "{command:?} failed: {}", String::from_utf8_lossy(&run.stderr));
        Ok(start.elapsed().as_secs_f64())
    };
    let (mut ours, mut theirs) = (Vec::new(), Vec::new());
    for round in 0..=repeats {
        let a = time(std::process::Command::new(&twin).arg("reconstruct").arg(ply).arg("--out").arg(&out))?;
        let b = time(std::process::Command::new(python).arg(script).arg(ply).arg("1"))?;
        if round > 0 {
            ours.push(a);
            theirs.push(b);
        }
    }
    Ok((median(ours), median(theirs)))
}
