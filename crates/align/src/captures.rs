//! Capture sets: several micrographs of one substrate's optics under known
//! differences (another pitch or field, a light set otherwise), aligned
//! together. The optics and materials are shared by every capture; each
//! capture has its own scene and mesh, and may hold some parameters at values
//! the microscope set (`set`). One top view does not determine the optics
//! (BENCHMARKS, "Alignment and parameter recovery"); a second view where the
//! stage shows around the array carries what the first lacks.
//!
//! The file (`captures.json`, paths relative to it):
//!
//! ```json
//! { "format": "tgv-twin-captures/1",
//!   "captures": [
//!     { "name": "array", "micrograph": "array.png", "scene": "calibrated.json" },
//!     { "name": "edge", "micrograph": "edge.png", "scene": "edge.json", "mesh": "via.obj",
//!       "set": { "sun_angle": 30.0 }, "field_of_view_um": 1260,
//!       "truth": "truth.json" } ] }
//! ```
//!
//! `truth` (the parameters a synthetic micrograph was rendered from) or
//! `second_exposure` (another image of the same field) give `validate` its
//! noise floor. A single micrograph is the set of one capture.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use tgv_render::{load_rgb, Physical, SceneSpec};

/// The `format` a capture set file declares.
pub const FORMAT: &str = "tgv-twin-captures/1";
/// Largest relative difference between a capture's stated field of view and
/// its scene's, or between the micrograph's and the render's aspect ratios.
const FIELD_TOLERANCE: f64 = 0.02;

/// What an alignment is measured to predict in worlds it was not aligned in
/// (another pitch, another via), so that a report can say what to expect:
/// KL(truth ‖ aligned) over the noise floor, the range of the medians over
/// the held-out worlds and the worst, by `tgv-bench --only predict`
/// (BENCHMARKS, "Prediction in worlds not aligned in": 5 targets, 1,000
/// renders at 128 × 96 and 16 spp, the worlds each search was not aligned in,
/// 2026-12-24).
#[derive(Debug, Clone, Copy)]
pub struct MeasuredPrediction {
    pub median_low: f64,
    pub median_high: f64,
    pub worst: f64,
}

impl MeasuredPrediction {
    /// Aligned to one micrograph.
    pub const ONE_VIEW: Self = Self { median_low: 5.5, median_high: 22.2, worst: 53.9 };
    /// Aligned to two (the array, and a view where the stage shows).
    pub const TWO_VIEWS: Self = Self { median_low: 10.7, median_high: 20.8, worst: 50.6 };

    /// The line a report prints.
    pub fn line(&self) -> String {
        format!(
            "in worlds it was not aligned in (another pitch or via), such an alignment renders {:.0}–{:.0} × the \
             noise floor's KL (medians; worst {:.0} ×; tgv-bench --only predict): `tgv-twin validate` measures yours",
            self.median_low, self.median_high, self.worst
        )
    }
}

/// A capture set that cannot be used, with the file and what is wrong.
#[derive(Debug, thiserror::Error)]
#[error("{}: {problem}", file.display())]
pub struct CaptureError {
    pub file: PathBuf,
    pub problem: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CaptureFile {
    format: String,
    captures: Vec<Entry>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Entry {
    name: Option<String>,
    micrograph: PathBuf,
    scene: PathBuf,
    mesh: Option<PathBuf>,
    #[serde(default)]
    set: Physical,
    field_of_view_um: Option<f64>,
    truth: Option<PathBuf>,
    second_exposure: Option<PathBuf>,
}

/// One capture, checked: its files exist and agree with each other.
#[derive(Debug, Clone)]
pub struct Capture {
    pub name: String,
    pub micrograph: PathBuf,
    pub scene: PathBuf,
    /// The via mesh (default: the paper's via).
    pub mesh: Option<PathBuf>,
    /// Parameters the microscope held at known values in this capture.
    pub set: Physical,
    /// The parameters a synthetic micrograph was rendered from (those not
    /// given at the scene's defaults).
    pub truth: Option<Physical>,
    /// Another image of the same field and exposure (a real micrograph's floor).
    pub second_exposure: Option<PathBuf>,
}

impl Capture {
    /// Its name as a folder's: anything but letters, digits, `-` and `_` as `_`.
    pub fn folder(&self) -> String {
        let keep = |c: char| c.is_ascii_alphanumeric() || c == '-' || c == '_';
        self.name.chars().map(|c| if keep(c) { c } else { '_' }).collect()
    }
}

/// A checked capture set.
#[derive(Debug, Clone)]
pub struct CaptureSet {
    pub file: PathBuf,
    pub captures: Vec<Capture>,
    /// The parameters every capture shares, as the first capture's scene declares them.
    pub spec: SceneSpec,
}

impl CaptureSet {
    /// Reads and checks `file`: every file named exists and reads, every
    /// scene declares the same parameters, every `set` names one of them
    /// within its scene's range, and each micrograph has its scene's aspect
    /// ratio (and stated field of view).
    pub fn load(file: &Path) -> Result<Self, CaptureError> {
        let fail = |problem: String| CaptureError { file: file.to_owned(), problem };
        let text = std::fs::read_to_string(file).map_err(|e| fail(format!("cannot read it: {e}")))?;
        let parsed: CaptureFile =
            serde_json::from_str(&text).map_err(|e| fail(format!("not a capture set: {e}")))?;
        if parsed.format != FORMAT {
            return Err(fail(format!("format {:?}, expected {FORMAT:?}", parsed.format)));
        }
        if parsed.captures.is_empty() {
            return Err(fail("no captures: give at least one".into()));
        }
        let base = file.parent().unwrap_or(Path::new("."));
        let mut captures = Vec::new();
        let mut first: Option<SceneSpec> = None;
        for (k, entry) in parsed.captures.into_iter().enumerate() {
            let name = entry.name.clone().unwrap_or_else(|| format!("capture{k}"));
            let (capture, spec) = check_entry(base, name.clone(), entry)
                .map_err(|problem| fail(format!("capture {name:?}: {problem}")))?;
            if captures.iter().any(|c: &Capture| c.name == capture.name) {
                return Err(fail(format!("two captures are named {:?}", capture.name)));
            }
            match &first {
                None => first = Some(spec),
                Some(shared) => {
                    let names = |s: &SceneSpec| -> BTreeSet<String> {
                        s.parameters.iter().chain(&s.pinned).map(|p| p.name.clone()).collect()
                    };
                    if names(shared) != names(&spec) {
                        return Err(fail(format!(
                            "capture {name:?}: its scene {} declares other parameters than the first capture's; \
                             the optics are shared, so every scene declares the same",
                            capture.scene.display()
                        )));
                    }
                }
            }
            captures.push(capture);
        }
        Ok(Self { file: file.to_owned(), captures, spec: first.expect("one capture at least") })
    }
}

/// One entry's files resolved against `base` and checked; its scene.
fn check_entry(base: &Path, name: String, e: Entry) -> Result<(Capture, SceneSpec), String> {
    let at = |p: &Path| if p.is_absolute() { p.to_owned() } else { base.join(p) };
    let existing = |p: &Path, what: &str| {
        let path = at(p);
        match path.is_file() {
            true => Ok(path),
            false => Err(format!("its {what} {} does not exist", path.display())),
        }
    };
    let micrograph = existing(&e.micrograph, "micrograph")?;
    let scene = existing(&e.scene, "scene")?;
    let mesh = e.mesh.as_deref().map(|m| existing(m, "mesh")).transpose()?;
    let second_exposure = e.second_exposure.as_deref().map(|s| existing(s, "second exposure")).transpose()?;
    let spec = SceneSpec::load(&scene).map_err(|err| err.to_string())?;
    let image = load_rgb(&micrograph).map_err(|err| err.to_string())?;
    check_field(&spec, (image.width(), image.height()), e.field_of_view_um, &micrograph)?;
    if let Some(second) = &second_exposure {
        let other = load_rgb(second).map_err(|err| err.to_string())?;
        if (other.width(), other.height()) != (image.width(), image.height()) {
            return Err(format!(
                "its second exposure {} is {}×{} pixels, the micrograph {}×{}",
                second.display(),
                other.width(),
                other.height(),
                image.width(),
                image.height()
            ));
        }
    }
    spec.check_physical(&e.set).map_err(|err| format!("its `set`: {err}"))?;
    let truth = match &e.truth {
        Some(t) => Some(read_truth(&existing(t, "truth")?, &spec)?),
        None => None,
    };
    Ok((Capture { name, micrograph, scene, mesh, set: e.set, truth, second_exposure }, spec))
}

/// The micrograph shows what the scene's camera sees: the same aspect ratio
/// as its renders and, where stated, the same field of view.
fn check_field(
    spec: &SceneSpec,
    image: (u32, u32),
    stated: Option<f64>,
    micrograph: &Path,
) -> Result<(), String> {
    let (rx, ry) = (spec.render.resolution_x, spec.render.resolution_y);
    let aspect = |(w, h): (u32, u32)| w as f64 / h as f64;
    if (aspect(image) / aspect((rx, ry)) - 1.0).abs() > FIELD_TOLERANCE {
        return Err(format!(
            "the micrograph {} is {}×{} pixels, its scene renders {rx}×{ry}: they disagree in field of view \
             (crop the micrograph to the scene's field)",
            micrograph.display(),
            image.0,
            image.1
        ));
    }
    let field = spec.field_of_view();
    if let Some(fov) = stated {
        if !(fov > 0.0 && (fov / field - 1.0).abs() <= FIELD_TOLERANCE) {
            return Err(format!(
                "its field_of_view_um is {fov} µm, its scene's camera sees {field} µm: they disagree in field of view"
            ));
        }
    }
    Ok(())
}

/// A parameters file of the truth, checked against the capture's scene.
fn read_truth(path: &Path, spec: &SceneSpec) -> Result<Physical, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("its truth {}: {e}", path.display()))?;
    let truth: Physical = serde_json::from_str(&text)
        .map_err(|e| format!("its truth {}: not a parameters file: {e}", path.display()))?;
    spec.check_physical(&truth).map_err(|e| format!("its truth {}: {e}", path.display()))?;
    // A subset: the rest at the scene's defaults, as `render --params` takes it.
    let mut full = spec.defaults();
    full.extend(truth);
    Ok(full)
}
