//! What the tool shows a person: the figures (PNG line and bar charts) that
//! reconstruction, alignment, training and datasets draw.

pub mod figure;
