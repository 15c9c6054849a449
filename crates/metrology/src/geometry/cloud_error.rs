//! The error every point-cloud reader gives (the file, the line or byte
//! offset, the problem), and the check each read point passes.

use std::io;
use std::path::{Path, PathBuf};

/// Coordinates beyond this (10 m in µm) are taken as a unit or parse mistake.
pub const MAX_ABS_COORDINATE: f64 = 1e7;

#[derive(Debug, thiserror::Error)]
pub enum CloudIoError {
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: io::Error },
    #[error("{}: line {line}: {message}", path.display())]
    Line { path: PathBuf, line: usize, message: String },
    #[error("{}: byte {offset}: {message}", path.display())]
    Byte { path: PathBuf, offset: usize, message: String },
    #[error("{}: {message}", path.display())]
    File { path: PathBuf, message: String },
}

impl CloudIoError {
    /// An error of the file as a whole.
    pub(super) fn file(path: &Path, message: impl Into<String>) -> Self {
        CloudIoError::File { path: path.to_owned(), message: message.into() }
    }
}

/// Rejects NaN, infinities and absurd magnitudes; `locate` builds the error.
pub(super) fn check_point(
    p: [f64; 3],
    locate: impl FnOnce(String) -> CloudIoError,
) -> Result<[f64; 3], CloudIoError> {
    for (axis, v) in ["x", "y", "z"].iter().zip(p) {
        if !v.is_finite() {
            return Err(locate(format!("{axis} is {v}: coordinates must be finite")));
        }
        if v.abs() > MAX_ABS_COORDINATE {
            return Err(locate(format!(
                "{axis} = {v:e} is beyond ±{MAX_ABS_COORDINATE:e} µm: is the file in µm?"
            )));
        }
    }
    Ok(p)
}
