"""Cycles' compute devices: what this Blender finds, and the choice of the
scene's `render.device` among them. Python stdlib; bpy only inside `find` and
`enable`, so that `choose` is tested without Blender (tests/devices.py).

The factory start-up (and read_factory_settings, which every scene build
calls) has no compute device chosen: the worker chooses it itself, after
the build. A device that is not there is an error naming what was found,
never a silent fallback to the CPU.
"""

# Cycles' device types in its preferences' enum; a build lacks those it was
# compiled without (Debian's 3.4 has CUDA and HIP, PyPI's 4.5 also OptiX and oneAPI).
GPU_TYPES = ("CUDA", "OPTIX", "HIP", "ONEAPI", "METAL")


def choose(requested, found):
    """The devices to enable for `requested` ("CPU" or one of GPU_TYPES)
    among `found` (dicts with "type", "name" and "id", as `find` lists
    them): none for the CPU. Raises ValueError naming what was found when
    none is of the requested type."""
    if requested == "CPU":
        return []
    if requested not in GPU_TYPES:
        raise ValueError("unknown render device %r (one of CPU, %s)" % (requested, ", ".join(GPU_TYPES)))
    chosen = [d for d in found if d["type"] == requested]
    if not chosen:
        seen = ", ".join("%s (%s)" % (d["name"], d["type"]) for d in found) or "nothing"
        raise ValueError("render device %s asked for, but this Blender found no %s device; it found: %s"
                         % (requested, requested, seen))
    return chosen


def _preferences():
    import bpy

    return bpy.context.preferences.addons["cycles"].preferences


def _devices_of(prefs, device_type):
    """The devices Cycles lists with `device_type` selected (the CPU's
    included), or None where this build was compiled without that type."""
    try:
        prefs.compute_device_type = device_type
    except TypeError:
        return None
    prefs.refresh_devices()
    return [{"type": d.type, "name": d.name, "id": d.id} for d in prefs.devices]


def find():
    """Every compute device this Blender finds, the CPU first; each once."""
    prefs = _preferences()
    found = {}
    for device_type in GPU_TYPES:
        for d in _devices_of(prefs, device_type) or []:
            found.setdefault(d["id"], d)
    prefs.compute_device_type = "NONE"
    return sorted(found.values(), key=lambda d: (d["type"] != "CPU", d["type"], d["name"]))


def enable(scene, requested):
    """Renders `scene` on `requested`: the CPU, or every device of that GPU
    type (and only those). Returns the devices used, for the reply."""
    found = find()
    chosen = choose(requested, found)
    if not chosen:
        scene.cycles.device = "CPU"
        return [d for d in found if d["type"] == "CPU"]
    prefs = _preferences()
    _devices_of(prefs, requested)  # selects the type and lists its devices
    ids = {d["id"] for d in chosen}
    for d in prefs.devices:
        d.use = d.id in ids
    scene.cycles.device = "GPU"
    return chosen
