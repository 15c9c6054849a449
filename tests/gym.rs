//! The twin from Python: `tgv-twin serve-env` behind `tgv_twin_gym.TgvTwinEnv`
//! (`python/`, installed into `.venv-gym` by scripts/setup with
//! TGV_WITH_GYM=1): one episode, its frames, a bad action, and Gymnasium's own
//! `check_env`, with real Blender renders.

mod common;

use std::path::Path;

#[test]
fn the_python_env_passes_gymnasium_s_checker() {
    let Some(blender) = common::blender() else { return };
    let python = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv-gym/bin/python");
    if !python.is_file() {
        if std::env::var_os("TGV_REQUIRE_BLENDER").is_some_and(|v| v == "1") {
            panic!(
                "{} is missing: run scripts/setup with TGV_WITH_GYM=1 (scripts/test does)",
                python.display()
            );
        }
        eprintln!("skipped: {} is missing", python.display());
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (scene, mesh) = (common::ci_scene(dir.path(), 48, 36, 2), common::small_mesh(dir.path()));
    let target = dir.path().join("target.png");
    let params = dir.path().join("p.json");
    std::fs::write(&params, r#"{"sun_energy": 6.0}"#).unwrap();
    let s = |p: &Path| p.to_str().unwrap().to_owned();
    let o = common::tgv(&[
        "render",
        "--blender",
        &s(&blender),
        "--scene",
        &s(&scene),
        "--mesh",
        &s(&mesh),
        "--params",
        &s(&params),
        "--out",
        &s(&target),
    ]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let flags = serde_json::json!({
        "blender": s(&blender), "scene": s(&scene), "mesh": s(&mesh), "target": s(&target),
        "reward": "histogram", "dir": s(&dir.path().join("serve")), "resolution": "40x30",
    });
    let o = std::process::Command::new(&python)
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python/check_gym_env.py"))
        .arg(flags.to_string())
        .env("TGV_TWIN", env!("CARGO_BIN_EXE_tgv-twin"))
        .output()
        .unwrap();
    let out = format!("{}{}", common::stdout(&o), common::stderr(&o));
    assert!(o.status.success() && out.contains("check_env: passed"), "{out}");
    assert!(!out.contains("WARN: "), "Gymnasium warned: {out}");
}
