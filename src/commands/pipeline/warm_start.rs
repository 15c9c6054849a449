//! `run`'s warm start: the target-conditioned policy for stage 1's scene,
//! kept in a cache and made there on first use, and its best renders on the
//! target, where stage 1 starts.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use super::{align_options, Layout, PipelineOptions, Report, WARM_START_RENDERS};
use crate::align::Method;
use crate::commands::align::{align, AlignOptions};
use crate::commands::train::{train, TrainOptions, TrainSummary};
use crate::rl::run::{Conditioning, RunDir};
use crate::scratch::Owner;

/// The name of the cached policy for a stage-1 scene and mesh (their
/// SHA-256s) and a bank: another scene, size, samples, mesh or bank, another policy.
fn cached_policy_name(scene_sha: &str, mesh_sha: &str, c: &Conditioning) -> String {
    format!(
        "policy-{}-{}-bank{}-seed{}-epochs{}",
        &scene_sha[..12],
        &mesh_sha[..12],
        c.bank,
        c.bank_seed,
        c.clone_epochs
    )
}

/// `run`'s warm-start policy for stage 1's scene and mesh, from the cache,
/// made there first if it has none. It is made beside its name and moved
/// there when whole, so a stopped making leaves nothing that looks made and
/// two runs making it at once both end with one.
pub(super) fn cached_policy(opts: &PipelineOptions, layout: &Layout, report: &mut Report) -> Result<PathBuf> {
    let sha = |p: &Path| crate::rl::run::sha256_file(p).with_context(|| format!("reading {}", p.display()));
    let name = cached_policy_name(&sha(&layout.scene1)?, &sha(&layout.mesh)?, &Conditioning::default());
    let cache = crate::commands::cache_dir().context(
        "no cache folder for the warm start's policy: set TGV_TWIN_CACHE, or give --policy DIR or --no-policy",
    )?;
    let policy = cache.join(&name);
    if policy_made(&policy) {
        return Ok(policy);
    }
    std::fs::create_dir_all(&cache).with_context(|| format!("creating the cache {}", cache.display()))?;
    remove_stopped_makings(&cache, &name);
    let making = cache.join(format!("{}{}", making_prefix(&name), Owner::this()));
    let _ = std::fs::remove_dir_all(&making);
    make_policy_step(opts, layout, (&making, &policy), report)?;
    if let Err(e) = std::fs::rename(&making, &policy) {
        if !policy_made(&policy) {
            return Err(e).with_context(|| format!("moving {} to {}", making.display(), policy.display()));
        }
        // Another run made it first.
        let _ = std::fs::remove_dir_all(&making);
    }
    Ok(policy)
}

/// A making of the policy `name`: `<name>.making-<host>-<pid>`.
fn making_prefix(name: &str) -> String {
    format!("{name}.making-")
}

/// Removes the makings of `name` in `cache` whose process is gone: makings
/// that were stopped (one still running, or on another host, is left to end).
fn remove_stopped_makings(cache: &Path, name: &str) {
    let prefix = making_prefix(name);
    crate::scratch::remove_left_behind(cache, |n| Owner::parse(n, &prefix));
}

/// Step 5a: the target-conditioned policy made in `policy`, in stage 1's
/// scene, reported under the folder it will be moved to.
fn make_policy_step(
    opts: &PipelineOptions,
    layout: &Layout,
    (policy, moved_to): (&Path, &Path),
    report: &mut Report,
) -> Result<()> {
    let c = Conditioning::default();
    report.step(
        "5a. The target-conditioned policy, made once for stage 1's scene (a bank of renders at known parameters, cloned)",
        &format!(
            "tgv-twin train --conditioned --bank {} --bank-seed {} --clone-epochs {} --scene {} --mesh {} --out {}",
            c.bank,
            c.bank_seed,
            c.clone_epochs,
            layout.scene1.display(),
            layout.mesh.display(),
            moved_to.display()
        ),
    );
    tracing::info!(policy = %moved_to.display(), "making the conditioned policy once (later runs reuse it)");
    let made = train_policy(opts, layout, policy, c)?;
    report.text(made.to_string().replace(&policy.display().to_string(), &moved_to.display().to_string()));
    Ok(())
}

/// Step 5's warm start: the target-conditioned policy at `policy` (made
/// there first, in stage 1's scene, if the folder has no run) rolled for
/// [`WARM_START_RENDERS`] renders on the target in stage 1's scene. Returns
/// the best parameters' file, where stage 1 starts.
pub(super) fn warm_start(
    opts: &PipelineOptions,
    layout: &Layout,
    target: &Path,
    policy: &Path,
    report: &mut Report,
) -> Result<PathBuf> {
    if !policy_made(policy) {
        make_policy_step(opts, layout, (policy, policy), report)?;
    } else if RunDir::at(policy).read_info()?.stages.first().map(|s| &s.scene_sha256)
        != Some(&crate::rl::run::sha256_file(&layout.scene1)?)
    {
        tracing::warn!(
            policy = %policy.display(),
            "the policy was made in another scene than stage 1's: its warm start may be far off"
        );
    }
    let out = opts.out.join("warm_start");
    report.step(
        "5b. Warm start: the conditioned policy's best on the target in stage 1's scene",
        &format!(
            "tgv-twin align --method policy --policy {} --reward histogram --budget {WARM_START_RENDERS} --scene {} --mesh {} --target {} --seed {} --out {}",
            policy.display(),
            layout.scene1.display(),
            layout.mesh.display(),
            target.display(),
            opts.seed,
            out.display()
        ),
    );
    let aligned = align(&AlignOptions {
        method: Method::Policy,
        reward: crate::align::Reward::Histogram,
        policy: Some(policy.to_owned()),
        ..align_options(opts, layout, (&layout.scene1, target), &out, WARM_START_RENDERS as usize)
    })?;
    let started =
        aligned.policy_start.as_ref().map(|s| format!("; {}", s.describe("KL"))).unwrap_or_default();
    report.text(format!(
        "warm start: best KL {:.5} in {} renders{started}",
        aligned.best_distance, aligned.renders
    ));
    Ok(out.join("best_params.json"))
}

/// A target-conditioned policy made in `policy` on `conditioning`'s bank, in
/// stage 1's scene at `opts`' size and samples: what `run --policy` makes on
/// first use (the bench makes its own from another bank seed).
pub fn make_policy(
    opts: &PipelineOptions,
    mesh: &Path,
    policy: &Path,
    conditioning: Conditioning,
) -> Result<TrainSummary> {
    train_policy(opts, &Layout::new(opts, mesh.to_owned())?, policy, conditioning)
}

fn train_policy(
    opts: &PipelineOptions,
    layout: &Layout,
    policy: &Path,
    conditioning: Conditioning,
) -> Result<TrainSummary> {
    train(&TrainOptions {
        blender: Some(layout.blender.clone()),
        backend: opts.backend.clone(),
        scene: Some(layout.scene1.clone()),
        mesh: Some(layout.mesh.clone()),
        out: Some(policy.to_owned()),
        workers: Some(opts.workers),
        reward: Some(crate::align::Reward::Histogram),
        conditioned: Some(conditioning),
        ..Default::default()
    })
}

/// Whether `policy` holds a conditioned policy made to its end (cloned and saved).
pub fn policy_made(policy: &Path) -> bool {
    policy.join("ckpt").join("latest").exists()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_cached_policy_is_named_by_its_scene_mesh_and_bank() {
        let (scene, mesh) = ("a".repeat(64), "b".repeat(64));
        let c = Conditioning::default();
        let name = cached_policy_name(&scene, &mesh, &c);
        assert_eq!(name, "policy-aaaaaaaaaaaa-bbbbbbbbbbbb-bank1024-seed2026-epochs10");
        let other = |n: String| assert_ne!(n, name);
        other(cached_policy_name(&"c".repeat(64), &mesh, &c));
        other(cached_policy_name(&scene, &"c".repeat(64), &c));
        other(cached_policy_name(&scene, &mesh, &Conditioning { bank: 512, ..c }));
        other(cached_policy_name(&scene, &mesh, &Conditioning { clone_epochs: 5, ..c }));
    }

    #[test]
    fn a_stopped_making_of_the_policy_is_removed_and_a_running_one_kept() {
        let cache = tempfile::tempdir().unwrap();
        let name = "policy-a-b-bank4-seed1-epochs1";
        // pid_max is at most 2²² on Linux: no process has this pid.
        let gone = Owner { pid: 4_294_967, ..Owner::this() };
        let stopped = cache.path().join(format!("{name}.making-{gone}"));
        let running = cache.path().join(format!("{name}.making-{}", Owner::this()));
        let elsewhere =
            cache.path().join(format!("{name}.making-{}", Owner { host: "node-2".into(), ..gone }));
        let other = cache.path().join(format!("policy-c-d-bank4-seed1-epochs1.making-{gone}"));
        for dir in [&stopped, &running, &elsewhere, &other] {
            std::fs::create_dir_all(dir).unwrap();
        }
        remove_stopped_makings(cache.path(), name);
        assert!(!stopped.exists() && running.exists(), "the stopped one goes, the running one stays");
        assert!(elsewhere.exists(), "a making on another host is not judged from this one");
        assert!(other.exists(), "another policy's makings are its own run's to clear");
    }
}
