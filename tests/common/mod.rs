//! Helpers shared by the integration tests: the binary, the Blender gate,
//! and small fixtures (a light via mesh, the shipped scene at a CI size).
#![allow(dead_code)] // each test binary uses its own subset

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// Runs the `tgv-twin` binary with `args`.
pub fn tgv(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_tgv-twin")).args(args).output().unwrap()
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The Blender the twin tests render with, or None (the test then returns
/// early, saying so) where none runs. `scripts/test` sets
/// TGV_REQUIRE_BLENDER=1, so CI fails instead of skipping.
pub fn blender() -> Option<PathBuf> {
    let blender = tgv_twin::twin::resolve_blender(None);
    let runs = Command::new(&blender).arg("--version").output().is_ok_and(|o| o.status.success());
    if runs {
        return Some(blender);
    }
    if std::env::var_os("TGV_REQUIRE_BLENDER").is_some_and(|v| v == "1") {
        panic!("{}: Blender does not run, and TGV_REQUIRE_BLENDER=1: run scripts/setup", blender.display());
    }
    eprintln!(
        "skipped: no runnable Blender at {} (set TGV_BLENDER, or run scripts/setup)",
        blender.display()
    );
    None
}

/// PyPI's bpy in `.venv-bpy` (scripts/setup with TGV_WITH_BPY=1), or None
/// with a message; required where TGV_REQUIRE_BLENDER=1 unless TGV_SKIP_BPY is set.
pub fn bpy() -> Option<PathBuf> {
    let python = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv-bpy/bin/python");
    if python.is_file() {
        return Some(python);
    }
    let required = std::env::var_os("TGV_REQUIRE_BLENDER").is_some_and(|v| v == "1");
    if required && std::env::var_os("TGV_SKIP_BPY").is_none() {
        panic!(
            "{} is missing: run scripts/setup with TGV_WITH_BPY=1 (scripts/test does), or set TGV_SKIP_BPY=1",
            python.display()
        );
    }
    eprintln!("skipped the bpy runtime: {} is missing", python.display());
    None
}

/// A light via mesh (32 around, 4 rings per half): the scene builds in a moment.
pub fn small_mesh(dir: &Path) -> PathBuf {
    let path = dir.join("via.obj");
    let profile = tgv_twin::geometry::TgvProfile::new(Default::default()).unwrap();
    tgv_twin::geometry::template_mesh(&profile, 32, 4).write(&path).unwrap();
    path
}

/// The shipped default scene at `width` × `height` and `samples`, in `dir`.
pub fn ci_scene(dir: &Path, width: u32, height: u32, samples: u32) -> PathBuf {
    tgv_twin::commands::scene_at_size(&tgv_twin::twin::default_scene(), dir, (width, height), samples)
        .unwrap()
}

/// `.venv-coco`'s Python with pycocotools (scripts/setup with
/// TGV_WITH_COCO=1, which scripts/test sets), or None with a message;
/// required where TGV_REQUIRE_BLENDER=1.
pub fn coco_python() -> Option<PathBuf> {
    let python = Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv-coco/bin/python");
    if python.is_file() {
        return Some(python);
    }
    if std::env::var_os("TGV_REQUIRE_BLENDER").is_some_and(|v| v == "1") {
        panic!("{} is missing: run scripts/setup with TGV_WITH_COCO=1 (scripts/test does)", python.display());
    }
    eprintln!("skipped the pycocotools check: {} is missing", python.display());
    None
}
