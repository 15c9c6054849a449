//! The geometry of image `i`, drawn from the spec: each via's variation and
//! defect, and the debris. It depends only on (spec, seed, i), so shards and
//! resumed runs draw the same images.

use std::collections::BTreeMap;
use std::f64::consts::TAU;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use super::spec::{DatasetSpec, Groove};
use tgv_render::layout::{id_color, Cut, CutShape, Layout, Particle, ViaSite};
use tgv_render::scene::ArraySpec;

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
    CloggedVia,
    ChippedRim,
    RadialCrack,
    Debris,
    Scratch,
}

impl Category {
    pub const ALL: [Category; 10] = [
        Category::Via,
        Category::MissingVia,
        Category::OversizeVia,
        Category::UndersizeVia,
        Category::MisplacedVia,
        Category::CloggedVia,
        Category::ChippedRim,
        Category::RadialCrack,
        Category::Debris,
        Category::Scratch,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Category::Via => "via",
            Category::MissingVia => "missing_via",
            Category::OversizeVia => "oversize_via",
            Category::UndersizeVia => "undersize_via",
            Category::MisplacedVia => "misplaced_via",
            Category::CloggedVia => "clogged_via",
            Category::ChippedRim => "chipped_rim",
            Category::RadialCrack => "radial_crack",
            Category::Debris => "debris",
            Category::Scratch => "scratch",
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
    /// What was drawn for it: a via's `diameter_scale`, `waist_scale` and
    /// `fill`; debris' `radius_um`; a cut's `length_um`, `width_um`,
    /// `depth_um` and `angle_deg`.
    pub drawn: BTreeMap<String, f64>,
}

impl Instance {
    fn new(id: u32, category: Category, (x, y): (f64, f64), drawn: &[(&str, f64)]) -> Self {
        let drawn = drawn.iter().map(|(k, v)| (k.to_string(), *v)).collect();
        Self { id, category, x, y, drawn }
    }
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

/// Draws the layout of image `index` and the instances it holds; vias'
/// top openings have radius `top_radius` (µm) before their scaling. With
/// `measured` vias (one per site), those replace the spec's variation.
pub fn draw_layout(
    spec: &DatasetSpec,
    array: &ArraySpec,
    top_radius: f64,
    measured: Option<&[MeasuredSite]>,
    seed: u64,
    index: usize,
) -> (Layout, Vec<Instance>) {
    let mut rng = image_rng(seed, index, 1);
    let mut draw = Draw { layout: Layout::default(), instances: Vec::new() };
    let centres = nominal_centres(array);
    for (k, &centre) in centres.iter().enumerate() {
        draw_via(&mut draw, spec, centre, measured.map(|m| &m[k]), &mut rng);
    }
    let d = &spec.defects;
    let cell = |rng: &mut ChaCha8Rng, (cx, cy): (f64, f64)| {
        (cx + rng.random_range(-0.5..0.5) * array.pitch_x, cy + rng.random_range(-0.5..0.5) * array.pitch_y)
    };
    // Defects of their own, each site drawn in turn.
    for (k, &nominal) in centres.iter().enumerate() {
        let site = draw.layout.vias[k].clone();
        let centre = (nominal.0 + site.dx, nominal.1 + site.dy);
        let rim = top_radius * site.diameter_scale;
        if let Some(c) =
            d.chipped_rim.as_ref().filter(|c| site.drilled && rng.random::<f64>() < c.probability)
        {
            let (size, a) = (rng.random_range(c.size_um[0]..=c.size_um[1]), rng.random_range(0.0..TAU));
            let at = (centre.0 + rim * a.cos(), centre.1 + rim * a.sin());
            // Longest along the rim, shallower than it is long.
            let shape = [size, 0.7 * size, 0.4 * size];
            draw.cut(Category::ChippedRim, CutShape::Chip, at, shape, a.to_degrees() + 90.0);
        }
        if let Some(g) =
            d.radial_crack.as_ref().filter(|g| site.drilled && rng.random::<f64>() < g.probability)
        {
            let (shape, a) = (groove(&mut rng, g), rng.random_range(0.0..TAU));
            // From just inside the rim outwards.
            let mid = rim + shape[0] / 2.0 - 2.0;
            draw.cut(
                Category::RadialCrack,
                CutShape::Groove,
                (centre.0 + mid * a.cos(), centre.1 + mid * a.sin()),
                shape,
                a.to_degrees(),
            );
        }
        if let Some(debris) = d.debris.as_ref().filter(|p| rng.random::<f64>() < p.probability) {
            let at = cell(&mut rng, nominal);
            let radius = rng.random_range(debris.radius_um[0]..=debris.radius_um[1]);
            let id = draw.next_id();
            draw.layout.particles.push(Particle { id, x: at.0, y: at.1, radius, id_color: id_color(id) });
            draw.instances.push(Instance::new(id, Category::Debris, at, &[("radius_um", radius)]));
        }
        if let Some(g) = d.scratch.as_ref().filter(|g| rng.random::<f64>() < g.probability) {
            let (at, shape) = (cell(&mut rng, nominal), groove(&mut rng, g));
            draw.cut(Category::Scratch, CutShape::Groove, at, shape, rng.random_range(0.0..180.0));
        }
    }
    (draw.layout, draw.instances)
}

/// The layout and its instances as they are drawn.
struct Draw {
    layout: Layout,
    instances: Vec<Instance>,
}

impl Draw {
    fn next_id(&self) -> u32 {
        (self.layout.vias.len() + self.layout.particles.len() + self.layout.cuts.len()) as u32 + 1
    }

    fn cut(
        &mut self,
        category: Category,
        shape: CutShape,
        at: (f64, f64),
        [length, width, depth]: [f64; 3],
        angle_deg: f64,
    ) {
        let id = self.next_id();
        self.layout.cuts.push(Cut {
            id,
            shape,
            x: at.0,
            y: at.1,
            length,
            width,
            depth,
            angle_deg,
            id_color: id_color(id),
        });
        let drawn =
            [("length_um", length), ("width_um", width), ("depth_um", depth), ("angle_deg", angle_deg)];
        self.instances.push(Instance::new(id, category, at, &drawn));
    }
}

/// A groove's length, width and depth, drawn from their ranges.
fn groove(rng: &mut ChaCha8Rng, g: &Groove) -> [f64; 3] {
    [
        rng.random_range(g.length_um[0]..=g.length_um[1]),
        rng.random_range(g.width_um[0]..=g.width_um[1]),
        rng.random_range(g.depth_um[0]..=g.depth_um[1]),
    ]
}

/// One site's measured via (`generate --vias`, read by [`super::measured`]).
#[derive(Debug, Clone, PartialEq)]
pub struct MeasuredSite {
    pub dx: f64,
    pub dy: f64,
    pub diameter_scale: f64,
    pub waist_scale: f64,
}

/// A via of the array: its variation (or its measured self), and at most
/// one via defect (one uniform draw walks the defects' probabilities).
fn draw_via(
    draw: &mut Draw,
    spec: &DatasetSpec,
    (cx, cy): (f64, f64),
    measured: Option<&MeasuredSite>,
    rng: &mut ChaCha8Rng,
) {
    let (v, d) = (&spec.variation, &spec.defects);
    let spread = |rng: &mut ChaCha8Rng, sigma: f64| {
        if sigma > 0.0 {
            Normal::new(0.0, sigma).expect("σ > 0").sample(rng)
        } else {
            0.0
        }
    };
    let id = draw.next_id();
    let x_mm = cx / 1000.0;
    // Drawn either way, so that a table leaves the defects' draws as they are.
    let diameter_scale = 1.0 + spread(rng, v.diameter_spread) + v.diameter_drift_per_mm * x_mm;
    let waist_scale = 1.0 + spread(rng, v.waist_spread) + v.waist_drift_per_mm * x_mm;
    let mut site = ViaSite {
        id,
        dx: measured.map_or(0.0, |m| m.dx),
        dy: measured.map_or(0.0, |m| m.dy),
        diameter_scale: measured.map_or(diameter_scale, |m| m.diameter_scale),
        waist_scale: measured.map_or(waist_scale, |m| m.waist_scale),
        drilled: true,
        fill: 0.0,
        id_color: id_color(id),
    };
    let mut u: f64 = rng.random();
    let mut hit = |p: f64| {
        let h = u < p;
        u -= p;
        h
    };
    let category = if d.missing_via.as_ref().is_some_and(|c| hit(c.probability)) {
        site.drilled = false;
        Category::MissingVia
    } else if let Some(s) = d.oversize_via.as_ref().filter(|s| hit(s.probability)) {
        scale_site(&mut site, rng.random_range(s.scale[0]..=s.scale[1]));
        Category::OversizeVia
    } else if let Some(s) = d.undersize_via.as_ref().filter(|s| hit(s.probability)) {
        scale_site(&mut site, rng.random_range(s.scale[0]..=s.scale[1]));
        Category::UndersizeVia
    } else if let Some(o) = d.misplaced_via.as_ref().filter(|o| hit(o.probability)) {
        let (r, a) = (rng.random_range(o.offset_um[0]..=o.offset_um[1]), rng.random_range(0.0..TAU));
        (site.dx, site.dy) = (site.dx + r * a.cos(), site.dy + r * a.sin());
        Category::MisplacedVia
    } else if let Some(f) = d.clogged_via.as_ref().filter(|f| hit(f.probability)) {
        site.fill = rng.random_range(f.fill[0]..=f.fill[1]);
        Category::CloggedVia
    } else {
        Category::Via
    };
    let drawn =
        [("diameter_scale", site.diameter_scale), ("waist_scale", site.waist_scale), ("fill", site.fill)];
    draw.instances.push(Instance::new(id, category, (cx + site.dx, cy + site.dy), &drawn));
    draw.layout.vias.push(site);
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
    use crate::spec::{Chance, Chip, Debris, Filled, Offset, Scaled};

    fn array() -> ArraySpec {
        ArraySpec { columns: 8, rows: 6, pitch_x: 150.0, pitch_y: 150.0, margin: 75.0 }
    }

    #[test]
    fn a_layout_depends_only_on_spec_seed_and_index() {
        let mut spec = DatasetSpec::default();
        spec.defects.debris = Some(Debris { probability: 0.3, radius_um: [3.0, 8.0] });
        spec.variation.diameter_spread = 0.02;
        let (a, _) = draw_layout(&spec, &array(), 22.5, None, 7, 3);
        assert_eq!(a, draw_layout(&spec, &array(), 22.5, None, 7, 3).0);
        assert_ne!(a, draw_layout(&spec, &array(), 22.5, None, 7, 4).0);
        assert_eq!(a.vias.len(), 48);
    }

    #[test]
    fn defects_are_drawn_at_their_rates() {
        let mut spec = DatasetSpec::default();
        let d = &mut spec.defects;
        let groove =
            Groove { probability: 0.1, length_um: [20.0, 40.0], width_um: [2.0, 3.0], depth_um: [5.0, 9.0] };
        d.missing_via = Some(Chance { probability: 0.1 });
        d.oversize_via = Some(Scaled { probability: 0.1, scale: [1.2, 1.3] });
        d.undersize_via = Some(Scaled { probability: 0.1, scale: [0.7, 0.8] });
        d.misplaced_via = Some(Offset { probability: 0.1, offset_um: [10.0, 20.0] });
        d.clogged_via = Some(Filled { probability: 0.1, fill: [0.3, 0.6] });
        d.chipped_rim = Some(Chip { probability: 0.1, size_um: [8.0, 12.0] });
        d.radial_crack = Some(groove.clone());
        d.debris = Some(Debris { probability: 0.1, radius_um: [3.0, 8.0] });
        d.scratch = Some(groove);
        let mut counts = BTreeMap::<Category, usize>::new();
        for i in 0..200 {
            let (layout, instances) = draw_layout(&spec, &array(), 22.5, None, 1, i);
            for (inst, site) in instances.iter().zip(&layout.vias) {
                match inst.category {
                    Category::MissingVia => assert!(!site.drilled),
                    Category::OversizeVia => assert!(site.diameter_scale >= 1.2),
                    Category::UndersizeVia => assert!(site.diameter_scale <= 0.8),
                    Category::MisplacedVia => assert!((10.0..=20.0).contains(&site.dx.hypot(site.dy))),
                    Category::CloggedVia => assert!((0.3..=0.6).contains(&site.fill)),
                    _ => assert!(site.drilled && site.fill == 0.0),
                }
            }
            // A chip sits on its via's rim; each instance has its own id.
            for chip in instances.iter().filter(|i| i.category == Category::ChippedRim) {
                let (via, site) = instances
                    .iter()
                    .zip(&layout.vias)
                    .min_by(|a, b| {
                        let d = |i: &Instance| (i.x - chip.x).hypot(i.y - chip.y);
                        d(a.0).total_cmp(&d(b.0))
                    })
                    .unwrap();
                let r = (via.x - chip.x).hypot(via.y - chip.y);
                assert!((r - 22.5 * site.diameter_scale).abs() < 1e-9, "chip {r} µm from its via's centre");
            }
            let ids: std::collections::BTreeSet<u32> = instances.iter().map(|i| i.id).collect();
            assert_eq!(ids.len(), instances.len());
            for inst in instances {
                *counts.entry(inst.category).or_default() += 1;
            }
        }
        // 200 images × 48 sites × 0.1 = 960 of each (chips and cracks: on
        // the 90 % of vias drilled, 864), within about 4σ.
        for c in &Category::ALL[1..] {
            let expected = if matches!(c, Category::ChippedRim | Category::RadialCrack) { 864 } else { 960 };
            assert!(counts[c].abs_diff(expected) <= 130, "{c:?}: {} (expected {expected})", counts[c]);
        }
    }

    #[test]
    fn measured_vias_replace_the_variation() {
        let mut spec = DatasetSpec::default();
        spec.variation.diameter_spread = 0.05;
        let measured: Vec<MeasuredSite> = (0..48)
            .map(|k| MeasuredSite {
                dx: k as f64 * 0.1,
                dy: -1.0,
                diameter_scale: 1.0 + k as f64 * 0.001,
                waist_scale: 0.9,
            })
            .collect();
        let (layout, instances) = draw_layout(&spec, &array(), 22.5, Some(&measured), 2, 0);
        for ((site, m), inst) in layout.vias.iter().zip(&measured).zip(&instances) {
            assert_eq!(
                (site.dx, site.dy, site.diameter_scale, site.waist_scale),
                (m.dx, m.dy, m.diameter_scale, 0.9)
            );
            assert_eq!(inst.drawn["diameter_scale"], m.diameter_scale);
        }
    }

    #[test]
    fn category_ids_round_trip() {
        for c in Category::ALL {
            assert_eq!(Category::from_id(c.id()), Some(c));
        }
    }
}
