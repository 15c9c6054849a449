//! What commands print on stdout: a summary as text or JSON, or lines as they
//! come. A closed pipe (`tgv-twin … | head`) surfaces as an error that
//! [`is_broken_pipe`] recognises, so the binary ends quietly with 0.

use std::fmt::Display;
use std::io::Write;

use serde::Serialize;

/// Prints `summary` as text, or as pretty JSON.
pub fn print(summary: &(impl Display + Serialize), json: bool) -> anyhow::Result<()> {
    if json {
        line(serde_json::to_string_pretty(summary)?)
    } else {
        line(summary)
    }
}

/// Writes one line to stdout and flushes it (long commands print as they go).
pub fn line(text: impl Display) -> anyhow::Result<()> {
    let mut out = std::io::stdout().lock();
    writeln!(out, "{text}")?;
    out.flush()?;
    Ok(())
}

/// Whether `error` (or anything in its chain) is a write to a closed pipe.
pub fn is_broken_pipe(error: &anyhow::Error) -> bool {
    error.chain().any(|e| {
        e.downcast_ref::<std::io::Error>().is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}
