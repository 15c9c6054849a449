"""Open3D's counterpart of `tgv-twin reconstruct`, timed stage by stage.

The baseline of issue 16's speed target: read the cloud, PCA normals over the
12 nearest neighbours turned away from the axis, screened Poisson at depth 9,
and the paper's 64 × 46 nearest-point ring fit on a k-d tree. Prints one JSON
object of seconds per stage (the interpreter's start and the import are not
counted, as the Rust side's process start is not).

Usage: python open3d_baseline.py CLOUD.ply [REPEATS]
"""
import json
import sys
import time

import numpy as np
import open3d as o3d


def once(path):
    seconds = {}
    start = time.perf_counter()

    def lap(name):
        nonlocal start
        now = time.perf_counter()
        seconds[name] = now - start
        start = now

    cloud = o3d.io.read_point_cloud(path)
    points = np.asarray(cloud.points)
    if len(points) == 0:
        raise SystemExit(f"{path}: no points")
    lap("read")

    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=12))
    normals = np.asarray(cloud.normals)
    centre = points.mean(axis=0)
    radial = points[:, :2] - centre[:2]
    flip = (normals[:, 0] * radial[:, 0] + normals[:, 1] * radial[:, 1]) < 0
    normals[flip] *= -1.0
    cloud.normals = o3d.utility.Vector3dVector(normals)
    lap("normals")

    mesh, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(cloud, depth=9)
    lap("poisson")

    # The paper's 64 × 46 template: at each of 46 heights the median radius,
    # and the nearest cloud point to each of 64 template vertices around.
    tree = o3d.geometry.KDTreeFlann(cloud)
    z = points[:, 2]
    heights = np.linspace(z.min(), z.max(), 46)
    r = np.hypot(radial[:, 0], radial[:, 1])
    band = (z.max() - z.min()) / 45
    rings = []
    for h in heights:
        near = np.abs(z - h) <= band
        radius = np.median(r[near]) if near.any() else np.median(r)
        ring = []
        for t in np.linspace(0, 2 * np.pi, 64, endpoint=False):
            query = [centre[0] + radius * np.cos(t), centre[1] + radius * np.sin(t), h]
            _, idx, _ = tree.search_knn_vector_3d(query, 1)
            ring.append(points[idx[0]])
        rings.append(ring)
    lap("ring_fit")
    seconds["total"] = sum(seconds.values())
    seconds["triangles"] = len(mesh.triangles)
    return seconds


def main():
    path = sys.argv[1]
    repeats = int(sys.argv[2]) if len(sys.argv) > 2 else 1
    runs = [once(path) for _ in range(repeats)]
    best = {k: float(np.median([run[k] for run in runs])) for k in runs[0]}
    best["open3d"] = o3d.__version__
    best["repeats"] = repeats
    print(json.dumps(best))


if __name__ == "__main__":
    main()
