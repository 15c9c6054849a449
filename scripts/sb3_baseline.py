"""Stable-Baselines3's side of `tgv-bench --only pendulum` and `--only sb3`.

Run with .venv-sb3's Python (`TGV_WITH_SB3=1 scripts/setup`). Prints one JSON
object; the interpreter's start and the imports are not timed (nor is ours).

    python sb3_baseline.py pendulum HYPERPARAMETERS_JSON
        PPO on Gymnasium's Pendulum-v1: the wall time of `steps` steps on
        `n_envs` environments, then the mean return of 20 deterministic
        episodes (seeds 10,000-10,019, as our bench).
    python sb3_baseline.py twin HYPERPARAMETERS_JSON SERVE_ENV_FLAGS_JSON
        PPO on the twin through tgv_twin_gym.TgvTwinEnv (one env, real Blender):
        the best (lowest) distance to the target over `steps` renders.

HYPERPARAMETERS_JSON holds `steps`, `n_envs` and PPO's keyword arguments under
SB3's names (`policy_kwargs` included).
"""
import json
import os
import sys
import time

import gymnasium
import numpy as np
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env


def pendulum(hyper):
    steps, n_envs = hyper.pop("steps"), hyper.pop("n_envs")
    env = make_vec_env("Pendulum-v1", n_envs=n_envs, seed=0)
    model = PPO("MlpPolicy", env, seed=0, device="cpu", **hyper)
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    wall = time.perf_counter() - start
    returns = []
    for episode in range(20):
        single = gymnasium.make("Pendulum-v1")
        obs, _ = single.reset(seed=10_000 + episode)
        total, done = 0.0, False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = single.step(action)
            total += reward
            done = terminated or truncated
        returns.append(total)
    return {"wall_s": wall, "mean_return": float(np.mean(returns)), "steps": model.num_timesteps}


class BestDistance(gymnasium.Wrapper):
    """Keeps the lowest distance (−reward) of every step: one render each."""

    def __init__(self, env):
        super().__init__(env)
        self.best, self.renders = float("inf"), 0

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.best, self.renders = min(self.best, -reward), self.renders + 1
        return obs, reward, terminated, truncated, info


def twin(hyper, flags):
    from tgv_twin_gym import TgvTwinEnv

    steps = hyper.pop("steps")
    assert hyper.pop("n_envs") == 1, "serve-env is one environment"
    env = BestDistance(TgvTwinEnv(**flags))
    model = PPO("MlpPolicy", env, seed=0, device="cpu", **hyper)
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    wall = time.perf_counter() - start
    best, renders = env.best, env.renders
    env.close()
    return {"wall_s": wall, "best_distance": best, "renders": renders, "steps": model.num_timesteps}


if __name__ == "__main__":
    # SB3's logger otherwise leaves a folder in the system's temp dir at every learn().
    os.environ["SB3_LOGDIR"] = os.path.join(os.path.dirname(os.path.abspath(__file__)), "sb3_log")
    which, hyper = sys.argv[1], json.loads(sys.argv[2])
    result = pendulum(hyper) if which == "pendulum" else twin(hyper, json.loads(sys.argv[3]))
    print(json.dumps(result))
