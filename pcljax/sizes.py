"""Sizes checked before the work: the device memory a training batch or an evaluation
plans to hold, estimated from shapes alone (nothing is allocated or compiled), against
what the local devices have.

A training batch holds its state once (chunks donate it: replay, env and agent states)
and, while it evaluates, one env state per evaluation episode of every run; an
evaluation holds an env state per episode and, when it records paths, the achieved
goals of every step. What XLA adds for its temporaries is not counted, so the check
refuses only what cannot fit.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp

from envs.base import GoalEnv
from pcljax.config import TrainConfig
from pcljax.runs import run_keys, stack_hyperparameters


class TooLargeError(ValueError):
    """A batch whose planned memory exceeds what the devices have."""


def nbytes(tree) -> int:
    """Bytes of the arrays (or shapes) of a pytree."""
    return sum(leaf.size * leaf.dtype.itemsize for leaf in jax.tree.leaves(tree))


def env_state_bytes(env: GoalEnv) -> int:
    """Bytes of one env's state."""
    goal = jax.ShapeDtypeStruct((env.goal_size,), jnp.float32)
    return nbytes(jax.eval_shape(env.reset_with_goal, jax.random.key(0), goal))


def device_bytes() -> tuple[int, str]:
    """(bytes, what) of memory the local devices have: the sum of their limits, or the
    host's memory for CPU devices."""
    devices = jax.local_devices()
    limits = [(d.memory_stats() or {}).get("bytes_limit") for d in devices]
    if all(limits):
        return sum(limits), f"{len(devices)} {devices[0].platform} device(s)"
    return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"), "this host's memory"


def _gib(count: int) -> str:
    return f"{count / 2**30:.1f} GiB"


def check_fits(planned: int, what: str, advice: str) -> None:
    """Raise TooLargeError when `planned` bytes exceed the devices' memory."""
    have, where = device_bytes()
    if planned > have:
        raise TooLargeError(f"{what} plans {_gib(planned)} of device memory, more than "
                            f"the {_gib(have)} of {where}: {advice}")


def check_training(trainer) -> None:
    """Refuse (TooLargeError) a training batch that cannot fit: `trainer.init`'s
    state of every run plus the env states of one evaluation of each."""
    config: TrainConfig = trainer.config
    state = jax.eval_shape(trainer.init, run_keys(config), stack_hyperparameters(config))
    evaluation = config.runs * trainer.evaluate.episodes * env_state_bytes(trainer.env)
    check_fits(nbytes(state) + evaluation,
               f"training {config.runs} run(s) (replay {_gib(nbytes(state.runs.replay))})",
               "lower replay.capacity, num_envs or the runs (--seeds, --vary)")


def check_evaluation(env: GoalEnv, runs: int, episodes: int, record: bool) -> None:
    """Refuse (TooLargeError) an evaluation of `episodes` per run that cannot fit."""
    per_episode = env_state_bytes(env) + (
        (env.episode_length + 1) * env.goal_size * 4 if record else 0)
    check_fits(runs * episodes * per_episode,
               f"evaluating {episodes} episode(s) of each of {runs} run(s)",
               "lower --attempts or the --goals")
