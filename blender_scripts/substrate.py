"""The glass plate and what is in or on it, built from a via mesh and a
layout: each via's own rings (scaled, moved, chipped), the plate welded
closed around them, grooves cut by a boolean, residue in clogged vias,
debris on the top face, and the flat shapes of the ID pass. Python stdlib,
bpy and bmesh only; scene_builder puts it in the scene.
Lengths are micrometres: one Blender unit is one micrometre.
"""

import math

import bpy


def read_obj(text, name):
    """Vertices and faces of an OBJ file's text (v and f records), 0-based;
    `name` names the file in errors."""
    vertices, faces = [], []
    for line in text.splitlines():
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "v":
            vertices.append(tuple(float(x) for x in parts[1:4]))
        elif parts[0] == "f":
            faces.append(tuple(int(p.split("/")[0]) - 1 for p in parts[1:]))
    if not vertices or not faces:
        raise ValueError("%s: no vertices or faces in the OBJ file" % name)
    return vertices, faces


def tube_rings(vertices, faces, name):
    """The rings of a capped tube as tgv-twin writes it (Model 2, the
    template): rings of equal size bottom to top, then two cap centres."""
    quads = sum(1 for f in faces if len(f) == 4)
    around = sum(1 for f in faces if len(f) == 3) // 2
    count = quads // around + 1 if around else 0
    if around < 3 or len(vertices) != count * around + 2 or quads != (count - 1) * around:
        raise ValueError("%s: not a capped tube (rings of equal size plus two cap centres), as tgv-twin's meshes are" % name)
    return [vertices[k * around:(k + 1) * around] for k in range(count)]


def ring_scales(rings, diameter_scale, waist_scale):
    """Per ring, its scale: `diameter_scale` at the widest ring, `waist_scale`
    at the narrowest, in proportion to the radius in between."""
    radii = [sum(math.hypot(x, y) for x, y, _ in ring) / len(ring) for ring in rings]
    wide, narrow = max(radii), min(radii)
    span = wide - narrow
    return [diameter_scale + (waist_scale - diameter_scale) * ((wide - r) / span if span > 0 else 0.0) for r in radii]


def substrate_mesh(array, sites):
    """The glass plate with a via through it at each drilled site, built
    directly (no boolean): per via its wall, and top and bottom faces fanning
    from its end rings out to its cell, the rectangle halfway to its nominal
    neighbours. An undrilled site gets the same fans, closed by a flat face.
    Returns the mesh and, per site, its top outline (x, y points)."""
    import bmesh

    bm = bmesh.new()
    hx, hy = array.extent[0] / 2.0, array.extent[1] / 2.0
    pitch, thickness = array.pitch, array.thickness
    outlines = []
    for site in sites:
        cx, cy = site["cx"], site["cy"]
        cell = (max(cx - pitch[0] / 2.0, -hx), min(cx + pitch[0] / 2.0, hx),
                max(cy - pitch[1] / 2.0, -hy), min(cy + pitch[1] / 2.0, hy))
        rings = array.site_rings(site)
        if not site["drilled"]:
            rings = [rings[0], rings[-1]]
        if site["chips"]:
            # The chipped rim, then a collar on the top face around it, so
            # the chip's slope ends a little outside it, not at the cell's edge.
            rings[-1:] = chip_rim(rings[-1], rings[-2], site)
        loops = [[bm.verts.new(p) for p in ring] for ring in rings]
        outlines.append([(v.co.x, v.co.y) for v in loops[-2 if site["chips"] else -1]])
        n = len(loops[0])
        if site["drilled"]:
            for a, b in zip(loops, loops[1:]):
                for j in range(n):
                    bm.faces.new((a[j], a[(j + 1) % n], b[(j + 1) % n], b[j]))
        else:
            for loop in loops:
                bm.faces.new(loop)
        # Spokes run from each ring point out to the cell's edge along the
        # template's own angles from the nominal centre, so neighbouring
        # cells meet in the same points (welded below) whatever this via's
        # offset or scale: no T-junctions, a closed plate.
        for loop, ring, z in ((loops[0], array.rings[0], 0.0), (loops[-1], array.rings[-1], thickness)):
            angles = [math.atan2(y, x) for x, y, _ in ring]
            outer = [bm.verts.new(cell_point(cx, cy, t, cell) + (z,)) for t in angles]
            for j in range(n):
                k = (j + 1) % n
                corners = [bm.verts.new(c + (z,)) for c in cell_corners_between(cx, cy, angles[j], angles[k], cell)]
                bm.faces.new([loop[j], outer[j]] + corners + [outer[k], loop[k]])
    # Cells share their edges' points; weld them, then close the plate's sides.
    # Float32 coordinates of ~1000 µm resolve 1e-4 µm: weld within 1e-3 µm.
    bmesh.ops.remove_doubles(bm, verts=bm.verts, dist=1e-3)
    bm.verts.ensure_lookup_table()
    # Each top rim point meets the bottom one nearest below it (top and bottom
    # rings differ in the last digits, so exact keys would miss some).
    from mathutils import kdtree

    bottom = [v for v in bm.verts if v.co.z == 0.0]
    tree = kdtree.KDTree(len(bottom))
    for k, v in enumerate(bottom):
        tree.insert((v.co.x, v.co.y, 0.0), k)
    tree.balance()

    def below(v):
        _, k, distance = tree.find((v.co.x, v.co.y, 0.0))
        if distance > 1e-2:
            raise ValueError("the plate's rim point (%.3f, %.3f) has no point below it" % (v.co.x, v.co.y))
        return bottom[k]
    # Coordinates are float32: the top is where z is the thickness to 1e-3 µm.
    for e in [e for e in bm.edges if e.is_boundary and all(abs(v.co.z - thickness) < 1e-3 for v in e.verts)]:
        a, b = e.verts
        bm.faces.new((a, b, below(b), below(a)))
    open_edges = sum(1 for e in bm.edges if e.is_boundary)
    if open_edges:
        raise ValueError("the substrate is not closed (%d open edges): a via reaches out of its cell" % open_edges)
    bmesh.ops.recalc_face_normals(bm, faces=bm.faces)
    mesh = bpy.data.meshes.new("substrate")
    bm.to_mesh(mesh)
    bm.free()
    return mesh, outlines


def chip_rim(top, below, site):
    """The top ring with its chips flaked off, and a collar around it: within
    a chip's span along the rim, each point pushed out by up to half the
    chip's width and down by up to its depth (a smooth cos² bump), so the
    face from it to the collar slopes into the via there. Cheap and exact,
    where a boolean would cost seconds; the depth stays above the ring
    below. The collar lies in the top face, just outside the widest chip."""
    ax, ay = site["cx"] + site["dx"], site["cy"] + site["dy"]
    drop_limit = 0.8 * (top[0][2] - below[0][2])
    chipped = []
    for x, y, z in top:
        r, theta = math.hypot(x - ax, y - ay), math.atan2(y - ay, x - ax)
        push = drop = 0.0
        for c in site["chips"]:
            at = math.atan2(c["y"] - ay, c["x"] - ax)
            half_span = c["length"] / 2.0 / max(r, 1e-9)
            off = abs((theta - at + math.pi) % (2 * math.pi) - math.pi)
            if off < half_span:
                bump = math.cos(0.5 * math.pi * off / half_span) ** 2
                push, drop = max(push, bump * c["width"] / 2.0), max(drop, bump * min(c["depth"], drop_limit))
        chipped.append((ax + (r + push) * math.cos(theta), ay + (r + push) * math.sin(theta), z - drop))
    margin = max(c["width"] for c in site["chips"]) / 2.0 + 1.0
    collar = [(ax + (math.hypot(x - ax, y - ay) + margin) * math.cos(math.atan2(y - ay, x - ax)),
               ay + (math.hypot(x - ax, y - ay) + margin) * math.sin(math.atan2(y - ay, x - ax)), z) for x, y, z in top]
    return [chipped, collar]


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


class ViaArray:
    """The via mesh's rings and the array's nominal geometry, read once."""

    def __init__(self, spec, mesh):
        vertices, faces = read_obj(mesh["text"], mesh["name"])
        self.z_min = min(v[2] for v in vertices)
        self.height = max(v[2] for v in vertices) - self.z_min
        self.rings = tube_rings(vertices, faces, mesh["name"])
        arr = spec["array"]
        cols, rows = int(arr["columns"]), int(arr["rows"])
        px, py, margin = float(arr["pitch_x"]), float(arr["pitch_y"]), float(arr["margin"])
        self.pitch = (px, py)
        self.centres = [((i - (cols - 1) / 2.0) * px, (j - (rows - 1) / 2.0) * py) for j in range(rows) for i in range(cols)]
        self.extent = (cols * px + 2 * margin - px, rows * py + 2 * margin - py)
        self.thickness = float(spec["substrate"]["thickness"])

    def site_rings(self, site):
        """A site's via rings, scaled and moved as the site says, from z = 0
        to the plate's thickness (the ends exactly on its faces)."""
        scales = ring_scales(self.rings, site["diameter_scale"], site["waist_scale"])
        ax, ay = site["cx"] + site["dx"], site["cy"] + site["dy"]
        scale = self.thickness / self.height
        rings = [[(ax + x * s, ay + y * s, (z - self.z_min) * scale) for x, y, z in ring] for ring, s in zip(self.rings, scales)]
        rings[0] = [(x, y, 0.0) for x, y, _ in rings[0]]
        rings[-1] = [(x, y, self.thickness) for x, y, _ in rings[-1]]
        return rings

    def sites(self, layout):
        """Each site's nominal centre with the layout's changes (none: the ideal array)."""
        vias = layout["vias"] if layout else [{}] * len(self.centres)
        if len(vias) != len(self.centres):
            raise ValueError("the layout has %d vias, the scene's array %d" % (len(vias), len(self.centres)))
        sites = [{"cx": cx, "cy": cy, "dx": float(v.get("dx", 0.0)), "dy": float(v.get("dy", 0.0)),
                  "diameter_scale": float(v.get("diameter_scale", 1.0)), "waist_scale": float(v.get("waist_scale", 1.0)),
                  "drilled": bool(v.get("drilled", True)), "fill": float(v.get("fill", 0.0)), "chips": []}
                 for (cx, cy), v in zip(self.centres, vias)]
        # A chip belongs to the via whose rim it sits on: the nearest one.
        for c in (layout or {}).get("cuts", []):
            if c["shape"] == "chip":
                site = min(sites, key=lambda t: math.hypot(c["x"] - t["cx"] - t["dx"], c["y"] - t["cy"] - t["dy"]))
                site["chips"].append(c)
        return sites


def build_substrate(scene, array, layout):
    """The glass plate with the via array of `layout`; returns (object, top outlines)."""
    mesh, outlines = substrate_mesh(array, array.sites(layout))
    substrate = bpy.data.objects.new("substrate", mesh)
    scene.collection.objects.link(substrate)
    return substrate, outlines


def ring_at(rings, z):
    """The via's ring at height z, between the two rings around it."""
    for lower, upper in zip(rings, rings[1:]):
        z0, z1 = lower[0][2], upper[0][2]
        if z0 <= z <= z1:
            t = (z - z0) / (z1 - z0) if z1 > z0 else 0.0
            return [(a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), z) for a, b in zip(lower, upper)]
    return [(x, y, z) for x, y, _ in rings[-1]]


def build_plugs(scene, array, layout, material):
    """Residue in partly filled vias: a solid following the via's wall,
    2 % inside it, from the bottom up to `fill` of the depth."""
    import bmesh

    plugs = []
    for site in array.sites(layout):
        if site["fill"] <= 0.0 or not site["drilled"]:
            continue
        rings = array.site_rings(site)
        ax, ay = site["cx"] + site["dx"], site["cy"] + site["dy"]
        top = site["fill"] * array.thickness
        heights = [top * k / 8.0 for k in range(9)]
        bm = bmesh.new()
        loops = [[bm.verts.new((ax + 0.98 * (x - ax), ay + 0.98 * (y - ay), z)) for x, y, z in ring_at(rings, h)] for h in heights]
        n = len(loops[0])
        for a, b in zip(loops, loops[1:]):
            for j in range(n):
                bm.faces.new((a[j], a[(j + 1) % n], b[(j + 1) % n], b[j]))
        for loop in (loops[0], loops[-1]):
            bm.faces.new(loop)
        bmesh.ops.recalc_face_normals(bm, faces=bm.faces)
        mesh = bpy.data.meshes.new("plug")
        bm.to_mesh(mesh)
        bm.free()
        obj = bpy.data.objects.new("plug", mesh)
        obj.data.materials.append(material)
        scene.collection.objects.link(obj)
        plugs.append(obj)
    return plugs


def cut_substrate(scene, array, layout, substrate):
    """Grooves (cracks, scratches) cut from the top face: a box cutter per
    groove, all subtracted by one boolean, which is then applied (so that
    swapping materials for the label passes does not evaluate it again) and
    the cutters removed. The fast solver takes a tenth of a second where the
    exact one takes seconds; should its result not be closed, the exact one
    redoes it. (Chips are shaped in the rim itself: chip_rim.)"""
    import bmesh

    cutters = []
    for c in [c for c in (layout or {}).get("cuts", []) if c["shape"] != "chip"]:
        if c["shape"] != "groove":
            raise ValueError("unknown cut shape %r (known: chip, groove)" % (c["shape"],))
        bm = bmesh.new()
        bmesh.ops.create_cube(bm, size=1.0)
        mesh = bpy.data.meshes.new("cutter")
        bm.to_mesh(mesh)
        bm.free()
        obj = bpy.data.objects.new("cutter", mesh)
        obj.location = (float(c["x"]), float(c["y"]), array.thickness)
        obj.scale = (c["length"], c["width"], 2.0 * c["depth"])
        obj.rotation_euler = (0.0, 0.0, math.radians(float(c["angle_deg"])))
        obj.hide_render = True
        scene.collection.objects.link(obj)
        cutters.append(obj)
    if not cutters:
        return
    collection = bpy.data.collections.new("cutters")
    for obj in cutters:
        collection.objects.link(obj)
    uncut = substrate.data
    for solver in ("FAST", "EXACT"):
        boolean = substrate.modifiers.new("cuts", "BOOLEAN")
        boolean.operation = "DIFFERENCE"
        boolean.operand_type = "COLLECTION"
        boolean.collection = collection
        boolean.solver = solver
        evaluated = substrate.evaluated_get(bpy.context.evaluated_depsgraph_get())
        cut = bpy.data.meshes.new_from_object(evaluated)
        substrate.modifiers.clear()
        if is_closed(cut):
            break
        bpy.data.meshes.remove(cut)
    else:
        raise ValueError("cutting the grooves left the substrate open")
    substrate.data = cut
    bpy.data.meshes.remove(uncut)
    remove_objects(cutters)
    bpy.data.collections.remove(collection)


def is_closed(mesh):
    """Whether every edge of the mesh has exactly two faces."""
    import bmesh

    bm = bmesh.new()
    bm.from_mesh(mesh)
    closed = all(len(e.link_faces) == 2 for e in bm.edges)
    bm.free()
    return closed


def cut_outline(cut, pixel):
    """A cut's footprint on the top face, at least 1.5 pixels wide (a
    groove thinner than that is labelled where it shows)."""
    a = math.radians(float(cut["angle_deg"]))
    half_l, half_w = cut["length"] / 2.0, max(cut["width"], 1.5 * pixel) / 2.0
    if cut["shape"] == "chip":
        points = [(half_l * math.cos(t), half_w * math.sin(t)) for t in (2 * math.pi * k / 32 for k in range(32))]
    else:
        points = [(-half_l, -half_w), (half_l, -half_w), (half_l, half_w), (-half_l, half_w)]
    return [(cut["x"] + u * math.cos(a) - v * math.sin(a), cut["y"] + u * math.sin(a) + v * math.cos(a)) for u, v in points]


def build_particles(scene, array, layout, material):
    """Debris: a sphere per particle resting on the top face, sunk a fifth into it."""
    import bmesh

    particles = []
    for p in (layout or {}).get("particles", []):
        bm = bmesh.new()
        bmesh.ops.create_icosphere(bm, subdivisions=2, radius=float(p["radius"]))
        mesh = bpy.data.meshes.new("debris")
        bm.to_mesh(mesh)
        bm.free()
        obj = bpy.data.objects.new("debris", mesh)
        obj.location = (float(p["x"]), float(p["y"]), array.thickness + 0.8 * float(p["radius"]))
        obj.data.materials.append(material)
        scene.collection.objects.link(obj)
        particles.append(obj)
    return particles


def flat_object(scene, name, outline, z, material):
    """A flat polygon at height z (an instance's region in the ID pass)."""
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata([(x, y, z) for x, y in outline], [], [tuple(range(len(outline)))])
    obj = bpy.data.objects.new(name, mesh)
    obj.data.materials.append(material)
    scene.collection.objects.link(obj)
    return obj


def remove_objects(objects):
    for obj in objects:
        mesh = obj.data
        bpy.data.objects.remove(obj)
        bpy.data.meshes.remove(mesh)
