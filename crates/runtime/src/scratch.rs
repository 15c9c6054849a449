//! Folders owned by a process, and scratch folders that outlive none.
//!
//! A child given a [`Scratch`] as its TMPDIR (Blender and its Python put their
//! temp folders there) leaves nothing behind even when it is killed: the
//! folder goes when its [`Scratch`] drops, and one whose process was killed
//! before it could drop is removed by the next process that makes one.
//!
//! An owned folder's name ends in its [`Owner`], the host and the process id,
//! so that on a temp folder or a cache shared between hosts (a cluster's home)
//! a folder is judged by its own host only: a process on another host is
//! never taken for gone.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// The process a folder belongs to: `<host>-<pid>` at the end of its name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Owner {
    pub host: String,
    pub pid: u32,
}

impl Owner {
    /// This process.
    pub fn this() -> Self {
        Self { host: host_name(), pid: std::process::id() }
    }

    /// The owner at the end of `name` after `prefix` (`<prefix><host>-<pid>`;
    /// `<prefix><pid>`, as makings were named before they named their host, is this host's).
    pub fn parse(name: &str, prefix: &str) -> Option<Self> {
        let owner = name.strip_prefix(prefix)?;
        let (host, pid) = match owner.rsplit_once('-') {
            Some((host, pid)) => (host.to_owned(), pid),
            None => (host_name(), owner),
        };
        Some(Self { host, pid: pid.parse().ok()? })
    }

    /// Whether the owner has ended: on this host and no longer running
    /// (without /proc, every process may still be alive).
    pub fn is_gone(&self) -> bool {
        self.host == host_name()
            && Path::new("/proc/self").exists()
            && !Path::new(&format!("/proc/{}", self.pid)).exists()
    }
}

impl std::fmt::Display for Owner {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}-{}", self.host, self.pid)
    }
}

/// The kernel's host name, else "localhost".
fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .map(|h| h.trim().to_owned())
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "localhost".into())
}

/// Removes the folders in `dir` whose owner, read from the name by `owner_of`, is gone.
pub fn remove_left_behind(dir: &Path, owner_of: impl Fn(&str) -> Option<Owner>) {
    for entry in std::fs::read_dir(dir).into_iter().flatten().flatten() {
        let name = entry.file_name();
        if name.to_str().and_then(&owner_of).is_some_and(|o| o.is_gone()) {
            tracing::info!(folder = %entry.path().display(), "removing a folder its process left behind");
            let _ = std::fs::remove_dir_all(entry.path());
        }
    }
}

/// `<temp>/<prefix>-<n>-<host>-<pid>`, removed (with everything in it) when dropped.
#[derive(Debug)]
pub struct Scratch {
    path: PathBuf,
}

impl Scratch {
    /// A new scratch folder; first removes those of `prefix` whose process is gone.
    pub fn new(prefix: &str) -> std::io::Result<Self> {
        static NEXT: AtomicU64 = AtomicU64::new(0);
        let temp = std::env::temp_dir();
        let lead = format!("{prefix}-");
        // `<n>-<owner>`: the counter first, so that the owner ends the name.
        remove_left_behind(&temp, |name| {
            let (n, owner) = name.strip_prefix(&lead)?.split_once('-')?;
            n.parse::<u64>().ok().and(Owner::parse(owner, ""))
        });
        let n = NEXT.fetch_add(1, Ordering::Relaxed);
        let path = temp.join(format!("{prefix}-{n}-{}", Owner::this()));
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_owner_is_read_back_from_a_name_with_dashes_in_its_host() {
        let o = Owner { host: "node-7.cluster".into(), pid: 4242 };
        assert_eq!(Owner::parse(&format!("policy.making-{o}"), "policy.making-"), Some(o));
        let unnamed = Owner::parse("policy.making-4242", "policy.making-");
        assert_eq!(
            unnamed,
            Some(Owner { pid: 4242, ..Owner::this() }),
            "a name without its host is this host's"
        );
        assert_eq!(Owner::parse("policy.making-node-x", "policy.making-"), None);
        assert_eq!(Owner::parse("other-node-1", "policy.making-"), None);
        assert!(!Owner::this().is_gone());
        // Another host's process is never taken for gone, whatever its pid.
        assert!(!Owner { host: "not-this-host".into(), pid: 4_194_305 }.is_gone());
        // Above Linux's largest pid (2^22): gone.
        assert!(Owner { pid: 4_194_305, ..Owner::this() }.is_gone());
    }

    #[test]
    fn a_scratch_goes_when_dropped_and_one_left_by_a_gone_process_at_the_next_start() {
        let prefix = format!("tgv-scratch-test-{}", std::process::id());
        let a = Scratch::new(&prefix).unwrap();
        std::fs::write(a.path().join("f"), b"x").unwrap();
        let kept = a.path().to_owned();
        drop(a);
        assert!(!kept.exists());

        let temp = std::env::temp_dir();
        let gone = Owner { pid: 4_194_305, ..Owner::this() };
        let dead = temp.join(format!("{prefix}-0-{gone}"));
        let elsewhere = temp.join(format!("{prefix}-0-{}", Owner { host: "not-this-host".into(), ..gone }));
        std::fs::create_dir_all(dead.join("blender_x")).unwrap();
        std::fs::create_dir_all(&elsewhere).unwrap();
        let b = Scratch::new(&prefix).unwrap();
        let c = Scratch::new(&prefix).unwrap();
        assert!(!dead.exists() && elsewhere.is_dir() && b.path().is_dir() && c.path().is_dir());
        assert_ne!(b.path(), c.path());
        std::fs::remove_dir_all(elsewhere).unwrap();
    }
}
