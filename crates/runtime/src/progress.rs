//! Progress bars and the log lines printed above them. Every bar belongs to
//! one `MultiProgress`; the log writer suspends the bars while it writes a
//! line, so `tracing` output never breaks a bar. Bars hide themselves when
//! stderr is not a terminal.

use std::io::Write;
use std::sync::LazyLock;

use indicatif::{MultiProgress, ProgressBar, ProgressStyle};

static BARS: LazyLock<MultiProgress> = LazyLock::new(MultiProgress::new);

/// A bar of `len` `unit`s (renders, steps, images) with a free message.
pub fn bar(len: u64, unit: &str) -> ProgressBar {
    let style = ProgressStyle::with_template(&format!(
        "{{elapsed_precise}} [{{bar:30}}] {{pos}}/{{len}} {unit} {{msg}}"
    ))
    .expect("a valid template")
    .progress_chars("=> ");
    BARS.add(ProgressBar::new(len).with_style(style))
}

/// stderr, written with the bars suspended: the `tracing` writer.
pub struct LogWriter;

impl Write for LogWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        BARS.suspend(|| std::io::stderr().write(buf))
    }

    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

/// For `tracing_subscriber::fmt().with_writer(progress::log_writer)`.
pub fn log_writer() -> LogWriter {
    LogWriter
}
