"""The curriculum interface and the baseline uniform curriculum.

A curriculum picks the goal of every episode. The trainer calls, per env and in order:
`update(state, success, hp)` with the outcome of the episode that just ended, then
`propose(state, key, s0, policy, hp)` with the first observation of the next episode
and the current policy `policy(obs[M, O], goals[M, G]) -> actions[M, A]`. A curriculum
that learns a model of the agent trains it in `learn(state, key, replay, hp)`, which the
trainer calls every `learn_every` env steps (None: never). All four are pure and
jit-able; `state` is any pytree.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax

from envs.base import GoalEnv

Policy = Callable[[jax.Array, jax.Array], jax.Array]


class Curriculum:
    """Base class: the uniform curriculum's no-op state handling."""

    #: env steps (per seed) between `learn` calls; None when the curriculum has no model
    learn_every: int | None = None

    def __init__(self, env: GoalEnv):
        self.env = env

    def init(self, key: jax.Array, hp: dict) -> Any:
        return ()

    def propose(
        self, state: Any, key: jax.Array, s0: jax.Array, policy: Policy, hp: dict
    ) -> tuple[Any, jax.Array, dict]:
        """(state, goal [G], diagnostics dict of scalars)."""
        raise NotImplementedError

    def update(self, state: Any, success: jax.Array, hp: dict) -> Any:
        return state

    def learn(self, state: Any, key: jax.Array, replay: Any, hp: dict) -> tuple[Any, dict]:
        return state, {}

    def diagnostics_template(self) -> dict:
        """Zeros of the diagnostics `propose` returns (fixes the pytree structure)."""
        return {}


class UniformCurriculum(Curriculum):
    """The paper's baseline: every goal from the env's uniform goal distribution."""

    def propose(self, state, key, s0, policy, hp):
        return state, self.env.sample_goal_for(key, s0), {}
