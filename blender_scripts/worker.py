"""tgv-twin's Blender worker: one JSON request per line on stdin, one framed
JSON reply per line on the protocol channel. Python stdlib and bpy only.

Run as    blender -b --factory-startup --python-exit-code 1 -P worker.py -- ARGS
or        python worker.py -- ARGS          (a Python with the bpy module)
ARGS:     --out-dir DIR [--threads N]

Blender's C code writes its own chatter ("Fra:1 Mem:...", "Saved: ...") to file
descriptor 1, so at start the real stdout is duplicated to a private handle and
fd 1 is pointed at stderr. Replies carry the prefix MARKER, so a reader can skip
any stray line that still reaches the channel.

Requests (every one may carry an "id", echoed in the reply):
  {"cmd": "hello"}                    protocol, Blender version, features, the setter targets
  {"cmd": "load_scene", "scene": PATH, "mesh": PATH}   the scene file with every key given
  {"cmd": "render", "params": {NAME: VALUE}, "file": NAME.png, "seed": N, "samples": N?,
   "mask": NAME.png?, "ids": NAME.png?, "resolution": [W, H]?, "layout": LAYOUT?}
                                      optionally also the hole mask and the ID pass, at
                                      another size, with the geometry of LAYOUT
                                      (tgv-twin's src/twin/layout.rs says what it holds)
  {"cmd": "chatter", "lines": N}      writes N junk lines to fd 1 (tests the channel)
  {"cmd": "shutdown"}
Replies: {"id": ..., "ok": true, ...} or {"id": ..., "ok": false, "error": MESSAGE}.
Renders go only to plain file names inside --out-dir; nothing received is
evaluated as code.
"""

import json
import os
import sys
import time

PROTOCOL_VERSION = 3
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
    if not options["out_dir"]:
        raise SystemExit("worker.py: --out-dir is required")
    return options


class Worker:
    def __init__(self, options):
        import bpy  # noqa: F401  (fails early and clearly outside Blender)

        self.out_dir = os.path.realpath(options["out_dir"])
        self.threads = int(options["threads"]) if options["threads"] else None
        self.scene = None

    def hello(self, _request):
        import bpy
        import scene_builder

        return {
            "protocol": PROTOCOL_VERSION,
            "blender": bpy.app.version_string,
            "features": {"denoiser": scene_builder.denoiser_available()},
            "scene_loaded": self.scene is not None,
            "targets": sorted(scene_builder.SETTERS),
        }

    def load_scene(self, request):
        import scene_builder

        for key in ("scene", "mesh"):
            if not isinstance(request.get(key), str):
                raise ValueError("load_scene needs %r as a path" % key)
        started = time.perf_counter()
        self.scene = scene_builder.load(request["scene"], request["mesh"], self.threads)
        return {"build_s": time.perf_counter() - started, "holes": len(self.scene.array.centres)}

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
        return reply

    def chatter(self, request):
        lines = int(request.get("lines", 100))
        for i in range(lines):
            os.write(1, ("Fra:1 Mem:%d.00M chatter line %d\n" % (i, i)).encode())
        print("python-level chatter")
        return {"lines": lines}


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
    os.makedirs(options["out_dir"], exist_ok=True)
    try:
        worker = Worker(options)
    except Exception as e:
        reply({"id": None, "ok": False, "error": "start-up failed: %s: %s" % (type(e).__name__, e)})
        raise SystemExit(1)
    serve(worker)


if __name__ == "__main__":
    main()
