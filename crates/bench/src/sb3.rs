//! Stable-Baselines3 beside our PPO, one after the other in one run
//! (`scripts/sb3_baseline.py` with `.venv-sb3`'s Python): on Gymnasium's
//! Pendulum-v1 and on the twin through the Python env (`tgv_twin_gym`).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde_json::{json, Value};

use super::twin::fixture;
use super::{Figure, Target};
use tgv_twin::commands;
use tgv_twin::rl::{LrSchedule, PpoConfig};

/// SB3's side, run by its own Python.
const SB3_BASELINE: &str = include_str!("../../../scripts/sb3_baseline.py");

/// TGV_SB3_PYTHON (an error when it names no file), else `.venv-sb3/bin/python`
/// of the working directory (`TGV_WITH_SB3=1 scripts/setup`), else None.
pub fn sb3_python() -> Result<Option<PathBuf>> {
    if let Some(given) = std::env::var_os("TGV_SB3_PYTHON") {
        let python = PathBuf::from(given);
        anyhow::ensure!(python.is_file(), "TGV_SB3_PYTHON={}: no such file", python.display());
        return Ok(Some(python));
    }
    let python = PathBuf::from(".venv-sb3/bin/python");
    Ok(python.is_file().then_some(python))
}

/// Our configuration under SB3's names, for `PPO(**kwargs)`. Refuses what SB3's
/// PPO has no switch for, so that the two never run different algorithms.
pub fn sb3_hyperparameters(cfg: &PpoConfig, steps: u64, n_envs: usize) -> Result<Value> {
    anyhow::ensure!(!cfg.shared_trunk, "SB3's PPO has no shared trunk (net_arch is two networks)");
    anyhow::ensure!(!cfg.normalize_observations, "SB3 normalises observations in VecNormalize, not in PPO");
    anyhow::ensure!(
        cfg.lr_schedule == LrSchedule::Constant,
        "only a constant learning rate is passed to SB3"
    );
    Ok(json!({
        "steps": steps, "n_envs": n_envs,
        "learning_rate": cfg.learning_rate, "n_steps": cfg.n_steps, "batch_size": cfg.batch_size,
        "n_epochs": cfg.n_epochs, "gamma": cfg.gamma, "gae_lambda": cfg.gae_lambda,
        "clip_range": cfg.clip_range, "clip_range_vf": cfg.clip_range_vf,
        "normalize_advantage": cfg.normalize_advantage, "ent_coef": cfg.ent_coef, "vf_coef": cfg.vf_coef,
        "max_grad_norm": cfg.max_grad_norm, "target_kl": cfg.target_kl,
        "policy_kwargs": {
            "net_arch": {"pi": cfg.net_arch, "vf": cfg.net_arch},
            "log_std_init": cfg.log_std_init,
        },
    }))
}

/// Runs `scripts/sb3_baseline.py WHICH ARGS…` in `dir`; its JSON answer.
pub fn run_sb3(python: &Path, dir: &Path, which: &str, args: &[Value]) -> Result<Value> {
    let script = dir.join("sb3_baseline.py");
    std::fs::write(&script, SB3_BASELINE).with_context(|| format!("writing {}", script.display()))?;
    // tgv_twin_gym starts tgv-twin's serve-env.
    let this = super::tgv_twin_binary()?;
    let run = std::process::Command::new(python)
        .env("TGV_TWIN", this)
        .arg(&script)
        .arg(which)
        .args(args.iter().map(Value::to_string))
        .output()
        .with_context(|| format!("running {}", python.display()))?;
    anyhow::ensure!(run.status.success(), "SB3 baseline failed: {}", String::from_utf8_lossy(&run.stderr));
    let last = String::from_utf8_lossy(&run.stdout).lines().last().unwrap_or_default().to_owned();
    serde_json::from_str(&last).with_context(|| format!("the SB3 baseline's JSON: {last:?}"))
}

/// The twin's renders per method in the side-by-side.
const TWIN_STEPS: u64 = 1024;
/// serve-env's episode, and ours.
const TWIN_EPISODE: usize = 16;

/// Our PPO and SB3's on the same twin (CI size, the paper's histogram reward,
/// the demo target), one environment each, the same hyperparameters (the
/// twin's, with SB3's two networks), [`TWIN_STEPS`] renders each.
pub fn bench_sb3_twin(blender: &Path, dir: &Path) -> Result<Vec<Figure>> {
    let python = sb3_python()?.context(
        "bench sb3: .venv-sb3 is missing: run `TGV_WITH_SB3=1 scripts/setup` (or set TGV_SB3_PYTHON)",
    )?;
    let _ = std::fs::remove_dir_all(dir.join("sb3"));
    let (dir, mesh, _, scene_ci) = fixture(&dir.join("sb3"))?;
    let ppo = PpoConfig { shared_trunk: false, ..commands::twin_ppo() };
    let started = std::time::Instant::now();
    let ours = commands::train(&commands::TrainOptions {
        blender: Some(blender.to_owned()),
        scene: Some(scene_ci.clone()),
        mesh: Some(mesh.clone()),
        target_params: Some(tgv_twin::twin::shipped("scenes/demo_target_params.json")),
        out: Some(dir.join("ours")),
        steps: TWIN_STEPS,
        workers: Some(1),
        ppo: ppo.clone(),
        episode_length: Some(TWIN_EPISODE),
        checkpoint_every: 1,
        ..Default::default()
    })?;
    let our_wall = started.elapsed().as_secs_f64();
    let s = |p: &Path| p.to_string_lossy().into_owned();
    let flags = json!({
        "blender": s(blender), "scene": s(&scene_ci), "mesh": s(&mesh),
        "target": s(&ours.run.join("target.png")), "reward": "histogram",
        "episode_length": TWIN_EPISODE, "dir": s(&dir.join("serve")),
    });
    let hyper = sb3_hyperparameters(&ppo, TWIN_STEPS, 1)?;
    let sb3 = run_sb3(&python, &dir, "twin", &[hyper, flags])?;
    let sb3_best = sb3["best_distance"].as_f64().context("the SB3 baseline's best_distance")?;
    let sb3_wall = sb3["wall_s"].as_f64().context("the SB3 baseline's wall_s")?;
    let kl = |name, value| Figure { name, value, unit: "", target: Target::None };
    let seconds = |name, value| Figure { name, value, unit: "s", target: Target::None };
    Ok(vec![
        kl("twin: KL at the defaults (both start there)", ours.initial_kl),
        kl("twin: ours, best KL in 1,024 renders", ours.best_kl),
        kl("twin: SB3 2.9.2, best KL in 1,024 renders", sb3_best),
        seconds("twin: ours, wall time (with Blender's start)", our_wall),
        seconds("twin: SB3 through tgv_twin_gym, wall time", sb3_wall),
        Figure {
            name: "twin: our best KL / SB3's",
            value: ours.best_kl / sb3_best,
            unit: "×",
            target: Target::AtMost(1.0),
        },
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn our_settings_go_to_sb3_under_its_names_and_a_shared_trunk_is_refused() {
        let cfg = PpoConfig { n_steps: 1024, gamma: 0.9, learning_rate: 1e-3, ..PpoConfig::default() };
        let h = sb3_hyperparameters(&cfg, 300_000, 4).unwrap();
        assert_eq!(
            (h["n_steps"].as_u64(), h["gamma"].as_f64(), h["steps"].as_u64()),
            (Some(1024), Some(0.9), Some(300_000))
        );
        assert_eq!(h["policy_kwargs"]["net_arch"]["pi"], json!([64, 64]));
        assert!(h["target_kl"].is_null() && h["clip_range_vf"].is_null());
        let shared = PpoConfig { shared_trunk: true, ..cfg.clone() };
        assert!(sb3_hyperparameters(&shared, 1, 1).unwrap_err().to_string().contains("shared trunk"));
        let linear = PpoConfig { lr_schedule: LrSchedule::Linear, ..cfg };
        assert!(sb3_hyperparameters(&linear, 1, 1).is_err());
    }
}
