"""Coverage: the fraction of (evaluation goal x attempt) episodes that succeed.

Every goal of the env's fixed evaluation set is attempted `env.eval_attempts` times
from the env's start distribution with the deterministic policy; all attempts run at
once (vmapped) for a full episode, inside the compiled training program.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from envs.base import GoalEnv


def eval_goal_set(env: GoalEnv) -> np.ndarray:
    """Every evaluation goal repeated `eval_attempts` times: [goals * attempts, G]."""
    return np.repeat(env.eval_goals(), env.eval_attempts, axis=0)


def make_evaluate(
    env: GoalEnv, act: Callable[[dict, jax.Array], jax.Array]
) -> Callable[[dict, jax.Array], jax.Array]:
    """`evaluate(actor_params, key) -> success [goals * attempts]` (float 0/1).

    `act(actor_params, obs_goal[N, O + G]) -> actions[N, A]` is the deterministic policy.
    An attempt succeeds if its episode ends by success before the time limit.
    """
    goals = jnp.asarray(eval_goal_set(env))

    def evaluate(actor_params: dict, key: jax.Array) -> jax.Array:
        keys = jax.random.split(key, goals.shape[0])
        state = jax.vmap(env.reset_with_goal)(keys, goals)

        def step(carry, _):
            state, succeeded, finished = carry
            action = act(actor_params, jnp.concatenate([state.obs, goals], axis=-1))
            state = jax.vmap(env.step)(state, action)
            succeeded = succeeded | (~finished & (state.info["success"] > 0))
            finished = finished | (state.done > 0)
            return (state, succeeded, finished), None

        flags = jnp.zeros(goals.shape[0], bool)
        (_, succeeded, _), _ = jax.lax.scan(
            step, (state, flags, flags), None, length=env.episode_length
        )
        return succeeded.astype(jnp.float32)

    return evaluate
