//! `tgv_twin` for Python: the metrology crate on numpy arrays. Points are
//! (N, 3) float64 arrays in µm; results are typed objects whose meshes are
//! numpy arrays; nothing is written unless asked (`Reconstruction.save`).
//! The GIL is released while a cloud is measured, warnings become Python
//! warnings, and a refused cloud raises `tgv_twin.RefusedError` with the
//! CLI's message.

use std::path::PathBuf;

use numpy::{PyArray1, PyArray2, PyReadonlyArray2, ToPyArray};
use pyo3::create_exception;
use pyo3::exceptions::{PyOSError, PyUserWarning, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

use tgv_metrology::geometry::{read_cloud, synthesize, SynthOptions, TgvParams, TgvProfile};
use tgv_metrology::mesh::Mesh;
use tgv_metrology::reconstruct::{self as metrology, ReconstructOptions};

create_exception!(
    tgv_twin,
    RefusedError,
    PyValueError,
    "A cloud the metrology refuses to measure, with the reason."
);
create_exception!(
    tgv_twin,
    MeasurementWarning,
    PyUserWarning,
    "What a reader must know before trusting the CDs."
);

/// A JSON value as the Python object `json.loads` would give.
fn to_python(py: Python<'_>, value: &serde_json::Value) -> PyResult<PyObject> {
    use serde_json::Value;
    Ok(match value {
        Value::Null => py.None(),
        Value::Bool(b) => b.into_pyobject(py)?.to_owned().into_any().unbind(),
        Value::Number(n) => match n.as_i64() {
            Some(i) => i.into_pyobject(py)?.into_any().unbind(),
            None => n.as_f64().unwrap_or(f64::NAN).into_pyobject(py)?.into_any().unbind(),
        },
        Value::String(s) => s.into_pyobject(py)?.into_any().unbind(),
        Value::Array(items) => {
            let list = PyList::empty(py);
            for item in items {
                list.append(to_python(py, item)?)?;
            }
            list.into_any().unbind()
        }
        Value::Object(map) => {
            let dict = PyDict::new(py);
            for (k, v) in map {
                dict.set_item(k, to_python(py, v)?)?;
            }
            dict.into_any().unbind()
        }
    })
}

fn json_of(value: &impl serde::Serialize) -> serde_json::Value {
    serde_json::to_value(value).expect("the metrology's results serialise")
}

/// A mesh for Python: vertices (V, 3) and triangles (F, 3).
type MeshArrays<'py> = (Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<u32>>);

/// Vertices (V, 3) and triangles (F, 3) of a mesh.
fn mesh_arrays<'py>(py: Python<'py>, mesh: &Mesh) -> PyResult<MeshArrays<'py>> {
    let vertices: Vec<Vec<f64>> = mesh.vertices.iter().map(|v| v.to_vec()).collect();
    let faces: Vec<Vec<u32>> = mesh.triangles().map(|t| t.to_vec()).collect();
    let empty = |n: usize| if n == 0 { Some(numpy::ndarray::Array2::<u32>::zeros((0, 3))) } else { None };
    let faces = match empty(faces.len()) {
        Some(none) => none.to_pyarray(py),
        None => PyArray2::from_vec2(py, &faces)?,
    };
    Ok((PyArray2::from_vec2(py, &vertices)?, faces))
}

/// (N, 3) points in µm from any array-like (converted to float64 as
/// `numpy.asarray` does), checked.
fn points_of(points: &Bound<'_, PyAny>) -> PyResult<Vec<[f64; 3]>> {
    let numpy = points.py().import("numpy")?;
    let array = numpy.call_method1("asarray", (points, "float64"))?;
    let array: PyReadonlyArray2<'_, f64> = array.extract().map_err(|_| {
        PyValueError::new_err("points must be an (N, 3) array of x, y, z in µm; got another shape")
    })?;
    let view = array.as_array();
    if view.ncols() != 3 {
        return Err(PyValueError::new_err(format!(
            "points must be an (N, 3) array of x, y, z in µm; got shape {:?}",
            view.shape()
        )));
    }
    Ok(view.rows().into_iter().map(|r| [r[0], r[1], r[2]]).collect())
}

/// One via measured: Model 2's critical dimensions with their expanded
/// uncertainty U (k = 2) and its budget, the coverage, the warnings, and
/// the meshes (in the via's frame: z along the axis from its origin).
#[pyclass(module = "tgv_twin", frozen)]
struct Reconstruction {
    inner: metrology::Reconstruction,
}

#[pymethods]
impl Reconstruction {
    /// Model 2's CDs: d_top, d_waist, d_bottom, height, z_waist (µm), waist_ratio, volume (µm³).
    #[getter]
    fn cds(&self, py: Python<'_>) -> PyResult<PyObject> {
        to_python(py, &json_of(&self.inner.model2_cds))
    }

    /// U (k = 2) of each CD, as `cds` names them; None when no bootstrap was run.
    #[getter]
    fn uncertainty(&self, py: Python<'_>) -> PyResult<PyObject> {
        match &self.inner.uncertainty {
            Some(u) => to_python(py, &json_of(&u.expanded)),
            None => Ok(py.None()),
        }
    }

    /// The terms U is built from (GUM): name, kind, the standard uncertainty of each CD, and how.
    #[getter]
    fn budget(&self, py: Python<'_>) -> PyResult<PyObject> {
        match &self.inner.uncertainty {
            Some(u) => to_python(py, &json_of(&u.budget)),
            None => Ok(PyList::empty(py).into_any().unbind()),
        }
    }

    /// Where the data are: the share of the height with points, the largest gaps.
    #[getter]
    fn coverage(&self, py: Python<'_>) -> PyResult<PyObject> {
        to_python(py, &json_of(&self.inner.coverage))
    }

    /// What a reader must know before trusting the CDs (also issued as MeasurementWarning).
    #[getter]
    fn warnings(&self) -> Vec<String> {
        self.inner.flags.clone()
    }

    /// The via's axis: origin and unit direction in the cloud's frame (µm).
    #[getter]
    fn axis<'py>(&self, py: Python<'py>) -> (Bound<'py, PyArray1<f64>>, Bound<'py, PyArray1<f64>>) {
        let f = &self.inner.frame;
        (f.origin.to_vec().to_pyarray(py), f.axis.to_vec().to_pyarray(py))
    }

    /// The parametric NURBS template fitted: d_top, d_waist, d_bottom, height, waist_ratio, w_lower, w_upper.
    #[getter]
    fn parametric(&self, py: Python<'_>) -> PyResult<PyObject> {
        to_python(py, &json_of(&self.inner.parametric))
    }

    /// Model 2 (64 × 45 by default): vertices (V, 3) float64 and triangles (F, 3) uint32.
    #[getter]
    fn model2<'py>(&self, py: Python<'py>) -> PyResult<MeshArrays<'py>> {
        mesh_arrays(py, &self.inner.model2.mesh)
    }

    /// Model 1 (Poisson) as Model 2, or None where it was skipped or left out.
    #[getter]
    fn model1<'py>(&self, py: Python<'py>) -> PyResult<Option<MeshArrays<'py>>> {
        self.inner.model1.as_ref().map(|(m, _)| mesh_arrays(py, &m.mesh)).transpose()
    }

    /// Writes model2.obj, model2.ply, model2.stl, model1.ply (where built)
    /// and parametric.step into `folder` (made); returns the paths written.
    fn save(&self, py: Python<'_>, folder: PathBuf) -> PyResult<Vec<PathBuf>> {
        let r = &self.inner;
        py.allow_threads(|| -> std::io::Result<Vec<PathBuf>> {
            std::fs::create_dir_all(&folder)?;
            let mut written = Vec::new();
            for name in ["model2.obj", "model2.ply", "model2.stl"] {
                r.model2.mesh.write(&folder.join(name))?;
                written.push(folder.join(name));
            }
            if let Some((m1, _)) = &r.model1 {
                m1.mesh.write(&folder.join("model1.ply"))?;
                written.push(folder.join("model1.ply"));
            }
            if let Ok(profile) = TgvProfile::new(r.parametric) {
                let step = folder.join("parametric.step");
                tgv_metrology::geometry::write_step(&profile, &step, "parametric_fit")?;
                written.push(step);
            }
            Ok(written)
        })
        .map_err(|e| PyOSError::new_err(format!("{}: {e}", folder.display())))
    }

    fn __repr__(&self) -> String {
        let c = &self.inner.model2_cds;
        format!(
            "Reconstruction(d_top={:.3}, d_waist={:.3}, d_bottom={:.3}, height={:.3}, volume={:.1}, warnings={})",
            c.d_top,
            c.d_waist,
            c.d_bottom,
            c.height,
            c.volume,
            self.inner.flags.len()
        )
    }
}

/// Each warning of a result as a Python MeasurementWarning.
fn warn_all(py: Python<'_>, flags: &[String]) -> PyResult<()> {
    let category = py.get_type::<MeasurementWarning>();
    for flag in flags {
        PyErr::warn(py, &category, &std::ffi::CString::new(flag.as_str()).unwrap_or_default(), 1)?;
    }
    Ok(())
}

fn options(
    skip_model1: bool,
    bootstrap: usize,
    around: usize,
    segments: usize,
    neighbours: usize,
) -> ReconstructOptions {
    let mut opts = ReconstructOptions { skip_model1, bootstrap, ..Default::default() };
    opts.model2.around = around;
    opts.model2.segments = segments;
    opts.model2.neighbours = neighbours;
    opts
}

/// Measures one via from `points`, an (N, 3) array in µm, as `tgv-twin
/// reconstruct` does: the axis, the Z-lock, Model 2 (`around` × `segments`
/// by KNN over `neighbours` points), Model 1 unless skipped, the CDs and
/// their U from `bootstrap` replicates (0: none).
#[pyfunction]
#[pyo3(signature = (points, *, skip_model1 = false, bootstrap = metrology::DEFAULT_BOOTSTRAP, around = 64, segments = 45, neighbours = 48))]
fn reconstruct(
    py: Python<'_>,
    points: &Bound<'_, PyAny>,
    skip_model1: bool,
    bootstrap: usize,
    around: usize,
    segments: usize,
    neighbours: usize,
) -> PyResult<Reconstruction> {
    let points = points_of(points)?;
    let opts = options(skip_model1, bootstrap, around, segments, neighbours);
    let inner = py
        .allow_threads(|| metrology::reconstruct(&points, &opts))
        .map_err(|e| RefusedError::new_err(format!("reconstruction failed: {e}")))?;
    warn_all(py, &inner.flags)?;
    Ok(Reconstruction { inner })
}

/// Measures every via of an array: the vias are found by their cells, and
/// each is reconstructed alone. Returns one Reconstruction per via, in the
/// order found; a via that cannot be measured raises RefusedError naming it.
#[pyfunction]
#[pyo3(signature = (points, *, skip_model1 = true, bootstrap = 0))]
fn reconstruct_array(
    py: Python<'_>,
    points: &Bound<'_, PyAny>,
    skip_model1: bool,
    bootstrap: usize,
) -> PyResult<Vec<Reconstruction>> {
    let points = points_of(points)?;
    let opts = options(skip_model1, bootstrap, 64, 45, 48);
    let results = py.allow_threads(|| {
        let vias = metrology::array::find_vias(&points);
        vias.iter()
            .enumerate()
            .map(|(k, ids)| {
                let via: Vec<[f64; 3]> = ids.iter().map(|&i| points[i as usize]).collect();
                metrology::reconstruct(&via, &opts).map_err(|e| format!("via {k}: {e}"))
            })
            .collect::<Result<Vec<_>, String>>()
    });
    let results = results.map_err(|e| RefusedError::new_err(format!("reconstruction failed: {e}")))?;
    for r in &results {
        warn_all(py, &r.flags)?;
    }
    Ok(results.into_iter().map(|inner| Reconstruction { inner }).collect())
}

/// The paper's synthetic cloud of the template (339,892 points by default), an (N, 3) array in µm.
#[pyfunction]
#[pyo3(signature = (*, seed = 0, noise_sigma = 0.0, outlier_fraction = 0.0, tilt_deg = 0.0, d_top = None, d_waist = None, d_bottom = None, height = None))]
#[allow(clippy::too_many_arguments)]
fn synth<'py>(
    py: Python<'py>,
    seed: u64,
    noise_sigma: f64,
    outlier_fraction: f64,
    tilt_deg: f64,
    d_top: Option<f64>,
    d_waist: Option<f64>,
    d_bottom: Option<f64>,
    height: Option<f64>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let paper = TgvParams::default();
    let params = TgvParams {
        d_top: d_top.unwrap_or(paper.d_top),
        d_waist: d_waist.unwrap_or(paper.d_waist),
        d_bottom: d_bottom.unwrap_or(paper.d_bottom),
        height: height.unwrap_or(paper.height),
        ..paper
    };
    let opts = SynthOptions { seed, noise_sigma, outlier_fraction, tilt_deg, ..Default::default() };
    let cloud = py
        .allow_threads(|| {
            let profile = TgvProfile::new(params)?;
            synthesize(&profile, &opts)
        })
        .map_err(|e| PyValueError::new_err(e.to_string()))?;
    points_array(py, &cloud.points)
}

/// The points of a cloud file (every format `tgv-twin reconstruct` reads), an (N, 3) array.
#[pyfunction]
fn read_cloud_file<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let points = py
        .allow_threads(|| read_cloud(&path))
        .map_err(|e| PyValueError::new_err(format!("{}: {e}", path.display())))?;
    points_array(py, &points)
}

fn points_array<'py>(py: Python<'py>, points: &[[f64; 3]]) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let flat: Vec<f64> = points.iter().flatten().copied().collect();
    Ok(numpy::ndarray::Array2::from_shape_vec((points.len(), 3), flat)
        .expect("three coordinates per point")
        .to_pyarray(py))
}

// The metrology's allocator, as in the binaries: the module's own blocks in huge pages.
#[global_allocator]
static ALLOCATOR: tgv_metrology::alloc::HugePages = tgv_metrology::alloc::HugePages;

#[pymodule]
fn tgv_twin(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(reconstruct, m)?)?;
    m.add_function(wrap_pyfunction!(reconstruct_array, m)?)?;
    m.add_function(wrap_pyfunction!(synth, m)?)?;
    m.add("read_cloud", wrap_pyfunction!(read_cloud_file, m)?)?;
    m.add_class::<Reconstruction>()?;
    m.add("RefusedError", m.py().get_type::<RefusedError>())?;
    m.add("MeasurementWarning", m.py().get_type::<MeasurementWarning>())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
