//! The long-work plumbing that every layer above the metrology shares: the one
//! tokio runtime, Ctrl-C and SIGTERM as a request to stop, and progress bars
//! that the log writes above.

pub mod interrupt;
pub mod progress;
pub mod runtime;
