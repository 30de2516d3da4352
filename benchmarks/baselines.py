"""The other side of the comparison: Stable-Baselines3 SAC (torch) and sbx SAC (JAX) on
the same tasks and SAC settings, when the optional `baselines` extra is installed.

Tasks: our DC motor through `GymGoalEnv` (a gymnasium view of any of our goal envs, the
agent seeing obs ++ goal like ours), and gymnasium-robotics' PointMaze_UMaze-v3 with its
dict observation flattened.
"""

from __future__ import annotations

import importlib.util
import time

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

import envs

#: our env each baseline task is compared with
OUR_ENV = {"dc_motor": "dc_motor", "PointMaze_UMaze-v3": "point_maze/u"}


def available() -> dict[str, bool]:
    """Which baseline libraries are importable."""
    return {"sb3": importlib.util.find_spec("stable_baselines3") is not None,
            "sbx": importlib.util.find_spec("sbx") is not None}


def make_gym_env(task: str):
    """A gymnasium env for `task`: one of ours by registry name, or a gymnasium id."""
    if task in envs.registered():
        return GymGoalEnv(task)
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    return gym.wrappers.FlattenObservation(gym.make(task))


class GymGoalEnv(gym.Env):
    """One of our goal envs as a single gymnasium env (jitted reset/step on the CPU):
    observation obs ++ goal, reward and success from the env, truncation at its limit."""

    def __init__(self, name: str, seed: int = 0, **options):
        self.env = envs.make(name, **options)
        size = int(self.env.observation_size) + self.env.goal_size
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (size,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self.env.action_size,), np.float32)
        self._reset = jax.jit(self.env.reset)
        self._step = jax.jit(self.env.step)
        self._key = jax.random.key(seed)
        self._state = None

    def _observation(self) -> np.ndarray:
        return np.asarray(jnp.concatenate([self._state.obs, self._state.info["goal"]]))

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._key = jax.random.key(seed)
        self._key, key = jax.random.split(self._key)
        self._state = self._reset(key)
        return self._observation(), {}

    def step(self, action):
        self._state = self._step(self._state, jnp.asarray(action, jnp.float32))
        info = jax.device_get(self._state.info)
        success = bool(info["success"] > 0)
        return (self._observation(), float(self._state.reward), success,
                bool(info["truncation"] > 0), {"is_success": success})


def sac_throughput(library: str, task: str, hidden: list[int], batch_size: int,
                   train_every: int, steps: int) -> dict:
    """Env steps/s of `library`'s SAC learning on `task` (after `batch_size` random
    steps and a short warm-up of updates, which are not timed)."""
    if library == "sb3":
        from stable_baselines3 import SAC

        extra = {"device": "cpu"}
    else:
        from sbx import SAC

        extra = {}
    env = make_gym_env(task)
    model = SAC("MlpPolicy", env, learning_rate=1e-3, buffer_size=100_000,
                learning_starts=batch_size, batch_size=batch_size, train_freq=train_every,
                gradient_steps=1, policy_kwargs={"net_arch": list(hidden)}, seed=0, verbose=0,
                **extra)
    model.learn(batch_size + 4 * train_every)  # compile/allocate outside the timing
    t0 = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    seconds = time.perf_counter() - t0
    return {"library": library, "task": task, "steps_per_s": steps / seconds,
            "timed_steps": steps}
