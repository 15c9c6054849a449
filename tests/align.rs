//! The rewards, `tgv-twin sensitivity` and `tgv-twin align` with real
//! Blender renders at a CI size, and their refusals of bad input.

mod common;

use std::path::{Path, PathBuf};

use common::{blender, ci_scene, small_mesh, stderr, stdout, tgv};
use tgv_twin::align::{Objective, Reward};
use tgv_twin::twin::{load_rgb, RenderJob, Renderer, RendererOptions};

#[test]
fn every_reward_is_zero_at_the_targets_own_render_and_grows_along_a_line() {
    let Some(blender) = blender() else { return };
    let dir = tempfile::tempdir().unwrap();
    let scene = ci_scene(dir.path(), 128, 96, 4);
    let mesh = small_mesh(dir.path());
    let renderer =
        Renderer::start(&RendererOptions::new(&blender, &scene, &mesh, &dir.path().join("r")).workers(2))
            .unwrap();
    let spec = renderer.scene().clone();
    let start = spec.action_from_physical(&spec.defaults()).unwrap();
    // A line from the defaults towards a corner of the box, every parameter moving.
    let along = |t: f64| -> Vec<f64> {
        start.iter().enumerate().map(|(i, a)| a + t * (if i % 2 == 0 { 1.0 } else { -1.0 } - a)).collect()
    };
    let ts = [0.0, 0.05, 0.15, 0.3];
    let jobs = ts
        .iter()
        .enumerate()
        .map(|(k, &t)| RenderJob::new(spec.physical_from_action(&along(t)).unwrap(), format!("l{k}.png"), 0))
        .collect();
    let images: Vec<_> = renderer.render(jobs).unwrap().iter().map(|r| load_rgb(&r.path).unwrap()).collect();
    let mask = renderer.hole_mask().unwrap();
    assert!(
        mask.pixels().any(|p| p[0] > 127) && mask.pixels().any(|p| p[0] <= 127),
        "the mask shows holes and glass"
    );
    for reward in Reward::ALL {
        let objective = Objective::new(reward, &images[0], Some(mask.clone()), renderer.size()).unwrap();
        let d: Vec<f64> = images.iter().map(|i| objective.distance(i).unwrap()).collect();
        assert!(d[0].abs() < 1e-5, "{reward}: {d:?}");
        assert!(d.windows(2).all(|w| w[1] > w[0]), "{reward} grows along the line: {d:?}");
    }
}

fn files_in(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .map(|r| r.map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect())
        .unwrap_or_default();
    names.sort();
    names
}

/// A CI scene at 64 × 48 and 4 spp, a flat grey target of its size, and the small mesh.
fn flat_target_setup(d: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let scene = ci_scene(d, 64, 48, 4);
    let target = d.join("target.png");
    image::RgbImage::from_pixel(64, 48, image::Rgb([90, 90, 90])).save(&target).unwrap();
    (scene, target, small_mesh(d))
}

fn best_params_of(out: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("best_params.json")).unwrap()).unwrap()
}

#[test]
fn align_at_a_tiny_budget_writes_every_file_it_promises() {
    let Some(blender) = blender() else { return };
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let scene = ci_scene(d, 128, 96, 4);
    let mesh = small_mesh(d);
    let params = d.join("p.json");
    std::fs::write(&params, r#"{"sun_energy": 5.5, "stage_base_gray": 0.45}"#).unwrap();
    let b = blender.to_str().unwrap();
    let (s, m) = (scene.to_str().unwrap(), mesh.to_str().unwrap());
    let target = d.join("target.png");
    let mut args = vec!["render", "--blender", b, "--scene", s, "--mesh", m, "--seed", "7"];
    args.extend(["--params", params.to_str().unwrap(), "--out", target.to_str().unwrap()]);
    let o = tgv(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    // Refined at the scene's own size (128 × 96) for three iterations at 2 spp.
    let refined = ["--refine", "3", "--refine-samples", "2"];
    // The target's parameters known: each parameter's error in align.json.
    let truth = ["--target-params", params.to_str().unwrap()];
    let refined_truth = [&refined[..], &truth[..]].concat();
    let mut methods: Vec<(&str, &str, &str, &[&str])> = vec![
        ("cma-es", "cma-es", "12", &truth),
        ("random", "random", "12", &["--no-identify"]),
        ("cma-es", "refined", "12", &refined_truth),
        // One linearisation (22 renders) and its candidates, then Broyden's
        // steps, the last 4 renders re-scoring its last new best.
        ("lm", "lm", "80", &truth),
    ];
    if cfg!(feature = "rl") {
        methods.push(("ppo", "ppo", "12", &["--no-identify"]));
    }
    for &(method, name, budget, extra) in &methods {
        let out = d.join(name);
        let mut args = vec!["--json", "align", "--blender", b, "--scene", s, "--mesh", m];
        args.extend(["--target", target.to_str().unwrap(), "--method", method, "--budget", budget]);
        args.extend(["--workers", "2", "--resolution", "64x48", "--out", out.to_str().unwrap()]);
        args.extend(extra);
        let o = tgv(&args);
        assert!(o.status.success(), "{name}: {}", stderr(&o));
        // The 128 × 96 target is averaged down to the 64 × 48 search: said.
        assert!(stderr(&o).contains("averaged down to the search's size"), "{name}: {}", stderr(&o));
        for f in
            ["align.json", "aligned.png", "best.png", "best_params.json", "convergence.png", "difference.png"]
        {
            assert!(out.join(f).is_file(), "{name}: {f} missing; have {:?}", files_in(&out));
        }
        let report: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
        assert_eq!(report["method"], method);
        assert_eq!(report["reward"], "regions", "the default reward");
        let renders = report["renders"].as_u64().unwrap();
        assert!(renders >= 12, "{report}");
        if name == "lm" {
            // Never past its budget; each verified candidate is 4 renders at other seeds.
            assert!((26..=80).contains(&renders), "{report}");
            let verified = report["verification"].as_array().unwrap();
            assert!(verified.len() <= 1, "{report}");
            assert!(verified.iter().all(|v| v["distances"].as_array().unwrap().len() == 4), "{report}");
            // From the start's render on: the first point is render 1.
            let convergence = report["convergence"].as_array().unwrap();
            assert!(convergence.len() >= 2 && convergence[0][0] == 1, "{report}");
        }
        assert_eq!(report["search_resolution"], serde_json::json!([64, 48]));
        // The best rendered at two seeds: their block means differ by the noise, and the
        // target (a render of the array) has structure of its own.
        let fit = &report["fit"];
        assert!(fit["floor_levels"].as_f64().unwrap() > 0.0, "{name}: {fit}");
        assert!(
            fit["structure_levels"].as_f64().unwrap() > fit["floor_levels"].as_f64().unwrap(),
            "{name}: {fit}"
        );
        // best.png is at the scene's own size.
        assert_eq!(load_rgb(&out.join("best.png")).unwrap().dimensions(), (128, 96));
        assert_eq!(best_params_of(&out).as_object().unwrap().len(), 10);
        if !extra.contains(&"--no-identify") {
            let ident = &report["identifiability"];
            assert_eq!(ident["identifiable"].as_array().unwrap().len(), 10, "{ident}");
            assert!(ident["condition_number"].as_f64().unwrap() >= 1.0);
        } else {
            assert!(report["identifiability"].is_null());
        }
        let recovery = &report["recovery"];
        if extra.contains(&"--target-params") {
            assert_eq!(recovery["truth"]["sun_energy"], 5.5, "{recovery}");
            let best = if name == "refined" { &recovery["refined"] } else { &recovery["search"] };
            let errors = best["parameters"].as_array().unwrap();
            assert_eq!(errors.len(), 10, "{recovery}");
            let mut sum = 0.0;
            for e in errors {
                let (found, error) = (e["found"].as_f64().unwrap(), e["error"].as_f64().unwrap());
                assert_eq!(found, best_params_of(&out)[e["name"].as_str().unwrap()], "{e}");
                assert!((0.0..=1.0).contains(&error), "{e}");
                sum += error;
                // Counted over what the analysis at that point identifies.
                assert!(e["identified"].is_boolean(), "{e}");
            }
            assert!((best["mean"].as_f64().unwrap() - sum / 10.0).abs() < 1e-12, "{best}");
            // Beside it, the middle of every range (no search): sun_energy's range is 0.5–10.
            let middle = recovery["middle"]["parameters"].as_array().unwrap();
            let sun = middle.iter().find(|e| e["name"] == "sun_energy").unwrap();
            assert_eq!(sun["found"], 5.25, "{sun}");
            assert!((sun["error"].as_f64().unwrap() - 0.25 / 9.5).abs() < 1e-12, "{sun}");
            if name == "refined" {
                // The search's best is not where the refinement's analysis was made.
                let search = recovery["search"]["parameters"].as_array().unwrap();
                assert!(search.iter().all(|e| e.get("identified").is_none()), "{recovery}");
            } else {
                assert!(recovery["refined"].is_null());
            }
        } else {
            assert!(recovery.is_null());
        }
        let refinement = &report["refinement"];
        if name == "refined" {
            // The first iteration linearises by finite differences (2n + 2
            // renders); after an accepted step the next uses Broyden's
            // updated Jacobian at the same Cycles seed; after a failed one it
            // linearises afresh at the next pair of seeds; a fresh failure
            // has converged. Each candidate is one render.
            let iterations = refinement["iterations"].as_array().unwrap();
            assert_eq!(iterations[0]["finite_differences"], true, "{refinement}");
            let (mut fresh_seen, mut seed) = (0, 0);
            for (k, it) in iterations.iter().enumerate() {
                let fresh = it["finite_differences"] == true;
                if k > 0 {
                    let accepted = !iterations[k - 1]["damping"].is_null();
                    assert_eq!(fresh, !accepted, "iteration {k}: {refinement}");
                }
                if fresh {
                    seed = 2 * fresh_seen;
                    fresh_seen += 1;
                }
                assert_eq!(it["seed"], seed, "iteration {k}: {refinement}");
            }
            let last = iterations.last().unwrap();
            let converged = last["finite_differences"] == true && last["damping"].is_null();
            assert_eq!(refinement["converged"], converged, "{refinement}");
            assert!(converged || iterations.len() == 3, "{refinement}");
            let renders: usize = iterations
                .iter()
                .map(|i| {
                    let fd = if i["finite_differences"] == true { 22 } else { 0 };
                    fd + i["candidates"].as_array().unwrap().len()
                })
                .sum();
            assert_eq!(refinement["renders"], renders, "{refinement}");
            assert_eq!(refinement["resolution"], serde_json::json!([128, 96]));
            assert_eq!(refinement["samples"], 2);
            let (start, best) = (
                refinement["start_distance"].as_f64().unwrap(),
                refinement["best_distance"].as_f64().unwrap(),
            );
            // Within one seed no iteration ends worse than it began; a fresh
            // seed re-scores the best, which may then read higher.
            assert!(best >= 0.0 && iterations[0]["distance"].as_f64().unwrap() <= start, "{refinement}");
            for w in iterations.windows(2).filter(|w| w[1]["finite_differences"] == false) {
                assert!(w[1]["distance"].as_f64() <= w[0]["distance"].as_f64(), "{refinement}");
            }
            assert_eq!(best, last["distance"].as_f64().unwrap(), "{refinement}");
            // It starts from the search's best, which align.json keeps beside the refinement's.
            assert_eq!(refinement["start_params"].as_object().map(|o| o.len()), Some(10), "{refinement}");
            // best_params.json holds the refinement's best, not the search's.
            assert_eq!(best_params_of(&out), refinement["best_params"]);
            assert!(out.join("search/refine/renders/best-refined.png").is_file());
        } else {
            assert!(refinement.is_null());
        }
    }

    // The aligned parameters feed `generate --params`.
    let o = tgv(&[
        "generate",
        "--blender",
        b,
        "--params",
        d.join("cma-es/best_params.json").to_str().unwrap(),
        "--scene",
        s,
        "--mesh",
        m,
        "--count",
        "1",
        "--resolution",
        "0x0",
        "--out",
        d.join("ds").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn a_pinned_parameter_stays_out_of_the_search_and_in_every_render() {
    let Some(blender) = blender() else { return };
    let dir = tempfile::tempdir().unwrap();
    let (scene, target, mesh) = flat_target_setup(dir.path());
    let d = dir.path();
    let truth = d.join("truth.json");
    std::fs::write(&truth, r#"{"glass_ior": 1.5, "stage_base_gray": 0.45}"#).unwrap();
    let (b, s, m) = (blender.to_str().unwrap(), scene.to_str().unwrap(), mesh.to_str().unwrap());
    let out = d.join("out");
    let mut args = vec!["--json", "align", "--blender", b, "--scene", s, "--mesh", m, "--budget", "12"];
    args.extend(["--target", target.to_str().unwrap(), "--target-params", truth.to_str().unwrap()]);
    // Far from the scene's defaults and from Blender's own (IOR 1.45), so that a pin not applied shows.
    args.extend(["--pin", "glass_ior=1.58", "--pin", "stage_base_gray=0.85", "--out", out.to_str().unwrap()]);
    let o = tgv(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    let report: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(report["pinned"], serde_json::json!({"glass_ior": 1.58, "stage_base_gray": 0.85}));
    // best_params.json is complete, the pins at their values.
    let best = best_params_of(&out);
    assert_eq!(best.as_object().unwrap().len(), 10);
    assert_eq!((best["glass_ior"].as_f64(), best["stage_base_gray"].as_f64()), (Some(1.58), Some(0.85)));
    // The analysis and the errors are over the 8 free parameters; the pins apart.
    assert_eq!(report["identifiability"]["identifiable"].as_array().unwrap().len(), 8, "{report}");
    let recovery = &report["recovery"]["search"];
    assert_eq!(recovery["parameters"].as_array().unwrap().len(), 8, "{recovery}");
    let pinned = recovery["pinned"].as_array().unwrap();
    let ior = pinned.iter().find(|p| p["name"] == "glass_ior").unwrap();
    assert!((ior["error"].as_f64().unwrap() - 0.4).abs() < 1e-9, "0.08 of a 0.2 range: {ior}");
    // The scene searched (OUT's copy) renders best_params.json as the scene given does.
    let searched = report["scene"].as_str().unwrap();
    assert!(searched.ends_with("out/tgv_array_8x6_pinned.json"), "{searched}");
    let params = out.join("best_params.json");
    let renders: Vec<_> = [searched, s]
        .iter()
        .enumerate()
        .map(|(k, scene)| {
            let png = d.join(format!("again{k}.png"));
            let mut args = vec!["render", "--blender", b, "--scene", scene, "--mesh", m, "--seed", "3"];
            args.extend(["--params", params.to_str().unwrap(), "--out", png.to_str().unwrap()]);
            let o = tgv(&args);
            assert!(o.status.success(), "{}", stderr(&o));
            load_rgb(&png).unwrap()
        })
        .collect();
    assert!(renders[0] == renders[1], "the pinned scene renders its pins");
    // A parameter file that contradicts a pin is refused by the scene searched.
    let contradicts = d.join("contradicts.json");
    std::fs::write(&contradicts, r#"{"glass_ior": 1.5}"#).unwrap();
    let png = d.join("refused.png");
    let o = tgv(&[
        "render",
        "--blender",
        b,
        "--scene",
        searched,
        "--mesh",
        m,
        "--params",
        contradicts.to_str().unwrap(),
        "--out",
        png.to_str().unwrap(),
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("'glass_ior' = 1.5, but it is pinned at 1.58"),
        "{}",
        stderr(&o)
    );
    assert!(!png.exists());
}

#[test]
fn sensitivity_reports_each_reward_and_draws_its_figure() {
    let Some(blender) = blender() else { return };
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let scene = ci_scene(d, 64, 48, 4);
    let mesh = small_mesh(d);
    let out = d.join("sens");
    let o = tgv(&[
        "--json",
        "sensitivity",
        "--blender",
        blender.to_str().unwrap(),
        "--scene",
        scene.to_str().unwrap(),
        "--mesh",
        mesh.to_str().unwrap(),
        "--workers",
        "2",
        "--reward",
        "histogram,regions",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let report: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let rewards = report["rewards"].as_array().unwrap();
    assert_eq!(rewards.len(), 2);
    for r in rewards {
        assert_eq!(r["singular_values"].as_array().unwrap().len(), 10);
        let resolvable = r["resolvable"].as_array().unwrap();
        assert!(resolvable.iter().all(|v| v.as_f64().unwrap() > 0.0), "{r}");
        assert!(r["noise_floor"].as_f64().unwrap() > 0.0, "two seeds differ: {r}");
    }
    // 2 base renders + 2 per parameter + the hole mask.
    assert_eq!(report["renders"], 23);
    assert!(out.join("sensitivity.png").is_file() && out.join("sensitivity.json").is_file());
}

/// Profiles: each parameter the linear analysis identifies, held a
/// tolerance off on each side while Levenberg–Marquardt moves the others.
#[test]
fn sensitivity_profiles_hold_each_identified_parameter_and_move_the_others() {
    let Some(blender) = blender() else { return };
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (scene, _, mesh) = flat_target_setup(d);
    let out = d.join("sens");
    let mut args = vec!["--json", "sensitivity", "--blender", blender.to_str().unwrap(), "--workers", "2"];
    args.extend([
        "--scene",
        scene.to_str().unwrap(),
        "--mesh",
        mesh.to_str().unwrap(),
        "--reward",
        "regions",
    ]);
    // At 64 × 48 and 4 spp a tenth of the range identifies a few parameters.
    args.extend(["--tolerance", "0.1", "--profile-budget", "30", "--out", out.to_str().unwrap()]);
    let o = tgv(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    let report: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let r = &report["rewards"][0];
    let names: Vec<&str> = r["parameters"].as_array().unwrap().iter().map(|n| n.as_str().unwrap()).collect();
    let identified: Vec<&str> = names
        .iter()
        .zip(r["identifiable"].as_array().unwrap())
        .filter(|(_, i)| i == &true)
        .map(|(n, _)| *n)
        .collect();
    let profiles = r["profiles"].as_array().unwrap();
    assert!(!profiles.is_empty(), "{r}");
    let spec = tgv_twin::twin::SceneSpec::load(&scene).unwrap();
    for p in profiles {
        let name = p["parameter"].as_str().unwrap();
        assert!(identified.contains(&name), "{name} is profiled but not identified: {r}");
        let offset = p["offset"].as_f64().unwrap();
        assert!((offset.abs() - 0.1).abs() < 1e-12, "{p}");
        assert!(p["renders"].as_u64().unwrap() <= 30, "{p}");
        let excess = p["excess"].as_f64().unwrap();
        assert!(excess.is_finite());
        assert_eq!(p["told_apart"], excess > 1.0, "{p}");
        // Held exactly where it was put; the others moved.
        let range =
            spec.parameters.iter().find(|q| q.name == name).map(|q| (q.min, q.max, q.default)).unwrap();
        let held = range.2 + offset * (range.1 - range.0);
        assert!((p["params"][name].as_f64().unwrap() - held).abs() < 1e-9, "{p}");
        let moved = p["moves"].as_array().unwrap();
        assert_eq!(moved.len(), 9, "{p}");
        assert!(moved.iter().all(|m| m[0] != name), "{p}");
    }
    // Every side profiled once; the refinement made up for some of the move.
    assert!(profiles.len() <= 2 * identified.len());
    let moved = |p: &serde_json::Value| p["moves"][0][1].as_f64().unwrap().abs() > 0.0;
    assert!(profiles.iter().any(moved), "{r}");
    assert!(out.join("profiles.png").is_file());
    assert_eq!(report["profiles_figure"], out.join("profiles.png").to_str().unwrap());
}

#[test]
fn align_searches_at_the_scenes_search_samples_and_shows_the_best_at_its_samples() {
    let Some(blender) = blender() else { return };
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (scene, target, mesh) = flat_target_setup(d);
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&scene).unwrap()).unwrap();
    v["render"]["search_samples"] = 2.into();
    std::fs::write(&scene, v.to_string()).unwrap();
    let out = d.join("out");
    let mut args = vec!["--json", "align", "--blender", blender.to_str().unwrap(), "--no-identify"];
    args.extend(["--scene", scene.to_str().unwrap(), "--mesh", mesh.to_str().unwrap(), "--budget", "4"]);
    args.extend(["--target", target.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    let o = tgv(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    let report: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(report["search_samples"], 2, "{report}");
    // The search renders from a copy of the scene at 2 samples; the best is shown from the scene (4).
    let copy = out.join("search").join(scene.file_name().unwrap());
    let copy: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&copy).unwrap()).unwrap();
    assert_eq!(copy["render"]["samples"], 2, "{copy}");
    assert!(copy["render"].get("search_samples").is_none(), "{copy}");
    // A grey image has none of the array's structure: said, not passed off as a fit.
    let fit = &report["fit"];
    assert_eq!(fit["explains"], false, "{report}");
    assert!(fit["structure_levels"].as_f64().unwrap() < 1e-9, "{fit}");
    let summary = tgv(&args[1..]);
    assert!(
        stdout(&summary).contains(
            "WARNING: the twin does not explain this micrograph (the micrograph shows no structure"
        ),
        "{}",
        stdout(&summary)
    );
}

#[test]
fn a_search_re_scores_its_best_at_other_seeds_and_keeps_that_mean() {
    let Some(blender) = blender() else { return };
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (scene, target, mesh) = flat_target_setup(d);
    let out = d.join("out");
    let mut args = vec!["--json", "align", "--blender", blender.to_str().unwrap(), "--no-identify"];
    args.extend(["--scene", scene.to_str().unwrap(), "--mesh", mesh.to_str().unwrap(), "--budget", "80"]);
    args.extend(["--method", "random", "--workers", "2"]);
    args.extend(["--target", target.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    let o = tgv(&args);
    assert!(o.status.success(), "{}", stderr(&o));
    let report: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    // 80 renders: 76 searched, then its last new best at 4 other seeds.
    assert_eq!(report["renders"], 80, "{report}");
    let verified = report["verification"].as_array().unwrap();
    assert_eq!(verified.len(), 1, "{report}");
    let distances: Vec<f64> =
        verified[0]["distances"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    assert_eq!(distances.len(), 4);
    // Other seeds, other noise: the four renders of one point score apart.
    assert!(distances.iter().any(|&x| x != distances[0]), "{distances:?}");
    let mean = distances.iter().sum::<f64>() / 4.0;
    let best = report["best_distance"].as_f64().unwrap();
    assert!((best - mean).abs() < 1e-9, "best {best}, mean {mean}");
    assert_eq!(report["convergence"].as_array().unwrap().last().unwrap(), &serde_json::json!([80, best]));
    assert_eq!(best_params_of(&out), verified[0]["params"]);
}

/// A SIGTERM (how Slurm and Kubernetes stop a job) in the search loses the
/// renders in flight only: align exits 130 with the best so far in
/// best_params.json, align.json and the convergence figure, and says that
/// the steps after the stop (the full-size render and its figures) were not made.
#[test]
fn a_sigterm_in_align_keeps_the_best_so_far() {
    let Some(blender) = blender() else { return };
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (scene, target, mesh) = flat_target_setup(d);
    // Random search stops in the search loop, LM in an iteration, and the
    // refinement after a finished search in its own (then not analysed).
    let cases: [(&str, &[&str], &str); 3] = [
        (
            "random",
            &["--method", "random", "--budget", "2000", "--no-identify"],
            "search/renders/best-random-search.png",
        ),
        ("lm", &["--method", "lm", "--budget", "2000", "--no-identify"], "search/renders/best-refined.png"),
        (
            "refined",
            &["--method", "random", "--budget", "12", "--refine", "200"],
            "search/refine/renders/best-refined.png",
        ),
    ];
    for (name, extra, best_copy) in cases {
        let out = d.join(name);
        let child = std::process::Command::new(env!("CARGO_BIN_EXE_tgv-twin"))
            .args(["--json", "align", "--blender", blender.to_str().unwrap()])
            .args(["--scene", scene.to_str().unwrap(), "--mesh", mesh.to_str().unwrap()])
            .args(["--workers", "2", "--target", target.to_str().unwrap()])
            .args(extra)
            .arg("--out")
            .arg(&out)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        // Stopped once the search has a best.
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(300);
        while !out.join(best_copy).exists() && std::time::Instant::now() < deadline {
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
        let _ = std::process::Command::new("kill").args(["-TERM", &child.id().to_string()]).status();
        let o = child.wait_with_output().unwrap();
        assert_eq!(o.status.code(), Some(130), "{name}: {}", stderr(&o));
        let report: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
        assert_eq!(report["interrupted"], true, "{report}");
        let renders = report["renders"].as_u64().unwrap();
        assert!((1..2000).contains(&renders), "{report}");
        assert!(report["best_distance"].as_f64().unwrap().is_finite(), "{report}");
        assert!(report["full_size_distance"].is_null(), "{report}");
        assert_eq!(best_params_of(&out).as_object().unwrap().len(), 10);
        assert_eq!(best_params_of(&out), report["best_params"]);
        let written = files_in(&out);
        for f in ["align.json", "best_params.json", "convergence.png"] {
            assert!(written.contains(&f.to_string()), "{name}: {f} missing; have {written:?}");
        }
        for f in ["best.png", "aligned.png", "difference.png"] {
            assert!(!written.contains(&f.to_string()), "{name}: {f} written after the stop");
        }
        let on_disk: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("align.json")).unwrap()).unwrap();
        assert_eq!(
            (&on_disk["interrupted"], &on_disk["best_params"]),
            (&report["interrupted"], &report["best_params"])
        );
        if name == "refined" {
            let refinement = &report["refinement"];
            assert_eq!(refinement["interrupted"], true, "{report}");
            assert_eq!(refinement["best_params"], report["best_params"], "{report}");
            assert!(report["identifiability"].is_null(), "{report}");
        }
    }
}

#[test]
fn a_search_stopped_by_sigterm_resumes_when_run_again_and_ends_where_an_unstopped_one_ends() {
    let Some(blender) = blender() else { return };
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let (scene, target, mesh) = flat_target_setup(d);
    let command = |out: &Path, budget: &str, seed: &str| {
        let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_tgv-twin"));
        c.args(["--json", "align", "--blender", blender.to_str().unwrap()])
            .args(["--scene", scene.to_str().unwrap(), "--mesh", mesh.to_str().unwrap()])
            .args(["--workers", "2", "--target", target.to_str().unwrap(), "--no-identify"])
            .args(["--budget", budget, "--seed", seed])
            .arg("--out")
            .arg(out)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped());
        c
    };
    let whole = command(&d.join("whole"), "60", "0").output().unwrap();
    assert!(whole.status.success(), "{}", stderr(&whole));
    let whole: serde_json::Value = serde_json::from_str(&stdout(&whole)).unwrap();
    assert_eq!(whole["resumed_renders"], 0);
    // Stopped once two batches are in the journal (its header and two lines).
    let out = d.join("stopped");
    let child = command(&out, "60", "0").spawn().unwrap();
    let journal = out.join("search/journal.jsonl");
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(300);
    let lines = || std::fs::read_to_string(&journal).map_or(0, |t| t.lines().count());
    while lines() < 3 && std::time::Instant::now() < deadline {
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let _ = std::process::Command::new("kill").args(["-TERM", &child.id().to_string()]).status();
    let stopped = child.wait_with_output().unwrap();
    assert_eq!(stopped.status.code(), Some(130), "{}", stderr(&stopped));
    assert!(stderr(&stopped).contains("resumes"), "the stop says how to go on: {}", stderr(&stopped));
    // The same command again replays the journal and goes on.
    let resumed = command(&out, "60", "0").output().unwrap();
    assert!(resumed.status.success(), "{}", stderr(&resumed));
    let resumed: serde_json::Value = serde_json::from_str(&stdout(&resumed)).unwrap();
    assert!(resumed["resumed_renders"].as_u64().unwrap() >= 20, "{resumed}");
    assert_eq!(resumed["renders"], whole["renders"]);
    assert_eq!(resumed["best_params"], whole["best_params"], "it ends where the unstopped search ends");
    assert_eq!(resumed["best_distance"], whole["best_distance"]);
    assert_eq!(resumed["convergence"], whole["convergence"]);
    // Another seed is another search: the journal is started afresh.
    let o = command(&out, "10", "1").output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let other: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(other["resumed_renders"], 0, "{other}");
}

#[test]
fn align_refuses_bad_input_with_a_clear_error_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let target = d.join("target.png");
    image::RgbImage::from_pixel(64, 48, image::Rgb([90, 90, 90])).save(&target).unwrap();
    let small = d.join("mask.png");
    image::GrayImage::new(32, 24).save(&small).unwrap();
    // One hole: the mean via cannot measure a pitch from it.
    let one_via = d.join("one_via.png");
    image::GrayImage::from_fn(64, 48, |x, y| {
        image::Luma([if (30..34).contains(&x) && (20..24).contains(&y) { 255 } else { 0 }])
    })
    .save(&one_via)
    .unwrap();
    let bad = d.join("bad.json");
    std::fs::write(&bad, r#"{"sun_energy": 99}"#).unwrap();
    let missing = d.join("missing.json");
    let t = target.to_str().unwrap();
    let out = d.join("out");
    let o = out.to_str().unwrap();
    let cases: [(Vec<&str>, &str); 17] = [
        (vec!["--pin", "glass_iorr=1.5"], "--pin: unknown parameter 'glass_iorr'"),
        (vec!["--pin", "glass_ior=3"], "parameter 'glass_ior' = 3 is outside [1.4, 1.6]"),
        (vec!["--pin", "glass_ior=1.5", "--pin", "glass_ior=1.45"], "parameter 'glass_ior' is pinned twice"),
        (vec!["--pin", "glass_ior"], "\"glass_ior\": expected NAME=VALUE"),
        // One parameter pinned, 9 searched: its first iteration is 2 renders shorter.
        (
            vec!["--method", "lm", "--budget", "20", "--pin", "glass_ior=1.5"],
            "--method lm --budget 20: its first iteration takes up to 28 renders with 9 parameters",
        ),
        (
            vec!["--target-params", bad.to_str().unwrap()],
            "bad.json: parameter 'sun_energy' = 99 is outside [0.5, 10]",
        ),
        (vec!["--target-params", missing.to_str().unwrap()], "missing.json"),
        (
            vec!["--reward", "hist"],
            "unknown reward \"hist\": one of histogram, regions, blocks, combined, vias",
        ),
        (vec!["--method", "sgd"], "unknown method \"sgd\""),
        (
            vec!["--method", "multistart"],
            "unknown method \"multistart\": one of cma-es, random, lm, ppo, policy",
        ),
        (vec!["--budget", "0"], "--budget 0"),
        (
            vec!["--method", "lm", "--budget", "20"],
            "--method lm --budget 20: its first iteration takes up to 30",
        ),
        (vec!["--samples", "0"], "invalid value '0' for '--samples <SAMPLES>'"),
        (vec!["--refine-samples", "64"], "give --refine N iterations too"),
        (vec!["--refine", "2", "--refine-samples", "0"], "--refine-samples"),
        (
            vec!["--mask", small.to_str().unwrap(), "--resolution", "64x48"],
            "mask.png: the hole mask is (32, 24) pixels but the render is (64, 48)",
        ),
        (
            vec!["--reward", "vias", "--mask", one_via.to_str().unwrap(), "--resolution", "64x48"],
            "one_via.png: reward vias: the hole mask shows 1 via(s): the mean via needs at least 2",
        ),
    ];
    for (extra, message) in cases {
        let mut args = vec!["align", "--blender", "/nonexistent/blender", "--target", t, "--out", o];
        args.extend(extra);
        let r = tgv(&args);
        assert!(!r.status.success(), "{args:?}");
        assert!(stderr(&r).contains(message), "{args:?}: {}", stderr(&r));
        assert!(!out.exists(), "{args:?}: nothing written");
    }
    let r = tgv(&["align", "--target", d.join("missing.png").to_str().unwrap(), "--out", o]);
    assert!(!r.status.success() && stderr(&r).contains("missing.png"), "{}", stderr(&r));
    // sensitivity checks its parameters and step before it writes or starts anything.
    for (extra, message) in [
        (vec!["--params", bad.to_str().unwrap()], "parameter 'sun_energy' = 99 is outside [0.5, 10]"),
        (vec!["--step", "0"], "--step 0 must be in (0, 0.25]"),
        (vec!["--pin", "sun_energy=99"], "--pin: parameter 'sun_energy' = 99 is outside [0.5, 10]"),
        (
            vec!["--profile-budget", "10"],
            "--profile-budget 10 is below one Levenberg–Marquardt iteration (30 renders",
        ),
    ] {
        let mut args = vec!["sensitivity", "--blender", "/nonexistent/blender", "--out", o];
        args.extend(extra);
        let r = tgv(&args);
        assert!(!r.status.success() && stderr(&r).contains(message), "{args:?}: {}", stderr(&r));
        assert!(!out.exists(), "{args:?}: nothing written");
    }
}
