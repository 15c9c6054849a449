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
/// `train --ppo FILE`: PPO's settings as JSON (SB3's names), written as `dir/ppo.json`.
pub fn ppo_file(dir: &Path, json: &str) -> PathBuf {
    let path = dir.join("ppo.json");
    std::fs::write(&path, json).unwrap();
    path
}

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
    venv_python(".venv-coco", "TGV_WITH_COCO", "the pycocotools check")
}

/// `.venv-cad`'s Python with gmsh and OCP, the CAD kernels that read our STEP
/// files (scripts/setup with TGV_WITH_CAD=1, which scripts/test sets).
pub fn cad_python() -> Option<PathBuf> {
    venv_python(".venv-cad", "TGV_WITH_CAD", "the CAD round trip")
}

/// `.venv-gym`'s Python (Gymnasium and tgv_twin_gym; TGV_WITH_GYM=1).
pub fn gym_python() -> Option<PathBuf> {
    venv_python(".venv-gym", "TGV_WITH_GYM", "the Gymnasium env test")
}

/// `.venv-sb3`'s Python (the same with Stable-Baselines3; TGV_WITH_SB3=1).
pub fn sb3_python() -> Option<PathBuf> {
    venv_python(".venv-sb3", "TGV_WITH_SB3", "the Stable-Baselines3 test")
}

/// The Python of the repository's venv `venv` that scripts/setup installs
/// with `flag`=1, or None with a message naming `what` is skipped; required
/// where TGV_REQUIRE_BLENDER=1 (scripts/test), so CI cannot skip it.
fn venv_python(venv: &str, flag: &str, what: &str) -> Option<PathBuf> {
    let python = Path::new(env!("CARGO_MANIFEST_DIR")).join(venv).join("bin/python");
    if python.is_file() {
        return Some(python);
    }
    if std::env::var_os("TGV_REQUIRE_BLENDER").is_some_and(|v| v == "1") {
        panic!("{} is missing: run scripts/setup with {flag}=1 (scripts/test does)", python.display());
    }
    eprintln!("skipped {what}: {} is missing", python.display());
    None
}

/// A render host for tests of workers anywhere: a folder of its own with
/// this version's `blender_scripts/` (as a host's install would hold them)
/// and a start script that runs Blender there, in a mount namespace of its
/// own where the client's folder is an empty tmpfs (where `unshare` works,
/// as root or in a user namespace), so the worker cannot read or write
/// anything of the client's: scene, mesh and images can only travel over
/// its stdin and stdout. The start script copies nothing in.
pub struct RemoteHost {
    pub dir: tempfile::TempDir,
    /// Whether the client's folder is hidden from the workers.
    pub isolated: bool,
}

impl RemoteHost {
    pub fn new(client: &Path) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let scripts = dir.path().join("blender_scripts");
        std::fs::create_dir_all(&scripts).unwrap();
        for entry in std::fs::read_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join("blender_scripts")).unwrap()
        {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "py") {
                std::fs::copy(&path, scripts.join(path.file_name().unwrap())).unwrap();
            }
        }
        std::fs::create_dir_all(dir.path().join("home")).unwrap();
        let works = |args: &[&str]| {
            Command::new("unshare").args(args).arg("true").status().is_ok_and(|s| s.success())
        };
        let unshare = if works(&["-m"]) {
            Some("unshare -m")
        } else if works(&["-r", "-m"]) {
            Some("unshare -r -m")
        } else {
            eprintln!(
                "warning: `unshare` does not work here: the test's workers can see the client's folder"
            );
            None
        };
        let start = match unshare {
            Some(unshare) => format!(
                "exec {unshare} sh -c 'mount -t tmpfs hidden \"$0\" && [ -z \"$(ls -A \"$0\")\" ] || \
                 {{ echo \"the client folder $0 is visible\" >&2; exit 3; }}; exec \"$@\"' '{}' \"$@\"",
                client.display()
            ),
            None => "exec \"$@\"".into(),
        };
        let script = dir.path().join("host.sh");
        std::fs::write(
            &script,
            format!(
                "#!/bin/sh\n# A render host of its own.\ncd \"$(dirname \"$0\")/home\" || exit 3\n{start}\n"
            ),
        )
        .unwrap();
        std::process::Command::new("chmod").args(["+x", script.to_str().unwrap()]).status().unwrap();
        Self { dir, isolated: unshare.is_some() }
    }

    /// The `--worker` line of one worker on this host running `blender`.
    pub fn line(&self, blender: &Path) -> String {
        let d = self.dir.path();
        format!(
            "scripts={} {} {}",
            d.join("blender_scripts").display(),
            d.join("host.sh").display(),
            blender.display()
        )
    }
}
