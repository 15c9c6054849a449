//! The dataset spec file (`generate --spec`): how the vias of an image vary
//! around the template and which defects are drawn, each with its own
//! parameters and probability. Checked like the scene file: an unknown key or
//! defect, a negative probability or an empty range is an error naming the file.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub const SPEC_FORMAT: &str = "tgv-twin-dataset-spec/1";

#[derive(Debug, thiserror::Error)]
#[error("{}: {message}", path.display())]
pub struct SpecError {
    pub path: PathBuf,
    pub message: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetSpec {
    pub format: String,
    #[serde(default)]
    pub description: String,
    #[serde(default)]
    pub variation: Variation,
    #[serde(default)]
    pub defects: Defects,
    /// Share of the images in the validation split (drawn per image from the seed).
    #[serde(default = "default_val_fraction")]
    pub val_fraction: f64,
}

fn default_val_fraction() -> f64 {
    0.2
}

impl Default for DatasetSpec {
    /// Ideal vias, no defects: what `generate` draws without `--spec`.
    fn default() -> Self {
        Self {
            format: SPEC_FORMAT.into(),
            description: "ideal vias, no defects".into(),
            variation: Variation::default(),
            defects: Defects::default(),
            val_fraction: default_val_fraction(),
        }
    }
}

/// How each via's critical dimensions vary around the template's.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Variation {
    /// σ of the top and bottom diameters, as a fraction of the template's.
    #[serde(default)]
    pub diameter_spread: f64,
    /// σ of the waist diameter, as a fraction of the template's.
    #[serde(default)]
    pub waist_spread: f64,
    /// Change of the diameters across the panel (left to right), as a
    /// fraction of the template's per mm (a drill or etch that drifts).
    #[serde(default)]
    pub diameter_drift_per_mm: f64,
    #[serde(default)]
    pub waist_drift_per_mm: f64,
}

/// The defect classes, each absent or with its probability per via site.
/// At most one via defect (missing, oversize, undersize, misplaced,
/// clogged) is drawn per site; chips, cracks, scratches and debris are
/// drawn on their own.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Defects {
    /// An undrilled via: glass where the hole should be.
    pub missing_via: Option<Chance>,
    /// A via out of spec, wider than the template by a factor in `scale`.
    pub oversize_via: Option<Scaled>,
    /// A via out of spec, narrower by a factor in `scale`.
    pub undersize_via: Option<Scaled>,
    /// A via off its place in the pitch grid by a distance in `offset_um`.
    pub misplaced_via: Option<Offset>,
    /// A via partly filled from the bottom, a share of its depth in `fill`.
    pub clogged_via: Option<Filled>,
    /// A chip flaked off a drilled via's top rim, `size_um` along the rim.
    pub chipped_rim: Option<Chip>,
    /// A crack running radially out of a drilled via's rim.
    pub radial_crack: Option<Groove>,
    /// A particle on the surface, anywhere in the site's cell.
    pub debris: Option<Debris>,
    /// A shallow scratch across the surface, anywhere in the site's cell.
    pub scratch: Option<Groove>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Filled {
    pub probability: f64,
    pub fill: [f64; 2],
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Chip {
    pub probability: f64,
    pub size_um: [f64; 2],
}

/// A crack or a scratch: a groove `length_um` long, `width_um` wide and
/// `depth_um` deep. In the ID pass a groove is at least 1.5 pixels wide,
/// so that it is labelled wherever it shows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Groove {
    pub probability: f64,
    pub length_um: [f64; 2],
    pub width_um: [f64; 2],
    pub depth_um: [f64; 2],
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Chance {
    pub probability: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scaled {
    pub probability: f64,
    pub scale: [f64; 2],
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Offset {
    pub probability: f64,
    pub offset_um: [f64; 2],
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Debris {
    pub probability: f64,
    pub radius_um: [f64; 2],
}

impl DatasetSpec {
    pub fn load(path: &Path) -> Result<Self, SpecError> {
        let err = |message: String| SpecError { path: path.to_owned(), message };
        let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
        let spec: DatasetSpec = serde_json::from_str(&text).map_err(|e| {
            let known = "known defects: missing_via, oversize_via, undersize_via, misplaced_via, \
                         clogged_via, chipped_rim, radial_crack, debris, scratch";
            err(format!("{e} ({known})"))
        })?;
        spec.validate().map_err(err)?;
        Ok(spec)
    }

    fn validate(&self) -> Result<(), String> {
        if self.format != SPEC_FORMAT {
            return Err(format!("format is '{}', expected '{SPEC_FORMAT}'", self.format));
        }
        let v = &self.variation;
        for (name, s) in [("diameter_spread", v.diameter_spread), ("waist_spread", v.waist_spread)] {
            if !(s.is_finite() && (0.0..=0.2).contains(&s)) {
                return Err(format!("variation.{name} = {s}: expected a fraction in [0, 0.2]"));
            }
        }
        for (name, d) in
            [("diameter_drift_per_mm", v.diameter_drift_per_mm), ("waist_drift_per_mm", v.waist_drift_per_mm)]
        {
            if !(d.is_finite() && d.abs() <= 0.2) {
                return Err(format!("variation.{name} = {d}: expected a fraction per mm in [-0.2, 0.2]"));
            }
        }
        if !(self.val_fraction.is_finite() && (0.0..=1.0).contains(&self.val_fraction)) {
            return Err(format!("val_fraction = {}: expected a fraction in [0, 1]", self.val_fraction));
        }
        self.check_probabilities()?;
        let d = &self.defects;
        let range = |name: &str, [lo, hi]: [f64; 2], ok: &dyn Fn(f64) -> bool, what: &str| {
            if lo.is_finite() && hi.is_finite() && lo <= hi && ok(lo) && ok(hi) {
                Ok(())
            } else {
                Err(format!("defects.{name} = [{lo}, {hi}]: expected [low, high] with {what}"))
            }
        };
        if let Some(s) = &d.oversize_via {
            range("oversize_via.scale", s.scale, &|x| x > 1.0 && x <= 2.0, "1 < low ≤ high ≤ 2")?;
        }
        if let Some(s) = &d.undersize_via {
            range("undersize_via.scale", s.scale, &|x| (0.3..1.0).contains(&x), "0.3 ≤ low ≤ high < 1")?;
        }
        if let Some(o) = &d.misplaced_via {
            range("misplaced_via.offset_um", o.offset_um, &|x| x > 0.0, "0 < low ≤ high µm")?;
        }
        if let Some(o) = &d.debris {
            range("debris.radius_um", o.radius_um, &|x| x > 0.0, "0 < low ≤ high µm")?;
        }
        if let Some(f) = &d.clogged_via {
            range("clogged_via.fill", f.fill, &|x| x > 0.0 && x <= 1.0, "0 < low ≤ high ≤ 1")?;
        }
        if let Some(c) = &d.chipped_rim {
            range("chipped_rim.size_um", c.size_um, &|x| x > 0.0, "0 < low ≤ high µm")?;
        }
        for (name, g) in [("radial_crack", &d.radial_crack), ("scratch", &d.scratch)] {
            if let Some(g) = g {
                let positive = |x: f64| x > 0.0;
                range(&format!("{name}.length_um"), g.length_um, &positive, "0 < low ≤ high µm")?;
                range(&format!("{name}.width_um"), g.width_um, &positive, "0 < low ≤ high µm")?;
                range(&format!("{name}.depth_um"), g.depth_um, &positive, "0 < low ≤ high µm")?;
            }
        }
        Ok(())
    }

    /// Each defect's probability is in [0, 1], and the via defects (at most one
    /// per site) add up to at most 1.
    fn check_probabilities(&self) -> Result<(), String> {
        let d = &self.defects;
        let probabilities = [
            ("missing_via", d.missing_via.as_ref().map(|c| c.probability)),
            ("oversize_via", d.oversize_via.as_ref().map(|c| c.probability)),
            ("undersize_via", d.undersize_via.as_ref().map(|c| c.probability)),
            ("misplaced_via", d.misplaced_via.as_ref().map(|c| c.probability)),
            ("clogged_via", d.clogged_via.as_ref().map(|c| c.probability)),
            ("chipped_rim", d.chipped_rim.as_ref().map(|c| c.probability)),
            ("radial_crack", d.radial_crack.as_ref().map(|c| c.probability)),
            ("debris", d.debris.as_ref().map(|c| c.probability)),
            ("scratch", d.scratch.as_ref().map(|c| c.probability)),
        ];
        for (name, p) in probabilities {
            if let Some(p) = p {
                if !(p.is_finite() && (0.0..=1.0).contains(&p)) {
                    return Err(format!(
                        "defects.{name}.probability = {p}: expected a probability in [0, 1]"
                    ));
                }
            }
        }
        let via_total: f64 = probabilities[..5].iter().filter_map(|(_, p)| *p).sum();
        if via_total > 1.0 + 1e-12 {
            return Err(format!(
                "the via defects' probabilities add up to {via_total}: at most one is drawn per via, so at most 1"
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_spec_loads_with_every_defect() {
        let spec = DatasetSpec::load(&tgv_render::shipped("scenes/inspection_dataset.json")).unwrap();
        let d = &spec.defects;
        assert!(d.missing_via.is_some() && d.oversize_via.is_some() && d.undersize_via.is_some());
        assert!(d.misplaced_via.is_some() && d.debris.is_some() && d.clogged_via.is_some());
        assert!(d.chipped_rim.is_some() && d.radial_crack.is_some() && d.scratch.is_some());
    }
}
