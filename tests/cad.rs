//! Files for and from other tools, with the real tools from `.venv-cad`: the
//! fitted NURBS and the template as STEP solids read back by gmsh and OCP
//! (both OpenCASCADE: one valid solid, in µm, whose volume and area match the
//! analytic ones within 0.01 %), and an E57 scan written by LibE57Format.

mod common;

use std::path::Path;

use common::tgv;
use tgv_twin::geometry::{TgvParams, TgvProfile};

/// Runs `tests/python/check_step.py` on `step` against `params`' analytic solid.
/// `default_rule`: also check OpenCASCADE's default mass properties to this fraction.
fn check_step(python: &Path, step: &Path, params: TgvParams, default_rule: Option<f64>) {
    let profile = TgvProfile::new(params).unwrap();
    let caps =
        std::f64::consts::PI * (profile.radius_at(0.0).powi(2) + profile.radius_at(params.height).powi(2));
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/check_step.py");
    let o = std::process::Command::new(python)
        .arg(script)
        .arg(step)
        .args([profile.volume(), profile.lateral_area() + caps, params.height].map(|x| x.to_string()))
        .args(default_rule.map(|t| t.to_string()))
        .output()
        .unwrap();
    println!("{}", String::from_utf8_lossy(&o.stdout));
    assert!(o.status.success(), "{}: {}", step.display(), String::from_utf8_lossy(&o.stderr));
}

#[test]
fn the_template_as_step_is_one_exact_solid_for_gmsh_and_opencascade() {
    let Some(python) = common::cad_python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let step = dir.path().join("via.stp");
    let params = TgvParams { waist_ratio: 0.4, d_top: 42.0, d_bottom: 46.5, ..Default::default() };
    let o = tgv(&[
        "template",
        "--waist-ratio",
        "0.4",
        "--d-top",
        "42",
        "--d-bottom",
        "46.5",
        "--out",
        step.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    assert!(std::fs::read_to_string(&step).unwrap().starts_with("ISO-10303-21;"));
    // OpenCASCADE's default rule within 0.05 % here too (was +0.26 % with the
    // wall as one face across the waist, issue 45).
    check_step(&python, &step, params, Some(5e-4));
}

#[test]
fn reconstruct_writes_the_parametric_fit_as_a_step_solid() {
    let Some(python) = common::cad_python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let cloud = dir.path().join("cloud.ply");
    let o = tgv(&["synth", "--noise", "0.3", "--seed", "4", "--out", cloud.to_str().unwrap()]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let out = dir.path().join("recon");
    let o = tgv(&["reconstruct", cloud.to_str().unwrap(), "--skip-model1", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert!(report["files"]
        .as_array()
        .unwrap()
        .iter()
        .any(|f| f.as_str().unwrap().ends_with("parametric.step")));
    let params: TgvParams = serde_json::from_value(report["models"]["parametric"]["params"].clone()).unwrap();
    // The paper's via: OpenCASCADE's default rule within 0.05 % (was +0.68 %, issue 45).
    check_step(&python, &out.join("parametric.step"), params, Some(5e-4));
}

#[test]
fn an_e57_scan_written_by_libe57format_is_measured_in_micrometres() {
    let Some(python) = common::cad_python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let (xyz, e57) = (dir.path().join("cloud.xyz"), dir.path().join("scan.e57"));
    let o = tgv(&["synth", "--noise", "0.2", "--random-points", "80000", "--out", xyz.to_str().unwrap()]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/write_e57.py");
    let o = std::process::Command::new(&python).arg(script).arg(&xyz).arg(&e57).output().unwrap();
    assert!(o.status.success(), "pye57: {}", String::from_utf8_lossy(&o.stderr));
    let out = dir.path().join("recon");
    let o = tgv(&["reconstruct", e57.to_str().unwrap(), "--skip-model1", "--out", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let cds = &report["models"]["model2"]["cds"];
    let p = TgvParams::default();
    assert!((cds["d_waist"].as_f64().unwrap() - p.d_waist).abs() < 0.1, "{cds}");
    assert!((cds["height"].as_f64().unwrap() - p.height).abs() < 0.5, "{cds}");
    // E57 is metres by its standard: another unit is refused.
    let o = tgv(&[
        "reconstruct",
        e57.to_str().unwrap(),
        "--units",
        "mm",
        "--out",
        dir.path().join("mm").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(common::stderr(&o).contains("E57 stores metres"), "{}", common::stderr(&o));
}
