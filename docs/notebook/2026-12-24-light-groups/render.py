# Research (issue 44, item 4): do Cycles' light groups in this Blender give each
# light's linear contribution, so that a render at other strengths is
# a*W + b*S of one render's passes? From the repository's root:
#   CLAMP=1 blender -b --factory-startup -P docs/notebook/2026-12-24-light-groups/render.py -- OUT MODEL2.obj
# (MODEL2.obj: any via mesh, e.g. reconstruct's model2.obj), then analyse.py OUT.
import json, math, os, sys
sys.path.insert(0, "blender_scripts")
import bpy
import scene_builder

out, mesh_path = sys.argv[sys.argv.index("--") + 1:][:2]
spec = json.load(open("scenes/tgv_array_8x6_calibrated.json"))
spec["render"]["device"] = "CPU"
spec.setdefault("pinned", [])
mesh = {"name": "via.obj", "text": open(mesh_path).read()}
s = scene_builder.load(spec, mesh, 2)
scene = s.scene
scene.render.resolution_x, scene.render.resolution_y = 128, 96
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
fo.base_path = out
fo.file_slots.clear()
print("render layer outputs:", [o.name for o in rl.outputs if o.enabled])
for name in ["Image", "Combined_world", "Combined_sun"]:
    if name in rl.outputs:
        fo.file_slots.new(name)
        tree.links.new(rl.outputs[name], fo.inputs[name])
    else:
        print("MISSING", name)
comp = tree.nodes.new("CompositorNodeComposite")
tree.links.new(rl.outputs["Image"], comp.inputs["Image"])
scene.view_settings.view_transform = "Standard"
scene.cycles.sample_clamp_indirect = float(os.environ.get("CLAMP", "1.0"))
print("clamp", scene.cycles.sample_clamp_indirect)

def render(tag, world, sun, seed, samples=16):
    s.apply({"world_strength": world, "sun_energy": sun})
    scene.cycles.seed = seed
    scene.cycles.samples = samples
    fo.base_path = os.path.join(out, tag)
    scene.render.filepath = os.path.join(out, tag, "png")
    bpy.ops.render.render(write_still=True)

render("base_s1", 0.5, 3.0, 1)
render("base_s2", 0.5, 3.0, 2)
render("other_s1", 1.0, 6.0, 1)
render("other_s3", 1.0, 6.0, 3)
render("mixed_s1", 0.35, 5.5, 1)
print("DONE")
