//! What the tool shows a person: the figures (PNG line and bar charts) that
//! reconstruction, alignment, training and datasets draw.

// `!(x0 < x1)` takes a NaN range for an empty one, on purpose.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod figure;
