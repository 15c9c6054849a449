//! Vias taken from an array reconstruction (`reconstruct`'s `vias.json`)
//! instead of drawn: each site of the scene's array gets the measured via
//! nearest its place, as an offset from the grid and the scales of its top
//! and waist diameters against the twin's mesh.

use std::path::Path;

use serde::Deserialize;

use super::draw::nominal_centres;
pub use super::draw::MeasuredSite;
use tgv_metrology::reconstruct::array::ViaRow;
use tgv_render::scene::ArraySpec;

pub use tgv_metrology::mesh::ViaRadii;

#[derive(Deserialize)]
struct Vias {
    vias: Vec<ViaRow>,
}

/// Reads `vias.json` and matches its vias to the scene's sites: the table's
/// centroid is put on the array's centre, and each site takes the measured
/// via within half a pitch of it. A site without one, a refused via, or an
/// offset beyond `max_offset` (a table of another array or pitch) is an error.
pub fn read(
    path: &Path,
    array: &ArraySpec,
    radii: ViaRadii,
    max_offset: f64,
) -> Result<Vec<MeasuredSite>, String> {
    let text = std::fs::read_to_string(path).map_err(|e| e.to_string())?;
    let table: Vias = serde_json::from_str(&text).map_err(|e| {
        format!("{e}: expected the vias.json that `tgv-twin reconstruct` writes for an array")
    })?;
    let sites = nominal_centres(array);
    if table.vias.len() != sites.len() {
        return Err(format!(
            "{} vias in the table, {} in the scene's {} × {} array",
            table.vias.len(),
            sites.len(),
            array.columns,
            array.rows
        ));
    }
    let n = table.vias.len() as f64;
    let (mx, my) = table.vias.iter().fold((0.0, 0.0), |(x, y), v| (x + v.centre[0] / n, y + v.centre[1] / n));
    let half = array.pitch_x.min(array.pitch_y) / 2.0;
    sites
        .iter()
        .map(|&(cx, cy)| {
            let offset = |v: &ViaRow| (v.centre[0] - mx - cx, v.centre[1] - my - cy);
            let via = table
                .vias
                .iter()
                .min_by(|a, b| {
                    let (da, db) = (offset(a), offset(b));
                    da.0.hypot(da.1).total_cmp(&db.0.hypot(db.1))
                })
                .expect("a non-empty table");
            let (dx, dy) = offset(via);
            if dx.hypot(dy) > half {
                return Err(format!("no measured via within half a pitch of the site at ({cx:.1}, {cy:.1}) µm"));
            }
            if let Some(why) = &via.refused {
                return Err(format!("via {} was refused by the reconstruction ({why}): no diameters to use", via.id));
            }
            if dx.hypot(dy) > max_offset {
                return Err(format!(
                    "via {} is {:.1} µm off its grid place, more than this scene allows ({max_offset:.1} µm): \
                     is the scene's pitch the array's?",
                    via.id,
                    dx.hypot(dy)
                ));
            }
            Ok(MeasuredSite {
                dx,
                dy,
                diameter_scale: via.d_top / (2.0 * radii.top),
                waist_scale: via.d_waist / (2.0 * radii.waist),
            })
        })
        .collect()
}
