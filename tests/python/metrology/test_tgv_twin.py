"""tgv_twin for Python: the metrology on numpy arrays (run by scripts/test in .venv-py)."""

import sys
import threading
import time
import warnings

import numpy as np
import pytest

import tgv_twin

# The paper's template, as `tgv-twin template` prints it.
PAPER = {"d_top": 44.57, "d_waist": 25.22, "d_bottom": 45.49, "height": 460.0}


@pytest.fixture(scope="module")
def cloud():
    return tgv_twin.synth()


def test_the_papers_cloud_is_measured_to_its_template(cloud):
    assert cloud.shape == (339_892, 3) and cloud.dtype == np.float64
    r = tgv_twin.reconstruct(cloud, skip_model1=True, bootstrap=0)
    for name, value in PAPER.items():
        assert abs(r.cds[name] - value) < 0.01, (name, r.cds[name])
    assert abs(r.cds["volume"] - 440_563.0) / 440_563.0 < 1e-4
    vertices, faces = r.model2
    assert vertices.shape == (2946, 3) and faces.shape[1] == 3 and faces.dtype == np.uint32
    assert faces.max() < len(vertices)
    assert r.model1 is None and r.uncertainty is None and r.warnings == []
    origin, direction = r.axis
    assert abs(np.linalg.norm(direction) - 1.0) < 1e-9 and abs(abs(direction[2]) - 1.0) < 1e-6
    assert "d_top=44.570" in repr(r)


def test_a_noisy_cloud_gets_its_uncertainty_and_budget():
    noisy = tgv_twin.synth(seed=3, noise_sigma=0.3)
    r = tgv_twin.reconstruct(noisy, skip_model1=True, bootstrap=8)
    u = r.uncertainty
    assert set(u) >= {"d_top", "d_waist", "d_bottom", "height", "volume"}
    assert all(v > 0 for v in u.values())
    names = [t["name"] for t in r.budget]
    assert "point noise" in names and all(t["kind"] in ("A", "B", "assumption") for t in r.budget)
    for name, value in PAPER.items():
        assert abs(r.cds[name] - value) < max(3 * u[name], 0.05), (name, r.cds[name], u[name])


def test_warnings_become_python_warnings(cloud):
    # The waist band unseen: Model 2 interpolates over it, and says so.
    z = cloud[:, 2]
    gap = cloud[np.abs(z - 230.0) > 15.0]
    with pytest.warns(tgv_twin.MeasurementWarning) as caught:
        r = tgv_twin.reconstruct(gap, skip_model1=True, bootstrap=0)
    assert r.warnings and str(caught[0].message) in r.warnings
    assert abs(r.cds["d_waist"] - PAPER["d_waist"]) < 0.1


def test_a_refused_cloud_raises_with_the_clis_message():
    with pytest.raises(tgv_twin.RefusedError, match="too few points"):
        tgv_twin.reconstruct(np.zeros((10, 3)))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        tgv_twin.reconstruct(np.zeros((10, 2)))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        tgv_twin.reconstruct(np.zeros(30))
    # Any array-like of numbers is taken as float64, as numpy.asarray does.
    with pytest.raises(tgv_twin.RefusedError, match="too few points"):
        tgv_twin.reconstruct([[0, 0, 0]] * 10)
    with pytest.raises(tgv_twin.RefusedError, match="not finite"):
        bad = tgv_twin.synth()
        bad[5, 1] = np.nan
        tgv_twin.reconstruct(bad, skip_model1=True, bootstrap=0)
    assert issubclass(tgv_twin.RefusedError, ValueError)


def test_read_cloud_and_save(tmp_path, cloud):
    path = tmp_path / "cloud.xyz"
    np.savetxt(path, cloud[::10], fmt="%.6f")
    back = tgv_twin.read_cloud(path)
    assert back.shape == cloud[::10].shape and np.allclose(back, cloud[::10], atol=1e-6)
    with pytest.raises(ValueError, match="missing.xyz"):
        tgv_twin.read_cloud(tmp_path / "missing.xyz")
    r = tgv_twin.reconstruct(back, skip_model1=True, bootstrap=0)
    written = r.save(tmp_path / "out")
    names = sorted(p.name for p in map(__import__("pathlib").Path, written))
    assert names == ["model2.obj", "model2.ply", "model2.stl", "parametric.step"]
    assert all((tmp_path / "out" / n).stat().st_size > 0 for n in names)


def test_every_via_of_an_array_is_measured():
    one = tgv_twin.synth()[::4]
    two = one + np.array([150.0, 0.0, 0.0])
    vias = tgv_twin.reconstruct_array(np.vstack([one, two]))
    assert len(vias) == 2
    for r in vias:
        assert abs(r.cds["d_waist"] - PAPER["d_waist"]) < 0.05


def test_the_gil_is_released_while_a_cloud_is_measured(cloud):
    done = threading.Event()
    calls = []

    def measure():
        for _ in range(3):
            t0 = time.perf_counter()
            tgv_twin.reconstruct(cloud, skip_model1=True, bootstrap=0)
            calls.append(time.perf_counter() - t0)
        done.set()

    worker = threading.Thread(target=measure)
    worker.start()
    last, longest, spins = time.perf_counter(), 0.0, 0
    while not done.is_set():
        now = time.perf_counter()
        longest, last, spins = max(longest, now - last), now, spins + 1
    worker.join()
    shortest = min(calls)
    # Held, the GIL would stop this loop for a whole measurement. Each one
    # must outlast Python's switch interval for that to show, on any machine.
    assert shortest > 4 * sys.getswitchinterval(), calls
    assert longest < shortest / 2, (calls, longest, spins)
