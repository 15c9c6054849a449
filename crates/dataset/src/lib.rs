//! Inspection datasets: the spec of how vias vary and which defects are
//! drawn, the per-image draw of the geometry, and COCO labels from the
//! worker's ID pass, and the same labels as detector tooling reads them
//! ([`formats`]). `commands::generate` renders them; `commands::dataset`
//! merges shards.

pub mod coco;
pub mod contact_sheet;
pub mod draw;
pub mod formats;
pub mod measured;
pub mod spec;

pub use coco::CocoFile;
pub use draw::{draw_layout, Category, Instance};
pub use spec::{DatasetSpec, SpecError};
