//! Scene files (`scenes/*.json`): the substrate, array, camera, render settings
//! and the action schema, checked on load; and the map from actions in
//! [-1, 1]^n to the physical values the schema declares.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub const SCENE_FORMAT: &str = "tgv-twin-scene/1";

#[derive(Debug, thiserror::Error)]
#[error("{}: {message}", path.display())]
pub struct SceneError {
    pub path: PathBuf,
    pub message: String,
}

/// Parameter values or an action that do not fit the scene's schema.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ParamError {
    #[error("action has {got} components, the scene's schema {expected}")]
    ActionLength { got: usize, expected: usize },
    #[error("action component for '{name}' is NaN")]
    NaN { name: String },
    #[error("unknown parameter '{name}' (the scene has {known})")]
    Unknown { name: String, known: String },
    #[error("parameter '{name}' = {value} is outside [{min}, {max}]")]
    OutOfRange { name: String, value: f64, min: f64, max: f64 },
    #[error("parameter '{name}' = {value}, but it is pinned at {pinned}")]
    Pinned { name: String, value: f64, pinned: f64 },
    #[error("parameter '{name}' is pinned twice")]
    PinnedTwice { name: String },
    #[error("pinning '{name}' leaves no parameter free")]
    NoneFree { name: String },
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArraySpec {
    pub columns: u32,
    pub rows: u32,
    /// Centre-to-centre spacing of the vias, µm.
    pub pitch_x: f64,
    pub pitch_y: f64,
    /// Glass beyond the outer vias' centres, µm.
    pub margin: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SubstrateSpec {
    /// Glass thickness, µm; the via mesh is stretched to it.
    pub thickness: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageSpec {
    /// Distance from the substrate's bottom face to the stage, µm.
    pub gap: f64,
    /// Stage size as a multiple of the substrate's larger side.
    pub size_factor: f64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    /// Orthographic camera height above the substrate's top face, µm (paper: 16,500).
    pub height_above_substrate: f64,
    /// Field of view as a multiple of the substrate's extent (when no
    /// `field_of_view` is given).
    pub frame_margin: f64,
    /// Width of the view, µm: a microscope's fixed field, which does not grow
    /// with the array (a recalibrated pitch then changes what is in view).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub field_of_view: Option<f64>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RenderSpec {
    pub resolution_x: u32,
    pub resolution_y: u32,
    /// Samples per pixel of a render that is a result: `render`, `align`'s
    /// best at full size and its refinement, a dataset's images.
    pub samples: u32,
    /// Samples per pixel of the many renders a search or training makes
    /// (`align`, `train`, `sensitivity`, `serve-env`) where no `--samples`
    /// is given; absent: `samples`. Read in Rust only: those commands
    /// render from a copy of the scene at these samples, or name them in
    /// each job. The shipped scenes search at 16 and show at 64, where their
    /// fireflies are gone (the benchmarks diary (docs/notebook), "What a top view identifies").
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub search_samples: Option<u32>,
    pub seed: u64,
    pub max_bounces: u32,
    pub transmission_bounces: u32,
    /// Cycles' indirect light clamp (a firefly guard); absent: [`RenderSpec::CLAMP_INDIRECT`].
    #[serde(default = "RenderSpec::default_clamp")]
    pub clamp_indirect: f64,
    /// Used only where the Blender build has OpenImageDenoise.
    pub denoise: bool,
    /// The camera's read noise: standard deviation in 8-bit levels added to
    /// every render (see `twin::sensor`); 0 or absent: none.
    #[serde(default)]
    pub sensor_noise: f64,
    /// Cycles' compute device; absent: the CPU. CPU and GPU renders differ
    /// slightly, so runs record it.
    #[serde(default)]
    pub device: Device,
}

/// A Cycles compute device type, as Blender names it (`render.device`, `--device`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "UPPERCASE")]
pub enum Device {
    #[default]
    Cpu,
    Cuda,
    Optix,
    Hip,
    Oneapi,
    Metal,
}

impl Device {
    pub const ALL: [Device; 6] =
        [Device::Cpu, Device::Cuda, Device::Optix, Device::Hip, Device::Oneapi, Device::Metal];

    /// Blender's name of it (CPU, CUDA, OPTIX, HIP, ONEAPI, METAL).
    pub fn name(self) -> &'static str {
        match self {
            Device::Cpu => "CPU",
            Device::Cuda => "CUDA",
            Device::Optix => "OPTIX",
            Device::Hip => "HIP",
            Device::Oneapi => "ONEAPI",
            Device::Metal => "METAL",
        }
    }
}

impl std::fmt::Display for Device {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Device {
    type Err = String;

    /// Any case: cuda, CUDA, OptiX.
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL.into_iter().find(|d| d.name().eq_ignore_ascii_case(s)).ok_or_else(|| {
            let known: Vec<&str> = Self::ALL.iter().map(|d| d.name()).collect();
            format!("unknown render device {s:?}: one of {}", known.join(", "))
        })
    }
}

impl RenderSpec {
    /// The defaults of the optional keys live here, and only here: the worker
    /// is sent the effective scene ([`SceneSpec::write_effective`]).
    pub const CLAMP_INDIRECT: f64 = 5.0;

    fn default_clamp() -> f64 {
        Self::CLAMP_INDIRECT
    }

    /// The samples of a search's or a training's renders: `search_samples`, else `samples`.
    pub fn search_samples(&self) -> u32 {
        self.search_samples.unwrap_or(self.samples)
    }
}

/// One action dimension: component a ∈ [-1, 1] sets `target` to
/// min + (a + 1)/2 · (max − min).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ParamSpec {
    pub name: String,
    pub target: String,
    pub min: f64,
    pub max: f64,
    pub default: f64,
    #[serde(default)]
    pub unit: String,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneSpec {
    pub format: String,
    pub name: String,
    #[serde(default)]
    pub description: String,
    pub array: ArraySpec,
    pub substrate: SubstrateSpec,
    pub stage: StageSpec,
    pub camera: CameraSpec,
    pub render: RenderSpec,
    pub parameters: Vec<ParamSpec>,
    /// Parameters held at a known value (`--pin NAME=VALUE`: a datasheet's
    /// glass IOR), each at its `default`: outside the action schema, and
    /// part of every [`Physical`] the scene maps an action to (so every job
    /// sets them, and a best_params.json is complete).
    #[serde(default)]
    pub pinned: Vec<ParamSpec>,
}

/// A parameter held at a known value, as `NAME=VALUE` (`--pin glass_ior=1.47`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Pin {
    pub name: String,
    pub value: f64,
}

impl std::str::FromStr for Pin {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let (name, value) = s.split_once('=').ok_or_else(|| format!("{s:?}: expected NAME=VALUE"))?;
        let value: f64 =
            value.trim().parse().map_err(|_| format!("{s:?}: the value {value:?} is not a number"))?;
        Ok(Pin { name: name.trim().to_owned(), value })
    }
}

/// Physical parameter values by name.
pub type Physical = BTreeMap<String, f64>;

impl SceneSpec {
    /// Reads and checks a scene file.
    pub fn load(path: &Path) -> Result<Self, SceneError> {
        let err = |message: String| SceneError { path: path.to_owned(), message };
        let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
        let spec: SceneSpec = serde_json::from_str(&text).map_err(|e| err(e.to_string()))?;
        spec.validate().map_err(err)?;
        Ok(spec)
    }

    fn validate(&self) -> Result<(), String> {
        if self.format != SCENE_FORMAT {
            return Err(format!("format is '{}', expected '{SCENE_FORMAT}'", self.format));
        }
        let positive = [
            ("array.pitch_x", self.array.pitch_x),
            ("array.pitch_y", self.array.pitch_y),
            ("substrate.thickness", self.substrate.thickness),
            ("stage.size_factor", self.stage.size_factor),
            ("camera.height_above_substrate", self.camera.height_above_substrate),
            ("camera.frame_margin", self.camera.frame_margin),
        ];
        if let Some(fov) = self.camera.field_of_view {
            if !(fov.is_finite() && fov > 0.0) {
                return Err(format!("camera.field_of_view = {fov}: expected a positive number of µm"));
            }
        }
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{name} = {v}: expected a positive number"));
            }
        }
        if !(self.array.margin.is_finite()
            && self.array.margin >= 0.0
            && self.stage.gap.is_finite()
            && self.stage.gap >= 0.0)
        {
            return Err("array.margin and stage.gap must be finite and ≥ 0".into());
        }
        if self.array.columns == 0 || self.array.rows == 0 {
            return Err("the array needs at least one column and one row".into());
        }
        let r = &self.render;
        if r.resolution_x == 0 || r.resolution_y == 0 || r.samples == 0 || r.search_samples == Some(0) {
            return Err("render resolution, samples and search_samples must be positive".into());
        }
        if !(r.sensor_noise.is_finite() && (0.0..=64.0).contains(&r.sensor_noise)) {
            return Err(format!(
                "render.sensor_noise = {}: expected 8-bit levels in [0, 64]",
                r.sensor_noise
            ));
        }
        if self.parameters.is_empty() {
            return Err("the action schema (parameters) is empty".into());
        }
        let all: Vec<&ParamSpec> = self.parameters.iter().chain(&self.pinned).collect();
        for (i, p) in all.iter().enumerate() {
            if !(p.min.is_finite() && p.max.is_finite() && p.min < p.max) {
                return Err(format!("parameter '{}': min {} must be below max {}", p.name, p.min, p.max));
            }
            if !(p.min..=p.max).contains(&p.default) {
                return Err(format!(
                    "parameter '{}': default {} is outside [{}, {}]",
                    p.name, p.default, p.min, p.max
                ));
            }
            if all[..i].iter().any(|q| q.name == p.name) {
                return Err(format!("parameter '{}' is declared twice", p.name));
            }
        }
        Ok(())
    }

    /// Writes the scene with every default filled in, as the worker reads it
    /// (so that no default is written twice, in Rust and in Python).
    pub fn write_effective(&self, path: &Path) -> std::io::Result<()> {
        let json = serde_json::to_string_pretty(self).map_err(std::io::Error::other)?;
        tgv_metrology::io_util::write_atomically(path, |w| std::io::Write::write_all(w, json.as_bytes()))
    }

    /// Dimension of the action space.
    /// The width of the view in µm: the camera's fixed field, or the
    /// substrate's extent times the frame margin (as the scene builder frames it).
    pub fn field_of_view(&self) -> f64 {
        if let Some(fov) = self.camera.field_of_view {
            return fov;
        }
        let a = &self.array;
        let extent_x = (a.columns as f64 - 1.0) * a.pitch_x + 2.0 * a.margin;
        let extent_y = (a.rows as f64 - 1.0) * a.pitch_y + 2.0 * a.margin;
        let aspect = self.render.resolution_x as f64 / self.render.resolution_y as f64;
        self.camera.frame_margin * extent_x.max(extent_y * aspect)
    }

    pub fn action_dim(&self) -> usize {
        self.parameters.len()
    }

    /// Every parameter at its default, the pinned ones at their value.
    pub fn defaults(&self) -> Physical {
        self.parameters.iter().chain(&self.pinned).map(|p| (p.name.clone(), p.default)).collect()
    }

    /// Every free parameter at the middle of its range, the pinned ones at
    /// their value: the guess of one who has seen no image.
    pub fn middle(&self) -> Physical {
        let free = self.parameters.iter().map(|p| (p.name.clone(), 0.5 * (p.min + p.max)));
        free.chain(self.pinned.iter().map(|p| (p.name.clone(), p.default))).collect()
    }

    /// Takes parameter `name` out of the action schema and holds it at
    /// `value` (within its range; one parameter at least stays free).
    pub fn pin(&mut self, name: &str, value: f64) -> Result<(), ParamError> {
        if self.pinned.iter().any(|p| p.name == name) {
            return Err(ParamError::PinnedTwice { name: name.into() });
        }
        let mut one = Physical::new();
        one.insert(name.into(), value);
        self.check_physical(&one)?;
        if self.parameters.len() == 1 {
            return Err(ParamError::NoneFree { name: name.into() });
        }
        let i = self.parameters.iter().position(|p| p.name == name).expect("checked above");
        let mut p = self.parameters.remove(i);
        p.default = value;
        self.pinned.push(p);
        Ok(())
    }

    /// A copy with every pin held ([`Self::pin`]).
    pub fn pinning(&self, pins: &[Pin]) -> Result<SceneSpec, ParamError> {
        let mut spec = self.clone();
        for pin in pins {
            spec.pin(&pin.name, pin.value)?;
        }
        Ok(spec)
    }

    /// The pinned parameters' values by name.
    pub fn pinned_values(&self) -> Physical {
        self.pinned.iter().map(|p| (p.name.clone(), p.default)).collect()
    }

    /// Maps an action to physical values; components are clipped to [-1, 1]
    /// first (a Gaussian policy's samples fall outside), NaN is an error.
    pub fn physical_from_action(&self, action: &[f64]) -> Result<Physical, ParamError> {
        if action.len() != self.parameters.len() {
            return Err(ParamError::ActionLength { got: action.len(), expected: self.parameters.len() });
        }
        self.parameters
            .iter()
            .zip(action)
            .map(|(p, &a)| {
                if a.is_nan() {
                    return Err(ParamError::NaN { name: p.name.clone() });
                }
                let a = a.clamp(-1.0, 1.0);
                Ok((p.name.clone(), p.min + 0.5 * (a + 1.0) * (p.max - p.min)))
            })
            .chain(self.pinned.iter().map(|p| Ok((p.name.clone(), p.default))))
            .collect()
    }

    /// The action in [-1, 1]^n that maps to `physical` (the inverse map).
    pub fn action_from_physical(&self, physical: &Physical) -> Result<Vec<f64>, ParamError> {
        self.check_physical(physical)?;
        Ok(self
            .parameters
            .iter()
            .map(|p| {
                let v = physical.get(&p.name).copied().unwrap_or(p.default);
                2.0 * (v - p.min) / (p.max - p.min) - 1.0
            })
            .collect())
    }

    /// Each parameter as a fraction of its range, in [0, 1] (the unit the
    /// identifiability analysis, the refinement and the recovery errors use).
    pub fn fractions_from_physical(&self, physical: &Physical) -> Result<Vec<f64>, ParamError> {
        Ok(self.action_from_physical(physical)?.iter().map(|a| 0.5 * (a + 1.0)).collect())
    }

    /// The inverse of [`Self::fractions_from_physical`] (clipped to the ranges).
    pub fn physical_from_fractions(&self, fractions: &[f64]) -> Result<Physical, ParamError> {
        self.physical_from_action(&fractions.iter().map(|u| 2.0 * u - 1.0).collect::<Vec<_>>())
    }

    /// Checks names and ranges of physical values (a subset may be given;
    /// a pinned parameter only at its value).
    pub fn check_physical(&self, physical: &Physical) -> Result<(), ParamError> {
        for (name, &v) in physical {
            if let Some(p) = self.pinned.iter().find(|p| &p.name == name) {
                // Within rounding: a value read back from a JSON file.
                if (v - p.default).abs() > 1e-9 * (p.max - p.min) {
                    return Err(ParamError::Pinned { name: name.clone(), value: v, pinned: p.default });
                }
                continue;
            }
            let p = self.parameters.iter().find(|p| &p.name == name).ok_or_else(|| {
                let names: Vec<&str> = self.parameters.iter().map(|p| p.name.as_str()).collect();
                ParamError::Unknown { name: name.clone(), known: names.join(", ") }
            })?;
            if !(v.is_finite() && (p.min..=p.max).contains(&v)) {
                return Err(ParamError::OutOfRange { name: name.clone(), value: v, min: p.min, max: p.max });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec() -> SceneSpec {
        SceneSpec::load(&crate::default_scene()).unwrap()
    }

    #[test]
    fn default_scene_has_the_ten_paper_parameters() {
        let s = spec();
        assert_eq!(s.action_dim(), 10);
        assert_eq!((s.array.columns, s.array.rows), (8, 6));
        assert_eq!(s.camera.height_above_substrate, 16_500.0);
        // Shown at 64 samples (no fireflies), searched at 16.
        assert_eq!((s.render.samples, s.render.search_samples()), (64, 16));
    }

    #[test]
    fn action_map_is_linear_clipped_and_invertible() {
        let s = spec();
        let mut a = vec![0.25; 10];
        a[0] = -3.0;
        a[1] = 7.0;
        let phys = s.physical_from_action(&a).unwrap();
        assert_eq!(phys["world_strength"], s.parameters[0].min);
        assert_eq!(phys["sun_energy"], s.parameters[1].max);
        let p = &s.parameters[3];
        assert!((phys[&p.name] - (p.min + 0.625 * (p.max - p.min))).abs() < 1e-12);
        let back = s.action_from_physical(&phys).unwrap();
        assert!((back[3] - 0.25).abs() < 1e-12 && back[0] == -1.0 && back[1] == 1.0);
        assert!(s.physical_from_action(&[0.0; 9]).is_err());
        assert!(s.physical_from_action(&[f64::NAN; 10]).is_err());
    }

    #[test]
    fn a_pin_leaves_the_schema_but_stays_in_every_physical() {
        let mut s = spec();
        s.pin("glass_ior", 1.47).unwrap();
        assert_eq!((s.action_dim(), s.pinned_values()["glass_ior"]), (9, 1.47));
        let phys = s.physical_from_action(&[0.0; 9]).unwrap();
        assert_eq!((phys.len(), phys["glass_ior"]), (10, 1.47));
        assert_eq!(s.defaults()["glass_ior"], 1.47);
        // The inverse map ignores the pin; a value other than the pin is refused.
        let back = s.action_from_physical(&phys).unwrap();
        assert!(back.len() == 9 && back.iter().all(|a| a.abs() < 1e-12), "{back:?}");
        let mut other = phys.clone();
        other.insert("glass_ior".into(), 1.5);
        assert!(matches!(s.check_physical(&other), Err(ParamError::Pinned { .. })));
        assert!(matches!(s.pin("glass_ior", 1.47), Err(ParamError::PinnedTwice { .. })));
        assert!(matches!(s.pin("sun_angle", 90.0), Err(ParamError::OutOfRange { .. })));
        // Written and read back, the scene keeps its pin; all pinned is refused.
        let dir = tempfile::tempdir().unwrap();
        s.write_effective(&dir.path().join("p.json")).unwrap();
        assert_eq!(SceneSpec::load(&dir.path().join("p.json")).unwrap().pinned_values(), s.pinned_values());
        let names: Vec<String> = s.parameters.iter().map(|p| p.name.clone()).collect();
        for name in &names[..8] {
            s.pin(name, s.defaults()[name]).unwrap();
        }
        assert!(matches!(s.pin(&names[8], s.defaults()[&names[8]]), Err(ParamError::NoneFree { .. })));
        assert!("glass_ior".parse::<Pin>().is_err() && "glass_ior=x".parse::<Pin>().is_err());
        assert_eq!("glass_ior = 1.47".parse::<Pin>().unwrap(), Pin { name: "glass_ior".into(), value: 1.47 });
    }

    #[test]
    fn physical_values_are_checked_by_name_and_range() {
        let s = spec();
        let mut p = Physical::new();
        p.insert("glass_ior".into(), 3.0);
        assert!(matches!(s.check_physical(&p), Err(ParamError::OutOfRange { .. })));
        p.clear();
        p.insert("glass_iorr".into(), 1.5);
        assert!(s.check_physical(&p).unwrap_err().to_string().contains("unknown parameter"));
    }
}
