//! Crash-safe checkpoints: the trainer (`tgv-twin train`, real Blender, tiny
//! renders) is SIGKILLed 50 times, every other time at a random moment and
//! otherwise while it writes its second checkpoint. After each kill the latest complete
//! checkpoint loads and never goes back; `--resume` continues from it; the
//! metrics stay one clean line per update; no Blender is left behind.
#![cfg(feature = "rl")] // PPO: the full build only

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use tgv_twin::rl::run::resolve_checkpoint;
use tgv_twin::rl::Ppo;

const KILLS: usize = 50;

fn setup(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let (mesh, scene) = (common::small_mesh(dir), common::ci_scene(dir, 32, 24, 1));
    let params = dir.join("p.json");
    std::fs::write(&params, r#"{"sun_energy": 6.0}"#).unwrap();
    (scene, mesh, params)
}

/// Steps of the checkpoint that `latest` names, loaded as `--resume` loads it.
/// While a trainer runs, the checkpoint read may be pruned (three newer ones
/// written) before it is loaded: then `latest` has moved on, and is read
/// again; a checkpoint that `latest` still names must load.
fn latest_steps(run: &Path) -> Option<u64> {
    loop {
        let ckpt = resolve_checkpoint(run).ok()?;
        match Ppo::load(&ckpt) {
            Ok(agent) => return Some(agent.total_steps),
            Err(_) if resolve_checkpoint(run).is_ok_and(|now| now != ckpt) => continue,
            Err(e) => panic!("{}: does not load: {e}", ckpt.display()),
        }
    }
}

/// The temporaries that process `pid` is writing in the run's ckpt/ folder.
fn writing(run: &Path, pid: u32) -> bool {
    let tag = format!("{pid}");
    std::fs::read_dir(run.join("ckpt")).into_iter().flatten().flatten().any(|e| {
        let name = e.file_name().to_string_lossy().into_owned();
        name.starts_with('.') && name.split(['-', '.']).any(|part| part == tag)
    })
}

fn signal(pid: u32, sig: &str) {
    let _ = Command::new("kill").args([sig, &pid.to_string()]).status();
}

/// Live (non-zombie) Blender workers rendering into `run`.
fn workers_of(run: &Path) -> usize {
    let tag = run.display().to_string();
    std::fs::read_dir("/proc")
        .unwrap()
        .flatten()
        .filter(|e| {
            let cmdline = std::fs::read(e.path().join("cmdline")).unwrap_or_default();
            let cmdline = String::from_utf8_lossy(&cmdline).replace('\0', " ");
            let stat = std::fs::read_to_string(e.path().join("stat")).unwrap_or_default();
            let state = stat.rsplit(')').next().unwrap_or("").split_whitespace().next().unwrap_or("");
            cmdline.contains("worker.py") && cmdline.contains(&tag) && state != "Z"
        })
        .count()
}

#[test]
fn fifty_trainer_kills_never_lose_the_latest_checkpoint() {
    let Some(blender) = common::blender() else { return };
    let dir = tempfile::tempdir().unwrap();
    let (scene, mesh, params) = setup(dir.path());
    let run = dir.path().join("run");
    let ppo = common::ppo_file(dir.path(), r#"{"n_steps": 8, "batch_size": 8, "n_epochs": 2}"#);
    let log = std::fs::File::create(dir.path().join("trainer.log")).unwrap();
    let train = |extra: &[&str]| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_tgv-twin"));
        cmd.arg("train").args(extra).arg("--blender").arg(&blender).args(["--render-timeout", "120"]);
        cmd.stdout(Stdio::null()).stderr(log.try_clone().unwrap());
        cmd
    };
    let new_run = || {
        let mut c = train(&["--steps", "1000000"]);
        c.arg("--scene").arg(&scene).arg("--mesh").arg(&mesh).arg("--target-params").arg(&params);
        // PPO's settings are a new run's: a resume keeps them.
        c.arg("--ppo").arg(&ppo);
        c.arg("--out").arg(&run);
        c
    };
    let resume = |steps: &str| {
        let mut c = train(&["--steps", steps]);
        c.arg("--resume").arg(&run);
        c
    };

    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let (mut last, mut mid_write, mut resumed_progress) = (None::<u64>, 0, 0);
    for kill in 0..KILLS {
        let mut child = if last.is_none() { new_run() } else { resume("1000000") }.spawn().unwrap();
        let pid = child.id();
        if kill % 2 == 0 {
            std::thread::sleep(Duration::from_millis(rng.random_range(0..4000)));
        } else {
            // After one checkpoint of its own, during the next one.
            let deadline = Instant::now() + Duration::from_secs(120);
            while latest_steps(&run) <= last && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(20));
            }
            while !writing(&run, pid) && Instant::now() < deadline {
                std::thread::sleep(Duration::from_micros(200));
            }
        }
        // Frozen first, so that what it was doing can be seen, then killed.
        signal(pid, "-STOP");
        mid_write += usize::from(writing(&run, pid));
        signal(pid, "-KILL");
        child.wait().unwrap();

        let now = latest_steps(&run);
        assert!(now >= last, "kill {kill}: the latest checkpoint went back from {last:?} to {now:?}");
        if last.is_some() && now > last {
            resumed_progress += 1;
        }
        last = now;
    }
    eprintln!(
        "{KILLS} kills, {mid_write} during a checkpoint write, {resumed_progress} resumed runs made progress"
    );
    assert!(mid_write >= KILLS / 4, "only {mid_write} kills landed during a checkpoint write");
    assert!(resumed_progress >= KILLS / 4, "only {resumed_progress} resumed runs got further");

    // --resume continues from the latest checkpoint, to the step.
    let before = last.expect("some checkpoint was written");
    let o = resume("16").arg("--json").stdout(Stdio::piped()).output().unwrap();
    assert!(o.status.success(), "the final resume failed");
    let summary: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(summary["total_steps"], before + 16, "{summary}");
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("run.json")).unwrap()).unwrap();
    assert_eq!(info["stages"].as_array().unwrap().last().unwrap()["start_step"], before);

    // One whole line per update, in step order: lines trained again after a
    // resume replaced, a line cut by a kill ended.
    let text = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let steps: Vec<u64> = text
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .map(|m| m["time/total_timesteps"].as_u64().unwrap())
        .collect();
    assert_eq!(text.lines().count(), steps.len(), "a cut line survived the resume");
    // progress.csv: the same updates, one row each under the header.
    let csv = std::fs::read_to_string(run.join("progress.csv")).unwrap();
    let rows: Vec<u64> = csv.lines().skip(1).map(|l| l.split(',').nth(1).unwrap().parse().unwrap()).collect();
    assert_eq!(rows, steps, "progress.csv and metrics.jsonl disagree");
    assert!(steps.windows(2).all(|w| w[0] < w[1]), "metrics steps not increasing: {steps:?}");
    assert_eq!(steps.last(), Some(&(before + 16)));
    assert!(run.join("best.json").is_file() && run.join("best.png").is_file());
    // A bank's cloning is a conditioned run's: refused here, nothing trained.
    let o = resume("16").args(["--clone-epochs", "3"]).stderr(Stdio::piped()).output().unwrap();
    assert_eq!(o.status.code(), Some(1));
    let says = String::from_utf8_lossy(&o.stderr);
    assert!(says.contains("are for a conditioned run"), "{says}");
    assert_eq!(std::fs::read_to_string(run.join("metrics.jsonl")).unwrap(), text);

    // The killed trainers' workers saw their stdin close and left.
    let deadline = Instant::now() + Duration::from_secs(30);
    while workers_of(&run) > 0 && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(200));
    }
    assert_eq!(workers_of(&run), 0, "Blender workers outlived their trainer");
}
