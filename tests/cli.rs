//! The `tgv-twin` binary as a user runs it: summaries, files, exit codes.

use std::path::Path;
use std::process::{Command, Output};

fn tgv(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_tgv-twin"))
        .args(args)
        .output()
        .unwrap()
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn synth_writes_the_papers_cloud_and_summarises_it() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("cloud.ply");
    let o = tgv(&[
        "synth",
        "--seed",
        "3",
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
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
    let (mesh, exact) = (
        s["mesh_volume"].as_f64().unwrap(),
        s["analytic"]["volume"].as_f64().unwrap(),
    );
    assert!(
        mesh < exact && (exact - mesh) / exact < 2e-4,
        "{mesh} vs {exact}"
    );
    let text = std::fs::read_to_string(&out).unwrap();
    assert_eq!(
        text.lines().filter(|l| l.starts_with("v ")).count(),
        256 * 401 + 2
    );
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
        assert!(
            err.starts_with("error:") && !err.contains("panicked"),
            "{err}"
        );
        assert!(!out.exists());
    }
    let o = tgv(&["synth", "--out", "cloud.las"]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("unknown point-cloud extension"));
    assert!(!Path::new("cloud.las").exists());
    assert!(stdout(&tgv(&["synth", "--help"])).contains("inclusive-start"));
}
