//! The geometry of image `i`, drawn from the spec: each via's variation and
//! defect, and the debris. It depends only on (spec, seed, i), so shards and
//! resumed runs draw the same images.

use std::f64::consts::TAU;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use super::spec::DatasetSpec;
use crate::twin::layout::{id_color, Layout, Particle, ViaSite};
use crate::twin::scene::ArraySpec;

/// What an instance is: a via or one of the defect classes. The order is
/// the COCO category ids' (1, 2, …).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Category {
    Via,
    MissingVia,
    OversizeVia,
    UndersizeVia,
    MisplacedVia,
    Debris,
}

impl Category {
    pub const ALL: [Category; 6] = [
        Category::Via,
        Category::MissingVia,
        Category::OversizeVia,
        Category::UndersizeVia,
        Category::MisplacedVia,
        Category::Debris,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Category::Via => "via",
            Category::MissingVia => "missing_via",
            Category::OversizeVia => "oversize_via",
            Category::UndersizeVia => "undersize_via",
            Category::MisplacedVia => "misplaced_via",
            Category::Debris => "debris",
        }
    }

    /// COCO category id.
    pub fn id(self) -> u32 {
        Category::ALL.iter().position(|&c| c == self).expect("in ALL") as u32 + 1
    }

    pub fn from_id(id: u32) -> Option<Category> {
        Category::ALL.get((id as usize).checked_sub(1)?).copied()
    }
}

/// One drawn instance, as `params.jsonl` records it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Instance {
    /// Its id in the ID pass.
    pub id: u32,
    pub category: Category,
    /// Centre in the substrate's plane, µm.
    pub x: f64,
    pub y: f64,
    /// Vias: the scales of the diameters and the waist; debris: its radius, µm.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub diameter_scale: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub waist_scale: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub radius_um: Option<f64>,
}

/// Nominal via centres in the worker's order: row by row from the lower left.
pub fn nominal_centres(array: &ArraySpec) -> Vec<(f64, f64)> {
    let (cols, rows) = (array.columns as f64, array.rows as f64);
    (0..array.rows)
        .flat_map(|j| {
            (0..array.columns).map(move |i| {
                (
                    (i as f64 - (cols - 1.0) / 2.0) * array.pitch_x,
                    (j as f64 - (rows - 1.0) / 2.0) * array.pitch_y,
                )
            })
        })
        .collect()
}

/// The RNG of image `index`'s stream `stream` (0: optics, 1: geometry, 2: split).
pub fn image_rng(seed: u64, index: usize, stream: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ (index as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
    rng.set_stream(stream);
    rng
}

/// Draws the layout of image `index` and the instances it holds.
pub fn draw_layout(
    spec: &DatasetSpec,
    array: &ArraySpec,
    seed: u64,
    index: usize,
) -> (Layout, Vec<Instance>) {
    let mut rng = image_rng(seed, index, 1);
    let v = &spec.variation;
    let d = &spec.defects;
    let mut layout = Layout::default();
    let mut instances = Vec::new();
    let spread = |rng: &mut ChaCha8Rng, sigma: f64| {
        if sigma > 0.0 {
            Normal::new(0.0, sigma).expect("σ > 0").sample(rng)
        } else {
            0.0
        }
    };
    let centres = nominal_centres(array);
    for &(cx, cy) in &centres {
        let id = layout.vias.len() as u32 + 1;
        let x_mm = cx / 1000.0;
        let mut site = ViaSite {
            id,
            dx: 0.0,
            dy: 0.0,
            diameter_scale: 1.0 + spread(&mut rng, v.diameter_spread) + v.diameter_drift_per_mm * x_mm,
            waist_scale: 1.0 + spread(&mut rng, v.waist_spread) + v.waist_drift_per_mm * x_mm,
            drilled: true,
            id_color: id_color(id),
        };
        // One uniform draw picks at most one via defect per site.
        let mut u: f64 = rng.random();
        let mut hit = |p: Option<f64>| match p {
            Some(p) if u < p => true,
            Some(p) => {
                u -= p;
                false
            }
            None => false,
        };
        let category = if hit(d.missing_via.as_ref().map(|c| c.probability)) {
            site.drilled = false;
            Category::MissingVia
        } else if let Some(s) = d.oversize_via.as_ref().filter(|s| hit(Some(s.probability))) {
            scale_site(&mut site, rng.random_range(s.scale[0]..=s.scale[1]));
            Category::OversizeVia
        } else if let Some(s) = d.undersize_via.as_ref().filter(|s| hit(Some(s.probability))) {
            scale_site(&mut site, rng.random_range(s.scale[0]..=s.scale[1]));
            Category::UndersizeVia
        } else if let Some(o) = d.misplaced_via.as_ref().filter(|o| hit(Some(o.probability))) {
            let (r, a) = (rng.random_range(o.offset_um[0]..=o.offset_um[1]), rng.random_range(0.0..TAU));
            (site.dx, site.dy) = (r * a.cos(), r * a.sin());
            Category::MisplacedVia
        } else {
            Category::Via
        };
        instances.push(Instance {
            id,
            category,
            x: cx + site.dx,
            y: cy + site.dy,
            diameter_scale: Some(site.diameter_scale),
            waist_scale: Some(site.waist_scale),
            radius_um: None,
        });
        layout.vias.push(site);
    }
    if let Some(debris) = &d.debris {
        for &(cx, cy) in &centres {
            if rng.random::<f64>() >= debris.probability {
                continue;
            }
            let id = (layout.vias.len() + layout.particles.len()) as u32 + 1;
            let x = cx + rng.random_range(-0.5..0.5) * array.pitch_x;
            let y = cy + rng.random_range(-0.5..0.5) * array.pitch_y;
            let radius = rng.random_range(debris.radius_um[0]..=debris.radius_um[1]);
            layout.particles.push(Particle { id, x, y, radius, id_color: id_color(id) });
            instances.push(Instance {
                id,
                category: Category::Debris,
                x,
                y,
                diameter_scale: None,
                waist_scale: None,
                radius_um: Some(radius),
            });
        }
    }
    (layout, instances)
}

/// An out-of-spec via: its whole profile scaled by `factor`.
fn scale_site(site: &mut ViaSite, factor: f64) {
    site.diameter_scale *= factor;
    site.waist_scale *= factor;
}

/// Whether image `index` is in the validation split.
pub fn is_val(seed: u64, index: usize, val_fraction: f64) -> bool {
    image_rng(seed, index, 2).random::<f64>() < val_fraction
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::spec::{Chance, Debris, Offset, Scaled};

    fn array() -> ArraySpec {
        ArraySpec { columns: 8, rows: 6, pitch_x: 150.0, pitch_y: 150.0, margin: 75.0 }
    }

    #[test]
    fn a_layout_depends_only_on_spec_seed_and_index() {
        let mut spec = DatasetSpec::default();
        spec.defects.debris = Some(Debris { probability: 0.3, radius_um: [3.0, 8.0] });
        spec.variation.diameter_spread = 0.02;
        let (a, _) = draw_layout(&spec, &array(), 7, 3);
        assert_eq!(a, draw_layout(&spec, &array(), 7, 3).0);
        assert_ne!(a, draw_layout(&spec, &array(), 7, 4).0);
        assert_eq!(a.vias.len(), 48);
    }

    #[test]
    fn defects_are_drawn_at_their_rates() {
        let mut spec = DatasetSpec::default();
        let d = &mut spec.defects;
        d.missing_via = Some(Chance { probability: 0.1 });
        d.oversize_via = Some(Scaled { probability: 0.1, scale: [1.2, 1.3] });
        d.undersize_via = Some(Scaled { probability: 0.1, scale: [0.7, 0.8] });
        d.misplaced_via = Some(Offset { probability: 0.1, offset_um: [10.0, 20.0] });
        d.debris = Some(Debris { probability: 0.1, radius_um: [3.0, 8.0] });
        let mut counts = std::collections::BTreeMap::<Category, usize>::new();
        for i in 0..200 {
            let (layout, instances) = draw_layout(&spec, &array(), 1, i);
            for (inst, site) in instances.iter().zip(&layout.vias) {
                match inst.category {
                    Category::MissingVia => assert!(!site.drilled),
                    Category::OversizeVia => assert!(site.diameter_scale >= 1.2),
                    Category::UndersizeVia => assert!(site.diameter_scale <= 0.8),
                    Category::MisplacedVia => assert!((10.0..=20.0).contains(&site.dx.hypot(site.dy))),
                    _ => {}
                }
            }
            for inst in instances {
                *counts.entry(inst.category).or_default() += 1;
            }
        }
        // 200 images × 48 sites × 0.1 = 960 of each, within 4σ (±120).
        for c in &Category::ALL[1..] {
            assert!((840..=1080).contains(&counts[c]), "{c:?}: {}", counts[c]);
        }
    }

    #[test]
    fn category_ids_round_trip() {
        for c in Category::ALL {
            assert_eq!(Category::from_id(c.id()), Some(c));
        }
    }
}
