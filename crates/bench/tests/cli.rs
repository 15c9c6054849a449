//! `tgv-bench` from the command line: only the sections asked for, its
//! refusals, and one real Blender section.

use std::path::PathBuf;
use std::process::{Command, Output};

fn tgv(args: &[&str]) -> Output {
    // The tests call it as `tgv-twin bench` was called: drop that word.
    let args = args.strip_prefix(&["bench"]).unwrap_or(args);
    Command::new(env!("CARGO_BIN_EXE_tgv-bench")).args(args).output().unwrap()
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// The Blender to render with, or None where none runs (TGV_REQUIRE_BLENDER=1 makes that a failure).
fn blender() -> Option<PathBuf> {
    let blender = tgv_twin::twin::resolve_blender(None);
    if Command::new(&blender).arg("--version").output().is_ok_and(|o| o.status.success()) {
        return Some(blender);
    }
    assert!(
        std::env::var_os("TGV_REQUIRE_BLENDER").is_none_or(|v| v != "1"),
        "{}: Blender does not run, and TGV_REQUIRE_BLENDER=1: run scripts/setup",
        blender.display()
    );
    eprintln!("skipped: no runnable Blender at {}", blender.display());
    None
}

#[test]
fn bench_runs_only_the_sections_asked_for() {
    let dir = tempfile::tempdir().unwrap();
    let o = tgv(&["bench", "--only", "geometry", "--repeats", "1", "--dir", dir.path().to_str().unwrap()]);
    let out = stdout(&o);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(out.starts_with("machine: ") && out.contains("cores"), "{out}");
    // The three geometry figures, each with a value and a target, and nothing else.
    let figures: Vec<&str> = out.lines().skip(1).collect();
    assert_eq!(figures.len(), 3, "{out}");
    assert!(figures.iter().all(|l| l.contains(" s ") && l.contains("target ≤")), "{out}");
    let o = tgv(&["bench", "--only", "nonsense"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("alignment"));
    for (flag, value) in [
        ("--recovery-samples", "0"),
        ("--recovery-targets", "0"),
        ("--recovery-size", "0x0"),
        ("--recovery-size", "256"),
    ] {
        let o = tgv(&["bench", "--only", "recovery", flag, value]);
        assert_eq!(o.status.code(), Some(2), "{flag} {value}");
        assert!(String::from_utf8_lossy(&o.stderr).contains(flag), "{flag} {value}");
    }
}

/// Real Blender, 46 renders: the camera's noise is what turns the KL's needle
/// around the target into a basin an optimiser can descend.
#[test]
fn bench_landscape_shows_the_camera_noise_widens_the_basin() {
    let Some(blender) = blender() else { return };
    let dir = tempfile::tempdir().unwrap();
    let dir_s = dir.path().to_str().unwrap();
    let o = tgv(&["bench", "--only", "landscape", "--dir", dir_s, "--blender", blender.to_str().unwrap()]);
    let out = stdout(&o);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let value = |name: &str| -> f64 {
        let line = out.lines().find(|l| l.starts_with(name)).unwrap_or_else(|| panic!("{name}: {out}"));
        line[name.len()..].split_whitespace().next().unwrap().parse().unwrap()
    };
    let miss = "worst 2.5 % one-parameter miss / initial";
    let (needle, basin) =
        (value(&format!("no camera noise: {miss}")), value(&format!("camera noise: {miss}")));
    assert!(needle > 3.0 * basin, "{out}");
    for noise in ["no camera noise", "camera noise"] {
        // The floor is a few percent of the KL at the defaults, below any miss.
        let floor = value(&format!("{noise}: floor / initial KL"));
        assert!(floor > 0.0 && floor < 5.0, "{out}");
        assert!(value(&format!("{noise}: KL at the defaults")) > 0.5, "{out}");
    }
}
