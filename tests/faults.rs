//! Fault injection during training: Blender workers are SIGKILLed 20 times at
//! random moments and one is made to hang (SIGSTOP) twice; training goes on,
//! every fault is detected and the worker restarted, at most the render in
//! flight is repeated; then a stop is requested (as Ctrl-C would), training
//! ends cleanly, no Blender is left behind, and the final checkpoint loads.
//! The stop, not a step budget, ends the run, so how fast this machine renders
//! cannot end training before all faults are injected.
#![cfg(feature = "rl")] // PPO: the full build only

mod common;

use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};

/// Pids of this process's Blender workers (children running worker.py for `tag`).
fn workers(tag: &str) -> Vec<i32> {
    let me = std::process::id().to_string();
    let mut pids = Vec::new();
    for entry in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = entry.file_name().to_string_lossy().parse::<i32>() else { continue };
        let cmdline = std::fs::read(entry.path().join("cmdline")).unwrap_or_default();
        let cmdline = String::from_utf8_lossy(&cmdline).replace('\0', " ");
        let stat = std::fs::read_to_string(entry.path().join("stat")).unwrap_or_default();
        let fields: Vec<&str> = stat.rsplit(')').next().unwrap_or("").split_whitespace().collect();
        let (state, ppid) = (fields.first().copied().unwrap_or(""), fields.get(1).copied().unwrap_or(""));
        if cmdline.contains("worker.py") && cmdline.contains(tag) && ppid == me && state != "Z" {
            pids.push(pid);
        }
    }
    pids
}

fn signal(pid: i32, sig: &str) {
    let _ = std::process::Command::new("kill").args([sig, &pid.to_string()]).status();
}

/// Once with local workers, once with two started by `--worker` lines on a
/// host that cannot see the client's folder (scene, mesh and images over
/// stdio only), one after the other: a stop request is the process's.
#[test]
fn training_survives_20_kills_and_2_hangs_with_local_and_remote_workers() {
    let Some(blender) = common::blender() else { return };
    let dir = tempfile::tempdir().unwrap();
    // Local workers write into the run's folder: its path is in their command line.
    let tag = dir.path().join("run").display().to_string();
    survive_faults(&blender, dir.path(), Default::default(), &tag);
    tgv_twin::interrupt::clear();

    let dir = tempfile::tempdir().unwrap();
    let host = common::RemoteHost::new(dir.path());
    let line: tgv_twin::twin::WorkerLine = host.line(&blender).parse().unwrap();
    let backend = tgv_twin::twin::Backend { workers: vec![line.clone(), line], device: None };
    // Remote workers run the host's copy of the scripts: its folder is in their command line.
    survive_faults(&blender, dir.path(), backend, &host.dir.path().display().to_string());
}

/// Trains with two workers (found by `tag` in their command line) while
/// 20 SIGKILLs and 2 SIGSTOPs hit them, then stops and checks nothing was lost.
fn survive_faults(
    blender: &std::path::Path,
    dir: &std::path::Path,
    backend: tgv_twin::twin::Backend,
    tag: &str,
) {
    let mesh = common::small_mesh(dir);
    let scene = common::ci_scene(dir, 64, 48, 12);
    let params = dir.join("p.json");
    std::fs::write(&params, r#"{"sun_energy": 6.0}"#).unwrap();
    let run = dir.join("run");
    let opts = tgv_twin::commands::TrainOptions {
        scene: Some(scene),
        mesh: Some(mesh),
        target_params: Some(params),
        out: Some(run.clone()),
        // More than the faults will take: the stop below ends the run.
        steps: 1_000_000,
        workers: Some(2),
        ppo: tgv_twin::rl::PpoConfig { n_steps: 50, batch_size: 50, n_epochs: 2, ..Default::default() },
        checkpoint_every: 2,
        blender: Some(blender.to_owned()),
        backend,
        timeouts: tgv_twin::twin::Timeouts::both(Duration::from_secs(4)),
        ..Default::default()
    };
    let trainer = std::thread::spawn(move || tgv_twin::commands::train(&opts));

    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let (mut kills, mut hangs) = (0, 0);
    let deadline = Instant::now() + Duration::from_secs(600);
    let mut first_seen: std::collections::HashMap<i32, Instant> = Default::default();
    while (kills < 20 || hangs < 2) && !trainer.is_finished() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(rng.random_range(200..800)));
        // Victims are workers that have been up a while: rendering, not starting.
        let now = Instant::now();
        let live: Vec<i32> = workers(tag)
            .into_iter()
            .filter(|pid| {
                now.duration_since(*first_seen.entry(*pid).or_insert(now)) > Duration::from_millis(2500)
            })
            .collect();
        if live.len() < 2 {
            continue; // a restart is under way
        }
        let victim = live[rng.random_range(0..live.len())];
        if kills < 20 && (hangs >= 2 || kills % 10 != 9) {
            signal(victim, "-KILL");
            kills += 1;
        } else {
            // Stops answering; the client's timeout must notice, kill and replace it.
            signal(victim, "-STOP");
            hangs += 1;
            std::thread::sleep(Duration::from_secs(6));
        }
    }
    assert_eq!((kills, hangs), (20, 2), "training ended before all faults were injected");
    // Both workers back and rendering before the stop, so the last fault's
    // restart is counted.
    while workers(tag).len() < 2 && !trainer.is_finished() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(200));
    }
    std::thread::sleep(Duration::from_secs(3));
    tgv_twin::interrupt::request();
    let summary = trainer.join().unwrap().expect("training survived the faults");
    println!(
        "{} steps, {} renders, {} restarts, {} repeated",
        summary.total_steps, summary.renders, summary.worker_restarts, summary.renders_repeated
    );
    assert!(summary.interrupted);
    assert!(summary.total_steps >= 100, "{} steps trained", summary.total_steps);
    assert!(summary.worker_restarts >= 22, "{} restarts for 22 faults", summary.worker_restarts);
    // Every step rendered once (plus the first reset; plus, at most, the part
    // of the rollout the stop cut), and a fault repeated at most the one
    // render its worker had in flight.
    let rollout = 50 * 2;
    assert!(
        (summary.total_steps + 1..=summary.total_steps + 1 + rollout).contains(&summary.renders),
        "{} renders for {} steps",
        summary.renders,
        summary.total_steps
    );
    assert!(
        summary.renders_repeated <= summary.worker_restarts,
        "{} renders repeated for {} detected faults",
        summary.renders_repeated,
        summary.worker_restarts
    );
    std::thread::sleep(Duration::from_millis(500));
    assert!(workers(tag).is_empty(), "workers left behind: {:?}", workers(tag));
    let ckpt = tgv_twin::rl::run::resolve_checkpoint(&run).unwrap();
    let agent = tgv_twin::rl::Ppo::load(&ckpt).unwrap();
    assert_eq!(agent.total_steps, summary.total_steps);
}
