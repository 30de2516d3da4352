"""The agent seam: what the trainer, evaluation, curricula and benchmarks need of an
off-policy goal-conditioned agent, the registry of agents, and one run's several updates
on pre-drawn minibatches (how the runs of a batch apply theirs: `pcljax.execution`).

An agent sees x = concat(obs, goal). Its state is a pytree with an `actor_params`
field (what acting and goal scoring read), a `critic_params` field (what `value` reads:
the curricula that judge goals by the agent's value) and an `actor_ema` field (None by
default): the moving average of the actor that evaluation reads where one is kept
(`actor_ema_rate` < 1), kept here for every agent (`init_state`, `update_many`). A
learning-rate schedule (`lr_schedule`) reads the state's `updates` count.
Settings live in the config section named like the agent (`sac`, `td3`), an
`AgentConfig`; that section's traced values arrive as `hp` at call time. To add an
agent: one file whose class subclasses `Agent` under `@register("name")`, a config
section of that name, and its module in the `AGENTS` line below.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax

from envs.base import GoalEnv
from pcljax.config import TrainConfig
from pcljax.config_agents import AgentConfig
from pcljax.keys import scan_with_keys
from pcljax.optim import CONSTANT, LearningRate, at_learning_rate
from pcljax.registry import Registry
from pcljax.traced import variants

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


# ------------------------------------------------------- the actor's moving average
def averages_actor(config: TrainConfig) -> bool:
    """Whether the runs of `config` keep a moving average of the actor: where any run's
    `actor_ema_rate` is below 1 (then every run of the batch keeps one; at rate 1 it
    equals the actor)."""
    return any(agent_config(c).actor_ema_rate < 1 for _, c in variants(config))


def acts_randomly(config: TrainConfig) -> bool:
    """Whether the runs of `config` may replace policy actions by random ones after the
    warm-up: where any run's `random_action_prob` or `go_explore_prob` is above 0 (the
    others' programs then draw the coins too, never taking one)."""
    return any(agent_config(c).random_action_prob > 0 or agent_config(c).go_explore_prob > 0
               for _, c in variants(config))


def init_state(agent: Agent, key: jax.Array, hp: dict, average_actor: bool) -> Any:
    """A fresh agent state (`Agent.init`) and, with `average_actor`, the actor's
    average, starting at the actor."""
    state = agent.init(key, hp)
    return state._replace(actor_ema=state.actor_params) if average_actor else state


def evaluated_actor(state: Any) -> Any:
    """The actor parameters that evaluations and the saved policy act with: the
    average where one is kept, else the actor."""
    return state.actor_params if state.actor_ema is None else state.actor_ema


# ------------------------------------------------------------- one run's updates
def update_many(agent: Agent, state: Any, batches: dict, key: jax.Array, hp: dict,
                learning_rate: LearningRate = CONSTANT) -> tuple[Any, dict]:
    """One run's updates, one after another, on pre-drawn minibatches (leading axis U):
    a decaying `learning_rate` schedule sets each update's rate in the state's
    optimisers first (at the state's `updates` count, reported as `learning_rate`), the
    actor's average (where kept) moves after it; metrics are their means."""
    def one(state, batch, key):
        rate = {}
        if learning_rate.decays:
            rate["learning_rate"] = learning_rate(hp["learning_rate"], hp["lr_floor"],
                                                  state.updates)
            state = at_learning_rate(state, rate["learning_rate"])
        new, metrics = agent.update(state, batch, key, hp)
        metrics = {**metrics, **rate}
        if state.actor_ema is not None:
            new = new._replace(actor_ema=optax.incremental_update(
                new.actor_params, state.actor_ema, hp["actor_ema_rate"]))
        return new, metrics

    state, metrics = scan_with_keys(one, state, batches, key)
    return state, jax.tree.map(jnp.mean, metrics)
