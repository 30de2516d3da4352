"""Coverage: the fraction of (evaluation goal x attempt) episodes that succeed.

Every goal of the env's fixed evaluation set is attempted `env.eval_attempts` times
from the env's start distribution with a given policy (the trainer's `eval_policy`:
deterministic by default); all attempts run at once (vmapped) for a full episode, inside
the compiled training program. `rollout` is the same episode for any goals, optionally
recording the achieved goals (paths).

Beside success, every episode reports its *closest hold*: the smallest, over the
episode's windows of `env.success_hold` consecutive steps, of the largest distance to
the goal within the window (`GoalEnv.goal_distance`). An episode succeeds exactly when
its closest hold is within the success tolerance, so the closest hold says by how much
a failed episode missed (the DC motor: |speed - goal| over the held steps against the
tolerance; a maze, hold 1: the nearest approach).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs.base import GoalEnv
from pcljax.keys import scan_with_keys

#: act(policy, obs_goal [N, O + G], key) -> actions [N, A]; `policy` is any pytree (the
#: parameters and, for an exploring policy, its noise state)
Act = Callable[[Any, jax.Array, jax.Array], jax.Array]


def eval_goal_set(env: GoalEnv, goals: np.ndarray | None = None,
                  attempts: int | None = None) -> np.ndarray:
    """Every goal (default: the env's evaluation goals) repeated `attempts` times
    (default: `env.eval_attempts`), goal-major: [goals * attempts, G]."""
    goals = env.eval_goals() if goals is None else np.asarray(goals, np.float32)
    return np.repeat(goals, env.eval_attempts if attempts is None else attempts, axis=0)


class Episodes(NamedTuple):
    """Outcomes of a batch of evaluation episodes, one entry per episode [N]."""

    #: 1.0 where the episode ended by success before the time limit, else 0.0
    success: jax.Array
    #: the closest hold (see the module docstring); inf where the episode was shorter
    #: than the hold
    closest: jax.Array
    #: with `record`: the achieved goals [T + 1, N, G] from the start state on, frozen
    #: once an episode has ended; else None
    paths: jax.Array | None = None


def rollout(env: GoalEnv, act: Act, policy: Any, goals: jax.Array, key: jax.Array,
            record: bool = False) -> Episodes:
    """One episode of `act(policy, ...)` per goal, all at once (see `Episodes`)."""
    reset_key, act_key = jax.random.split(key)
    n = goals.shape[0]
    state = jax.vmap(env.reset_with_goal)(jax.random.split(reset_key, n), goals)

    def step(carry, _, key):
        state, succeeded, finished, position, window, closest = carry
        # the goal of the episode: the env may have perturbed the one asked for
        action = act(policy, jnp.concatenate([state.obs, state.info["goal"]], axis=-1), key)
        state = jax.vmap(env.step)(state, action)
        succeeded = succeeded | (~finished & (state.info["success"] > 0))
        achieved = env.achieved_goal(state.obs)
        # the distances of the last `success_hold` steps; their largest is this step's hold
        window = jnp.concatenate(
            [window[:, 1:], env.goal_distance(achieved, state.info["goal"])[:, None]], axis=1)
        closest = jnp.where(finished, closest, jnp.minimum(closest, jnp.max(window, axis=1)))
        position = jnp.where(finished[:, None], position, achieved)
        # an attempt ends at its first success also where training episodes run on
        finished = finished | (state.done > 0) | (state.info["success"] > 0)
        return (state, succeeded, finished, position, window, closest), (
            position if record else None)

    flags = jnp.zeros(n, bool)
    far = jnp.full(n, jnp.inf, jnp.float32)
    start = env.achieved_goal(state.obs)
    carry = (state, flags, flags, start, jnp.full((n, env.success_hold), jnp.inf), far)
    (_, succeeded, _, _, _, closest), path = scan_with_keys(
        step, carry, None, act_key, env.episode_length)
    paths = jnp.concatenate([start[None], path], axis=0) if record else None
    return Episodes(succeeded.astype(jnp.float32), closest, paths)


class Evaluate:
    """`evaluate(policy, key) -> Episodes` over a fixed goal set (default: the env's
    evaluation set), each goal `env.eval_attempts` times, goal-major (`episodes` = goals
    x attempts), with `act(policy, obs_goal, key)`."""

    def __init__(self, env: GoalEnv, act: Act, goals: np.ndarray | None = None):
        self.env, self.act = env, act
        self.goals = jnp.asarray(eval_goal_set(env, goals))
        self.episodes = int(self.goals.shape[0])

    def __call__(self, policy: Any, key: jax.Array) -> Episodes:
        return rollout(self.env, self.act, policy, self.goals, key)


def make_evaluate(env: GoalEnv, act: Act, goals: np.ndarray | None = None) -> Evaluate:
    """The evaluation of `env` with the policy `act` on `goals` (default: its evaluation
    goals; see `Evaluate`)."""
    return Evaluate(env, act, goals)
