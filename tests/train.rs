//! A short real training run: real Blender, tiny renders, a target rendered
//! from known parameters. The mean KL falls; checkpoints resume; the env
//! checker passes on TgvTwinEnv.
#![cfg(feature = "rl")] // PPO: the full build only

mod common;

use common::tgv;

use std::path::{Path, PathBuf};

use tgv_twin::align::{Objective, Reward};
use tgv_twin::rl::{check_env, TgvTwinEnv, TwinEnvOptions, VecEnv};
use tgv_twin::twin::{Renderer, RendererOptions};

/// The shipped scene at 48 × 36, 2 samples, and a light via.
fn tiny_setup(dir: &Path) -> (PathBuf, PathBuf) {
    (common::ci_scene(dir, 48, 36, 2), common::small_mesh(dir))
}

fn metrics(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn a_short_real_training_run_lowers_the_kl_and_resumes() {
    let Some(blender) = common::blender() else { return };
    let dir = tempfile::tempdir().unwrap();
    let (scene, mesh) = tiny_setup(dir.path());
    let params = dir.path().join("target_params.json");
    std::fs::write(&params, r#"{"sun_energy": 7.5, "stage_base_gray": 0.6, "world_strength": 1.2}"#).unwrap();
    let run = dir.path().join("run");
    let p = |x: &Path| x.to_str().unwrap().to_string();
    let (scene_s, mesh_s, params_s, run_s) = (p(&scene), p(&mesh), p(&params), p(&run));
    let ppo_s = p(&common::ppo_file(
        dir.path(),
        r#"{"n_steps": 32, "batch_size": 32, "gamma": 0, "log_std_init": -1}"#,
    ));
    let o = tgv(&[
        "train",
        "--blender",
        blender.to_str().unwrap(),
        "--scene",
        &scene_s,
        "--mesh",
        &mesh_s,
        "--target-params",
        &params_s,
        "--steps",
        "512",
        "--ppo",
        &ppo_s,
        "--lr",
        "3e-3",
        "--episode-length",
        "8",
        "--seed",
        "1",
        "--out",
        &run_s,
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(summary["total_steps"], 512);
    assert!(summary["best_kl"].as_f64().unwrap() < summary["initial_kl"].as_f64().unwrap());
    let m = metrics(&run);
    assert_eq!(m.len(), 16);
    let mean = |xs: &[serde_json::Value]| {
        xs.iter().map(|x| x["mean_kl"].as_f64().unwrap()).sum::<f64>() / xs.len() as f64
    };
    let (early, late) = (mean(&m[..4]), mean(&m[12..]));
    println!("mean KL early {early:.3}, late {late:.3}");
    assert!(late < early, "mean KL did not fall: {early} → {late}");
    for f in
        ["run.json", "target.png", "best.png", "best.json", "best_params.json", "reward.png", "ckpt/latest"]
    {
        assert!(run.join(f).exists(), "{f} missing");
    }
    let reward = image::open(run.join("reward.png")).unwrap();
    assert_eq!(reward.width(), 1000);

    // Resume with a smaller rate: the step counter continues, a stage is added.
    let o = tgv(&["train", "--resume", &run_s, "--lr", "1e-4", "--steps", "64", "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(summary["total_steps"], 576);
    assert_eq!(summary["stage"], "stage 2");
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("run.json")).unwrap()).unwrap();
    assert_eq!(info["stages"].as_array().unwrap().len(), 2);
    assert_eq!(info["stages"][1]["learning_rate"], 1e-4);
    assert_eq!(info["stages"][1]["start_step"], 512);
    // Each stage names the Blender build that rendered it.
    for stage in info["stages"].as_array().unwrap() {
        assert!(
            stage["blender_build"].as_str().unwrap().starts_with(|c: char| c.is_ascii_digit()),
            "{stage}"
        );
    }
    let m = metrics(&run);
    assert_eq!(m.last().unwrap()["stage"], "stage 2");
    assert_eq!(m.last().unwrap()["train/learning_rate"], 1e-4);
    // SB3's names, and its CSV logger's file with a row per update.
    for key in ["time/total_timesteps", "rollout/ep_rew_mean", "train/approx_kl", "train/entropy_loss"] {
        assert!(m.last().unwrap().get(key).is_some(), "{key} missing: {}", m.last().unwrap());
    }
    let csv = std::fs::read_to_string(run.join("progress.csv")).unwrap();
    assert!(csv.starts_with("stage,time/total_timesteps,train/learning_rate,"), "{csv}");
    assert_eq!(csv.lines().count(), m.len() + 1);

    // A stage that refines the best so far: its episodes start there (its
    // first render is the best's own, the same scene and seed), its policy
    // narrower, its rate annealed over the stage.
    let best: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("best.json")).unwrap()).unwrap();
    let best_kl = best["kl"].as_f64().unwrap();
    let start = p(&run.join("best_params.json"));
    let o = tgv(&[
        "train",
        "--resume",
        &run_s,
        "--start-params",
        &start,
        "--std",
        "0.05",
        "--lr",
        "3e-3",
        "--lr-schedule",
        "linear",
        "--steps",
        "64",
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!((summary["initial_kl"].as_f64().unwrap() - best_kl).abs() < 1e-12, "{summary} against {best_kl}");
    assert!(summary["best_kl"].as_f64().unwrap() <= best_kl);
    let m = metrics(&run);
    let (first, last) = (&m[m.len() - 2], &m[m.len() - 1]);
    assert_eq!(last["stage"], "stage 3");
    assert!(first["train/std"].as_f64().unwrap() < 0.06, "{first}");
    assert_eq!(first["train/learning_rate"], 3e-3);
    assert_eq!(last["train/learning_rate"], 1.5e-3);
    // A bad start is refused before anything starts: the run keeps its three stages.
    let bad = dir.path().join("bad_start.json");
    std::fs::write(&bad, r#"{"sun_energy": "x"}"#).unwrap();
    let o = tgv(&["train", "--resume", &run_s, "--start-params", bad.to_str().unwrap(), "--steps", "8"]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("bad_start.json"));
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("run.json")).unwrap()).unwrap();
    assert_eq!(info["stages"].as_array().unwrap().len(), 3);
    let o = tgv(&["train", "--resume", &run_s, "--std", "0", "--steps", "8"]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--std must be positive"));
}

#[test]
fn env_checker_passes_on_the_twin_env() {
    let Some(blender) = common::blender() else { return };
    let dir = tempfile::tempdir().unwrap();
    let (scene, mesh) = tiny_setup(dir.path());
    let renderer = Renderer::start(
        &RendererOptions::new(&blender, &scene, &mesh, &dir.path().join("renders")).workers(2),
    )
    .unwrap();
    // Any image will do as a target for the checker; each reward has its own observation.
    let target = dir.path().join("grey.png");
    image::RgbImage::from_pixel(48, 36, image::Rgb([90, 90, 90])).save(&target).unwrap();
    let mut renderer = Some(renderer);
    for reward in [Reward::Histogram, Reward::Combined] {
        let r = renderer.take().unwrap();
        let objective = Objective::for_renderer(&r, reward, &target, None).unwrap();
        let opts = TwinEnvOptions { n_envs: 2, episode_length: 3, ..Default::default() };
        let mut env = TgvTwinEnv::new(r, objective, opts);
        assert_eq!(env.observation_space().shape(), reward.observation_dim());
        check_env(&mut env, 4, 0).unwrap();
        renderer = Some(env.into_renderer());
    }
}

#[test]
fn a_resume_keeps_its_reward_and_refuses_another() {
    let dir = tempfile::tempdir().unwrap();
    let (scene, mesh) = tiny_setup(dir.path());
    // A checkpoint of an agent trained on the regions reward, made without Blender.
    let ckpt = dir.path().join("run/ckpt/step-0000000000");
    std::fs::create_dir_all(&ckpt).unwrap();
    tgv_twin::rl::Ppo::new(Reward::Regions.observation_dim(), 10, Default::default()).save(&ckpt).unwrap();
    let info = serde_json::json!({"scene": scene, "scene_sha256": "", "mesh": mesh, "target": scene, "target_sha256": "", "blender": "blender", "workers": 1, "episode_length": 4, "samples": null, "reward": "regions", "stages": []});
    std::fs::write(ckpt.join("checkpoint.json"), info.to_string()).unwrap();
    let o = tgv(&["train", "--resume", ckpt.to_str().unwrap(), "--reward", "histogram", "--steps", "8"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("observes reward regions's features, not histogram's"), "{err}");
}

#[test]
fn a_checkpoint_from_another_scene_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (scene, mesh) = tiny_setup(dir.path());
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&scene).unwrap()).unwrap();
    v["parameters"].as_array_mut().unwrap().truncate(4);
    let other = dir.path().join("four.json");
    std::fs::write(&other, v.to_string()).unwrap();
    // A checkpoint of a 10-parameter agent, made without Blender.
    let ckpt = dir.path().join("run/ckpt/step-0000000000");
    std::fs::create_dir_all(&ckpt).unwrap();
    tgv_twin::rl::Ppo::new(768, 10, Default::default()).save(&ckpt).unwrap();
    let info = serde_json::json!({"scene": other, "scene_sha256": "", "mesh": mesh, "target": scene, "target_sha256": "", "blender": "blender", "workers": 1, "episode_length": 4, "samples": null, "stages": []});
    std::fs::write(ckpt.join("checkpoint.json"), info.to_string()).unwrap();
    let o = tgv(&["train", "--resume", ckpt.to_str().unwrap(), "--steps", "8"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("another scene") && err.contains("four.json"), "{err}");
}

/// A second trainer on a folder in use is refused with the holder's pid; a
/// SIGTERM (how Slurm and Kubernetes stop a job) ends training after a
/// checkpoint, with exit code 130 and the summary printed.
#[test]
fn a_busy_run_folder_is_refused_and_sigterm_stops_after_a_checkpoint() {
    let Some(blender) = common::blender() else { return };
    let dir = tempfile::tempdir().unwrap();
    let (scene, mesh) = tiny_setup(dir.path());
    let run = dir.path().join("run");
    let first = std::process::Command::new(env!("CARGO_BIN_EXE_tgv-twin"))
        .args(["train", "--blender", blender.to_str().unwrap(), "--scene", scene.to_str().unwrap()])
        .args(["--mesh", mesh.to_str().unwrap(), "--out", run.to_str().unwrap(), "--json"])
        .args(["--steps", "100000", "--ppo"])
        .arg(common::ppo_file(dir.path(), r#"{"n_steps": 8, "batch_size": 8}"#))
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let started = std::time::Instant::now();
    while tgv_twin::rl::run::resolve_checkpoint(&run).is_err() {
        assert!(started.elapsed().as_secs() < 120, "no checkpoint after 2 minutes");
        std::thread::sleep(std::time::Duration::from_millis(200));
    }
    let second = tgv(&["train", "--resume", run.to_str().unwrap(), "--steps", "8"]);
    let err = common::stderr(&second);
    assert_eq!(second.status.code(), Some(1), "{err}");
    assert!(err.contains(&format!("in use by process {}", first.id())), "{err}");

    let _ = std::process::Command::new("kill").args(["-TERM", &first.id().to_string()]).status();
    let out = first.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(130), "a stopped run exits 130");
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(summary["interrupted"], true);
    let ckpt = tgv_twin::rl::run::resolve_checkpoint(&run).unwrap();
    let agent = tgv_twin::rl::Ppo::load(&ckpt).unwrap();
    assert_eq!(
        summary["total_steps"].as_u64(),
        Some(agent.total_steps),
        "the summary's steps are the checkpoint's"
    );
    // The folder is free again: a resume takes it.
    let o = tgv(&["train", "--resume", run.to_str().unwrap(), "--steps", "8", "--json"]);
    assert!(o.status.success(), "{}", common::stderr(&o));
}

/// `tgv-twin train --blender B` and nothing else trains on the embedded
/// default (shipped scene, the paper's via, the demo target), from any folder.
#[test]
fn train_with_nothing_else_uses_the_embedded_default_from_any_folder() {
    let Some(blender) = common::blender() else { return };
    let cwd = tempfile::tempdir().unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_tgv-twin"))
        .current_dir(cwd.path())
        .args(["train", "--blender", blender.to_str().unwrap()])
        .args(["--steps", "8", "--samples", "1", "--json", "--ppo"])
        .arg(common::ppo_file(cwd.path(), r#"{"n_steps": 8, "batch_size": 8}"#))
        .output()
        .unwrap();
    let err = common::stderr(&o);
    assert!(o.status.success(), "{err}");
    for said in [
        "no --scene: using",
        "no --mesh: using",
        "no --target: rendering the demo target",
        "no --out: using runs/train-1",
    ] {
        assert!(err.contains(said), "not said: {said}\n{err}");
    }
    let run = cwd.path().join("runs/train-1");
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("run.json")).unwrap()).unwrap();
    assert!(info["scene"].as_str().unwrap().ends_with("scenes/tgv_array_8x6.json"), "{info}");
    assert!(
        run.join("via.obj").is_file() && run.join("target.png").is_file() && run.join("best.png").is_file()
    );
}
