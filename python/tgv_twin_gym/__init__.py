"""The tgv-twin digital twin as a Gymnasium environment.

`TgvTwinEnv` starts `tgv-twin serve-env` (the Rust tool, which drives real
Blender Cycles workers) and speaks its JSON lines over stdin/stdout: the
action moves the scene's physical parameters (each in [-1, 1] of its range),
the observation is the chosen reward's features of the render, the reward is
minus its distance to the target micrograph.

    import gymnasium
    import tgv_twin_gym  # registers "TgvTwin-v0"
    env = gymnasium.make("TgvTwin-v0", target="micrograph.png", reward="regions", render_mode="rgb_array")
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    env.close()
"""

import base64
import json
import os
import subprocess

import gymnasium
import numpy as np

__all__ = ["TgvTwinEnv"]

gymnasium.register(id="TgvTwin-v0", entry_point="tgv_twin_gym:TgvTwinEnv")


class TgvTwinEnv(gymnasium.Env):
    """One twin episode: starts at the scene's defaults, truncated after
    `episode_length` steps. Every keyword but `render_mode`, `tgv_twin` and
    `args` becomes a `serve-env` flag (`episode_length=8` → `--episode-length 8`)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, render_mode=None, tgv_twin=None, args=(), **flags):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError("render_mode %r: only 'rgb_array' is supported" % (render_mode,))
        self.render_mode = render_mode
        command = [tgv_twin or os.environ.get("TGV_TWIN", "tgv-twin"), "serve-env"]
        for key, value in flags.items():
            command += ["--" + key.replace("_", "-"), str(value)]
        command += list(args)
        self._process = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        spaces = self._call({"cmd": "spaces"})
        self.observation_space = gymnasium.spaces.Box(
            spaces["obs_low"], spaces["obs_high"], (spaces["obs_dim"],), np.float32)
        self.action_space = gymnasium.spaces.Box(
            spaces["act_low"], spaces["act_high"], (spaces["act_dim"],), np.float32)

    def _call(self, request):
        if self._process is None or self._process.poll() is not None:
            raise RuntimeError("tgv-twin serve-env is not running (see its messages on stderr)")
        self._process.stdin.write(json.dumps(request) + "\n")
        self._process.stdin.flush()
        line = self._process.stdout.readline()
        if not line:
            raise RuntimeError("tgv-twin serve-env exited (see its messages on stderr)")
        reply = json.loads(line)
        if not reply.get("ok"):
            raise RuntimeError("tgv-twin serve-env: %s" % reply.get("error"))
        return reply

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        reply = self._call({"cmd": "reset", "seed": seed})
        return np.asarray(reply["obs"], dtype=np.float32), reply["info"]

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        if action.shape != self.action_space.shape:
            raise ValueError("an action of shape %s, expected %s" % (action.shape, self.action_space.shape))
        action = np.clip(action, self.action_space.low, self.action_space.high)
        reply = self._call({"cmd": "step", "action": action.tolist()})
        obs = np.asarray(reply["obs"], dtype=np.float32)
        return obs, float(reply["reward"]), bool(reply["terminated"]), bool(reply["truncated"]), reply["info"]

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        reply = self._call({"cmd": "render"})
        pixels = np.frombuffer(base64.b64decode(reply["rgb"]), dtype=np.uint8)
        return pixels.reshape(reply["height"], reply["width"], 3)

    def close(self):
        """Stops the server and its Blender workers."""
        if self._process is not None and self._process.poll() is None:
            try:
                self._call({"cmd": "close"})
            except (RuntimeError, OSError, ValueError):
                pass
            try:
                self._process.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self._process.kill()
                self._process.wait()
        if self._process is not None:
            # Popen leaves its pipes open until garbage collection: a ResourceWarning each.
            for pipe in (self._process.stdin, self._process.stdout):
                try:
                    pipe.close()
                except OSError:
                    pass
        self._process = None
