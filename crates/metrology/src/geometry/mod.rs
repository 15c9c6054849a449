//! The parametric TGV: its parameters, degree-2 NURBS profile, surface of
//! revolution, synthetic point clouds and point-cloud files. Units: µm.

mod array;
mod cloud_error;
mod cloud_io;
mod e57_io;
mod nurbs;
mod params;
mod profile;
mod sampling;
mod step;
mod stl;

pub use array::{synthesize_array, ArrayLayout, ArraySite};
pub use cloud_io::{
    read_cloud, read_cloud_with_normals, write_cloud, Cloud, CloudFormat, CloudIoError, MAX_ABS_COORDINATE,
};
pub use nurbs::NurbsCurve;
pub use params::TgvParams;
pub use profile::TgvProfile;
pub use sampling::{slice_heights, synthesize, SynthOptions, SyntheticCloud};
pub use step::{step_text, write_step};

use crate::mesh::Mesh;

#[derive(Debug, thiserror::Error)]
pub enum GeometryError {
    #[error("{name} = {value}: expected {expected}")]
    InvalidParameter { name: &'static str, value: f64, expected: &'static str },
    #[error("invalid NURBS curve: {0}")]
    InvalidCurve(String),
}

/// The ideal surface as a closed mesh: `around` vertices per ring and
/// `segments_per_half` ring intervals on each parabola, so the waist is a ring.
pub fn template_mesh(profile: &TgvProfile, around: usize, segments_per_half: usize) -> Mesh {
    let rings: Vec<Vec<[f64; 3]>> = (0..=2 * segments_per_half)
        .map(|k| {
            let u = k as f64 / segments_per_half as f64;
            (0..around)
                .map(|j| profile.surface_point(u, std::f64::consts::TAU * j as f64 / around as f64))
                .collect()
        })
        .collect();
    Mesh::capped_tube(&rings)
}
