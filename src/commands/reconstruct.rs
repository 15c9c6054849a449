//! `tgv-twin reconstruct`: a cloud file in; meshes, `report.json` and the
//! profile figure out. Nothing is written unless reconstruction succeeds.

use std::fmt;
use std::path::Path;

use anyhow::{Context, Result};
use serde::Serialize;

use super::array::{reconstruct_array, ArrayReport};
use super::via::{write_via, ReconstructReport, ReconstructRequest, Units};
use crate::geometry::{read_cloud_with_normals, Cloud};
use crate::reconstruct::{self, ReconstructOptions};

/// What `reconstruct` measured: one via, or every via of an array.
// One per command: an array's report unboxed costs nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Serialize)]
#[serde(untagged)]
pub enum Reconstructed {
    Via(Box<ReconstructReport>),
    Array(ArrayReport),
}

impl fmt::Display for Reconstructed {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Reconstructed::Via(r) => r.fmt(f),
            Reconstructed::Array(a) => a.fmt(f),
        }
    }
}

/// `tgv-twin reconstruct`: the cloud in its unit; one via, or each via of
/// an array when it holds several (unless `single`); every output written
/// into `out` at once.
pub fn reconstruct(req: &ReconstructRequest) -> Result<Reconstructed> {
    let is_e57 = req.input.extension().is_some_and(|e| e.eq_ignore_ascii_case("e57"));
    anyhow::ensure!(
        !is_e57 || req.units == Units::Um,
        "{}: E57 stores metres by its standard, and the points are read in µm from them: --units {} does not apply",
        req.input.display(),
        req.units.name()
    );
    let Cloud { mut points, normals } = read_cloud_with_normals(&req.input)?;
    let scale = req.units.to_um();
    if scale != 1.0 {
        points.iter_mut().flatten().for_each(|c| *c *= scale);
    }
    let vias = if req.single { Vec::new() } else { reconstruct::array::find_vias(&points) };
    write_all_or_nothing(&req.out, |staging| {
        if vias.len() > 1 {
            reconstruct_array(&points, normals.as_deref(), &vias, req, staging).map(Reconstructed::Array)
        } else {
            let cloud = CloudInput {
                points: &points,
                normals: normals.as_deref(),
                path: &req.input,
                units: req.units,
            };
            reconstruct_points(&cloud, staging, &req.out, &req.options)
                .map(|r| Reconstructed::Via(Box::new(r)))
        }
    })
}

/// Reads `input` (µm) as one via, reconstructs, writes everything into `out`.
pub fn reconstruct_file(input: &Path, out: &Path, opts: &ReconstructOptions) -> Result<ReconstructReport> {
    let Cloud { points, normals } = read_cloud_with_normals(input)?;
    let cloud = CloudInput { points: &points, normals: normals.as_deref(), path: input, units: Units::Um };
    write_all_or_nothing(out, |staging| reconstruct_points(&cloud, staging, out, opts))
}

/// A cloud read for one via: its points (µm), normals where the file had
/// them, and where it came from.
struct CloudInput<'a> {
    points: &'a [[f64; 3]],
    normals: Option<&'a [[f64; 3]]>,
    path: &'a Path,
    units: Units,
}

/// Runs `write` on a fresh staging folder beside `out`, then puts it in
/// `out`'s place: a failure (a full disk, a refused cloud) leaves `out` as it
/// was and no half-written set of files.
pub(super) fn write_all_or_nothing<T>(out: &Path, write: impl FnOnce(&Path) -> Result<T>) -> Result<T> {
    let name = out.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "out".into());
    let sibling = |tag: &str| out.with_file_name(format!(".{name}.{tag}-{}", std::process::id()));
    let (staging, old) = (sibling("part"), sibling("old"));
    let _ = std::fs::remove_dir_all(&staging);
    std::fs::create_dir_all(&staging).with_context(|| format!("creating {}", staging.display()))?;
    let result = write(&staging).and_then(|value| {
        if out.exists() {
            std::fs::rename(out, &old).with_context(|| format!("moving the old {} aside", out.display()))?;
        }
        std::fs::rename(&staging, out).with_context(|| format!("moving the results to {}", out.display()))?;
        let _ = std::fs::remove_dir_all(&old);
        Ok(value)
    });
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&staging);
    }
    result
}

/// Reconstructs `points` (µm) and writes the set of outputs into `dir`,
/// naming them as they will be in `out`.
fn reconstruct_points(
    cloud: &CloudInput,
    dir: &Path,
    out: &Path,
    opts: &ReconstructOptions,
) -> Result<ReconstructReport> {
    let r = reconstruct::reconstruct_with_normals(cloud.points, cloud.normals, opts)
        .with_context(|| format!("{}: reconstruction failed", cloud.path.display()))?;
    write_via(&r, cloud.path, cloud.units, dir, out, opts)
}
