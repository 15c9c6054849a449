"""tgv_twin: metrology of through-glass vias from point clouds, on numpy arrays (µm)."""

from os import PathLike
from typing import Any, Optional, TypedDict

import numpy as np
import numpy.typing as npt

__version__: str

class RefusedError(ValueError):
    """A cloud the metrology refuses to measure; the message says why."""

class MeasurementWarning(UserWarning):
    """What a reader must know before trusting the CDs (a gap interpolated over, say)."""

class CriticalDimensions(TypedDict):
    d_top: float
    d_waist: float
    d_bottom: float
    height: float
    z_waist: float
    waist_ratio: float
    volume: float

Mesh = tuple[npt.NDArray[np.float64], npt.NDArray[np.uint32]]

class Reconstruction:
    """One via measured: Model 2's CDs, their U (k = 2) and its budget, coverage, warnings, meshes."""

    @property
    def cds(self) -> CriticalDimensions: ...
    @property
    def uncertainty(self) -> Optional[CriticalDimensions]:
        """U (k = 2) of each CD; None when bootstrap=0."""
    @property
    def budget(self) -> list[dict[str, Any]]:
        """The GUM terms U is built from: name, kind, u (per CD), how."""
    @property
    def coverage(self) -> dict[str, Any]: ...
    @property
    def warnings(self) -> list[str]: ...
    @property
    def axis(self) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """(origin, unit direction) of the via's axis, in the cloud's frame."""
    @property
    def parametric(self) -> dict[str, float]:
        """The fitted NURBS template's parameters."""
    @property
    def model2(self) -> Mesh:
        """Vertices (V, 3) and triangles (F, 3), in the via's frame."""
    @property
    def model1(self) -> Optional[Mesh]: ...
    def save(self, folder: str | PathLike[str]) -> list[str]:
        """Writes model2.obj/.ply/.stl, model1.ply and parametric.step into folder."""

def reconstruct(
    points: npt.ArrayLike,
    *,
    skip_model1: bool = False,
    bootstrap: int = 40,
    around: int = 64,
    segments: int = 45,
    neighbours: int = 48,
) -> Reconstruction:
    """Measures one via from an (N, 3) float64 array in µm, as `tgv-twin reconstruct` does."""

def reconstruct_array(
    points: npt.ArrayLike, *, skip_model1: bool = True, bootstrap: int = 0
) -> list[Reconstruction]:
    """Measures every via of an array cloud, one Reconstruction each."""

def synth(
    *,
    seed: int = 0,
    noise_sigma: float = 0.0,
    outlier_fraction: float = 0.0,
    tilt_deg: float = 0.0,
    d_top: Optional[float] = None,
    d_waist: Optional[float] = None,
    d_bottom: Optional[float] = None,
    height: Optional[float] = None,
) -> npt.NDArray[np.float64]:
    """The paper's synthetic cloud of the template (339,892 points), (N, 3) in µm."""

def read_cloud(path: str | PathLike[str]) -> npt.NDArray[np.float64]:
    """The points of a cloud file (XYZ, PLY, PCD, LAS, E57, ...), (N, 3) in µm."""
