"""Writes a cloud as an E57 scan with LibE57Format (through pye57), the
reference implementation, as a laser scanner's software would.

Usage: write_e57.py CLOUD.xyz OUT.e57   (CLOUD in µm; E57 stores metres)
"""

import sys

import numpy as np
import pye57

points_um = np.loadtxt(sys.argv[1], ndmin=2)
metres = points_um * 1e-6
scan = {"cartesianX": metres[:, 0], "cartesianY": metres[:, 1], "cartesianZ": metres[:, 2]}
e57 = pye57.E57(sys.argv[2], mode="w")
e57.write_scan_raw(scan)
e57.close()
print(f"wrote {len(metres)} points to {sys.argv[2]}")
