//! tgv-metrology: measuring through-glass vias (TGVs) from point clouds.
//!
//! [`geometry`] holds the paper's parametric NURBS template, its synthetic
//! clouds and the cloud file formats; [`reconstruct`] fits the axis, locks the
//! ends (Z-lock) and builds Model 2 (64 × 45 template by KNN), Model 1
//! (Poisson) and the critical dimensions with their uncertainty; [`mesh`]
//! writes the meshes; [`alloc`] is the allocator its hosts (the binaries,
//! the Python module) declare. No libtorch and no Blender: the Python module and the
//! CLI's metrology commands build on this crate alone. All lengths are µm.

// `!(x > 0.0)` refuses NaN with the values out of range, on purpose.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod alloc;
pub mod geometry;
#[doc(hidden)]
pub mod io_util;
pub mod math;
pub mod mesh;
#[doc(hidden)]
pub mod parallel;
pub mod reconstruct;
