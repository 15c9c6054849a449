"""Stable-Baselines3's PPO on the twin (run by tests/gym.rs with .venv-sb3's
Python): SB3's own env checker, then a short PPO run through
tgv_twin_gym.TgvTwinEnv, a save and a load. Prints one JSON line of figures.
Arguments: a JSON object of serve-env flags, the number of steps, a folder."""

import json
import math
import os
import sys

import numpy as np
from stable_baselines3 import PPO
from stable_baselines3.common.env_checker import check_env

from tgv_twin_gym import TgvTwinEnv

flags, steps, out = json.loads(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
# SB3's logger otherwise leaves a folder in the system's temp dir at every learn().
os.environ["SB3_LOGDIR"] = os.path.join(out, "sb3_log")
episode_length = 8
env = TgvTwinEnv(episode_length=episode_length, **flags)
check_env(env, warn=True)

# Small rollouts so that a few hundred steps make several updates.
model = PPO("MlpPolicy", env, n_steps=64, batch_size=32, n_epochs=2, seed=0, device="cpu")
model.learn(total_timesteps=steps)
assert model.num_timesteps == steps, model.num_timesteps
episodes = list(model.ep_info_buffer)
assert len(episodes) == steps // episode_length, len(episodes)
returns = [e["r"] for e in episodes]
assert all(math.isfinite(r) and r <= 0 for r in returns), returns

path = os.path.join(out, "sb3_ppo.zip")
model.save(path)
loaded = PPO.load(path, device="cpu")
obs, _ = env.reset(seed=1)
action, _ = loaded.predict(obs, deterministic=True)
assert env.action_space.contains(action.astype(np.float32)), action
assert np.allclose(action, model.predict(obs, deterministic=True)[0]), "the loaded policy differs"
env.close()

half = len(returns) // 2
print(json.dumps({
    "steps": model.num_timesteps,
    "episodes": len(returns),
    "first_half_return": float(np.mean(returns[:half])),
    "second_half_return": float(np.mean(returns[half:])),
}))
print("sb3 ppo: passed")
