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

/// `error` and its causes, joined by ": " as anyhow's `{:#}` joins them, but
/// without a cause that the message before it already ends with: the
/// library's errors name a file and say their cause in one message
/// (`"mask.png: the hole mask is …"`) and keep the cause as their source too.
pub fn error_message(error: &anyhow::Error) -> String {
    let mut message = String::new();
    let mut last = String::new();
    for cause in error.chain() {
        let text = cause.to_string();
        if !last.ends_with(&text) {
            if !message.is_empty() {
                message.push_str(": ");
            }
            message.push_str(&text);
        }
        last = text;
    }
    message
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    #[error("inner")]
    struct Inner;

    #[derive(Debug, thiserror::Error)]
    #[error("file.png: {source}")]
    struct Named {
        source: Inner,
    }

    #[test]
    fn a_cause_said_in_its_error_is_printed_once() {
        let e = anyhow::Error::new(Named { source: Inner }).context("reading the mask");
        assert_eq!(error_message(&e), "reading the mask: file.png: inner");
        let plain = anyhow::anyhow!("inner").context("outer");
        assert_eq!(error_message(&plain), "outer: inner");
    }
}
