"""Builds the TGV substrate scene in Blender from a scene file and a via mesh,
and applies the action parameters. Python stdlib and bpy only.

One function per part of the scene (stage, camera, lights, Cycles settings;
the substrate and everything in or on it in substrate.py), the materials
(Surface), the label passes (hole mask, ID pass), and one table of parameter
setters (SETTERS). The scene file arrives with every key given: defaults live
in tgv-twin's Rust scene spec only.
Every difference between Blender versions is handled in this file, as the
table "Version differences" below says (and the device types a build has, in
devices.py); nothing else looks at versions.
Lengths are micrometres: one Blender unit is one micrometre.
"""

import json
import math

import bpy

import devices

from substrate import (ViaArray, build_particles, build_plugs, build_substrate, cut_outline, cut_substrate,
                       flat_object, remove_objects)

# Version differences: what differs between the builds we render on (Debian's
# 3.4, PyPI's bpy 4.5) and how this file makes them render alike.
#   * The Principled BSDF changed its diffuse, its layering and its input names
#     in 4.0: at the same parameters 4.5 rendered the stage 1 % darker and the
#     holes 13 % brighter than 3.4. No material uses it: Surface builds each
#     from BSDF nodes that both render alike, every distribution named (GGX;
#     the defaults differ).
#   * The default view transform (Filmic in 3.x, AgX in 4.x): Standard on both.
#   * OpenImageDenoise is built into PyPI's bpy, not into Debian's 3.4:
#     denoiser_available().

# The materials' version, recorded beside the Blender build wherever parameters
# are aligned or images rendered: parameters aligned under other materials
# render differently. Bump it when a material renders differently.
MATERIALS = "surface/1"


def denoiser_available():
    """OpenImageDenoise is optional at build time (Debian's 3.4 has none)."""
    try:
        import _cycles

        return bool(getattr(_cycles, "with_openimagedenoise", False))
    except ImportError:
        return False


def emission_material(name, strength, color=(1.0, 1.0, 1.0)):
    mat = bpy.data.materials.get(name)
    if mat is not None:
        return mat
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nodes = mat.node_tree.nodes
    nodes.clear()
    emission = nodes.new("ShaderNodeEmission")
    emission.inputs["Color"].default_value = tuple(color) + (1.0,)
    emission.inputs["Strength"].default_value = strength
    output = nodes.new("ShaderNodeOutputMaterial")
    mat.node_tree.links.new(emission.outputs["Emission"], output.inputs["Surface"])
    return mat


class Surface:
    """A material that Blender 3.x and 4.x render alike (see Version
    differences): a dielectric, Lambert diffuse under a GGX glossy coat, mixed
    by the Fresnel term of the coat's index; for glass, a GGX glass BSDF mixed
    over it by `Transmission`. Its inputs keep the Principled BSDF's names and
    3.x meanings: `Specular` 0.5 is a 4 % reflectance at normal incidence
    (F0 = 0.08 * specular), `IOR` is the glass's, `Roughness` that of the coat
    and the glass alike; the diffuse has no roughness of its own."""

    def __init__(self, name, glass=False):
        self.material = bpy.data.materials.new(name)
        self.material.use_nodes = True
        tree = self.material.node_tree
        tree.nodes.clear()
        diffuse = tree.nodes.new("ShaderNodeBsdfDiffuse")
        diffuse.inputs["Roughness"].default_value = 0.0
        coat = tree.nodes.new("ShaderNodeBsdfGlossy")
        coat.distribution = "GGX"
        coat.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
        self.fresnel = tree.nodes.new("ShaderNodeFresnel")
        dielectric = tree.nodes.new("ShaderNodeMixShader")
        tree.links.new(self.fresnel.outputs["Fac"], dielectric.inputs["Fac"])
        tree.links.new(diffuse.outputs["BSDF"], dielectric.inputs[1])
        tree.links.new(coat.outputs["BSDF"], dielectric.inputs[2])
        self.inputs = {"Base Color": [diffuse.inputs["Color"]], "Roughness": [coat.inputs["Roughness"]]}
        top = dielectric
        if glass:
            bsdf = tree.nodes.new("ShaderNodeBsdfGlass")
            bsdf.distribution = "GGX"
            top = tree.nodes.new("ShaderNodeMixShader")
            tree.links.new(dielectric.outputs["Shader"], top.inputs[1])
            tree.links.new(bsdf.outputs["BSDF"], top.inputs[2])
            self.inputs["Base Color"].append(bsdf.inputs["Color"])
            self.inputs["Roughness"].append(bsdf.inputs["Roughness"])
            self.inputs["IOR"] = [bsdf.inputs["IOR"]]
            self.inputs["Transmission"] = [top.inputs["Fac"]]
        output = tree.nodes.new("ShaderNodeOutputMaterial")
        tree.links.new(top.outputs["Shader"], output.inputs["Surface"])
        # The Principled BSDF's defaults (3.x), until the scene's parameters set them.
        self.set("Base Color", 0.8)
        self.set("Roughness", 0.5)
        self.set("Specular", 0.5)
        if glass:
            self.set("IOR", 1.45)
            self.set("Transmission", 0.0)

    def set(self, name, value):
        """Sets input `name` to `value` (a grey level for `Base Color`, or an RGB triple)."""
        if name == "Specular":
            # The coat's index for reflectance F0 = 0.08 * specular (3.x's meaning).
            root = math.sqrt(0.08 * value)
            self.fresnel.inputs["IOR"].default_value = (1.0 + root) / (1.0 - root)
            return
        if name not in self.inputs:
            raise KeyError("material %r has no input %r (it has %s)" % (self.material.name, name, ", ".join(sorted(self.inputs) + ["Specular"])))
        if name == "Base Color":
            value = tuple(value) + (1.0,) if isinstance(value, tuple) else (value, value, value, 1.0)
        for socket in self.inputs[name]:
            socket.default_value = value


def build_stage(scene, spec, extent):
    """The stage under the substrate: a square facing up, `gap` below it."""
    s = float(spec["stage"]["size_factor"]) * max(extent) / 2.0
    gap = float(spec["stage"]["gap"])
    mesh = bpy.data.meshes.new("stage")
    mesh.from_pydata([(-s, -s, -gap), (s, -s, -gap), (s, s, -gap), (-s, s, -gap)], [], [(0, 1, 2, 3)])
    stage = bpy.data.objects.new("stage", mesh)
    scene.collection.objects.link(stage)
    return stage


def build_camera(scene, spec, extent):
    """The orthographic camera looking straight down at the substrate."""
    cam = spec["camera"]
    data = bpy.data.cameras.new("camera")
    data.type = "ORTHO"
    data.sensor_fit = "HORIZONTAL"
    thickness, height_above = float(spec["substrate"]["thickness"]), float(cam["height_above_substrate"])
    data.clip_start = 1.0
    data.clip_end = height_above + thickness + float(spec["stage"]["gap"]) + 1000.0
    camera = bpy.data.objects.new("camera", data)
    camera.location = (0.0, 0.0, thickness + height_above)
    scene.collection.objects.link(camera)
    scene.camera = camera


def set_resolution(scene, spec, extent, width, height):
    """The image size, and the view it frames: a fixed field of view is a
    microscope's; without one the view frames the substrate at any aspect."""
    scene.render.resolution_x, scene.render.resolution_y = int(width), int(height)
    cam = spec["camera"]
    if cam.get("field_of_view") is not None:
        scene.camera.data.ortho_scale = float(cam["field_of_view"])
    else:
        aspect = float(width) / float(height)
        scene.camera.data.ortho_scale = float(cam["frame_margin"]) * max(extent[0], extent[1] * aspect)


def build_lights(scene):
    """A sun (1° wide) and a white world; returns (sun, world background node)."""
    sun_data = bpy.data.lights.new("sun", "SUN")
    sun_data.angle = math.radians(1.0)
    sun = bpy.data.objects.new("sun", sun_data)
    scene.collection.objects.link(sun)
    world = bpy.data.worlds.new("world")
    world.use_nodes = True
    scene.world = world
    background = world.node_tree.nodes.get("Background")
    background.inputs["Color"].default_value = (1.0, 1.0, 1.0, 1.0)
    return sun, background


def configure_cycles(scene, render):
    """Cycles (its device: `load`), the scene's sampling and bounces, 8-bit sRGB PNG."""
    scene.render.engine = "CYCLES"
    scene.render.resolution_percentage = 100
    scene.cycles.samples = int(render["samples"])
    scene.cycles.max_bounces = int(render["max_bounces"])
    scene.cycles.transmission_bounces = int(render["transmission_bounces"])
    scene.cycles.use_denoising = bool(render["denoise"]) and denoiser_available()
    # Caustics through the glass are fireflies at low sample counts and add
    # nothing a histogram could match; clamping tames what is left.
    scene.cycles.caustics_reflective = False
    scene.cycles.caustics_refractive = False
    scene.cycles.sample_clamp_indirect = float(render["clamp_indirect"])
    scene.render.use_persistent_data = True
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGB"
    scene.render.image_settings.color_depth = "8"
    # The same tone mapping on every version (Filmic in 3.x, AgX in 4.x by default).
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"


def set_bsdf(which, name):
    """A setter of the glass's or the stage's Surface input `name`."""
    def setter(scene, v):
        (scene.glass if which == "glass" else scene.stage).set(name, v)
    return setter


def set_sun_rotation(axis):
    def setter(scene, v):
        scene.sun.rotation_euler[axis] = math.radians(v)
    return setter


def set_world_strength(scene, v):
    scene.background.inputs["Strength"].default_value = v


def set_sun_energy(scene, v):
    scene.sun.data.energy = v


# Every parameter target a scene file may name, and what it sets: the one
# list of them (the worker reports it in `hello`; tgv-twin checks scenes against it).
SETTERS = {
    "world.strength": set_world_strength,
    "sun.energy": set_sun_energy,
    "sun.angle_deg": set_sun_rotation(0),
    "sun.azimuth_deg": set_sun_rotation(2),
    "glass.ior": set_bsdf("glass", "IOR"),
    "glass.roughness": set_bsdf("glass", "Roughness"),
    "glass.transmission": set_bsdf("glass", "Transmission"),
    "glass.specular": set_bsdf("glass", "Specular"),
    "glass.base_gray": set_bsdf("glass", "Base Color"),
    "stage.base_gray": set_bsdf("stage", "Base Color"),
    "stage.roughness": set_bsdf("stage", "Roughness"),
    "stage.specular": set_bsdf("stage", "Specular"),
}


def id_pass_settings(scene):
    """Exact colours, one per pixel: one sample at the pixel's centre, no
    dither, no tone mapping, no denoiser. Returns a function that restores
    what it changed."""
    saved = (scene.view_settings.view_transform, scene.render.dither_intensity,
             scene.cycles.filter_width, scene.cycles.use_denoising)
    scene.view_settings.view_transform = "Raw"
    scene.render.dither_intensity = 0.0
    scene.cycles.filter_width = 0.01
    scene.cycles.use_denoising = False

    def restore():
        (scene.view_settings.view_transform, scene.render.dither_intensity,
         scene.cycles.filter_width, scene.cycles.use_denoising) = saved
    return restore


class Scene:
    """The built scene and the handles that parameters act on."""

    def __init__(self, spec, mesh):
        self.spec = spec
        # Pinned parameters: out of the search, at their "default" (Rust checks each job's value).
        self.parameters = {p["name"]: p for p in spec["parameters"] + spec["pinned"]}
        unknown = [p for p in self.parameters.values() if p["target"] not in SETTERS]
        if unknown:
            raise ValueError("parameter %r: unknown target %r (known: %s)" % (unknown[0]["name"], unknown[0]["target"], ", ".join(sorted(SETTERS))))
        bpy.ops.wm.read_factory_settings(use_empty=True)
        self.scene = bpy.context.scene
        self.array = ViaArray(spec, mesh)
        self.glass = Surface("glass", glass=True)
        self.debris = Surface("debris")
        self.debris.set("Base Color", (0.25, 0.22, 0.2))
        self.debris.set("Roughness", 0.8)
        self.residue = Surface("residue")
        self.residue.set("Base Color", (0.55, 0.5, 0.42))
        self.residue.set("Roughness", 0.6)
        self.layout_key, self.layout, self.particles, self.plugs = "ideal", None, [], []
        self.substrate, self.outlines = build_substrate(self.scene, self.array, None)
        self.substrate.data.materials.append(self.glass.material)
        self.stage_object = build_stage(self.scene, spec, self.array.extent)
        self.stage = Surface("stage")
        self.stage_object.data.materials.append(self.stage.material)
        build_camera(self.scene, spec, self.array.extent)
        self.sun, self.background = build_lights(self.scene)
        configure_cycles(self.scene, spec["render"])
        self.resize(None)
        self.apply({name: p["default"] for name, p in self.parameters.items()})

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
            SETTERS[p["target"]](self, float(value))
            applied[name] = float(value)
        return applied

    def resize(self, resolution):
        """The scene's resolution, or (width, height)."""
        render = self.spec["render"]
        width, height = resolution or (render["resolution_x"], render["resolution_y"])
        set_resolution(self.scene, self.spec, self.array.extent, width, height)

    def lay_out(self, layout):
        """Rebuilds the substrate, its cuts, the plugs and the debris for
        `layout` (None: the ideal array), unless they already are."""
        key = json.dumps(layout, sort_keys=True) if layout else "ideal"
        if key == self.layout_key:
            return
        remove_objects([self.substrate] + self.particles + self.plugs)
        self.substrate, self.outlines = build_substrate(self.scene, self.array, layout)
        self.substrate.data.materials.append(self.glass.material)
        cut_substrate(self.scene, self.array, layout, self.substrate)
        self.plugs = build_plugs(self.scene, self.array, layout, self.residue.material)
        self.particles = build_particles(self.scene, self.array, layout, self.debris.material)
        self.layout_key, self.layout = key, layout

    def render(self, path, seed, samples=None):
        self.scene.cycles.seed = int(seed)
        self.scene.cycles.samples = int(samples) if samples is not None else int(self.spec["render"]["samples"])
        self.scene.render.filepath = path
        bpy.ops.render.render(write_still=True)

    def render_flat(self, path, substrate, stage, extras):
        """A render with every surface a flat emitter (a mask or an ID pass):
        the glass, the stage, and each other object (debris, plugs) the
        material `extras` gives it; no sun, no sky. The scene's materials
        and lighting are restored afterwards."""
        flats = [(self.substrate, substrate), (self.stage_object, stage)] + list(extras.items())
        saved = [(obj, obj.data.materials[0]) for obj, _ in flats]
        strength = self.background.inputs["Strength"].default_value
        for obj, material in flats:
            obj.data.materials[0] = material
        self.background.inputs["Strength"].default_value = 0.0
        self.sun.hide_render = True
        restore = id_pass_settings(self.scene)
        try:
            self.render(path, 0, 1)
        finally:
            for obj, material in saved:
                obj.data.materials[0] = material
            self.background.inputs["Strength"].default_value = strength
            self.sun.hide_render = False
            restore()

    def render_mask(self, path):
        """A hole mask: white where the stage is seen through a via, black
        elsewhere (the glass, debris and residue opaque black emitters, the
        stage a white one)."""
        black = emission_material("mask_black", 0.0)
        extras = {obj: black for obj in self.particles + self.plugs}
        self.render_flat(path, black, emission_material("mask_white", 1.0), extras)

    def render_ids(self, path):
        """The ID pass: each via's top opening, each cut's footprint and each
        particle in its instance colour (the layout's id_color bytes), the
        rest black."""
        layout = self.layout
        if layout is None:
            raise ValueError("an ID pass needs a layout (the instances and their colours)")
        black = emission_material("mask_black", 0.0)
        # Just above the top face, cuts over vias, under any particle resting on it.
        t = self.array.thickness
        pixel = self.scene.camera.data.ortho_scale / self.scene.render.resolution_x
        flats = [flat_object(self.scene, "id_via", outline, t + 0.05, id_material(v["id_color"]))
                 for v, outline in zip(layout["vias"], self.outlines)]
        flats += [flat_object(self.scene, "id_cut", cut_outline(c, pixel), t + 0.06, id_material(c["id_color"]))
                  for c in layout.get("cuts", [])]
        extras = {obj: id_material(p["id_color"]) for obj, p in zip(self.particles, layout["particles"])}
        extras.update({obj: black for obj in self.plugs})
        try:
            self.render_flat(path, black, black, extras)
        finally:
            remove_objects(flats)


def id_material(rgb):
    """A flat emitter of exactly these 8-bit values (written raw, untoned)."""
    r, g, b = (int(c) for c in rgb)
    return emission_material("id_%d_%d_%d" % (r, g, b), 1.0, (r / 255.0, g / 255.0, b / 255.0))


def load(spec, mesh, threads=None):
    """Builds the scene from the scene file's contents and the via mesh
    ({"name": ..., "text": OBJ}) on the scene's `render.device`; `threads`
    fixes Cycles' CPU threads (workers sharing a machine split its cores
    instead of all claiming every core; unset, Cycles takes every core of
    the machine it runs on)."""
    scene = Scene(spec, mesh)
    # After the build: it reads the factory settings, which choose no device.
    scene.devices = devices.enable(scene.scene, spec["render"]["device"])
    if threads:
        scene.scene.render.threads_mode = "FIXED"
        scene.scene.render.threads = int(threads)
    return scene
