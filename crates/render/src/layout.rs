//! The geometry of one image when it is not the scene's ideal array: each
//! via's offset from its nominal place and its scale, vias left undrilled or
//! partly filled, debris on the surface, and cuts into the glass (chips,
//! cracks, scratches). Sent with a render request; the worker builds
//! the substrate from it (`scene_builder.build_substrate`) and, for an ID
//! pass, draws every instance in its own flat colour (`render_ids`).
//!
//! The colour of an instance is chosen here and sent as bytes, so the
//! encoding lives in this file only: [`id_color`] and [`id_of_pixel`].

use serde::{Deserialize, Serialize};

/// One via of the array, in the scene's order (row by row, from the
/// lower-left one), so the worker knows its nominal centre.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ViaSite {
    /// Instance id in the ID pass (≥ 1; 0 is the background).
    pub id: u32,
    /// Offset of the centre from the nominal one, µm.
    pub dx: f64,
    pub dy: f64,
    /// Scale of the widest rings (the top and bottom diameters).
    pub diameter_scale: f64,
    /// Scale of the waist; rings in between are scaled in proportion to
    /// how close their radius is to the waist's.
    pub waist_scale: f64,
    /// False: a missing via, glass where the hole should be.
    pub drilled: bool,
    /// The share of the via's depth filled from the bottom by residue (0:
    /// open; 1: clogged through).
    pub fill: f64,
    /// The instance's colour in the ID pass, from [`id_color`].
    pub id_color: [u8; 3],
}

/// A debris particle resting on the top surface.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Particle {
    pub id: u32,
    /// Centre in the substrate's plane, µm (the array's centre is 0, 0).
    pub x: f64,
    pub y: f64,
    pub radius: f64,
    pub id_color: [u8; 3],
}

/// The shape of glass cut away at the top face.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CutShape {
    /// A chip flaked off the rim of the via it sits on: `length` along the
    /// rim, the rim pushed out by up to width/2 and down by up to `depth`.
    Chip,
    /// A box cut out by a boolean (a crack or a scratch): length × width,
    /// depth deep.
    Groove,
}

/// Glass removed at the top face, centred at (x, y), its length along
/// `angle_deg` (counter-clockwise from +x).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cut {
    pub id: u32,
    pub shape: CutShape,
    pub x: f64,
    pub y: f64,
    pub length: f64,
    pub width: f64,
    pub depth: f64,
    pub angle_deg: f64,
    pub id_color: [u8; 3],
}

#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Layout {
    pub vias: Vec<ViaSite>,
    pub particles: Vec<Particle>,
    pub cuts: Vec<Cut>,
}

/// The ID pass's colour of instance `id`: its low byte in red, the next in
/// green (65,535 instances an image; black is the background).
pub fn id_color(id: u32) -> [u8; 3] {
    assert!((1..=0xFFFF).contains(&id), "instance id {id} outside 1..=65535");
    [(id & 0xFF) as u8, (id >> 8) as u8, 0]
}

/// The instance id an ID-pass pixel shows (0: none).
pub fn id_of_pixel(rgb: [u8; 3]) -> u32 {
    u32::from(rgb[0]) | u32::from(rgb[1]) << 8
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn colours_round_trip() {
        for id in [1, 2, 255, 256, 257, 48_000, 65_535] {
            assert_eq!(id_of_pixel(id_color(id)), id);
        }
        assert_eq!(id_of_pixel([0, 0, 0]), 0);
    }
}
