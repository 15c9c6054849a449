//! Ctrl-C and SIGTERM (how Slurm and Kubernetes stop a job) as one request to
//! stop. The first signal sets a flag that long commands check at their safe
//! points (a checkpoint, the next image) and cuts a render in flight; a second
//! one exits at once with 130.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Once;

use tokio::sync::Notify;

static REQUESTED: AtomicBool = AtomicBool::new(false);
static NOTIFY: Notify = Notify::const_new();

/// The exit code of a command stopped by a signal (128 + SIGINT).
pub const EXIT_CODE: u8 = 130;

/// Starts listening for SIGINT and SIGTERM (idempotent). Until it is called
/// the signals keep their default action, which ends the process.
pub fn install() {
    static INSTALLED: Once = Once::new();
    INSTALLED.call_once(|| {
        let rt = crate::runtime::get();
        let _guard = rt.enter();
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
            .expect("SIGTERM handler");
        rt.spawn(async move {
            loop {
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = term.recv() => {}
                }
                if requested() {
                    eprintln!("interrupted twice: exiting now");
                    std::process::exit(EXIT_CODE.into());
                }
                tracing::warn!("interrupted: finishing the step in flight (again to exit at once)");
                request();
            }
        });
    });
}

/// Requests a stop, as a first signal does: for a program that embeds the
/// library and stops a long command from its own code (a GUI's Stop button).
pub fn request() {
    REQUESTED.store(true, Ordering::SeqCst);
    NOTIFY.notify_waiters();
}

/// Forgets a stop request, so that the next long command runs (a GUI's Start
/// after its Stop); a stop cuts only the command it reached.
pub fn clear() {
    REQUESTED.store(false, Ordering::SeqCst);
}

/// Whether a stop was requested.
pub fn requested() -> bool {
    REQUESTED.load(Ordering::SeqCst)
}

/// Resolves once a stop is requested (never, if [`install`] was not called).
pub async fn wait() {
    let notified = NOTIFY.notified();
    tokio::pin!(notified);
    notified.as_mut().enable();
    if requested() {
        return;
    }
    notified.await;
}
