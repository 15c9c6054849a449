# Research (issue 44, item 4): do Cycles' light groups in this Blender give each
# light's linear contribution, so that a render at other strengths is
# a*W + b*S of one render's passes? From the repository's root:
#   CLAMP=1 blender -b --factory-startup -P docs/notebook/2026-12-24-light-groups/render.py -- OUT MODEL2.obj
# (MODEL2.obj: any via mesh, e.g. reconstruct's model2.obj), then analyse.py OUT.
import os, sys
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from lightgroups import scene_with_light_groups, render

out, mesh_path = sys.argv[sys.argv.index("--") + 1:][:2]
s, fo = scene_with_light_groups(mesh_path)
for tag, world, sun, seed in [("base_s1", 0.5, 3.0, 1), ("base_s2", 0.5, 3.0, 2), ("other_s1", 1.0, 6.0, 1),
                              ("other_s3", 1.0, 6.0, 3), ("mixed_s1", 0.35, 5.5, 1)]:
    render(s, fo, out, tag, {"world_strength": world, "sun_energy": sun}, seed, 16)
print("DONE")
