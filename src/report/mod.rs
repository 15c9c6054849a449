//! What the tool shows a person: the figures (PNG line and bar charts) that
//! reconstruction, training and comparison draw.

pub mod contact_sheet;
pub mod figure;
