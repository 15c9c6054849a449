//! The `tgv-twin` binary as a user runs it: summaries, files, exit codes.

mod common;

use common::{stdout, tgv};

use std::path::Path;

#[test]
fn synth_writes_the_papers_cloud_and_summarises_it() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("cloud.ply");
    let o = tgv(&["synth", "--seed", "3", "--out", out.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(summary["points"], 339_892);
    assert_eq!(summary["layers"], 46);
    assert_eq!(summary["z_max"], 460.0);
    let volume = summary["analytic"]["volume"].as_f64().unwrap();
    assert!((volume - 440_555.48).abs() / 440_555.48 < 1e-4);
    let cloud = tgv_twin::geometry::read_cloud(&out).unwrap();
    assert_eq!(cloud.len(), 339_892);
}

#[test]
fn same_seed_identical_file_other_seed_different_file() {
    let dir = tempfile::tempdir().unwrap();
    let run = |seed: &str, name: &str| {
        let path = dir.path().join(name);
        let o = tgv(&[
            "synth",
            "--random-points",
            "2000",
            "--noise",
            "0.2",
            "--seed",
            seed,
            "--out",
            path.to_str().unwrap(),
        ]);
        assert!(o.status.success());
        std::fs::read(path).unwrap()
    };
    let (a, b, c) = (run("5", "a.xyz"), run("5", "b.xyz"), run("6", "c.xyz"));
    assert_eq!(a, b);
    assert_ne!(a, c);
}

#[test]
fn template_writes_a_closed_reference_mesh() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("template.obj");
    let o = tgv(&[
        "template",
        "--around",
        "256",
        "--segments-per-half",
        "200",
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(s["vertices"], 256 * 401 + 2);
    // The inscribed polygon loses area ∝ 1/n²: 256 around is within 0.02 %.
    let (mesh, exact) = (s["mesh_volume"].as_f64().unwrap(), s["analytic"]["volume"].as_f64().unwrap());
    assert!(mesh < exact && (exact - mesh) / exact < 2e-4, "{mesh} vs {exact}");
    let text = std::fs::read_to_string(&out).unwrap();
    assert_eq!(text.lines().filter(|l| l.starts_with("v ")).count(), 256 * 401 + 2);
}

#[test]
fn bad_values_fail_cleanly_and_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("cloud.ply");
    for args in [
        vec!["synth", "--waist-ratio", "1.2"],
        vec!["synth", "--d-top", "-3"],
        vec!["synth", "--layers", "1"],
        vec!["synth", "--noise", "nan"],
    ] {
        let mut args = args.clone();
        args.extend(["--out", out.to_str().unwrap()]);
        let o = tgv(&args);
        assert_eq!(o.status.code(), Some(1), "{args:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.starts_with("error:") && !err.contains("panicked"), "{err}");
        assert!(!out.exists());
    }
    // serve-env reads its target before it creates its folder or starts Blender.
    let serve = dir.path().join("serve");
    let o = tgv(&["serve-env", "--target", "/nonexistent/micrograph.png", "--dir", serve.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("/nonexistent/micrograph.png"));
    assert!(!serve.exists());
    let o = tgv(&["synth", "--out", "cloud.las"]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("unknown point-cloud extension"));
    assert!(!Path::new("cloud.las").exists());
    assert!(stdout(&tgv(&["synth", "--help"])).contains("inclusive-start"));
    // `run` parses its flags in the PPO build (beside `tgv-twin` in every test run of scripts/test).
    let run_out = dir.path().join("run");
    let o = tgv(&["run", "--resolution", "128", "--out", run_out.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    if cfg!(feature = "rl") || ppo_beside_tgv_twin() {
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(err.contains("128: expected WIDTHxHEIGHT"), "{err}");
    } else {
        assert_eq!(o.status.code(), Some(1), "{err}");
        assert!(err.contains("tgv-twin-ppo"), "{err}");
    }
    assert!(!run_out.exists());
}

/// The PPO build's binary beside the tested `tgv-twin`, where cargo put it:
/// scripts/test builds it first and sets TGV_REQUIRE_PPO=1, so it must be there.
fn ppo_beside_tgv_twin() -> bool {
    let found = Path::new(env!("CARGO_BIN_EXE_tgv-twin")).with_file_name("tgv-twin-ppo").is_file();
    if !found && std::env::var_os("TGV_REQUIRE_PPO").is_some_and(|v| v == "1") {
        panic!("no tgv-twin-ppo beside {}, and TGV_REQUIRE_PPO=1", env!("CARGO_BIN_EXE_tgv-twin"));
    }
    found
}

/// `tgv-twin` (without the `rl` feature) does not link libtorch, and hands
/// the PPO commands to `tgv-twin-ppo` beside it, with the same arguments and
/// exit status; without one it says how to build it, before anything is written.
#[cfg(not(feature = "rl"))]
#[test]
fn the_ppo_commands_run_in_tgv_twin_ppo() {
    let ldd = std::process::Command::new("ldd").arg(env!("CARGO_BIN_EXE_tgv-twin")).output().unwrap();
    assert!(ldd.status.success());
    assert!(!stdout(&ldd).contains("libtorch"), "{}", stdout(&ldd));
    assert!(stdout(&tgv(&["--help"])).contains("they run in tgv-twin-ppo"));

    let dir = tempfile::tempdir().unwrap();
    let twin = dir.path().join("tgv-twin");
    std::fs::copy(env!("CARGO_BIN_EXE_tgv-twin"), &twin).unwrap();
    let target = dir.path().join("target.png");
    image::RgbImage::from_pixel(32, 24, image::Rgb([90, 90, 90])).save(&target).unwrap();
    let out = dir.path().join("aligned");
    let align = |method: &str| {
        let args = ["align", "--blender", "/nonexistent/blender", "--target", target.to_str().unwrap()];
        let method = if method == "policy" {
            vec!["--method", "policy", "--policy", "runs/x"]
        } else {
            vec!["--method", method]
        };
        std::process::Command::new(&twin)
            .args(args)
            .args(method)
            .args(["--out", out.to_str().unwrap()])
            .output()
            .unwrap()
    };
    // None beside it: the command is refused, saying where it looked and how to build one.
    for o in
        [std::process::Command::new(&twin).args(["train", "--steps", "8"]).output().unwrap(), align("ppo")]
    {
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{err}");
        assert!(err.contains("tgv-twin-ppo") && err.contains("scripts/build"), "{err}");
        assert!(!err.contains("panicked"), "{err}");
    }
    assert!(!out.exists());

    // One beside it (a stand-in that records its arguments) gets them all, and its exit status is the command's.
    let record = dir.path().join("args.txt");
    let fake = dir.path().join("tgv-twin-ppo");
    std::fs::write(&fake, format!("#!/bin/sh\nprintf '%s\\n' \"$@\" > '{}'\nexit 7\n", record.display()))
        .unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&fake, std::fs::Permissions::from_mode(0o755)).unwrap();
    let o = std::process::Command::new(&twin)
        .args(["--json", "train", "--steps", "3", "--help"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(7));
    let argv = std::fs::read_to_string(&record).unwrap();
    assert_eq!(argv, "--json\ntrain\n--steps\n3\n--help\n");
    for method in ["ppo", "policy"] {
        std::fs::remove_file(&record).unwrap();
        assert_eq!(align(method).status.code(), Some(7));
        assert!(std::fs::read_to_string(&record).unwrap().contains(&format!("--method\n{method}\n")));
    }
    // A black-box method stays here (and fails on the missing Blender).
    std::fs::remove_file(&record).unwrap();
    assert_eq!(align("cma-es").status.code(), Some(1));
    assert!(!record.exists());

    // The real one, where cargo built it: it parses and prints the PPO flags, in tgv-twin's name.
    if ppo_beside_tgv_twin() {
        let help = stdout(&tgv(&["train", "--help"]));
        assert!(help.contains("Usage: tgv-twin train [OPTIONS]") && help.contains("--steps"), "{help}");
    }
}

#[test]
fn reconstruct_writes_meshes_in_the_papers_counts_report_and_figure() {
    let dir = tempfile::tempdir().unwrap();
    let cloud = dir.path().join("cloud.ply");
    assert!(tgv(&["synth", "--out", cloud.to_str().unwrap()]).status.success());
    let out = dir.path().join("recon");
    let o = tgv(&["reconstruct", cloud.to_str().unwrap(), "--out", out.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let obj = std::fs::read_to_string(out.join("model2.obj")).unwrap();
    let vertices = obj.lines().filter(|l| l.starts_with("v ")).count();
    let faces: Vec<usize> =
        obj.lines().filter(|l| l.starts_with("f ")).map(|l| l.split_whitespace().count() - 1).collect();
    assert_eq!(vertices, 2946);
    assert_eq!(faces.len(), 3008);
    assert_eq!(faces.iter().filter(|&&n| n == 4).count(), 45 * 64);
    assert_eq!(faces.iter().filter(|&&n| n == 3).count(), 2 * 64);
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let v = report["models"]["model2"]["cds"]["volume"].as_f64().unwrap();
    assert!((v - 440_563.0).abs() / 440_563.0 < 5e-4, "{v}");
    assert!(report["models"]["model1"]["cds"]["volume"].as_f64().is_some());
    let png = image::open(out.join("profile.png")).unwrap();
    assert_eq!((png.width(), png.height()), (1000, 700));
    for name in ["model2.ply", "model2.stl", "model1.ply"] {
        assert!(std::fs::metadata(out.join(name)).unwrap().len() > 1000, "{name}");
    }
}

#[test]
fn reconstruct_without_a_font_measures_and_leaves_only_the_figure_out() {
    let dir = tempfile::tempdir().unwrap();
    let cloud = dir.path().join("cloud.xyz");
    assert!(tgv(&["synth", "--out", cloud.to_str().unwrap(), "--random-points", "40000"]).status.success());
    let out = dir.path().join("recon");
    // A file that is no TrueType font: figures cannot be drawn.
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_tgv-twin"))
        .args(["reconstruct", cloud.to_str().unwrap(), "--skip-model1", "--out", out.to_str().unwrap()])
        .env("TGV_FONT", &cloud)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stderr).contains("profile.png not written"));
    assert!(out.join("report.json").is_file() && out.join("model2.obj").is_file());
    assert!(!out.join("profile.png").exists());
}

#[test]
fn reconstruct_refuses_bad_clouds_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let cases: [(&str, String, &str); 4] = [
        ("few.xyz", "1 2 3\n4 5 6\n".into(), "too few points"),
        ("plane.xyz", (0..2000).map(|i| format!("{} {} 5\n", i % 50, i / 50)).collect(), "plane"),
        ("nan.xyz", "1 2 3\nnan 1 1\n".into(), "line 2"),
        (
            "blob.xyz",
            (0..5000u64)
                .map(|i| {
                    format!(
                        "{} {} {}\n",
                        (i * 7919 % 97) as f64 * 0.4,
                        (i * 104_729 % 89) as f64 * 0.45,
                        (i * 1_299_709 % 401) as f64
                    )
                })
                .collect(),
            "no via shape",
        ),
    ];
    for (name, text, words) in cases {
        let path = dir.path().join(name);
        std::fs::write(&path, text).unwrap();
        let out = dir.path().join(format!("out-{name}"));
        let o = tgv(&["reconstruct", path.to_str().unwrap(), "--out", out.to_str().unwrap()]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{name}: {err}");
        assert!(err.contains(name) && err.contains(words) && !err.contains("panicked"), "{name}: {err}");
        assert!(!out.exists(), "{name}: wrote output");
    }
}

#[test]
fn histogram_reads_an_images_noise() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("micrograph.png");
    let mut image = image::RgbImage::from_fn(200, 150, |x, _| image::Rgb([(60 + x / 4) as u8; 3]));
    tgv_twin::twin::sensor::add_read_noise(&mut image, 5.0, 11);
    image.save(&path).unwrap();
    let o = tgv(&["histogram", path.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let noise = v["noise_estimate"].as_f64().unwrap();
    assert!((noise - 5.0).abs() < 0.4, "{noise}");
    assert!(stdout(&tgv(&["histogram", path.to_str().unwrap()])).contains("noise "));
}

/// `tgv-twin … | head`: a reader that goes away ends the command quietly, exit 0.
#[test]
fn a_closed_stdout_ends_quietly() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("c.ply");
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_tgv-twin"))
        .args(["synth", "--out", out.to_str().unwrap()])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take()); // the reader is gone before anything is printed
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", common::stderr(&o));
    assert!(common::stderr(&o).is_empty(), "{}", common::stderr(&o));
}

/// The shipped scene is found from the install, not the working directory.
#[test]
fn render_finds_the_shipped_scene_from_any_folder() {
    let cwd = tempfile::tempdir().unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_tgv-twin"))
        .current_dir(cwd.path())
        .args(["render", "--mesh", "missing.obj", "--out", "x.png"])
        .output()
        .unwrap();
    let err = common::stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("missing.obj: no such mesh file"),
        "the scene loaded, the mesh is what is missing: {err}"
    );
}

/// `--units mm` reads a millimetre cloud; a refused cloud leaves no output
/// folder behind, and a refused re-run leaves the earlier results as they were.
#[test]
fn reconstruct_reads_units_and_writes_all_or_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let corpus = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/bad_inputs/cloud_in_mm.xyz");
    let out = dir.path().join("recon");
    let o = tgv(&[
        "reconstruct",
        corpus.to_str().unwrap(),
        "--units",
        "mm",
        "--skip-model1",
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(report["units"], "mm");
    assert!((report["z_lock"]["height"].as_f64().unwrap() - 460.0).abs() < 0.1, "{}", report["z_lock"]);
    let before = std::fs::read(out.join("report.json")).unwrap();
    let o = tgv(&["reconstruct", corpus.to_str().unwrap(), "--skip-model1", "--out", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(1), "in µm the cloud is refused");
    assert_eq!(std::fs::read(out.join("report.json")).unwrap(), before, "the earlier results stay");
    let leftovers: Vec<_> = std::fs::read_dir(dir.path()).unwrap().flatten().map(|e| e.file_name()).collect();
    assert_eq!(leftovers, vec![std::ffi::OsString::from("recon")], "no staging folder is left");
    let o =
        tgv(&["reconstruct", corpus.to_str().unwrap(), "--units", "inch", "--out", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2), "an unknown unit is a usage error");
}

/// An array from `synth --array` is split into its vias, each measured, with
/// the table, the statistics, the pitch and the map; `--single` refuses it.
#[test]
fn reconstruct_measures_every_via_of_an_array() {
    let dir = tempfile::tempdir().unwrap();
    let cloud = dir.path().join("array.ply");
    let o = tgv(&[
        "synth",
        "--array",
        "3x2",
        "--pitch",
        "150",
        "--waist-drift",
        "1.0",
        "--noise",
        "0.2",
        "--outliers",
        "0.01",
        "--points-per-layer",
        "120",
        "--random-points",
        "60000",
        "--out",
        cloud.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let synth: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let sites = synth["array"][1].as_array().unwrap().clone();
    assert_eq!(sites.len(), 6);
    let out = dir.path().join("recon");
    let o = tgv(&[
        "reconstruct",
        cloud.to_str().unwrap(),
        "--skip-model1",
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(report["stats"]["measured"], 6, "{}", report["stats"]);
    for (via, site) in report["vias"].as_array().unwrap().iter().zip(&sites) {
        let (got, want) = (via["d_waist"].as_f64().unwrap(), site["params"]["d_waist"].as_f64().unwrap());
        assert!((got - want).abs() < 0.1, "via {}: waist {got} vs {want}", via["id"]);
        let u = via["expanded_uncertainty"]["d_waist"].as_f64().unwrap();
        assert!(u > 0.0 && u < 0.1, "via {}: U(d_waist) {u}", via["id"]);
        for a in 0..2 {
            assert!((via["centre"][a].as_f64().unwrap() - site["centre"][a].as_f64().unwrap()).abs() < 0.2);
        }
        assert!(out.join(via["folder"].as_str().unwrap()).join("model2.obj").is_file());
    }
    for pitch in ["pitch_x", "pitch_y"] {
        assert!(
            (report["stats"][pitch]["mean"].as_f64().unwrap() - 150.0).abs() < 0.1,
            "{}",
            report["stats"]
        );
    }
    let csv = std::fs::read_to_string(out.join("vias.csv")).unwrap();
    assert_eq!(csv.lines().count(), 7, "a header and a row per via");
    assert!(image::open(out.join("array_map.png")).is_ok());

    let single = dir.path().join("single");
    let o = tgv(&[
        "reconstruct",
        cloud.to_str().unwrap(),
        "--single",
        "--skip-model1",
        "--out",
        single.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(common::stderr(&o).contains("not one via"), "{}", common::stderr(&o));
    assert!(!single.exists());
}
