//! A search's journal: every batch it scored, appended (and synced) as the
//! optimiser is told, so that a stopped search resumes where it stopped.
//! The optimisers are pure ask/tell types, deterministic given their seed
//! and what they are told, so resuming replays the journal's batches into a
//! fresh optimiser without rendering, then goes on rendering. A crash or a
//! stop loses the batch in flight only.
//!
//! The first line is the search's header (what it searches and how); a
//! journal whose header differs is another search's, and is started afresh.

use std::collections::VecDeque;
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

#[derive(Debug, thiserror::Error)]
#[error("{}: {problem}", path.display())]
pub struct JournalError {
    pub path: PathBuf,
    pub problem: String,
}

/// One scored batch: the points asked (in the optimiser's box) and each
/// point's distance in every capture.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Batch {
    pub points: Vec<Vec<f64>>,
    pub per_capture: Vec<Vec<f64>>,
}

pub struct Journal {
    path: PathBuf,
    file: std::fs::File,
    /// The batches still to replay, oldest first.
    recorded: VecDeque<Batch>,
    replayed: usize,
}

impl Journal {
    /// Opens the journal at `path`: its batches are replayed where its
    /// header is `header`; otherwise (none, or another search's) it starts afresh.
    pub fn open(path: &Path, header: &serde_json::Value) -> Result<Self, JournalError> {
        let fail = |problem: String| JournalError { path: path.to_owned(), problem };
        let recorded = match std::fs::File::open(path) {
            Ok(f) => read_batches(std::io::BufReader::new(f), header).map_err(fail)?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => return Err(fail(format!("cannot read it: {e}"))),
        };
        // Written afresh either way, so that a line a crash cut short is not continued.
        let file = std::fs::File::create(path).map_err(|e| fail(format!("cannot write it: {e}")))?;
        let mut journal = Self { path: path.to_owned(), file, recorded: VecDeque::new(), replayed: 0 };
        journal.append(header)?;
        if let Some(batches) = recorded {
            for b in &batches {
                journal.append(b)?;
            }
            tracing::info!(
                journal = %path.display(),
                batches = batches.len(),
                "resuming the search: its scored batches are replayed without rendering"
            );
            journal.recorded = batches;
        }
        Ok(journal)
    }

    /// The next recorded batch, if its points are `points` (the optimiser
    /// asked the same again); None once the journal is used up.
    pub fn replay(&mut self, points: &[Vec<f64>]) -> Option<Batch> {
        let same = self.recorded.front().is_some_and(|b| {
            b.points.len() == points.len()
                && b.points
                    .iter()
                    .zip(points)
                    .all(|(a, p)| a.len() == p.len() && a.iter().zip(p).all(|(x, y)| (x - y).abs() <= 1e-12))
        });
        if !same {
            if !self.recorded.is_empty() {
                tracing::warn!(journal = %self.path.display(), "the optimiser asked other points than the journal holds: rendering from here");
                self.recorded.clear();
            }
            return None;
        }
        let batch = self.recorded.pop_front()?;
        self.replayed += batch.points.len() * batch.per_capture.first().map_or(1, Vec::len);
        Some(batch)
    }

    /// Appends a batch just scored (synced: a crash after it keeps it).
    pub fn record(&mut self, batch: &Batch) -> Result<(), JournalError> {
        self.append(batch)
    }

    /// Renders the journal saved this search.
    pub fn replayed(&self) -> usize {
        self.replayed
    }

    fn append(&mut self, value: &impl Serialize) -> Result<(), JournalError> {
        let fail = |e: std::io::Error| JournalError {
            path: self.path.clone(),
            problem: format!("cannot write it: {e}"),
        };
        let line = serde_json::to_string(value).expect("a journal line serialises");
        writeln!(self.file, "{line}").map_err(fail)?;
        self.file.sync_data().map_err(fail)
    }
}

/// The batches of a journal whose first line is `header`; None where it is
/// another search's. A last line cut short by a crash is dropped.
fn read_batches(reader: impl BufRead, header: &serde_json::Value) -> Result<Option<VecDeque<Batch>>, String> {
    let mut lines = reader.lines();
    let first = match lines.next() {
        Some(line) => line.map_err(|e| format!("cannot read it: {e}"))?,
        None => return Ok(None),
    };
    if serde_json::from_str::<serde_json::Value>(&first).ok().as_ref() != Some(header) {
        tracing::info!("the journal is of another search: starting afresh");
        return Ok(None);
    }
    let mut batches = VecDeque::new();
    for line in lines {
        let line = line.map_err(|e| format!("cannot read it: {e}"))?;
        match serde_json::from_str::<Batch>(&line) {
            Ok(b) => batches.push_back(b),
            // Only the last line can be cut short; what follows a bad line is not trusted.
            Err(_) => break,
        }
    }
    Ok(Some(batches))
}

/// A file's contents as 16 hex digits (FNV-1a), for a journal's header: a
/// target or scene changed under the same name is another search.
pub fn fingerprint(path: &Path) -> std::io::Result<String> {
    let bytes = std::fs::read(path)?;
    let hash =
        bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3));
    Ok(format!("{hash:016x}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_journal_replays_its_batches_only_for_its_own_search_and_only_while_the_points_agree() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("journal.jsonl");
        let header = serde_json::json!({"seed": 1});
        let batch = |x: f64| Batch { points: vec![vec![x, 0.5]], per_capture: vec![vec![x * 2.0]] };
        {
            let mut j = Journal::open(&path, &header).unwrap();
            assert!(j.replay(&[vec![0.1, 0.5]]).is_none(), "a new journal has nothing to replay");
            j.record(&batch(0.1)).unwrap();
            j.record(&batch(0.2)).unwrap();
        }
        // A line cut short by a crash is dropped.
        std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .unwrap()
            .write_all(b"{\"points\": [[0.3")
            .unwrap();
        let mut j = Journal::open(&path, &header).unwrap();
        assert_eq!(j.replay(&[vec![0.1, 0.5]]).unwrap().per_capture, [[0.2]]);
        assert!(j.replay(&[vec![0.9, 0.5]]).is_none(), "other points: the rest is rendered");
        assert!(j.replay(&[vec![0.2, 0.5]]).is_none(), "and not replayed after");
        assert_eq!(j.replayed(), 1);
        // Another search's journal is started afresh.
        let mut other = Journal::open(&path, &serde_json::json!({"seed": 2})).unwrap();
        assert!(other.replay(&[vec![0.1, 0.5]]).is_none());
        let lines = std::fs::read_to_string(&path).unwrap();
        assert_eq!(lines.lines().count(), 1, "{lines}");
    }
}
