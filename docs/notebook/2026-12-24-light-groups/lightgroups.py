# The scene both experiments render: the calibrated scene at 128 x 96 with the world and the sun in
# light groups of their own, written as EXR passes (Image, Combined_world, Combined_sun) and the
# Standard view's PNG, with the indirect clamp from $CLAMP (the shipped 1.0 by default).
import json, os, sys
sys.path.insert(0, "blender_scripts")
import bpy
import scene_builder


def scene_with_light_groups(mesh_path):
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
    print("clamp", scene.cycles.sample_clamp_indirect)
    return s, fo


def render(s, fo, out, tag, values, seed, samples):
    s.apply(values)
    s.scene.cycles.seed = seed
    s.scene.cycles.samples = samples
    fo.base_path = os.path.join(out, tag)
    s.scene.render.filepath = os.path.join(out, tag, "png")
    bpy.ops.render.render(write_still=True)
