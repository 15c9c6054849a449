//! Where and on what Blender renders: local workers of one Blender, or one
//! worker per `--worker` line (a command that starts Blender anywhere: `ssh
//! -T render1 blender`, `srun … blender`), and Cycles' compute device. The
//! same for every command that renders.
//!
//! A worker line: `[threads=N] [scripts=DIR] COMMAND ARGS…`, split as a POSIX
//! shell would split it (quotes, backslashes) but never run by one. COMMAND
//! starts a Blender (or a Python with `bpy`) on that host; tgv-twin appends
//! the worker's arguments, with `DIR/worker.py` as that host sees it
//! (default: this install's `blender_scripts/`, right where the host has the
//! same layout: the Docker image, a shared home). `threads=N` fixes its Cycles
//! threads (default: every core of that host). A workers file holds one line
//! per worker; `#` starts a comment.

use std::path::{Path, PathBuf};

use super::scene::Device;

/// One worker started by a command of the user's.
#[derive(Debug, Clone, PartialEq)]
pub struct WorkerLine {
    /// The words that start Blender there.
    pub start: Vec<String>,
    /// Cycles' threads there (None: the host's cores).
    pub threads: Option<usize>,
    /// `blender_scripts/` as that host sees it (None: this install's).
    pub scripts: Option<PathBuf>,
}

#[derive(Debug, thiserror::Error)]
pub enum WorkerLineError {
    #[error("worker line `{0}`: unbalanced quotes or a trailing backslash")]
    Quoting(String),
    #[error("worker line `{0}`: no command (give the command that starts Blender there, e.g. `ssh -T render1 blender`)")]
    Empty(String),
    #[error("worker line `{line}`: {key}={value}: {why}")]
    Option { line: String, key: String, value: String, why: &'static str },
    #[error("{}: {source}", path.display())]
    File { path: PathBuf, source: std::io::Error },
    #[error("{}:{number}: {source}", path.display())]
    InFile { path: PathBuf, number: usize, source: Box<WorkerLineError> },
    #[error("{}: no worker lines (one per worker: `[threads=N] COMMAND …`)", .0.display())]
    NoLines(PathBuf),
}

impl std::str::FromStr for WorkerLine {
    type Err = WorkerLineError;

    fn from_str(line: &str) -> Result<Self, WorkerLineError> {
        let words = shlex::split(line).ok_or_else(|| WorkerLineError::Quoting(line.into()))?;
        let mut worker = WorkerLine { start: Vec::new(), threads: None, scripts: None };
        let mut words = words.into_iter().peekable();
        // Options come before the command: `threads=` later is one of its words.
        while let Some((key, value)) = words.peek().and_then(|w| w.split_once('=')) {
            let bad = |why| WorkerLineError::Option {
                line: line.into(),
                key: key.into(),
                value: value.into(),
                why,
            };
            match key {
                "threads" => {
                    worker.threads = Some(
                        value
                            .parse()
                            .ok()
                            .filter(|&n: &usize| n > 0)
                            .ok_or(bad("a positive whole number"))?,
                    )
                }
                "scripts" if !value.is_empty() => worker.scripts = Some(PathBuf::from(value)),
                "scripts" => return Err(bad("a folder")),
                _ => break,
            }
            words.next();
        }
        worker.start = words.collect();
        if worker.start.is_empty() {
            return Err(WorkerLineError::Empty(line.into()));
        }
        Ok(worker)
    }
}

impl WorkerLine {
    /// The worker script as this worker's host sees it.
    pub fn worker_script(&self) -> PathBuf {
        match &self.scripts {
            Some(dir) => dir.join("worker.py"),
            None => super::worker_script(),
        }
    }

    /// The lines of a workers file (errors name the file and the line).
    pub fn read_file(path: &Path) -> Result<Vec<WorkerLine>, WorkerLineError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| WorkerLineError::File { path: path.into(), source })?;
        let lines: Vec<WorkerLine> = text
            .lines()
            .enumerate()
            .map(|(i, l)| (i + 1, l.split_once('#').map_or(l, |(before, _)| before).trim()))
            .filter(|(_, l)| !l.is_empty())
            .map(|(number, l)| {
                l.parse().map_err(|e| WorkerLineError::InFile {
                    path: path.into(),
                    number,
                    source: Box::new(e),
                })
            })
            .collect::<Result<_, _>>()?;
        if lines.is_empty() {
            return Err(WorkerLineError::NoLines(path.into()));
        }
        Ok(lines)
    }
}

/// Where and on what the workers render.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Backend {
    /// Workers started by these lines, instead of local ones (then `--workers`
    /// is their number: one per line).
    pub workers: Vec<WorkerLine>,
    /// Cycles' device, instead of the scene's `render.device`.
    pub device: Option<Device>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_split_like_a_shell_with_options_first() {
        let w: WorkerLine =
            "threads=8 scripts='/opt/tgv twin/blender_scripts' ssh -T render1 blender".parse().unwrap();
        assert_eq!(w.start, ["ssh", "-T", "render1", "blender"]);
        assert_eq!(w.threads, Some(8));
        assert_eq!(w.worker_script(), Path::new("/opt/tgv twin/blender_scripts/worker.py"));
        let w: WorkerLine = "env A=1 blender".parse().unwrap();
        assert_eq!((w.start.len(), w.threads), (3, None));
    }

    #[test]
    fn bad_lines_are_named() {
        assert!(matches!("".parse::<WorkerLine>(), Err(WorkerLineError::Empty(_))));
        assert!(matches!("threads=4".parse::<WorkerLine>(), Err(WorkerLineError::Empty(_))));
        assert!(matches!("ssh 'host".parse::<WorkerLine>(), Err(WorkerLineError::Quoting(_))));
        let e = "threads=0 blender".parse::<WorkerLine>().unwrap_err().to_string();
        assert!(e.contains("threads=0") && e.contains("positive"), "{e}");
    }

    #[test]
    fn a_workers_file_names_its_bad_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("workers");
        std::fs::write(&path, "# render farm\nssh -T a blender  # 16 cores\n\nthreads=x ssh -T b blender\n")
            .unwrap();
        let e = WorkerLine::read_file(&path).unwrap_err().to_string();
        assert!(e.contains("workers:4:") && e.contains("threads=x"), "{e}");
        std::fs::write(&path, "# render farm\nssh -T a blender  # 16 cores\nthreads=2 blender\n").unwrap();
        let lines = WorkerLine::read_file(&path).unwrap();
        assert_eq!(lines.len(), 2);
        assert_eq!(lines[1].threads, Some(2));
        std::fs::write(&path, "# nothing\n").unwrap();
        assert!(matches!(WorkerLine::read_file(&path), Err(WorkerLineError::NoLines(_))));
    }
}
