//! The target-conditioned twin environment with real Blender at a tiny size:
//! our env checker passes, the observation is the feature difference and the
//! parameters, and the reward is the share of the distance a step removes.

mod common;

use tgv_twin::align::Reward;
use tgv_twin::rl::{check_env, ConditionedOptions, ConditionedTwinEnv, TargetBank, VecEnv};
use tgv_twin::twin::{Renderer, RendererOptions};

fn renderer(dir: &std::path::Path, workers: usize) -> Option<Renderer> {
    let blender = common::blender()?;
    let (scene, mesh) = (common::ci_scene(dir, 48, 36, 4), common::small_mesh(dir));
    Some(
        Renderer::start(
            &RendererOptions::new(&blender, &scene, &mesh, &dir.join("renders")).workers(workers),
        )
        .unwrap(),
    )
}

#[test]
fn the_env_checker_passes_and_the_spaces_hold_the_difference_and_the_parameters() {
    let dir = tempfile::tempdir().unwrap();
    let Some(renderer) = renderer(dir.path(), 2) else { return };
    let bank = TargetBank::render(&renderer, Reward::Combined, 3, 1, None).unwrap();
    assert_eq!(bank.targets.len(), 3);
    // Drawn from the middle 80 % of each range.
    assert!(bank.targets.iter().flat_map(|t| t.action.as_ref().unwrap()).all(|a| a.abs() <= 0.8));
    let n = renderer.scene().action_dim();
    let opts = ConditionedOptions { n_envs: 2, episode_length: 3, ..Default::default() };
    let mut env = ConditionedTwinEnv::new(renderer, bank, opts);
    assert_eq!(env.observation_space().shape(), Reward::Combined.observation_dim() + n);
    assert_eq!(env.action_space().shape(), n);
    check_env(&mut env, 4, 0).unwrap();
    // The episode starts at the defaults: the observation ends with them.
    let obs = env.reset(Some(3)).unwrap();
    let defaults = env.scene().action_from_physical(&env.scene().defaults()).unwrap();
    for (o, d) in obs[0][obs[0].len() - n..].iter().zip(&defaults) {
        assert!((*o as f64 - d).abs() < 1e-6);
    }
    // A wrong-sized action is refused, not padded.
    assert!(env.step(&[vec![0.0; n - 1], vec![0.0; n]]).is_err());
}

#[test]
fn a_step_onto_the_target_removes_most_of_the_distance_and_one_away_adds_to_it() {
    let dir = tempfile::tempdir().unwrap();
    let Some(renderer) = renderer(dir.path(), 1) else { return };
    let bank = TargetBank::render(&renderer, Reward::Histogram, 1, 5, None).unwrap();
    let target = bank.targets[0].action.clone().unwrap();
    // Steps of up to 2 reach any point of the box in one.
    let opts = ConditionedOptions { n_envs: 1, episode_length: 2, step_size: 2.0, ..Default::default() };
    let mut env = ConditionedTwinEnv::new(renderer, bank, opts);
    let start = env.scene().action_from_physical(&env.scene().defaults()).unwrap();
    let toward: Vec<f32> = target.iter().zip(&start).map(|(t, s)| ((t - s) / 2.0) as f32).collect();
    let away: Vec<f32> = toward.iter().map(|d| -d.signum() * 0.5).collect();
    env.reset(Some(0)).unwrap();
    let onto = env.step(&[toward]).unwrap().remove(0);
    assert!(onto.info["parameter_error"] < 1e-6, "{:?}", onto.info);
    assert!(onto.reward > 0.5 && (onto.info["gain"] - onto.reward).abs() < 1e-9, "{:?}", onto);
    env.reset(Some(0)).unwrap();
    let off = env.step(&[away]).unwrap().remove(0);
    assert!(off.reward < onto.reward && off.info["parameter_error"] > 0.1, "{:?}", off);
}

#[cfg(feature = "rl")]
#[test]
fn train_conditioned_runs_on_a_bank_checkpoints_resumes_and_its_policy_aligns() {
    let Some(_) = common::blender() else { return };
    let dir = tempfile::tempdir().unwrap();
    let (scene, mesh) = (common::ci_scene(dir.path(), 48, 36, 4), common::small_mesh(dir.path()));
    let run = dir.path().join("run");
    let base = ["--scene", scene.to_str().unwrap(), "--mesh", mesh.to_str().unwrap(), "--workers", "2"];
    let ppo_file = common::ppo_file(dir.path(), r#"{"n_steps": 16, "batch_size": 16}"#);
    let ppo = ["--ppo", ppo_file.to_str().unwrap(), "--episode-length", "4"];
    let first: Vec<&str> =
        ["train", "--conditioned", "--bank", "3", "--steps", "64", "--out", run.to_str().unwrap()]
            .into_iter()
            .chain(base)
            .chain(ppo)
            .collect();
    let o = common::tgv(&first);
    assert!(o.status.success(), "{}", common::stderr(&o));
    assert!(common::stdout(&o).contains("over a bank of 3 targets"), "{}", common::stdout(&o));
    // Cloned first (the default), with no target to hold out of 3; the resume below reads it back.
    assert!(common::stdout(&o).contains("(no target held out"), "{}", common::stdout(&o));
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("run.json")).unwrap()).unwrap();
    assert_eq!(info["conditioned"]["bank"], 3);
    let lines = |run: &std::path::Path| -> Vec<serde_json::Value> {
        std::fs::read_to_string(run.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    };
    let metrics = lines(&run);
    assert_eq!(metrics.len(), 2);
    for key in ["gain", "parameter_error", "distance"] {
        assert!(metrics[1]["info_means"][key].as_f64().is_some_and(f64::is_finite), "{key}: {}", metrics[1]);
    }
    // A resume continues the bank's run; --conditioned again or a target is refused.
    let o = common::tgv(&["train", "--resume", run.to_str().unwrap(), "--steps", "32"]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    assert_eq!(lines(&run).len(), 3, "one more update of 2 × 16 steps (the run's own n_steps)");
    // PPO's settings are the run's: one given with --resume is refused, not ignored.
    let o = common::tgv(&["train", "--resume", run.to_str().unwrap(), "--steps", "32", "--ppo", "twin"]);
    assert_eq!(o.status.code(), Some(2), "{}", common::stderr(&o));
    assert!(common::stderr(&o).contains("--ppo"), "{}", common::stderr(&o));
    assert_eq!(lines(&run).len(), 3);
    let o = common::tgv(&["train", "--resume", run.to_str().unwrap(), "--target", scene.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(common::stderr(&o).contains("trains on its bank of targets"), "{}", common::stderr(&o));
    // The trained policy aligns a micrograph: every file align promises.
    let target = run.join("renders/bank-1.png");
    let aligned = dir.path().join("aligned");
    let align = |extra: &[&str], out: &std::path::Path| {
        let mut args =
            vec!["--json", "align", "--scene", scene.to_str().unwrap(), "--mesh", mesh.to_str().unwrap()];
        args.extend([
            "--target",
            target.to_str().unwrap(),
            // Past one trained episode (4 steps): the policy restarts from its best twice.
            "--budget",
            "12",
            "--no-identify",
            "--out",
            out.to_str().unwrap(),
        ]);
        args.extend(extra);
        common::tgv(&args)
    };
    let o =
        align(&["--method", "policy", "--policy", run.to_str().unwrap(), "--reward", "histogram"], &aligned);
    assert!(o.status.success(), "{}", common::stderr(&o));
    for file in
        ["best_params.json", "best.png", "aligned.png", "difference.png", "convergence.png", "align.json"]
    {
        assert!(aligned.join(file).is_file(), "{file} missing");
    }
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(aligned.join("align.json")).unwrap()).unwrap();
    assert_eq!((report["method"].as_str(), report["renders"].as_u64()), (Some("policy"), Some(12)));
    // Refused before anything is written: no --policy, another reward, a run that is not
    // conditioned, a checkpoint whose weights are cut short.
    let refused = dir.path().join("refused");
    let broken = dir.path().join("broken");
    copy_dir(&run.join("ckpt"), &broken.join("ckpt"));
    std::fs::copy(run.join("run.json"), broken.join("run.json")).unwrap();
    let latest = std::fs::read_to_string(broken.join("ckpt/latest")).unwrap();
    let weights = broken.join("ckpt").join(latest.trim()).join("weights.safetensors");
    let bytes = std::fs::read(&weights).unwrap();
    std::fs::write(&weights, &bytes[..bytes.len() / 2]).unwrap();
    for (extra, says) in [
        (vec!["--method", "policy"], "needs --policy RUN"),
        (
            vec!["--method", "policy", "--policy", run.to_str().unwrap(), "--reward", "regions"],
            "align with --reward histogram",
        ),
        (
            vec!["--method", "policy", "--policy", dir.path().to_str().unwrap(), "--reward", "histogram"],
            "no checkpoint here",
        ),
        (
            vec!["--method", "policy", "--policy", broken.to_str().unwrap(), "--reward", "histogram"],
            "weights.safetensors",
        ),
    ] {
        let o = align(&extra, &refused);
        assert_eq!(o.status.code(), Some(1), "{extra:?}");
        assert!(common::stderr(&o).contains(says), "{extra:?}: {}", common::stderr(&o));
        assert!(!refused.exists(), "{extra:?} wrote {}", refused.display());
    }
    let o = common::tgv(&[
        "train",
        "--conditioned",
        "--step-size",
        "0",
        "--out",
        dir.path().join("bad").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(common::stderr(&o).contains("--step-size positive"), "{}", common::stderr(&o));
    assert!(!dir.path().join("bad").exists(), "refused before the run folder");
}

#[cfg(feature = "rl")]
#[test]
fn behaviour_cloning_alone_fits_the_bank_s_moves_and_its_policy_aligns() {
    let Some(_) = common::blender() else { return };
    let dir = tempfile::tempdir().unwrap();
    let (scene, mesh) = (common::ci_scene(dir.path(), 48, 36, 4), common::small_mesh(dir.path()));
    let run = dir.path().join("cloned");
    let (scene, mesh, out) = (scene.to_str().unwrap(), mesh.to_str().unwrap(), run.to_str().unwrap());
    let o = common::tgv(&[
        "train",
        "--conditioned",
        "--bank",
        "16",
        "--clone-epochs",
        "40",
        "--scene",
        scene,
        "--mesh",
        mesh,
        "--workers",
        "2",
        "--out",
        out,
    ]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    assert!(common::stdout(&o).contains("behaviour cloned on"), "{}", common::stdout(&o));
    // No --steps: a cloning run's default is the cloned policy alone.
    assert!(common::stdout(&o).contains(": 0 steps this stage"), "{}", common::stdout(&o));
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("run.json")).unwrap()).unwrap();
    let fit = &info["stages"][0]["behaviour_cloning"];
    // 16 targets: 7 and 15 held out; 14 fitted, each from 13 others and the start.
    assert_eq!(
        (fit["demonstrations"].as_u64(), fit["held_out_demonstrations"].as_u64()),
        (Some(14 * 14), Some(2 * 16))
    );
    let (before, after) = (fit["loss_before"].as_f64().unwrap(), fit["loss"].as_f64().unwrap());
    assert!(after < 0.7 * before, "the fit: {fit}");
    assert!(fit["held_out_loss"].as_f64().is_some_and(f64::is_finite), "{fit}");
    // The std comes from the fit's residuals: below 1, the start's.
    assert!(fit["std"].as_f64().is_some_and(|s| s > 0.0 && s < 1.0), "{fit}");
    assert!(
        common::stdout(&o).contains("the policy's std set to the fit's spread"),
        "{}",
        common::stdout(&o)
    );
    assert!(
        !run.join("metrics.jsonl").exists()
            || std::fs::read_to_string(run.join("metrics.jsonl")).unwrap().is_empty()
    );
    // The cloned policy aligns a target as a trained one does.
    let aligned = dir.path().join("aligned");
    let target = run.join("renders/bank-15.png");
    // The first run's policy aligns `target` in `scene` for `budget` renders into `into`.
    let align_with = |scene: &str, budget: &str, into: &std::path::Path, extra: &[&str]| {
        let mut args = vec![
            "align",
            "--scene",
            scene,
            "--mesh",
            mesh,
            "--target",
            target.to_str().unwrap(),
            "--method",
            "policy",
            "--policy",
            out,
            "--reward",
            "histogram",
            "--budget",
            budget,
            "--no-identify",
            "--out",
            into.to_str().unwrap(),
        ];
        args.extend(extra);
        common::tgv(&args)
    };
    let align = |scene: &str, budget: &str, into: &std::path::Path| align_with(scene, budget, into, &[]);
    let started = |into: &std::path::Path| -> serde_json::Value {
        let report: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(into.join("align.json")).unwrap()).unwrap();
        report["policy_start"].clone()
    };
    let o = align(scene, "8", &aligned);
    assert!(o.status.success(), "{}", common::stderr(&o));
    assert!(!common::stderr(&o).contains("the policy was trained in"), "{}", common::stderr(&o));
    // The target is the bank's render 15: the nearest bank target, at distance 0 (to rounding), is where
    // the policy starts (the default); its parameters are the bank's.
    let start = started(&aligned);
    assert_eq!(start["bank_target"].as_u64(), Some(15), "{start}");
    assert!(start["bank_distance"].as_f64().is_some_and(|d| d.abs() < 1e-4), "{start}");
    let spec = tgv_twin::twin::SceneSpec::load(std::path::Path::new(scene)).unwrap();
    let bank = tgv_twin::rl::conditioned_env::bank_actions(spec.action_dim(), 16, 2026);
    let want = spec.physical_from_action(&bank[15]).unwrap();
    for (name, value) in &want {
        assert!((start["params"][name].as_f64().unwrap() - value).abs() < 1e-9, "{name}: {start}");
    }
    assert!(
        common::stdout(&o).contains("the policy started at its bank's target 15"),
        "{}",
        common::stdout(&o)
    );
    // Asked to, it starts at the defaults, as training did.
    let from_defaults = dir.path().join("from-defaults");
    let o = align_with(scene, "2", &from_defaults, &["--policy-start", "defaults"]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let start = started(&from_defaults);
    assert!(start["bank_target"].is_null() && start["note"].is_null(), "{start}");
    assert_eq!(start["params"], serde_json::to_value(spec.defaults()).unwrap());
    // Transfer: the cloned policy cloned again on a small bank of the calibrated scene (the
    // run's own step); no --steps, so nothing else. The step is the run's: refused.
    std::fs::create_dir_all(dir.path().join("calibrated")).unwrap();
    let other = tgv_twin::commands::scene_at_size(
        &tgv_twin::twin::shipped("scenes/tgv_array_8x6_calibrated.json"),
        &dir.path().join("calibrated"),
        (48, 36),
        4,
    )
    .unwrap();
    let tuned = dir.path().join("tuned");
    let restage = |extra: &[&str]| {
        let mut args = vec!["train", "--resume", out, "--scene", other.to_str().unwrap(), "--out"];
        args.extend([tuned.to_str().unwrap(), "--bank", "8", "--clone-lr", "1e-4"]);
        args.extend(extra);
        common::tgv(&args)
    };
    let o = restage(&["--clone-epochs", "5", "--step-size", "0.5"]);
    assert_eq!(o.status.code(), Some(2), "{}", common::stderr(&o));
    let o = restage(&["--steps", "16"]);
    assert_eq!(o.status.code(), Some(1), "{}", common::stderr(&o));
    assert!(common::stderr(&o).contains("this stage does not clone"), "{}", common::stderr(&o));
    assert!(!tuned.exists(), "refused before the run folder");
    let o = restage(&["--clone-epochs", "5"]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    // 8 targets: target 7 held out (from 7 others and the start); 7 fitted, each from 6 and the start.
    assert!(
        common::stdout(&o).contains("behaviour cloned on 49 of the bank's moves"),
        "{}",
        common::stdout(&o)
    );
    assert!(common::stdout(&o).contains("stage 2: 0 steps this stage"), "{}", common::stdout(&o));
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tuned.join("run.json")).unwrap()).unwrap();
    let stages = info["stages"].as_array().unwrap();
    assert_eq!(
        (stages[0]["conditioned"]["bank"].as_u64(), stages[1]["conditioned"]["bank"].as_u64()),
        (Some(16), Some(8))
    );
    assert_eq!(stages[1]["behaviour_cloning"]["held_out_demonstrations"], 8);
    assert_eq!(stages[1]["behaviour_cloning"]["learning_rate"], 1e-4);
    assert_eq!(info["conditioned"]["bank"], 8);
    // The first stage's policy in the calibrated scene: aligned, with a warning that says so.
    let o = align(other.to_str().unwrap(), "4", &dir.path().join("as-is"));
    assert!(o.status.success(), "{}", common::stderr(&o));
    assert!(common::stderr(&o).contains("the policy was trained in"), "{}", common::stderr(&o));
    // Its bank is of the other scene: the defaults, and why.
    let note = started(&dir.path().join("as-is"))["note"].as_str().unwrap_or_default().to_owned();
    assert!(note.contains("not of this scene"), "{note}");
    // The run's scene file gone (the folder of the `run` that made a cached policy removed): the
    // same scene elsewhere is known by its SHA-256, and the policy still starts at its bank.
    let moved = dir.path().join("moved.json");
    std::fs::rename(scene, &moved).unwrap();
    let o = align(moved.to_str().unwrap(), "2", &dir.path().join("moved"));
    std::fs::rename(&moved, scene).unwrap();
    assert!(o.status.success(), "{}", common::stderr(&o));
    assert!(!common::stderr(&o).contains("the policy was trained in"), "{}", common::stderr(&o));
    let start = started(&dir.path().join("moved"));
    assert_eq!(start["bank_target"].as_u64(), Some(15), "{start}");
    // --steps 0 is only the cloned policy alone: anywhere else it trains nothing and is refused.
    let bad = dir.path().join("bad");
    for extra in [&["--clone-epochs", "0"][..], &[]] {
        let mut args =
            vec!["train", "--steps", "0", "--scene", scene, "--mesh", mesh, "--out", bad.to_str().unwrap()];
        if !extra.is_empty() {
            args.extend(["--conditioned"].iter().chain(extra));
        }
        let o = common::tgv(&args);
        assert_eq!(o.status.code(), Some(1), "{args:?}");
        assert!(common::stderr(&o).contains("--steps 0 trains nothing"), "{}", common::stderr(&o));
        assert!(!bad.exists(), "refused before the run folder");
    }
}

/// Copies folder `from` (files and folders) to `to`.
#[cfg(feature = "rl")]
fn copy_dir(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap().flatten() {
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}
