# Issue 44 item 4, step 2: the strengths in closed form. Renders (Blender 3.4 headless) a target at
# known parameters (64 spp) and search renders (16 spp) at other strengths, with the others right or
# wrong, writing the light-group passes; solve.py then solves world and sun by least squares.
#   CLAMP=0 blender -b --factory-startup -P docs/notebook/2026-12-24-light-groups/closed.py -- OUT MODEL2.obj
import json, os, sys
sys.path.insert(0, "blender_scripts")
import bpy
import scene_builder

out, mesh_path = sys.argv[sys.argv.index("--") + 1:][:2]
spec = json.load(open("scenes/tgv_array_8x6_calibrated.json"))
spec["render"]["device"] = "CPU"
spec.setdefault("pinned", [])
s = scene_builder.load(spec, {"name": "via.obj", "text": open(mesh_path).read()}, 2)
scene = s.scene
s.resize((128, 96))
vl = scene.view_layers[0]
for g in ("world", "sun"):
    vl.lightgroups.add(name=g)
s.sun.lightgroup = "sun"
scene.world.lightgroup = "world"
scene.use_nodes = True
tree = scene.node_tree
for n in list(tree.nodes):
    tree.nodes.remove(n)
rl = tree.nodes.new("CompositorNodeRLayers")
fo = tree.nodes.new("CompositorNodeOutputFile")
fo.format.file_format = "OPEN_EXR"
fo.format.color_depth = "32"
fo.file_slots.clear()
for name in ["Image", "Combined_world", "Combined_sun"]:
    fo.file_slots.new(name)
    tree.links.new(rl.outputs[name], fo.inputs[name])
comp = tree.nodes.new("CompositorNodeComposite")
tree.links.new(rl.outputs["Image"], comp.inputs["Image"])
scene.view_settings.view_transform = "Standard"
scene.cycles.sample_clamp_indirect = float(os.environ.get("CLAMP", "1.0"))
truth = json.load(open("scenes/demo_target_params.json"))

def render(tag, values, seed, samples):
    s.apply({**truth, **values})
    scene.cycles.seed = seed
    scene.cycles.samples = samples
    fo.base_path = os.path.join(out, tag)
    scene.render.filepath = os.path.join(out, tag, "png")
    bpy.ops.render.render(write_still=True)

render("target", {}, 100, 64)
render("target_s2", {}, 101, 64)
for seed in (1, 2):
    render(f"right_s{seed}", {"world_strength": 0.6, "sun_energy": 3.0}, seed, 16)
render("truth16_s1", {}, 1, 16)
render("wrong_rough", {"world_strength": 0.6, "sun_energy": 3.0, "glass_roughness": truth["glass_roughness"] + 0.1}, 1, 16)
render("wrong_gray", {"world_strength": 0.6, "sun_energy": 3.0, "stage_base_gray": truth["stage_base_gray"] + 0.1}, 1, 16)
render("wrong_angle", {"world_strength": 0.6, "sun_energy": 3.0, "sun_angle": truth["sun_angle"] + 5.0}, 1, 16)
print("DONE")
