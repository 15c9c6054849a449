//! `tgv-twin bench`: measures the figures BENCHMARKS.md records, and prints
//! them with a description of the machine, so that anyone can rerun them.

use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result};

use crate::geometry::{
    read_cloud, synthesize, write_cloud, CloudFormat, SynthOptions, TgvParams, TgvProfile,
};

/// One line per figure: name, median seconds over `repeats`, and the target.
pub struct Figure {
    pub name: &'static str,
    pub median_s: f64,
    pub target_s: f64,
}

fn median_of(repeats: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    let mut times = Vec::with_capacity(repeats);
    for _ in 0..repeats {
        let start = Instant::now();
        f()?;
        times.push(start.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    Ok(times[repeats / 2])
}

/// CPU model, cores and memory, from /proc (Linux).
pub fn machine_description() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_owned())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    let mem_gib = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|s| {
            s.lines().next().and_then(|l| l.split_whitespace().nth(1)).and_then(|k| k.parse::<f64>().ok())
        })
        .map_or(0.0, |kib| kib / 1024.0 / 1024.0);
    format!("{cpu}, {cores} cores, {mem_gib:.0} GiB")
}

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
        Figure {
            name: "synthesize + write binary PLY (339,892 points)",
            median_s: synth_write,
            target_s: 0.3,
        },
        Figure { name: "read binary PLY", median_s: read_ply, target_s: 0.1 },
        Figure { name: "read XYZ text", median_s: read_xyz, target_s: 0.3 },
    ])
}

/// Peak resident memory of this process so far, GiB (Linux `VmHWM`).
pub fn peak_memory_gib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kib| kib / 1024.0 / 1024.0)
}

/// Reconstruction of the default cloud: Model 2 with its CDs (file reading
/// excluded), Model 1 alone, and the whole `reconstruct` command in-process.
pub fn bench_reconstruction(dir: &Path, repeats: usize) -> Result<Vec<Figure>> {
    use crate::reconstruct::{reconstruct, ReconstructOptions};
    let ply = dir.join("bench.ply");
    if !ply.exists() {
        let cloud = synthesize(&TgvProfile::new(TgvParams::default())?, &SynthOptions::default())?;
        write_cloud(&ply, &cloud.points, CloudFormat::PlyBinary)?;
    }
    let points = read_cloud(&ply)?;
    let model2_only = ReconstructOptions { skip_model1: true, ..Default::default() };
    let model2 = median_of(repeats, || reconstruct(&points, &model2_only).map(drop).context("Model 2"))?;
    let mut model1_times = Vec::new();
    for _ in 0..repeats {
        let r = reconstruct(&points, &ReconstructOptions::default())?;
        model1_times.push(r.timings.model1);
    }
    model1_times.sort_by(f64::total_cmp);
    let whole = median_of(repeats, || {
        super::reconstruct_file(&ply, &dir.join("recon"), &ReconstructOptions::default()).map(drop)
    })?;
    Ok(vec![
        Figure { name: "Model 2 + CDs (axis, Z-lock, k-d tree, KNN fit)", median_s: model2, target_s: 0.1 },
        Figure {
            name: "Model 1 (normals, Poisson, trim, caps; 0.9 µm cells)",
            median_s: model1_times[repeats / 2],
            target_s: 3.0,
        },
        Figure {
            name: "whole reconstruct command (read, all models, write)",
            median_s: whole,
            target_s: 4.0,
        },
    ])
}
