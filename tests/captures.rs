//! Capture sets: `align --captures` searches several micrographs of the same
//! optics together, `validate` scores parameters in captures they were not
//! aligned in against each one's noise floor, and a bad set is refused
//! before anything is written.

mod common;

use std::path::{Path, PathBuf};

use common::{blender, ci_scene, small_mesh, stderr, stdout, tgv};

/// The calibrated scene (pitch 165) at `width` × `height` and `samples`, in `dir`.
fn calibrated_scene(dir: &Path, width: u32, height: u32, samples: u32) -> PathBuf {
    let shipped = tgv_twin::twin::default_scene().with_file_name("tgv_array_8x6_calibrated.json");
    tgv_twin::commands::scene_at_size(&shipped, dir, (width, height), samples).unwrap()
}

fn write(path: &Path, text: &str) -> PathBuf {
    std::fs::write(path, text).unwrap();
    path.to_owned()
}

fn grey(path: &Path, width: u32, height: u32) -> PathBuf {
    image::RgbImage::from_pixel(width, height, image::Rgb([90, 90, 90])).save(path).unwrap();
    path.to_owned()
}

#[test]
fn a_bad_capture_set_is_refused_before_anything_is_written() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let scene = ci_scene(d, 64, 48, 4);
    let s = scene.to_str().unwrap();
    grey(&d.join("m.png"), 64, 48);
    grey(&d.join("square.png"), 64, 64);
    let other = d.join("other.json");
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&scene).unwrap()).unwrap();
    v["parameters"].as_array_mut().unwrap().pop();
    std::fs::write(&other, v.to_string()).unwrap();
    let params = write(&d.join("p.json"), r#"{"sun_energy": 5.5}"#);
    let one = |extra: &str| {
        format!(
            r#"{{"format": "tgv-twin-captures/1", "captures": [{{"micrograph": "m.png", "scene": "{s}"{extra}}}]}}"#
        )
    };
    let cases: Vec<(String, &str)> = vec![
        (one(r#", "set": {"no_such_light": 1.0}"#), "unknown parameter 'no_such_light'"),
        (one(r#", "set": {"sun_energy": 99.0}"#), "is outside [0.5, 10]"),
        (one(r#", "field_of_view_um": 900"#), "disagree in field of view"),
        (one(r#", "mesh": "missing.obj""#), "missing.obj does not exist"),
        (one(r#", "truth": "missing.json""#), "missing.json does not exist"),
        (one(r#", "exposure": 2"#), "unknown field `exposure`"),
        (
            format!(
                r#"{{"format": "tgv-twin-captures/1", "captures": [{{"micrograph": "square.png", "scene": "{s}"}}]}}"#
            ),
            "disagree in field of view",
        ),
        (
            format!(
                r#"{{"format": "tgv-twin-captures/1", "captures": [{{"micrograph": "gone.png", "scene": "{s}"}}]}}"#
            ),
            "gone.png does not exist",
        ),
        (
            format!(
                r#"{{"format": "tgv-twin-captures/1", "captures": [{{"micrograph": "m.png", "scene": "{s}"}},
                   {{"micrograph": "m.png", "scene": "{}"}}]}}"#,
                other.display()
            ),
            "declares other parameters",
        ),
        (r#"{"format": "tgv-twin-captures/1", "captures": []}"#.into(), "no captures"),
        (r#"{"format": "tgv-twin-captures/9", "captures": []}"#.into(), "expected \"tgv-twin-captures/1\""),
    ];
    for (k, (text, says)) in cases.iter().enumerate() {
        let file = write(&d.join(format!("captures{k}.json")), text);
        let out = d.join(format!("out{k}"));
        let f = file.to_str().unwrap();
        for args in [
            vec!["align", "--captures", f, "--budget", "4", "--out", out.to_str().unwrap()],
            vec![
                "validate",
                "--captures",
                f,
                "--params",
                params.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ],
        ] {
            let o = tgv(&args);
            assert!(!o.status.success(), "case {k} ({says}): accepted");
            let err = stderr(&o);
            assert!(err.contains(says) && err.contains(&format!("captures{k}.json")), "case {k}: {err}");
            assert!(!out.exists(), "case {k}: {} was written", out.display());
        }
    }
    // What a capture set cannot be searched by, and what it replaces, are refused too.
    let good = write(&d.join("good.json"), &one(""));
    let g = good.to_str().unwrap();
    let out = d.join("refused");
    for (args, says) in [
        (vec!["--method", "lm"], "a capture set is searched by cma-es or random"),
        (vec!["--budget", "0"], "give at least 1"),
        (vec!["--target", "m.png"], "cannot be used with"),
        (vec!["--scene", s], "cannot be used with"),
    ] {
        let mut all = vec!["align", "--captures", g, "--out", out.to_str().unwrap()];
        all.extend(args);
        let o = tgv(&all);
        assert!(!o.status.success() && stderr(&o).contains(says), "{says}: {}", stderr(&o));
        assert!(!out.exists());
    }
}

#[test]
fn a_joint_align_writes_every_file_and_validate_scores_the_truth_within_its_floor() {
    let Some(blender) = blender() else { return };
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let b = blender.to_str().unwrap();
    let mesh = small_mesh(d);
    let m = mesh.to_str().unwrap();
    let shipped = ci_scene(d, 64, 48, 4);
    std::fs::create_dir_all(d.join("cal")).unwrap();
    let calibrated = calibrated_scene(&d.join("cal"), 64, 48, 4);
    let truth =
        write(&d.join("truth.json"), r#"{"sun_energy": 5.5, "stage_base_gray": 0.45, "sun_angle": 18}"#);
    // The second capture's light comes from another angle, set by the microscope.
    for (scene, name, extra) in [(&shipped, "array.png", None), (&calibrated, "edge.png", Some("30"))] {
        let params = match extra {
            Some(angle) => write(
                &d.join("truth_edge.json"),
                &format!(r#"{{"sun_energy": 5.5, "stage_base_gray": 0.45, "sun_angle": {angle}}}"#),
            ),
            None => truth.clone(),
        };
        let out = d.join(name);
        let args = ["render", "--blender", b, "--scene", scene.to_str().unwrap(), "--mesh", m, "--seed", "7"];
        let o =
            tgv(&[&args[..], &["--params", params.to_str().unwrap(), "--out", out.to_str().unwrap()]]
                .concat());
        assert!(o.status.success(), "{}", stderr(&o));
    }
    let captures = write(
        &d.join("captures.json"),
        &format!(
            r#"{{"format": "tgv-twin-captures/1", "captures": [
                {{"name": "array", "micrograph": "array.png", "scene": "{}", "mesh": "via.obj", "truth": "truth.json"}},
                {{"name": "edge view", "micrograph": "edge.png", "scene": "cal/{}", "mesh": "via.obj",
                  "set": {{"sun_angle": 30}}, "truth": "truth.json", "field_of_view_um": 1260}}]}}"#,
            shipped.display(),
            calibrated.file_name().unwrap().to_string_lossy()
        ),
    );
    let out = d.join("joint");
    let c = captures.to_str().unwrap();
    let o = tgv(&[
        "--json",
        "align",
        "--blender",
        b,
        "--captures",
        c,
        "--budget",
        "24",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let report: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    // Each point is rendered once per capture: an even count, within the budget.
    let renders = report["renders"].as_u64().unwrap();
    assert!((12..=24).contains(&renders) && renders.is_multiple_of(2), "{report}");
    let per_capture = report["captures"].as_array().unwrap();
    assert_eq!(per_capture.len(), 2);
    let sum: f64 = per_capture.iter().map(|c| c["search_distance"].as_f64().unwrap()).sum();
    let best = report["best_distance"].as_f64().unwrap();
    assert!(
        (sum - best).abs() <= 1e-9 * best.max(1.0),
        "the captures' distances add to the best: {sum} vs {best}"
    );
    assert!(per_capture.iter().all(|c| c["full_size_kl"].as_f64().is_some()), "{report}");
    assert_eq!(per_capture[1]["set"]["sun_angle"], 30.0);
    // The captures agree on their truth: its errors are reported.
    assert_eq!(report["recovery"]["search"]["parameters"].as_array().unwrap().len(), 10, "{report}");
    for f in [
        "align.json",
        "best_params.json",
        "convergence.png",
        "captures/array/aligned.png",
        "captures/edge_view/best.png",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    // The searched scene is the capture's; its render the capture's setting.
    let best_edge = image::open(out.join("captures/edge_view/best.png")).unwrap();
    assert_eq!((best_edge.width(), best_edge.height()), (64, 48));

    // The truth predicts each capture as well as the noise allows: within 2 × the floor.
    let checked = d.join("validated");
    let o = tgv(&[
        "--json",
        "validate",
        "--blender",
        b,
        "--params",
        truth.to_str().unwrap(),
        "--captures",
        c,
        "--out",
        checked.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    for capture in v["captures"].as_array().unwrap() {
        assert_eq!(capture["floor_from"], "truth at another seed");
        let ratio = capture["kl"]["ratio"].as_f64().unwrap();
        assert!(ratio > 0.0 && ratio < 2.0, "the truth within its floor: {capture}");
        assert!(capture["distance"]["ratio"].as_f64().unwrap() < 2.0, "{capture}");
    }
    assert!(checked.join("validate.json").is_file() && checked.join("edge_view.png").is_file());
    // Together the captures resolve every parameter at least as well as either alone
    // (information adds), and a candidate is ranked by what it adds.
    let candidates = write(
        &d.join("candidates.json"),
        &format!(
            r#"{{"format": "tgv-twin-captures/1", "captures": [
                {{"name": "low sun", "micrograph": "array.png", "scene": "{}", "mesh": "via.obj", "set": {{"sun_angle": 40}}}}]}}"#,
            shipped.display()
        ),
    );
    let sens = d.join("sens");
    let o = tgv(&[
        "--json",
        "sensitivity",
        "--blender",
        b,
        "--captures",
        c,
        "--candidates",
        candidates.to_str().unwrap(),
        "--params",
        truth.to_str().unwrap(),
        "--out",
        sens.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let together: Vec<f64> =
        s["set"]["resolvable"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    assert_eq!(together.len(), 10);
    for (name, alone) in s["alone"].as_array().unwrap().iter().map(|a| (&a[0], &a[1])) {
        let params = alone["parameters"].as_array().unwrap();
        for (i, p) in s["set"]["parameters"].as_array().unwrap().iter().enumerate() {
            let Some(j) = params.iter().position(|q| q == p) else { continue };
            let own = alone["resolvable"][j].as_f64().unwrap();
            assert!(together[i] <= own * (1.0 + 1e-9), "{name}: {p} together {} > alone {own}", together[i]);
        }
    }
    // The edge view sets the sun's angle: its own analysis is of the 9 others.
    assert_eq!(s["alone"][1][1]["parameters"].as_array().unwrap().len(), 9);
    let ranked = s["candidates"].as_array().unwrap();
    assert_eq!(ranked.len(), 1);
    assert!(ranked[0]["gain"].as_f64().unwrap() >= 0.0, "{s}");
    assert!(sens.join("captures.png").is_file() && sens.join("sensitivity.json").is_file());

    // Far from the truth, the prediction is worse than the floor.
    let far =
        write(&d.join("far.json"), r#"{"sun_energy": 0.6, "stage_base_gray": 0.85, "world_strength": 1.9}"#);
    let o = tgv(&[
        "--json",
        "validate",
        "--blender",
        b,
        "--params",
        far.to_str().unwrap(),
        "--captures",
        c,
        "--out",
        d.join("far").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert!(v["worst_kl_ratio"].as_f64().unwrap() > 2.0, "{v}");
}
