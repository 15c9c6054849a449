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


def emission_material(name, strength):
    mat = bpy.data.materials.get(name)
    if mat is not None:
        return mat
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nodes = mat.node_tree.nodes
    nodes.clear()
    emission = nodes.new("ShaderNodeEmission")
    emission.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    emission.inputs["Strength"].default_value = strength
    output = nodes.new("ShaderNodeOutputMaterial")
    mat.node_tree.links.new(emission.outputs["Emission"], output.inputs["Surface"])
    return mat


def tube_rings(vertices, faces, path):
    """The rings of a capped tube as tgv-twin writes it (Model 2, the
    template): rings of equal size bottom to top, then two cap centres."""
    quads = sum(1 for f in faces if len(f) == 4)
    around = sum(1 for f in faces if len(f) == 3) // 2
    count = quads // around + 1 if around else 0
    if around < 3 or len(vertices) != count * around + 2 or quads != (count - 1) * around:
        raise ValueError("%s: not a capped tube (rings of equal size plus two cap centres), as tgv-twin's meshes are" % path)
    return [vertices[k * around:(k + 1) * around] for k in range(count)]


def substrate_mesh(rings, z_min, height, thickness, centres, pitch, extent):
    """The glass plate with a via through it at each centre, built directly
    (no boolean): per via its wall, and top and bottom faces fanning from its
    end rings out to its cell, the rectangle halfway to its neighbours."""
    import bmesh

    bm = bmesh.new()
    hx, hy = extent[0] / 2.0, extent[1] / 2.0
    scale = thickness / height
    for cx, cy in centres:
        cell = (max(cx - pitch[0] / 2.0, -hx), min(cx + pitch[0] / 2.0, hx),
                max(cy - pitch[1] / 2.0, -hy), min(cy + pitch[1] / 2.0, hy))
        loops = [[bm.verts.new((cx + x, cy + y, (z - z_min) * scale)) for x, y, z in ring] for ring in rings]
        # The ends sit exactly on the plate's faces.
        for v in loops[0]:
            v.co.z = 0.0
        for v in loops[-1]:
            v.co.z = thickness
        n = len(loops[0])
        for a, b in zip(loops, loops[1:]):
            for j in range(n):
                bm.faces.new((a[j], a[(j + 1) % n], b[(j + 1) % n], b[j]))
        for loop, z in ((loops[0], 0.0), (loops[-1], thickness)):
            angles = [math.atan2(v.co.y - cy, v.co.x - cx) for v in loop]
            outer = [bm.verts.new(cell_point(cx, cy, t, cell) + (z,)) for t in angles]
            for j in range(n):
                k = (j + 1) % n
                corners = [bm.verts.new(c + (z,)) for c in cell_corners_between(cx, cy, angles[j], angles[k], cell)]
                bm.faces.new([loop[j], outer[j]] + corners + [outer[k], loop[k]])
    # Cells share their edges' points; weld them, then close the plate's sides.
    # Float32 coordinates of ~1000 µm resolve 1e-4 µm: weld within 1e-3 µm.
    bmesh.ops.remove_doubles(bm, verts=bm.verts, dist=1e-3)
    bm.verts.ensure_lookup_table()
    bottom = {(round(v.co.x, 2), round(v.co.y, 2)): v for v in bm.verts if v.co.z == 0.0}
    for e in [e for e in bm.edges if e.is_boundary and all(v.co.z == thickness for v in e.verts)]:
        a, b = e.verts
        a0, b0 = bottom[(round(a.co.x, 2), round(a.co.y, 2))], bottom[(round(b.co.x, 2), round(b.co.y, 2))]
        bm.faces.new((a, b, b0, a0))
    bmesh.ops.recalc_face_normals(bm, faces=bm.faces)
    mesh = bpy.data.meshes.new("substrate")
    bm.to_mesh(mesh)
    bm.free()
    return mesh


def cell_point(cx, cy, angle, cell):
    """Where the ray from (cx, cy) at `angle` leaves the rectangle `cell`."""
    x0, x1, y0, y1 = cell
    c, s = math.cos(angle), math.sin(angle)
    t = min((x1 - cx) / c if c > 1e-12 else (x0 - cx) / c if c < -1e-12 else math.inf,
            (y1 - cy) / s if s > 1e-12 else (y0 - cy) / s if s < -1e-12 else math.inf)
    return (cx + t * c, cy + t * s)


def cell_corners_between(cx, cy, a, b, cell):
    """The cell's corners strictly between angles a and b (counter-clockwise)."""
    x0, x1, y0, y1 = cell
    span = (b - a) % (2 * math.pi)
    found = []
    for corner in ((x1, y1), (x0, y1), (x0, y0), (x1, y0)):
        d = (math.atan2(corner[1] - cy, corner[0] - cx) - a) % (2 * math.pi)
        if 1e-9 < d < span - 1e-9:
            found.append((d, corner))
    return [c for _, c in sorted(found)]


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

        centres = [((i - (cols - 1) / 2.0) * px, (j - (rows - 1) / 2.0) * py) for j in range(rows) for i in range(cols)]
        self.hole_centres = centres
        width, depth = cols * px + 2 * margin - px, rows * py + 2 * margin - py
        self.extent = (width, depth)
        rings = tube_rings(vertices, faces, mesh_path)
        substrate = bpy.data.objects.new("substrate", substrate_mesh(rings, z_min, height, thickness, centres, (px, py), (width, depth)))
        self.substrate = substrate
        scene.collection.objects.link(substrate)

        self.glass, self.glass_bsdf = principled_material("glass")
        substrate.data.materials.append(self.glass)

        stage_spec = spec["stage"]
        s = float(stage_spec["size_factor"]) * max(width, depth) / 2.0
        gap = float(stage_spec["gap"])
        stage_mesh = bpy.data.meshes.new("stage")
        stage_mesh.from_pydata([(-s, -s, -gap), (s, -s, -gap), (s, s, -gap), (-s, s, -gap)], [], [(0, 1, 2, 3)])
        stage = bpy.data.objects.new("stage", stage_mesh)
        self.stage_object = stage
        scene.collection.objects.link(stage)
        self.stage, self.stage_bsdf = principled_material("stage")
        stage.data.materials.append(self.stage)

        cam_spec = spec["camera"]
        cam_data = bpy.data.cameras.new("camera")
        cam_data.type = "ORTHO"
        render_spec = spec["render"]
        aspect = float(render_spec["resolution_x"]) / float(render_spec["resolution_y"])
        # A fixed field of view is a microscope's; without one the view frames the substrate.
        if cam_spec.get("field_of_view") is not None:
            cam_data.sensor_fit = "HORIZONTAL"
            cam_data.ortho_scale = float(cam_spec["field_of_view"])
        else:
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
        self.scene.cycles.samples = int(samples) if samples is not None else int(self.spec["render"]["samples"])
        self.scene.render.filepath = path
        bpy.ops.render.render(write_still=True)

    def render_mask(self, path):
        """A hole mask: white where the stage is seen through a via, black
        elsewhere. The glass becomes an opaque black emitter and the stage a
        white one, with the world dark; everything is restored afterwards."""
        black, white = emission_material("mask_black", 0.0), emission_material("mask_white", 1.0)
        saved = (self.substrate.data.materials[0], self.stage_object.data.materials[0],
                 self.background.inputs["Strength"].default_value, self.scene.cycles.use_denoising)
        self.substrate.data.materials[0] = black
        self.stage_object.data.materials[0] = white
        self.background.inputs["Strength"].default_value = 0.0
        self.scene.cycles.use_denoising = False
        try:
            self.render(path, 0, 1)
        finally:
            self.substrate.data.materials[0], self.stage_object.data.materials[0] = saved[0], saved[1]
            self.background.inputs["Strength"].default_value = saved[2]
            self.scene.cycles.use_denoising = saved[3]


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
