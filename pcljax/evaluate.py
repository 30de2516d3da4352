"""Coverage: the fraction of (evaluation goal x attempt) episodes that succeed.

Every goal of the env's fixed evaluation set is attempted `env.eval_attempts` times
from the env's start distribution with the deterministic policy; all attempts run at
once (vmapped) for a full episode, inside the compiled training program. `rollout`
is the same episode for any goals, optionally recording the achieved goals (paths).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from envs.base import GoalEnv

Act = Callable[[dict, jax.Array], jax.Array]


def eval_goal_set(env: GoalEnv, goals: np.ndarray | None = None,
                  attempts: int | None = None) -> np.ndarray:
    """Every goal (default: the env's evaluation goals) repeated `attempts` times
    (default: `env.eval_attempts`), goal-major: [goals * attempts, G]."""
    goals = env.eval_goals() if goals is None else np.asarray(goals, np.float32)
    return np.repeat(goals, env.eval_attempts if attempts is None else attempts, axis=0)


def rollout(env: GoalEnv, act: Act, actor_params: dict, goals: jax.Array, key: jax.Array,
            record: bool = False):
    """One deterministic-policy episode per goal, all at once.

    Returns success [N] (float 0/1: the episode ended by success before the time limit)
    and, with `record`, the achieved goals [T + 1, N, G] from the start state on, frozen
    once an episode has ended."""
    keys = jax.random.split(key, goals.shape[0])
    state = jax.vmap(env.reset_with_goal)(keys, goals)

    def step(carry, _):
        state, succeeded, finished, position = carry
        action = act(actor_params, jnp.concatenate([state.obs, goals], axis=-1))
        state = jax.vmap(env.step)(state, action)
        succeeded = succeeded | (~finished & (state.info["success"] > 0))
        position = jnp.where(finished[:, None], position, env.achieved_goal(state.obs))
        finished = finished | (state.done > 0)
        return (state, succeeded, finished, position), position if record else None

    flags = jnp.zeros(goals.shape[0], bool)
    start = env.achieved_goal(state.obs)
    (_, succeeded, _, _), path = jax.lax.scan(
        step, (state, flags, flags, start), None, length=env.episode_length)
    success = succeeded.astype(jnp.float32)
    if not record:
        return success
    return success, jnp.concatenate([start[None], path], axis=0)


def make_evaluate(env: GoalEnv, act: Act) -> Callable[[dict, jax.Array], jax.Array]:
    """`evaluate(actor_params, key) -> success [goals * attempts]` over the env's
    evaluation set. `act(actor_params, obs_goal[N, O + G]) -> actions[N, A]` is the
    deterministic policy."""
    goals = jnp.asarray(eval_goal_set(env))
    return lambda actor_params, key: rollout(env, act, actor_params, goals, key)
