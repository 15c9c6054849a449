//! The target-conditioned twin environment with real Blender at a tiny size:
//! our env checker passes, the observation is the feature difference and the
//! parameters, and the reward is the share of the distance a step removes.

mod common;

use tgv_twin::rl::{check_env, ConditionedOptions, ConditionedTwinEnv, TargetBank, VecEnv};
use tgv_twin::twin::{Renderer, RendererOptions, Reward};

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
    let ppo = ["--n-steps", "16", "--batch-size", "16", "--episode-length", "4"];
    let first: Vec<&str> =
        ["train", "--conditioned", "--bank", "3", "--steps", "64", "--out", run.to_str().unwrap()]
            .into_iter()
            .chain(base)
            .chain(ppo)
            .collect();
    let o = common::tgv(&first);
    assert!(o.status.success(), "{}", common::stderr(&o));
    assert!(common::stdout(&o).contains("over a bank of 3 targets"), "{}", common::stdout(&o));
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
    let o = common::tgv(&["train", "--resume", run.to_str().unwrap(), "--steps", "32", "--n-steps", "16"]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    assert_eq!(lines(&run).len(), 3, "one more update of 2 × 16 steps");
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
