//! Synthetic clouds of a whole via array, as a panel scan holds them: the
//! paper's cloud at every site of a columns × rows grid, each via seeded on its
//! own, with an optional drift of the waist diameter across the panel.

use super::{synthesize, GeometryError, SynthOptions, TgvParams, TgvProfile};

/// Where the vias stand and how they vary.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ArrayLayout {
    pub columns: usize,
    pub rows: usize,
    /// Centre-to-centre spacing along x and y, µm.
    pub pitch: f64,
    /// Change of the waist diameter from the first column to the last, µm
    /// (linear in the column; 0: every via the same).
    pub waist_drift: f64,
}

/// One via of a synthetic array: its place and its true parameters.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ArraySite {
    pub column: usize,
    pub row: usize,
    /// The bottom centre, µm.
    pub centre: [f64; 2],
    pub params: TgvParams,
}

/// The via at `column` of a layout: the base parameters with the drift applied.
fn site_params(base: TgvParams, layout: &ArrayLayout, column: usize) -> TgvParams {
    let t = if layout.columns > 1 { column as f64 / (layout.columns - 1) as f64 - 0.5 } else { 0.0 };
    TgvParams { d_waist: base.d_waist + layout.waist_drift * t, ..base }
}

/// Every via of the array, sampled with `opts` (its seed plus the via's index;
/// its offset added to the site's centre). Returns the points and the sites.
pub fn synthesize_array(
    base: TgvParams,
    opts: &SynthOptions,
    layout: &ArrayLayout,
) -> Result<(Vec<[f64; 3]>, Vec<ArraySite>), GeometryError> {
    if layout.columns == 0 || layout.rows == 0 || !(layout.pitch.is_finite() && layout.pitch > 0.0) {
        return Err(GeometryError::InvalidParameter {
            name: "array",
            value: layout.pitch,
            expected: "at least 1 × 1 vias at a positive pitch",
        });
    }
    let (mut points, mut sites) = (Vec::new(), Vec::new());
    for row in 0..layout.rows {
        for column in 0..layout.columns {
            let params = site_params(base, layout, column);
            let centre = [column as f64 * layout.pitch, row as f64 * layout.pitch];
            let via = SynthOptions {
                seed: opts.seed.wrapping_add((row * layout.columns + column) as u64),
                offset: [opts.offset[0] + centre[0], opts.offset[1] + centre[1], opts.offset[2]],
                ..opts.clone()
            };
            points.extend(synthesize(&TgvProfile::new(params)?, &via)?.points);
            sites.push(ArraySite { column, row, centre, params });
        }
    }
    Ok((points, sites))
}
