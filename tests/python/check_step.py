"""Opens a STEP file of tgv-twin's with two CAD kernels and checks the solid.

Usage: check_step.py FILE VOLUME AREA HEIGHT [DEFAULT_RULE_TOLERANCE]
       (µm³, µm², µm: the analytic values; the last, a fraction, also checks
       OpenCASCADE's default mass properties, which FreeCAD shows)

gmsh (OpenCASCADE inside) must import it as one volume bounded by four
surfaces (the wall below and above the waist, two caps), in µm, 0 ≤ z ≤ HEIGHT. OCP (OpenCASCADE's own bindings) must find a
valid closed solid whose volume and area match VOLUME and AREA within 0.01 %:
its adaptive integration (BRepGProp with a tolerance) is exact to 1e-9 here,
where gmsh's getMass and OCP's default mass properties integrate the rational
wall with a fixed rule (0.7 % off on the template's two spans as one face;
within 0.05 % on the file's two faces of 12 spans each, volume and area, which
the last argument checks). Prints one JSON line of the figures; exits 1 on any mismatch.
"""

import json
import sys

import gmsh
from OCP.BRepCheck import BRepCheck_Analyzer
from OCP.BRepGProp import BRepGProp
from OCP.GProp import GProp_GProps
from OCP.IFSelect import IFSelect_RetDone
from OCP.STEPControl import STEPControl_Reader

TOLERANCE = 1e-4  # 0.01 %


def with_gmsh(path):
    gmsh.initialize()
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.option.setString("Geometry.OCCTargetUnit", "UM")
        gmsh.model.occ.importShapes(path)
        gmsh.model.occ.synchronize()
        return {
            "volumes": len(gmsh.model.getEntities(3)),
            "surfaces": len(gmsh.model.getEntities(2)),
            "bbox": gmsh.model.getBoundingBox(-1, -1),
        }
    finally:
        gmsh.finalize()


def with_ocp(path):
    reader = STEPControl_Reader()
    if reader.ReadFile(path) != IFSelect_RetDone:
        raise SystemExit(f"{path}: OCP could not read it")
    reader.TransferRoots()
    shape = reader.OneShape()
    mm3, mm2, default, default_area = GProp_GProps(), GProp_GProps(), GProp_GProps(), GProp_GProps()
    BRepGProp.VolumeProperties_s(shape, mm3, 1e-10)
    BRepGProp.SurfaceProperties_s(shape, mm2, 1e-10)
    BRepGProp.VolumeProperties_s(shape, default)
    BRepGProp.SurfaceProperties_s(shape, default_area)
    # OCP works in mm: the file's µm arrive converted.
    return {
        "valid": BRepCheck_Analyzer(shape).IsValid(),
        "solid": str(shape.ShapeType()).endswith("SOLID"),
        "volume": mm3.Mass() * 1e9,
        "area": mm2.Mass() * 1e6,
        "default_rule_volume": default.Mass() * 1e9,
        "default_rule_area": default_area.Mass() * 1e6,
    }


def main():
    path, volume, area, height = sys.argv[1], *map(float, sys.argv[2:5])
    default_rule_tolerance = float(sys.argv[5]) if len(sys.argv) > 5 else None
    g, o = with_gmsh(path), with_ocp(path)
    report = {
        "gmsh": g,
        "ocp": o,
        "volume_error": o["volume"] / volume - 1,
        "area_error": o["area"] / area - 1,
        "default_rule_volume_error": o["default_rule_volume"] / volume - 1,
        "default_rule_area_error": o["default_rule_area"] / area - 1,
    }
    print(json.dumps(report))
    failures = []
    if (g["volumes"], g["surfaces"]) != (1, 4):
        failures.append(f"gmsh: {g['volumes']} volumes and {g['surfaces']} surfaces, expected 1 and 4")
    z_min, z_max = g["bbox"][2], g["bbox"][5]
    if abs(z_min) > 1e-3 or abs(z_max - height) > 1e-3:
        failures.append(f"gmsh: z from {z_min} to {z_max} µm, expected 0 to {height}")
    if not (o["valid"] and o["solid"]):
        failures.append(f"OCP: not a valid solid ({o})")
    for what, expected in (("volume", volume), ("area", area)):
        if abs(report[f"{what}_error"]) > TOLERANCE:
            failures.append(f"OCP: {what} {o[what]} against {expected} ({100 * report[f'{what}_error']:+.4f} %)")
    for what, expected in (("volume", volume), ("area", area)):
        error = report[f"default_rule_{what}_error"]
        if default_rule_tolerance is not None and abs(error) > default_rule_tolerance:
            failures.append(
                f"OCP's default rule: {what} {o[f'default_rule_{what}']} against {expected} ({100 * error:+.4f} %)"
            )
    if failures:
        raise SystemExit("; ".join(failures))


if __name__ == "__main__":
    main()
