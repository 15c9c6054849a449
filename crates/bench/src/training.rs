//! The bench's sections that train PPO (the `rl` feature): training
//! throughput and alignment quality against the baselines (real Blender).

use std::path::Path;

use anyhow::{Context, Result};

use super::twin::fixture;
use super::{Figure, Target};
use tgv_twin::commands;

/// Training: PPO's share of the wall time at the default scene size, and
/// training steps per second at the CI size for 1 and 2 workers.
pub fn bench_training(blender: &Path, dir: &Path) -> Result<Vec<Figure>> {
    use tgv_twin::rl::PpoConfig;
    let _ = std::fs::remove_dir_all(dir.join("train"));
    let (dir, mesh, scene_default, scene_ci) = fixture(&dir.join("train"))?;
    let target_params = dir.join("target.json");
    std::fs::write(&target_params, r#"{"sun_energy": 6.0, "stage_base_gray": 0.5}"#)?;
    let run = |scene: &Path, workers: usize, steps: u64, name: &str| {
        commands::train(&commands::TrainOptions {
            blender: Some(blender.to_owned()),
            scene: Some(scene.to_owned()),
            mesh: Some(mesh.clone()),
            target_params: Some(target_params.clone()),
            out: Some(dir.join(name)),
            steps,
            workers: Some(workers),
            // SB3's defaults but n_steps: PPO's share is the same for any n_steps
            // (both the update and the rollout grow with it).
            ppo: PpoConfig { n_steps: 32, ..PpoConfig::default() },
            checkpoint_every: 1,
            ..Default::default()
        })
    };
    let default = run(&scene_default, 1, 64, "default")?;
    let one = run(&scene_ci, 1, 128, "ci1")?;
    let two = run(&scene_ci, 2, 128, "ci2")?;
    let rate = |s: &commands::TrainSummary| s.steps_this_stage as f64 / s.wall_seconds;
    Ok(vec![
        Figure {
            name: "PPO updates' share of training wall time (default size)",
            value: 100.0 * default.ppo_update_seconds / default.wall_seconds,
            unit: "%",
            target: Target::AtMost(3.0),
        },
        Figure {
            name: "training steps/s, 1 worker (CI size, with start-up)",
            value: rate(&one),
            unit: "1/s",
            target: Target::None,
        },
        Figure {
            name: "training steps/s, 2 workers (CI size, with start-up)",
            value: rate(&two),
            unit: "1/s",
            target: Target::None,
        },
    ])
}

/// Alignment quality on a target rendered in the same scene at parameters
/// the agent has not seen (`scenes/demo_target_params.json`), at the CI size:
/// PPO with the twin's settings ([`commands::twin_ppo`]) against random search and
/// CMA-ES, `budget` renders each.
pub fn bench_alignment(blender: &Path, dir: &Path, budget: u64) -> Result<Vec<Figure>> {
    let _ = std::fs::remove_dir_all(dir.join("alignment"));
    let (dir, mesh, _, scene_ci) = fixture(&dir.join("alignment"))?;
    let run = dir.join("ppo");
    let ppo = commands::train(&commands::TrainOptions {
        blender: Some(blender.to_owned()),
        scene: Some(scene_ci),
        mesh: Some(mesh),
        target_params: Some(tgv_twin::twin::shipped("scenes/demo_target_params.json")),
        out: Some(run.clone()),
        steps: budget,
        ppo: commands::twin_ppo(),
        checkpoint_every: 1,
        ..Default::default()
    })?;
    let cmp = commands::compare(&commands::CompareOptions {
        target: run.join("target.png"),
        runs: vec![run],
        out: dir.join("compare"),
        baseline_budget: budget as usize,
        seed: 0,
        blender: Some(blender.to_owned()),
        backend: Default::default(),
        workers: 1,
    })?;
    let best =
        |method: &str| cmp.baselines.iter().find(|b| b.method == method).map_or(f64::NAN, |b| b.best_kl);
    let (random, cma) = (best("random search"), best("CMA-ES"));
    let share = |kl: f64| 100.0 * kl / ppo.initial_kl;
    let percent = |name, value, target| Figure { name, value, unit: "%", target };
    Ok(vec![
        Figure {
            name: "KL at the initial (default) parameters",
            value: ppo.initial_kl,
            unit: "",
            target: Target::None,
        },
        percent("PPO: best KL / initial KL", share(ppo.best_kl), Target::AtMost(5.0)),
        percent("random search: best KL / initial KL", share(random), Target::None),
        percent("CMA-ES: best KL / initial KL", share(cma), Target::None),
        Figure {
            name: "PPO best KL / random search best KL",
            value: ppo.best_kl / random,
            unit: "×",
            target: Target::AtMost(1.0),
        },
    ])
}

/// Stable-Baselines3 2.9.2's PPO on Gymnasium's Pendulum-v1 with the same
/// settings, tried by hand on this machine (issue 14): mean return of 20
/// deterministic episodes and wall time. Used only where `.venv-sb3` is
/// missing, and the figures' names then say so.
const SB3_PENDULUM_RECORDED: (f64, f64) = (-159.0, 133.0);

/// Pendulum-v1 as a regression check of our PPO against SB3's: 300,000
/// steps, 4 environments × 1,024 steps, γ 0.9, lr 1e-3, the rest SB3's
/// defaults; then 20 deterministic episodes (the policy's mean). SB3 runs
/// after ours with the same settings where `.venv-sb3` exists.
pub fn bench_pendulum(dir: &Path) -> Result<Vec<Figure>> {
    use tgv_twin::rl::classic::Pendulum;
    use tgv_twin::rl::{Env, Ppo, PpoConfig, SyncVecEnv};
    const STEPS: u64 = 300_000;
    const N_ENVS: usize = 4;
    // Before ours trains: a TGV_SB3_PYTHON that names no file is refused at once.
    let sb3 = super::sb3::sb3_python()?;
    let mut env = SyncVecEnv { envs: (0..N_ENVS as u64).map(Pendulum::new).collect() };
    let cfg = PpoConfig { n_steps: 1024, gamma: 0.9, learning_rate: 1e-3, ..PpoConfig::default() };
    let mut agent = Ppo::new(3, 1, cfg.clone());
    let started = std::time::Instant::now();
    agent.learn(&mut env, STEPS, &mut |_, _, _| Ok(true))?;
    let wall = started.elapsed().as_secs_f64();
    let mut total = 0.0;
    for episode in 0..20 {
        let mut pendulum = Pendulum::new(10_000 + episode);
        let (mut obs, _) = pendulum.reset(Some(10_000 + episode))?;
        loop {
            let step = pendulum.step(&agent.predict(&[obs])[0])?;
            total += step.reward;
            obs = step.obs;
            if step.terminated || step.truncated {
                break;
            }
        }
    }
    let ours = [
        Figure {
            name: "Pendulum-v1: ours, mean return of 20 deterministic episodes",
            value: total / 20.0,
            unit: "",
            target: Target::None,
        },
        Figure {
            name: "Pendulum-v1: ours, wall time of 300,000 steps",
            value: wall,
            unit: "s",
            target: Target::None,
        },
    ];
    let (sb3_return, sb3_wall, measured) = match sb3 {
        Some(python) => {
            std::fs::create_dir_all(dir)?;
            let hyper = super::sb3::sb3_hyperparameters(&cfg, STEPS, N_ENVS)?;
            let sb3 = super::sb3::run_sb3(&python, dir, "pendulum", &[hyper])?;
            let get = |key: &str| sb3[key].as_f64().with_context(|| format!("the SB3 baseline's {key}"));
            (get("mean_return")?, get("wall_s")?, true)
        }
        None => (SB3_PENDULUM_RECORDED.0, SB3_PENDULUM_RECORDED.1, false),
    };
    let (return_name, wall_name, gap_name, ratio_name) = if measured {
        (
            "Pendulum-v1: SB3 2.9.2, mean return (this run)",
            "Pendulum-v1: SB3 2.9.2, wall time (this run)",
            "Pendulum-v1: our return − SB3's",
            "Pendulum-v1: our wall time / SB3's",
        )
    } else {
        (
            "Pendulum-v1: SB3, RECORDED mean return (no .venv-sb3)",
            "Pendulum-v1: SB3, RECORDED wall time (no .venv-sb3)",
            "Pendulum-v1: our return − SB3's recorded",
            "Pendulum-v1: our wall time / SB3's recorded",
        )
    };
    Ok(ours
        .into_iter()
        .chain([
            Figure { name: return_name, value: sb3_return, unit: "", target: Target::None },
            Figure { name: wall_name, value: sb3_wall, unit: "s", target: Target::None },
            Figure {
                name: gap_name,
                value: total / 20.0 - sb3_return,
                unit: "",
                target: Target::AtLeast(-10.0),
            },
            Figure { name: ratio_name, value: wall / sb3_wall, unit: "×", target: Target::AtMost(0.5) },
        ])
        .collect())
}
