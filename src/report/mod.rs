//! What the tool shows a person: figures (PNG) and, later, reports.

pub mod figure;
