"""Builds the TGV substrate scene in Blender from a scene file and a via mesh,
and applies the action parameters. Python stdlib and bpy only.

Every difference between Blender versions is handled in this file, in
PRINCIPLED_ALIASES and denoiser_available(); nothing else looks at versions.
Lengths are micrometres: one Blender unit is one micrometre.
"""

import json
import math

import bpy

# Principled BSDF inputs renamed in Blender 4.0; the first name that exists wins.
PRINCIPLED_ALIASES = {
    "Specular": ("Specular IOR Level", "Specular"),
    "Transmission": ("Transmission Weight", "Transmission"),
    "Emission": ("Emission Color", "Emission"),
    "Subsurface": ("Subsurface Weight", "Subsurface"),
    "Clearcoat": ("Coat Weight", "Clearcoat"),
    "Sheen": ("Sheen Weight", "Sheen"),
}


def principled_input(node, name):
    for candidate in PRINCIPLED_ALIASES.get(name, (name,)):
        if candidate in node.inputs:
            return node.inputs[candidate]
    raise KeyError("Principled BSDF has no input %r in Blender %s" % (name, bpy.app.version_string))


def denoiser_available():
    """OpenImageDenoise is optional at build time (Debian's 3.4 has none)."""
    try:
        import _cycles

        return bool(getattr(_cycles, "with_openimagedenoise", False))
    except ImportError:
        return False


def read_obj(path):
    """Vertices and faces of an OBJ file (v and f records), 0-based."""
    vertices, faces = [], []
    with open(path, encoding="utf-8") as f:
        for number, line in enumerate(f, 1):
            parts = line.split()
            if not parts:
                continue
            if parts[0] == "v":
                vertices.append(tuple(float(x) for x in parts[1:4]))
            elif parts[0] == "f":
                faces.append(tuple(int(p.split("/")[0]) - 1 for p in parts[1:]))
    if not vertices or not faces:
        raise ValueError("%s: no vertices or faces in the OBJ file" % path)
    return vertices, faces


def principled_material(name):
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    node = mat.node_tree.nodes.get("Principled BSDF")
    return mat, node


class Scene:
    """The built scene and the handles that parameters act on."""

    def __init__(self, spec, mesh_path):
        self.spec = spec
        self.parameters = {p["name"]: p for p in spec["parameters"]}
        bpy.ops.wm.read_factory_settings(use_empty=True)
        scene = bpy.context.scene
        self.scene = scene
        vertices, faces = read_obj(mesh_path)
        z_min = min(v[2] for v in vertices)
        z_max = max(v[2] for v in vertices)
        height = z_max - z_min
        thickness = float(spec["substrate"]["thickness"])
        arr = spec["array"]
        cols, rows = int(arr["columns"]), int(arr["rows"])
        px, py, margin = float(arr["pitch_x"]), float(arr["pitch_y"]), float(arr["margin"])

        # Cutters reach 1 µm past both faces: coplanar faces break booleans.
        stretch = (thickness + 2.0) / height
        cutter_mesh = bpy.data.meshes.new("via")
        cutter_mesh.from_pydata(
            [(x, y, (z - z_min) * stretch - 1.0) for x, y, z in vertices], [], faces
        )
        cutter_mesh.update()
        holes = bpy.data.collections.new("holes")
        scene.collection.children.link(holes)
        self.hole_centres = []
        for j in range(rows):
            for i in range(cols):
                obj = bpy.data.objects.new("via_%d_%d" % (j, i), cutter_mesh)
                obj.location = ((i - (cols - 1) / 2.0) * px, (j - (rows - 1) / 2.0) * py, 0.0)
                holes.objects.link(obj)
                self.hole_centres.append(tuple(obj.location[:2]))
        width, depth = cols * px + 2 * margin - px, rows * py + 2 * margin - py
        self.extent = (width, depth)

        substrate_mesh = bpy.data.meshes.new("substrate")
        hx, hy = width / 2.0, depth / 2.0
        substrate_mesh.from_pydata(
            [(-hx, -hy, 0), (hx, -hy, 0), (hx, hy, 0), (-hx, hy, 0),
             (-hx, -hy, thickness), (hx, -hy, thickness), (hx, hy, thickness), (-hx, hy, thickness)],
            [],
            [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)],
        )
        substrate = bpy.data.objects.new("substrate", substrate_mesh)
        scene.collection.objects.link(substrate)
        cut = substrate.modifiers.new("holes", "BOOLEAN")
        cut.operation = "DIFFERENCE"
        cut.operand_type = "COLLECTION"
        cut.collection = holes
        # FAST (BMesh) handles this closed, non-coplanar case in a fraction of EXACT's time.
        cut.solver = "FAST"
        # Bake the boolean once: renders then never re-evaluate the geometry.
        depsgraph = bpy.context.evaluated_depsgraph_get()
        baked = bpy.data.meshes.new_from_object(substrate.evaluated_get(depsgraph))
        substrate.modifiers.remove(cut)
        substrate.data = baked
        for obj in list(holes.objects):
            bpy.data.objects.remove(obj)
        bpy.data.collections.remove(holes)

        self.glass, self.glass_bsdf = principled_material("glass")
        substrate.data.materials.append(self.glass)

        stage_spec = spec["stage"]
        s = float(stage_spec["size_factor"]) * max(width, depth) / 2.0
        gap = float(stage_spec["gap"])
        stage_mesh = bpy.data.meshes.new("stage")
        stage_mesh.from_pydata([(-s, -s, -gap), (s, -s, -gap), (s, s, -gap), (-s, s, -gap)], [], [(0, 1, 2, 3)])
        stage = bpy.data.objects.new("stage", stage_mesh)
        scene.collection.objects.link(stage)
        self.stage, self.stage_bsdf = principled_material("stage")
        stage.data.materials.append(self.stage)

        cam_spec = spec["camera"]
        cam_data = bpy.data.cameras.new("camera")
        cam_data.type = "ORTHO"
        render_spec = spec["render"]
        aspect = float(render_spec["resolution_x"]) / float(render_spec["resolution_y"])
        cam_data.ortho_scale = float(cam_spec["frame_margin"]) * max(width, depth * aspect)
        height_above = float(cam_spec["height_above_substrate"])
        cam_data.clip_start = 1.0
        cam_data.clip_end = height_above + thickness + gap + 1000.0
        camera = bpy.data.objects.new("camera", cam_data)
        camera.location = (0.0, 0.0, thickness + height_above)
        scene.collection.objects.link(camera)
        scene.camera = camera

        sun_data = bpy.data.lights.new("sun", "SUN")
        sun_data.angle = math.radians(1.0)
        self.sun = bpy.data.objects.new("sun", sun_data)
        scene.collection.objects.link(self.sun)

        world = bpy.data.worlds.new("world")
        world.use_nodes = True
        scene.world = world
        self.background = world.node_tree.nodes.get("Background")
        self.background.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)

        scene.render.engine = "CYCLES"
        scene.cycles.device = "CPU"
        scene.render.resolution_x = int(render_spec["resolution_x"])
        scene.render.resolution_y = int(render_spec["resolution_y"])
        scene.render.resolution_percentage = 100
        scene.cycles.samples = int(render_spec["samples"])
        scene.cycles.max_bounces = int(render_spec["max_bounces"])
        scene.cycles.transmission_bounces = int(render_spec["transmission_bounces"])
        scene.cycles.use_denoising = bool(render_spec.get("denoise", False)) and denoiser_available()
        # Caustics through the glass are fireflies at low sample counts and add
        # nothing a histogram could match; clamping tames what is left.
        scene.cycles.caustics_reflective = False
        scene.cycles.caustics_refractive = False
        scene.cycles.sample_clamp_indirect = float(render_spec.get("clamp_indirect", 5.0))
        scene.render.use_persistent_data = True
        scene.render.image_settings.file_format = "PNG"
        scene.render.image_settings.color_mode = "RGB"
        scene.render.image_settings.color_depth = "8"
        # The same tone mapping on every version (Filmic in 3.x, AgX in 4.x by default).
        scene.view_settings.view_transform = "Standard"
        scene.view_settings.look = "None"
        self.seed = int(render_spec.get("seed", 0))

        self.apply({p["name"]: p["default"] for p in spec["parameters"]})

    def apply(self, values):
        """Sets physical parameter values by name; returns what was applied.
        Raises ValueError for an unknown name or a value outside its range."""
        applied = {}
        for name, value in values.items():
            if name not in self.parameters:
                raise ValueError("unknown parameter %r (the scene has %s)" % (name, ", ".join(self.parameters)))
            p = self.parameters[name]
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
                raise ValueError("parameter %r must be a finite number, got %r" % (name, value))
            if not p["min"] <= value <= p["max"]:
                raise ValueError("parameter %r = %r is outside [%r, %r]" % (name, value, p["min"], p["max"]))
            self._set(p["target"], float(value))
            applied[name] = float(value)
        return applied

    def _set(self, target, v):
        if target == "world.strength":
            self.background.inputs["Strength"].default_value = v
        elif target == "sun.energy":
            self.sun.data.energy = v
        elif target == "sun.angle_deg":
            self.sun.rotation_euler[0] = math.radians(v)
        elif target == "sun.azimuth_deg":
            self.sun.rotation_euler[2] = math.radians(v)
        elif target.startswith("glass.") or target.startswith("stage."):
            material, prop = target.split(".", 1)
            bsdf = self.glass_bsdf if material == "glass" else self.stage_bsdf
            if prop == "base_gray":
                principled_input(bsdf, "Base Color").default_value = (v, v, v, 1.0)
            else:
                name = {"ior": "IOR", "roughness": "Roughness", "transmission": "Transmission", "specular": "Specular"}[prop]
                principled_input(bsdf, name).default_value = v
        else:
            raise ValueError("unknown parameter target %r" % target)

    def render(self, path, seed, samples=None):
        self.scene.cycles.seed = int(seed)
        if samples is not None:
            self.scene.cycles.samples = int(samples)
        self.scene.render.filepath = path
        bpy.ops.render.render(write_still=True)


def load(scene_path, mesh_path, threads=None):
    """Builds the scene; `threads` fixes Cycles' CPU threads (workers sharing
    a machine split its cores instead of all claiming every core)."""
    with open(scene_path, encoding="utf-8") as f:
        spec = json.load(f)
    scene = Scene(spec, mesh_path)
    if threads:
        scene.scene.render.threads_mode = "FIXED"
        scene.scene.render.threads = int(threads)
    return scene
