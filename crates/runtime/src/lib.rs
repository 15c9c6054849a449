//! The long-work plumbing that every layer above the metrology shares: the one
//! tokio runtime, Ctrl-C and SIGTERM as a request to stop, progress bars
//! that the log writes above, and scratch folders that outlive no process.

pub mod interrupt;
pub mod progress;
pub mod runtime;
pub mod scratch;
