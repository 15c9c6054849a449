"""tgv-twin's Blender worker: one JSON request per line on stdin, one framed
JSON reply per line on the protocol channel. Python stdlib and bpy only.

Run as    blender -b --factory-startup --python-exit-code 1 -P worker.py -- ARGS
or        python worker.py -- ARGS          (a Python with the bpy module)
ARGS:     [--out-dir DIR] [--threads N]
          --out-dir: where renders are written (default: a private temporary
          folder, removed at exit); --threads: Cycles' CPU threads (default:
          every core of the machine the worker runs on).

Blender's C code writes its own chatter ("Fra:1 Mem:...", "Saved: ...") to file
descriptor 1, so at start the real stdout is duplicated to a private handle and
fd 1 is pointed at stderr. Replies carry the prefix MARKER, so a reader can skip
any stray line that still reaches the channel.

Requests (every one may carry an "id", echoed in the reply):
  {"cmd": "hello"}                    protocol, Blender version, features, the setter
                                      targets, the compute devices found, the cores
  {"cmd": "load_scene", "scene": SCENE, "mesh": {"name": NAME, "text": OBJ}}
                                      the scene file's contents with every key given
                                      (its render.device chooses the device) and the via
                                      mesh's: nothing is read from the client's disk
  {"cmd": "render", "params": {NAME: VALUE}, "file": NAME.png, "seed": N, "samples": N?,
   "mask": NAME.png?, "ids": NAME.png?, "resolution": [W, H]?, "layout": LAYOUT?,
   "inline": BOOL?}
                                      optionally also the hole mask and the ID pass, at
                                      another size, with the geometry of LAYOUT
                                      (tgv-twin's crates/render/src/layout.rs says what it holds);
                                      inline: the reply carries the PNGs' bytes
                                      ("files": {NAME: BASE64}) and the files are removed
  {"cmd": "chatter", "lines": N}      writes N junk lines to fd 1 (tests the channel)
  {"cmd": "shutdown"}
Replies: {"id": ..., "ok": true, ...} or {"id": ..., "ok": false, "error": MESSAGE}.
Renders go only to plain file names inside --out-dir; nothing received is
evaluated as code.
"""

import atexit
import base64
import json
import os
import shutil
import sys
import tempfile
import time

PROTOCOL_VERSION = 4
MARKER = "@tgv-twin@ "

_channel = None


def open_channel():
    global _channel
    _channel = os.fdopen(os.dup(1), "w", buffering=1, encoding="utf-8")
    os.dup2(2, 1)
    sys.stdout = sys.stderr


def reply(message):
    _channel.write(MARKER + json.dumps(message) + "\n")
    _channel.flush()


def parse_args(argv):
    args = argv[argv.index("--") + 1:] if "--" in argv else []
    options = {"out_dir": None, "threads": None}
    i = 0
    while i < len(args):
        key = args[i].lstrip("-").replace("-", "_")
        if key not in options or i + 1 >= len(args):
            raise SystemExit("worker.py: unknown or incomplete argument %r" % args[i])
        options[key] = args[i + 1]
        i += 2
    return options


class Worker:
    def __init__(self, options):
        import bpy  # noqa: F401  (fails early and clearly outside Blender)

        self.out_dir = os.path.realpath(options["out_dir"] or private_dir())
        self.threads = int(options["threads"]) if options["threads"] else None
        self.scene = None

    def hello(self, _request):
        import bpy
        import devices
        import scene_builder

        return {
            "protocol": PROTOCOL_VERSION,
            "blender": bpy.app.version_string,
            "materials": scene_builder.MATERIALS,
            "features": {"denoiser": scene_builder.denoiser_available()},
            "scene_loaded": self.scene is not None,
            "targets": sorted(scene_builder.SETTERS),
            "devices": devices.find(),
            "cores": os.cpu_count() or 1,
        }

    def load_scene(self, request):
        import scene_builder

        scene, mesh = request.get("scene"), request.get("mesh")
        if not isinstance(scene, dict) or not isinstance(scene.get("render"), dict):
            raise ValueError("load_scene needs 'scene': the scene file's contents (a JSON object)")
        if not (isinstance(mesh, dict) and isinstance(mesh.get("name"), str) and isinstance(mesh.get("text"), str)):
            raise ValueError("load_scene needs 'mesh': {\"name\": file name, \"text\": the OBJ file's text}")
        started = time.perf_counter()
        self.scene = scene_builder.load(scene, mesh, self.threads)
        return {"build_s": time.perf_counter() - started, "holes": len(self.scene.array.centres),
                "devices": self.scene.devices}

    def render(self, request):
        if self.scene is None:
            raise ValueError("no scene loaded: send load_scene first")
        name = request.get("file")
        params = request.get("params", {})
        if not isinstance(params, dict):
            raise ValueError("'params' must be an object of name: value")
        seed = request.get("seed", 0)
        samples = request.get("samples")
        if not isinstance(seed, int) or (samples is not None and (not isinstance(samples, int) or samples < 1)):
            raise ValueError("'seed' must be an integer and 'samples' a positive integer")
        mask, ids = request.get("mask"), request.get("ids")
        for file in [name] + [f for f in (mask, ids) if f is not None]:
            if not isinstance(file, str) or not file.endswith(".png") or os.path.basename(file) != file or file.startswith("."):
                raise ValueError("file names must be plain names ending in .png, got %r" % (file,))
        resolution = request.get("resolution")
        if resolution is not None and not (isinstance(resolution, list) and len(resolution) == 2
                                           and all(isinstance(v, int) and 0 < v <= 16384 for v in resolution)):
            raise ValueError("'resolution' must be [width, height] in pixels, got %r" % (resolution,))
        layout = request.get("layout")
        if layout is not None and not (isinstance(layout, dict) and isinstance(layout.get("vias"), list)
                                       and isinstance(layout.get("particles", []), list)
                                       and isinstance(layout.get("cuts", []), list)):
            raise ValueError("'layout' must be an object with lists of vias, particles and cuts")
        started = time.perf_counter()
        applied = self.scene.apply(params)
        self.scene.resize(resolution)
        self.scene.lay_out(layout)
        build_s = time.perf_counter() - started
        path = os.path.join(self.out_dir, name)
        started = time.perf_counter()
        self.scene.render(path, seed, samples)
        reply = {"path": path, "render_s": time.perf_counter() - started, "build_s": build_s, "applied": applied}
        started = time.perf_counter()
        if mask is not None:
            reply["mask"] = os.path.join(self.out_dir, mask)
            self.scene.render_mask(reply["mask"])
        if ids is not None:
            reply["ids"] = os.path.join(self.out_dir, ids)
            self.scene.render_ids(reply["ids"])
        reply["labels_s"] = time.perf_counter() - started
        if request.get("inline"):
            reply["files"] = take_files([reply[k] for k in ("path", "mask", "ids") if k in reply])
        return reply

    def chatter(self, request):
        lines = int(request.get("lines", 100))
        for i in range(lines):
            os.write(1, ("Fra:1 Mem:%d.00M chatter line %d\n" % (i, i)).encode())
        print("python-level chatter")
        return {"lines": lines}


def private_dir():
    """A temporary folder of this worker's own, removed when it exits."""
    path = tempfile.mkdtemp(prefix="tgv-twin-worker-")
    atexit.register(shutil.rmtree, path, True)
    return path


def take_files(paths):
    """The files' bytes as base64 by file name; the files are removed (an
    inline reply leaves nothing behind on the worker's disk)."""
    files = {}
    for path in paths:
        with open(path, "rb") as f:
            files[os.path.basename(path)] = base64.b64encode(f.read()).decode("ascii")
        os.remove(path)
    return files


def serve(worker):
    handlers = {"hello": worker.hello, "load_scene": worker.load_scene, "render": worker.render, "chatter": worker.chatter}
    for line in sys.stdin:
        line = line.strip()
        if not line:
            continue
        request_id = None
        try:
            request = json.loads(line)
            if not isinstance(request, dict):
                raise ValueError("a request must be a JSON object")
            request_id = request.get("id")
            command = request.get("cmd")
            if command == "shutdown":
                reply({"id": request_id, "ok": True})
                return
            if command not in handlers:
                raise ValueError("unknown command %r (known: %s, shutdown)" % (command, ", ".join(handlers)))
            result = handlers[command](request)
            result.update({"id": request_id, "ok": True})
            reply(result)
        except Exception as e:  # every failure becomes an error reply; the loop goes on
            reply({"id": request_id, "ok": False, "error": "%s: %s" % (type(e).__name__, e)})


def main():
    open_channel()
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    options = parse_args(sys.argv)
    if options["out_dir"]:
        os.makedirs(options["out_dir"], exist_ok=True)
    try:
        worker = Worker(options)
    except Exception as e:
        reply({"id": None, "ok": False, "error": "start-up failed: %s: %s" % (type(e).__name__, e)})
        raise SystemExit(1)
    serve(worker)


if __name__ == "__main__":
    main()
