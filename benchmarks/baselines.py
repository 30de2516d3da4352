"""The other side of the comparison: Stable-Baselines3 SAC (torch, on the CPU) and sbx
SAC (JAX) on the same tasks and SAC settings, when the optional `baselines` extra is
installed. A CPU comparison: on a GPU machine only sbx would use the GPU.

Tasks: our DC motor through `GymGoalEnv` (a gymnasium view of any of our goal envs, the
agent seeing obs ++ goal like ours), and gymnasium-robotics' PointMaze_UMaze-v3 (native
MuJoCo) with its dict observation flattened, against our MJX `point_maze/u`.
What differs: ours relabels with HER (ratio 0.8) and keeps a 10^6 buffer; theirs is
plain SAC with a 10^5 buffer, i.e. ours does at least their work per step.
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
        if not self.env.end_at_success:  # gymnasium's `terminated` is the success flag
            raise ValueError("a gymnasium env ends its episodes at success: "
                             "end_at_success=false is not supported here")
        size = int(self.env.observation_size) + self.env.goal_size
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (size,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (self.env.action_size,), np.float32)
        self._reset = jax.jit(lambda key: self._view(self.env.reset(key)))
        self._step = jax.jit(lambda state, action: self._view(self.env.step(state, action)))
        self._key = jax.random.key(seed)
        self._state = None

    @staticmethod
    def _view(state):
        """The state and what gymnasium needs of it (fetched in one transfer)."""
        return state, (jnp.concatenate([state.obs, state.info["goal"]]), state.reward,
                       state.info["success"] > 0, state.info["truncation"] > 0)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._key = jax.random.key(seed)
        self._key, key = jax.random.split(self._key)
        self._state, (obs, *_) = self._reset(key)
        return np.asarray(obs), {}

    def step(self, action):
        self._state, view = self._step(self._state, jnp.asarray(action, jnp.float32))
        obs, reward, success, truncated = jax.device_get(view)
        return obs, float(reward), bool(success), bool(truncated), {"is_success": bool(success)}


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
