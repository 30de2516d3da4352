"""The agent seam: what the trainer, evaluation, curricula and benchmarks need of an
off-policy goal-conditioned agent, the registry of agents, and one run's several updates
on pre-drawn minibatches (how the runs of a batch apply theirs: `pcljax.execution`).

An agent sees x = concat(obs, goal). Its state is a pytree with an `actor_params`
field (what acting, evaluation and goal scoring read) and a `critic_params` field (what
`value` reads: the curricula that judge goals by the agent's value). Settings live in the config
section named like the agent (`sac`, `td3`), an `AgentConfig`; that section's traced
values arrive as `hp` at call time. To add an agent: one file whose class subclasses
`Agent` under `@register("name")`, a config section of that name, and its module in
the `AGENTS` line below.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from envs.base import GoalEnv
from pcljax.config import TrainConfig
from pcljax.config_agents import AgentConfig
from pcljax.keys import scan_with_keys
from pcljax.registry import Registry

#: the agents by name; their modules register them when imported
AGENTS = Registry("agent", ("pcljax.sac", "pcljax.td3"))
register = AGENTS.register


class Agent:
    """Base class and interface. Subclasses implement `from_config`, `init`,
    `deterministic_action`, `value`, `explore` and `update`; the exploration state defaults to
    none. All are pure and jit-able, and `hp` is the traced values of the agent's config
    section."""

    #: the registry name, which is also the config section (set by `register`)
    name: str = ""
    #: env steps (per run) between redraws of the exploration state (None: at each
    #: update call)
    redraw_every: int | None = None

    @classmethod
    def from_config(cls, config: TrainConfig, env: GoalEnv) -> Agent:
        """The agent of `config`'s section of its name, for `env`."""
        raise NotImplementedError

    def init(self, key: jax.Array, hp: dict) -> Any:
        """A fresh agent state (with an `actor_params` field)."""
        raise NotImplementedError

    def deterministic_action(self, actor_params: Any, x: jax.Array) -> jax.Array:
        """The noise-free action in [-1, 1]: evaluation and goal scoring use it."""
        raise NotImplementedError

    def value(self, critic_params: Any, x: jax.Array, action: jax.Array) -> jax.Array:
        """The agent's estimate Q(x, a) [batch] of a batch (twin critics: their min, the
        value their targets bootstrap from)."""
        raise NotImplementedError

    def init_exploration(self, key: jax.Array, actor_params: Any, num_envs: int,
                         hp: dict) -> Any:
        """The behaviour noise state of `num_envs` envs (any pytree, () if none; traced
        noise scales of `hp` may live in it, as `explore` gets no `hp`)."""
        return ()

    def explore(self, actor_params: Any, x: jax.Array, exploration: Any,
                key: jax.Array) -> jax.Array:
        """Behaviour actions of a batch, with exploration noise."""
        raise NotImplementedError

    def redraw(self, exploration: Any, actor_params: Any, key: jax.Array) -> Any:
        """A fresh exploration state (called at the steps where noise is redrawn)."""
        return exploration

    def update(self, state: Any, batch: dict, key: jax.Array, hp: dict) -> tuple[Any, dict]:
        """One gradient step on a minibatch (x, action, reward, next_x, terminal, as
        `replay.her_batch` draws it); returns the state and scalar metrics."""
        raise NotImplementedError


def make_agent(config: TrainConfig, env: GoalEnv) -> Agent:
    """The agent `config.agent` names, built from its config section."""
    return AGENTS.get(config.agent).from_config(config, env)


def agent_config(config: TrainConfig) -> AgentConfig:
    """The config section of the agent `config.agent` names."""
    return getattr(config, config.agent)


# ------------------------------------------------------------- one run's updates
def update_many(agent: Agent, state: Any, batches: dict, key: jax.Array,
                hp: dict) -> tuple[Any, dict]:
    """One run's updates, one after another, on pre-drawn minibatches (leading axis U);
    metrics are their means."""
    def one(state, batch, key):
        return agent.update(state, batch, key, hp)

    state, metrics = scan_with_keys(one, state, batches, key)
    return state, jax.tree.map(jnp.mean, metrics)
