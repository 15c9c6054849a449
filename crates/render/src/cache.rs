//! Renders kept by everything that made them, for the renders that repeat:
//! a random search's points and seeds do not depend on the micrograph, so
//! in one scene and mesh its renders are the same for every target, and
//! `compare` makes them once rather than once per micrograph.
//!
//! An image is kept as the worker wrote it, before the camera's read noise
//! (added here on the way out, as for a fresh render), under a folder named
//! by what every image of a renderer depends on (the scene as the workers
//! get it, the mesh, the Blender build and CPU, the worker's scripts) and a
//! file named by the job (parameters to the last bit, seed, samples, size).
//! Jobs with a mask, an ID pass or a layout of their own are not kept.
//!
//! Every scene calibrated to another micrograph gets a folder of its own, so
//! the folders are swept as a folder is opened: the least recently used go
//! first once all of them hold more than [`RenderCache::LIMIT_BYTES`].

use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use super::worker::{Hello, RenderJob, Rendered, SceneLoad};

/// A renderer's folder in the cache, and how many of its renders came from it.
#[derive(Debug)]
pub struct RenderCache {
    dir: PathBuf,
    hits: std::sync::atomic::AtomicUsize,
}

impl RenderCache {
    /// The folder under `root` for renders of `load` by workers that said
    /// `hello` running `scripts` (the worker's folder: every file in it counts).
    pub fn open(root: &Path, load: &SceneLoad, hello: &Hello, scripts: &Path) -> std::io::Result<Self> {
        let mut h = Sha256::new();
        h.update(serde_json::to_vec(&*load.spec).map_err(std::io::Error::other)?);
        h.update(load.mesh.text.as_bytes());
        h.update(hello.build().as_bytes());
        for d in &hello.devices {
            h.update(d.name.as_bytes());
        }
        let mut files: Vec<PathBuf> =
            std::fs::read_dir(scripts)?.filter_map(|e| e.ok().map(|e| e.path())).collect();
        files.retain(|p| p.extension().is_some_and(|x| x == "py"));
        files.sort();
        for f in files {
            h.update(std::fs::read(&f)?);
        }
        let renders = root.join("renders");
        let dir = renders.join(&hex(&h.finalize())[..16]);
        std::fs::create_dir_all(&dir)?;
        // Marked as used now: the sweep goes by a folder's time. Best effort:
        // a folder shared with others' renders may not be ours to re-date.
        let _ = std::fs::File::open(&dir).and_then(|f| f.set_modified(std::time::SystemTime::now()));
        sweep(&renders, &dir, Self::LIMIT_BYTES);
        Ok(Self { dir, hits: 0.into() })
    }

    /// What the renderers' folders may hold together before the least
    /// recently used go: some 130 scenes of `compare`'s 1,280 renders.
    pub const LIMIT_BYTES: u64 = 2 << 30;

    /// The folder its images are kept in.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Renders taken from the cache so far.
    pub fn hits(&self) -> usize {
        self.hits.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// The file `job`'s image is kept as; None for a job that is not kept.
    fn entry(&self, job: &RenderJob) -> Option<PathBuf> {
        if job.mask.is_some() || job.ids.is_some() || job.layout.is_some() {
            return None;
        }
        let mut h = Sha256::new();
        for (name, value) in &job.params {
            h.update(format!("{name}={:016x};", value.to_bits()));
        }
        h.update(format!("seed={};samples={:?};resolution={:?}", job.seed, job.samples, job.resolution));
        Some(self.dir.join(format!("{}.png", &hex(&h.finalize())[..32])))
    }

    /// `job`'s image copied from the cache into `out_dir` as the worker would
    /// have written it; None where it is not kept.
    pub fn take(&self, job: &RenderJob, out_dir: &Path) -> Option<Rendered> {
        let entry = self.entry(job)?;
        let path = out_dir.join(&job.file);
        std::fs::copy(&entry, &path).ok()?;
        self.hits.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        Some(Rendered::from_cache(path, job.params.clone()))
    }

    /// Keeps a fresh render of `job` (before the read noise); written beside
    /// and renamed, so that a reader never sees half an image. A failure to
    /// keep it costs a render later, nothing now.
    pub fn keep(&self, job: &RenderJob, rendered: &Rendered) {
        let Some(entry) = self.entry(job) else { return };
        let part = entry.with_extension(format!("part-{}", std::process::id()));
        let kept = std::fs::copy(&rendered.path, &part).and_then(|_| std::fs::rename(&part, &entry));
        if let Err(e) = kept {
            tracing::warn!(cache = %self.dir.display(), "a render was not kept in the cache: {e}");
            let _ = std::fs::remove_file(&part);
        }
    }
}

/// Removes the folders of `renders` used least recently (by their time: a
/// folder's changes when it is opened or an image is kept in it), but never
/// `keep`, until the rest hold at most `limit` bytes. A folder that cannot
/// be read or removed is left as it is: a sweep costs nothing but space.
fn sweep(renders: &Path, keep: &Path, limit: u64) {
    let Ok(entries) = std::fs::read_dir(renders) else { return };
    let mut folders: Vec<(std::time::SystemTime, u64, PathBuf)> = entries
        .flatten()
        .filter_map(|e| {
            let used = e.metadata().ok().filter(|m| m.is_dir())?.modified().ok()?;
            Some((used, folder_bytes(&e.path()), e.path()))
        })
        .collect();
    folders.sort_by_key(|f| std::cmp::Reverse(f.0));
    let mut held = 0u64;
    for (_, bytes, path) in folders {
        held += bytes;
        if held > limit && path != keep {
            tracing::info!(folder = %path.display(), bytes, "removing the least recently used renders of the cache");
            let _ = std::fs::remove_dir_all(&path);
            held -= bytes;
        }
    }
}

/// The bytes of the files in `dir` (not below it: the folders hold images only).
fn folder_bytes(dir: &Path) -> u64 {
    let Ok(entries) = std::fs::read_dir(dir) else { return 0 };
    entries.flatten().filter_map(|e| e.metadata().ok()).filter(|m| m.is_file()).map(|m| m.len()).sum()
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    fn cache(dir: &Path) -> RenderCache {
        RenderCache { dir: dir.to_owned(), hits: 0.into() }
    }

    #[test]
    fn a_job_is_kept_by_its_parameters_to_the_last_bit_and_its_seed() {
        let c = cache(Path::new("/c"));
        let job =
            |x: f64, seed| RenderJob::new(BTreeMap::from([("sun_energy".to_owned(), x)]), "a.png", seed);
        let a = c.entry(&job(4.2, 0)).unwrap();
        assert_eq!(
            a,
            c.entry(&RenderJob { file: "b.png".into(), ..job(4.2, 0) }).unwrap(),
            "the file name does not count"
        );
        assert_ne!(a, c.entry(&job(4.2 + 1e-15, 0)).unwrap());
        assert_ne!(a, c.entry(&job(4.2, 1)).unwrap());
        assert_ne!(a, c.entry(&RenderJob { samples: Some(8), ..job(4.2, 0) }).unwrap());
        assert_ne!(a, c.entry(&RenderJob { resolution: Some([64, 48]), ..job(4.2, 0) }).unwrap());
        assert!(c.entry(&RenderJob { mask: Some("m.png".into()), ..job(4.2, 0) }).is_none());
        assert!(c.entry(&RenderJob { ids: Some("i.png".into()), ..job(4.2, 0) }).is_none());
    }

    #[test]
    fn the_sweep_removes_the_least_recently_used_folders_but_never_the_one_opened() {
        let root = tempfile::tempdir().unwrap();
        let now = std::time::SystemTime::now();
        // Folders a..d of 100 bytes each, a used longest ago; d the one opened.
        for (k, name) in ["a", "b", "c", "d"].iter().enumerate() {
            let dir = root.path().join(name);
            std::fs::create_dir(&dir).unwrap();
            std::fs::write(dir.join("x.png"), [0u8; 100]).unwrap();
            let used = now - std::time::Duration::from_secs(3600 * (4 - k as u64));
            std::fs::File::open(&dir).unwrap().set_modified(used).unwrap();
        }
        sweep(root.path(), &root.path().join("a"), 250);
        let left: Vec<bool> = ["a", "b", "c", "d"].iter().map(|n| root.path().join(n).exists()).collect();
        // d and c are the most recent (200 bytes); b would pass 250; a is the one opened.
        assert_eq!(left, [true, false, true, true]);
        sweep(root.path(), &root.path().join("d"), 1000);
        assert!(
            root.path().join("a").exists() && root.path().join("c").exists(),
            "under the limit nothing goes"
        );
    }
}
