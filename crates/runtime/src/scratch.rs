//! Scratch folders of a process's own under the system's temp folder.
//!
//! A child given one as its TMPDIR (Blender and its Python put their temp
//! folders there) leaves nothing behind even when it is killed: the folder
//! goes when its [`Scratch`] drops, and one whose process was killed before
//! it could drop is removed by the next process that makes one.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// Whether process `pid` has ended. Without /proc every process may still be alive.
pub fn process_gone(pid: u32) -> bool {
    Path::new("/proc/self").exists() && !Path::new(&format!("/proc/{pid}")).exists()
}

/// `<temp>/<prefix>-<pid>-<n>`, removed (with everything in it) when dropped.
#[derive(Debug)]
pub struct Scratch {
    path: PathBuf,
}

impl Scratch {
    /// A new scratch folder; first removes those of `prefix` whose process is gone.
    pub fn new(prefix: &str) -> std::io::Result<Self> {
        static NEXT: AtomicU64 = AtomicU64::new(0);
        let temp = std::env::temp_dir();
        remove_left_behind(&temp, prefix);
        let n = NEXT.fetch_add(1, Ordering::Relaxed);
        let path = temp.join(format!("{prefix}-{}-{n}", std::process::id()));
        std::fs::create_dir_all(&path)?;
        Ok(Self { path })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.path);
    }
}

/// Removes `<prefix>-<pid>-<n>` folders in `temp` whose process `pid` is gone.
fn remove_left_behind(temp: &Path, prefix: &str) {
    let lead = format!("{prefix}-");
    for entry in std::fs::read_dir(temp).into_iter().flatten().flatten() {
        let name = entry.file_name();
        let pid = name
            .to_str()
            .and_then(|n| n.strip_prefix(&lead))
            .and_then(|rest| rest.split_once('-'))
            .and_then(|(pid, n)| n.parse::<u64>().ok().and(pid.parse::<u32>().ok()));
        if pid.is_some_and(process_gone) {
            let _ = std::fs::remove_dir_all(entry.path());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_scratch_goes_when_dropped_and_a_gone_process_s_at_the_next_start() {
        let prefix = format!("tgv-scratch-test-{}", std::process::id());
        let a = Scratch::new(&prefix).unwrap();
        std::fs::write(a.path().join("f"), b"x").unwrap();
        let kept = a.path().to_owned();
        drop(a);
        assert!(!kept.exists());

        // A folder left by a process that has ended (pid 2^22 + 1 is above Linux's pid_max)
        // and one of a live process (this one).
        let temp = std::env::temp_dir();
        let dead = temp.join(format!("{prefix}-4194305-0"));
        std::fs::create_dir_all(dead.join("blender_x")).unwrap();
        let b = Scratch::new(&prefix).unwrap();
        let c = Scratch::new(&prefix).unwrap();
        assert!(!dead.exists() && b.path().is_dir() && c.path().is_dir());
        assert_ne!(b.path(), c.path());
    }
}
