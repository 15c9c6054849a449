//! The paper's workflow end to end with real Blender at tiny sizes:
//! synth → reconstruct → stage 1 → stage 2 → compare → generate, a few steps each.
#![cfg(feature = "rl")] // PPO: the full build only

mod common;

use common::tgv;

use std::path::Path;

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())))
        .unwrap()
}

/// `run` at 48 × 36, 2 samples, rollouts of 32, with `flags` on top; its
/// cache `cache/` beside `out`.
fn tiny_run(blender: &Path, out: &Path, flags: &[&str]) -> std::process::Output {
    let (blender, out) = (blender.to_str().unwrap(), out.to_str().unwrap());
    let mut args = vec!["run", "--blender", blender, "--out", out];
    args.extend(["--resolution", "48x36", "--samples", "2", "--n-steps", "32"]);
    args.extend(flags);
    with_cache(&Path::new(out).with_file_name("cache"), &args)
}

/// tgv-twin with `args`, its cache in `cache`.
fn with_cache(cache: &Path, args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_tgv-twin"))
        .env("TGV_TWIN_CACHE", cache)
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn the_whole_workflow_at_tiny_sizes() {
    let Some(blender) = common::blender() else { return };
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let o = tiny_run(
        &blender,
        &out,
        &[
            "--no-policy",
            "--steps-stage1",
            "128",
            "--steps-stage2",
            "64",
            "--dataset",
            "3",
            "--baseline-budget",
            "16",
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for f in [
        "cloud.ply",
        "recon/model2.obj",
        "recon/model1.ply",
        "recon/report.json",
        "recon/profile.png",
        "target.png",
        "stage1/reward.png",
        "stage1/best.png",
        "stage2/reward.png",
        "stage2/best.json",
        "compare/kl.png",
        "compare/strip.png",
        "compare/convergence.png",
        "compare/histograms_stage1.png",
        "compare/histograms_stage2.png",
        "compare/compare.json",
        "align/align.json",
        "align/aligned.png",
        "align/best_params.json",
        "dataset/manifest.json",
        "dataset/params.jsonl",
        "report.md",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    // Stage 2 continued stage 1's step counter and ended no worse than where it started.
    let best = json(&out.join("stage2/best.json"));
    assert!(best["kl"].as_f64().unwrap() <= best["initial_kl"].as_f64().unwrap(), "{best}");
    let stages = json(&out.join("stage2/run.json"))["stages"].clone();
    assert_eq!(stages.as_array().unwrap().len(), 2);
    assert_eq!(stages[1]["start_step"], 128);
    // Stage 2 refines stage 1's best at a rate annealed from 3e-3; the reward is −ln KL.
    assert_eq!(stages[1]["learning_rate"], 3e-3);
    assert_eq!(json(&out.join("stage2/run.json"))["reward_scale"], "log");
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(report.contains("--start-params") && report.contains("Here stage 2 "), "{report}");
    let cmp = json(&out.join("compare/compare.json"));
    assert_eq!(cmp["runs"].as_array().unwrap().len(), 2);
    let methods: Vec<&str> =
        cmp["baselines"].as_array().unwrap().iter().map(|b| b["method"].as_str().unwrap()).collect();
    assert_eq!(methods, ["random search", "CMA-ES"]);
    // The target's noise and the best renders': the bias is named where the renders are noisier.
    let noise = &cmp["noise"];
    let (t, r) = (noise["target"].as_f64().unwrap(), noise["renders"].as_f64().unwrap());
    assert!(t > 0.0 && r > 0.0, "{noise}");
    assert!(report.contains("noise: target"), "{report}");
    assert_eq!(report.contains("the parameters found are biased"), r > 1.25 * t, "{report}");
    for b in cmp["baselines"].as_array().unwrap() {
        assert_eq!(b["renders"], 16);
        assert!(b["best_kl"].as_f64().unwrap().is_finite(), "{b}");
        assert_eq!(b["best_so_far"].as_array().unwrap().last().unwrap()[0], 16);
    }
    // Random search's renders were kept: compared again, it takes all 16 from the cache and
    // ends where it ended; CMA-ES renders afresh.
    assert_eq!(cmp["cached"]["renders"], 0, "{}", cmp["cached"]);
    let again = dir.path().join("compare-again");
    let (stage1, stage2) = (out.join("stage1"), out.join("stage2"));
    let o = with_cache(
        &dir.path().join("cache"),
        &[
            "compare",
            "--blender",
            blender.to_str().unwrap(),
            "--target",
            out.join("target.png").to_str().unwrap(),
            "--runs",
            stage1.to_str().unwrap(),
            stage2.to_str().unwrap(),
            "--baseline-budget",
            "16",
            "--out",
            again.to_str().unwrap(),
        ],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("random search took 16 of its renders from"));
    let cmp_again = json(&again.join("compare.json"));
    assert_eq!(cmp_again["cached"]["renders"], 16);
    assert_eq!(cmp_again["baselines"][0]["best_params"], cmp["baselines"][0]["best_params"]);
    assert_eq!(cmp_again["baseline_kls"][0], cmp["baseline_kls"][0]);

    // Masks have their images' sizes; the dataset resumes.
    let dataset = out.join("dataset");
    for i in 0..3 {
        let img = image::open(dataset.join(format!("images/{i:06}.png"))).unwrap();
        let mask = image::open(dataset.join(format!("masks/{i:06}.png"))).unwrap();
        assert_eq!((img.width(), img.height()), (mask.width(), mask.height()));
        assert_eq!((img.width(), img.height()), (48, 36));
    }
    let o = tgv(&[
        "generate",
        "--run",
        out.join("stage2").to_str().unwrap(),
        "--count",
        "4",
        "--out",
        dataset.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let g: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!((g["kept"].as_u64(), g["rendered"].as_u64()), (Some(3), Some(1)));
    let lines = std::fs::read_to_string(dataset.join("params.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 4);
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(report.contains("tgv-twin train --resume") && report.contains("![KL per stage](compare/kl.png)"));
    // The truth is known (the demo target's parameters): every method's errors are tabled.
    assert!(report.contains("| align cma-es (regions) |"), "{report}");
    assert!(report.contains("| PPO stage 2 |") && report.contains("| CMA-ES (histogram) |"), "{report}");
    // Beside them, no search: the middle of every range against the demo target's truth.
    assert!(report.contains("| the middle of every range (no search) | 15.3 | 34.6 |"), "{report}");
    let aligned = json(&out.join("align/align.json"));
    assert_eq!((aligned["renders"].as_u64(), aligned["reward"].as_str()), (Some(16), Some("regions")));

    // A warm start: a tiny conditioned policy in stage 1's scene, then `run --policy`.
    let policy = dir.path().join("policy");
    let scene1 = out.join("scenes/tgv_array_8x6.json");
    let o = tgv(&[
        "train",
        "--blender",
        blender.to_str().unwrap(),
        "--conditioned",
        "--bank",
        "8",
        "--clone-epochs",
        "1",
        "--scene",
        scene1.to_str().unwrap(),
        "--mesh",
        out.join("recon/model2.obj").to_str().unwrap(),
        "--out",
        policy.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let warm = dir.path().join("warm");
    let tiny = |out: &Path, steps_stage1: &str, policy: &Path| {
        let policy = policy.to_str().unwrap();
        let flags = [
            "--policy",
            policy,
            "--steps-stage1",
            steps_stage1,
            "--steps-stage2",
            "32",
            "--dataset",
            "1",
            "--baseline-budget",
            "4",
        ];
        tiny_run(&blender, out, &flags)
    };
    // Refused before anything is written: a policy of one target, a file, a folder of other
    // files, no renders left for stage 1.
    let refusals = [
        ("96", out.join("stage1"), "not a conditioned one"),
        ("96", out.join("target.png"), "not a folder"),
        ("96", out.join("recon"), "holds files but no run"),
        ("32", policy.clone(), "must be more"),
    ];
    for (steps, p, says) in refusals {
        let o = tiny(&dir.path().join("refused"), steps, &p);
        assert!(!o.status.success() && common::stderr(&o).contains(says), "{}", common::stderr(&o));
        assert!(!dir.path().join("refused").exists());
    }
    let o = tiny(&warm, "96", &policy);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // Stage 1 started at the policy's best and spent the warm start's 32 renders fewer.
    let start: serde_json::Value = json(&warm.join("warm_start/best_params.json"));
    assert_eq!(json(&warm.join("stage1/run.json"))["stages"][0]["steps"], 64);
    let align = json(&warm.join("warm_start/align.json"));
    assert_eq!((align["method"].as_str(), align["renders"].as_u64()), (Some("policy"), Some(32)));
    assert!(start.as_object().is_some_and(|p| p.len() == 10), "{start}");
    let report = std::fs::read_to_string(warm.join("report.md")).unwrap();
    assert!(report.contains("5b. Warm start") && report.contains("--method policy"), "{report}");
    // The report says where the policy started: its bank fits the run's stage-1 scene.
    assert!(report.contains("; the policy started at its bank's target"), "{report}");
}
