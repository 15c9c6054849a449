//! What each subcommand does, callable from the binary and from tests. This is
//! the edge of the library: errors are `anyhow`, with the file and value named.

mod bench;
mod synth;

pub use bench::{bench_geometry, machine_description, Figure};

pub use synth::{synth, template, AnalyticCds, SynthSummary, TemplateSummary};
