"""The twin from Python (run by tests/gym.rs with .venv-gym's Python):
tgv_twin_gym.TgvTwinEnv through one episode, then Gymnasium's own checker.
Argument: a JSON object of serve-env flags (scene, mesh, target, dir, …)."""

import gc
import json
import sys
import warnings

import gymnasium
import numpy as np
from gymnasium.utils.env_checker import check_env

from tgv_twin_gym import TgvTwinEnv  # also registers "TgvTwin-v0"

# Python hides ResourceWarning by default: show it, so that an unclosed pipe fails the test.
warnings.simplefilter("always", ResourceWarning)
flags = json.loads(sys.argv[1])
env = TgvTwinEnv(render_mode="rgb_array", episode_length=3, **flags)
assert env.observation_space.dtype == np.float32 and env.action_space.shape == (10,), env.action_space
obs, info = env.reset(seed=0)
assert env.observation_space.contains(obs), obs
first = env.render()
assert first.dtype == np.uint8 and first.ndim == 3 and first.shape[2] == 3, first.shape
width, height = (int(v) for v in flags.get("resolution", "0x0").split("x"))
assert width == 0 or first.shape[:2] == (height, width), (first.shape, flags)
rewards, truncated = [], False
while not truncated:
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs) and not terminated
    assert info["kl"] == -reward, info
    rewards.append(reward)
assert len(rewards) == 3, rewards
assert not np.array_equal(env.render(), first), "the render did not follow the step"
obs_again, _ = env.reset(seed=0)
assert np.array_equal(env.render(), first), "reset did not return to the defaults' frame"
try:
    env.step([0.0] * 3)
    raise AssertionError("a wrong-sized action was accepted")
except ValueError as e:
    assert "expected (10,)" in str(e), e
env.close()
env.close()  # closing twice is allowed

# Made as a user would, so that the checker also tries the other render mode.
checked = gymnasium.make("TgvTwin-v0", render_mode="rgb_array", episode_length=3, **flags).unwrapped
check_env(checked)
checked.close()
del env, checked
gc.collect()
print("gymnasium check_env: passed")
