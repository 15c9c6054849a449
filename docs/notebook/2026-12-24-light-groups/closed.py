# Issue 44 item 4, step 2: the strengths in closed form. Renders (Blender 3.4 headless) a target at
# known parameters (64 spp) and search renders (16 spp) at other strengths, with the others right or
# wrong, writing the light-group passes; solve.py then solves world and sun by least squares.
#   CLAMP=0 blender -b --factory-startup -P docs/notebook/2026-12-24-light-groups/closed.py -- OUT MODEL2.obj
import json, os, sys
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from lightgroups import scene_with_light_groups, render

out, mesh_path = sys.argv[sys.argv.index("--") + 1:][:2]
s, fo = scene_with_light_groups(mesh_path)
truth = json.load(open("scenes/demo_target_params.json"))
off = {"world_strength": 0.6, "sun_energy": 3.0}
for tag, values, seed, samples in [
    ("target", {}, 100, 64),
    ("target_s2", {}, 101, 64),
    ("right_s1", off, 1, 16),
    ("right_s2", off, 2, 16),
    ("truth16_s1", {}, 1, 16),
    ("wrong_rough", {**off, "glass_roughness": truth["glass_roughness"] + 0.1}, 1, 16),
    ("wrong_gray", {**off, "stage_base_gray": truth["stage_base_gray"] + 0.1}, 1, 16),
    ("wrong_angle", {**off, "sun_angle": truth["sun_angle"] + 5.0}, 1, 16),
]:
    render(s, fo, out, tag, {**truth, **values}, seed, samples)
print("DONE")
