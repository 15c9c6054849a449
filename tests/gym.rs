//! The twin from Python: `tgv-twin serve-env` behind `tgv_twin_gym.TgvTwinEnv`
//! (`python/`, installed into `.venv-gym` by scripts/setup with
//! TGV_WITH_GYM=1): one episode, its frames, a bad action, and Gymnasium's own
//! `check_env`, and Stable-Baselines3's PPO on it (`.venv-sb3`, TGV_WITH_SB3=1),
//! with real Blender renders.

mod common;

use std::path::Path;
use std::process::Command;

/// serve-env's flags on a tiny CI scene, with a target rendered from other parameters.
fn serve_env_flags(blender: &Path, dir: &Path) -> serde_json::Value {
    let (scene, mesh) = (common::ci_scene(dir, 48, 36, 2), common::small_mesh(dir));
    let target = dir.join("target.png");
    let params = dir.join("p.json");
    std::fs::write(&params, r#"{"sun_energy": 6.0}"#).unwrap();
    let s = |p: &Path| p.to_str().unwrap().to_owned();
    let o = common::tgv(&[
        "render",
        "--blender",
        &s(blender),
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
    serde_json::json!({
        "blender": s(blender), "scene": s(&scene), "mesh": s(&mesh), "target": s(&target),
        "reward": "histogram", "dir": s(&dir.join("serve")), "resolution": "40x30",
    })
}

/// Runs one of tests/python/ with `python`, our binary as TGV_TWIN; its stdout and stderr.
fn run_script(python: &Path, script: &str, args: &[&str]) -> (bool, String) {
    let o = Command::new(python)
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/python").join(script))
        .args(args)
        .env("TGV_TWIN", env!("CARGO_BIN_EXE_tgv-twin"))
        .output()
        .unwrap();
    (o.status.success(), format!("{}{}", common::stdout(&o), common::stderr(&o)))
}

#[test]
fn the_python_env_passes_gymnasium_s_checker() {
    let Some(blender) = common::blender() else { return };
    let Some(python) = common::gym_python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let flags = serve_env_flags(&blender, dir.path());
    let (ok, out) = run_script(&python, "check_gym_env.py", &[&flags.to_string()]);
    assert!(ok && out.contains("check_env: passed"), "{out}");
    assert!(!out.contains("WARN: "), "Gymnasium warned: {out}");
    assert!(!out.contains("ResourceWarning"), "the env left a file open: {out}");
}

#[test]
fn stable_baselines3_s_ppo_trains_on_the_twin() {
    let Some(blender) = common::blender() else { return };
    let Some(python) = common::sb3_python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let flags = serve_env_flags(&blender, dir.path());
    let (ok, out) =
        run_script(&python, "sb3_smoke.py", &[&flags.to_string(), "256", dir.path().to_str().unwrap()]);
    assert!(ok && out.contains("sb3 ppo: passed"), "{out}");
    // SB3's checker warns through Python's warnings (UserWarning: …).
    assert!(!out.contains("Warning"), "SB3 or Gymnasium warned: {out}");
    let figures: serde_json::Value =
        serde_json::from_str(out.lines().find(|l| l.starts_with('{')).unwrap()).unwrap();
    assert_eq!(figures["episodes"], 32, "{figures}");
    eprintln!("{figures}");
    assert!(dir.path().join("sb3_ppo.zip").is_file());
}
