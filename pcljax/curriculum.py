"""The curriculum interface and the baselines: uniform (the env's desired goals) and
box (uniform over the goal space's bounding box).

A curriculum picks the goal of every episode. At a step where episodes ended, the
trainer calls, per env in order, `update(state, success, hp)` with the outcome of each
episode that ended; then a proposal for each of those envs, in two parts:

- `prepare(state, key, s0, agent, hp)`: the costly part (candidates, their scores),
  from the first observation s0 of the next episode and the current agent seen as an
  `AgentView`: its deterministic policy `agent.policy(obs[M, O], goals[M, G]) ->
  actions[M, A]` and its value `agent.value(obs, goals, actions) -> [M]`. It is
  computed for all ended episodes at once, from the state as it was after the
  updates, so it must not read what `choose` changes;
- `choose(state, prepared, key, hp) -> (state, goal, diagnostics)`: the cheap part,
  per env in order, with a key of its own.

`propose` is the two in a row (on two keys split from its own). A curriculum that
learns a model of the agent trains it in `learn(state, key, replay, agent, hp)`
(`replay` the run's `ReplayState`, `agent` its `AgentView`), which the trainer calls
every `learn_every` env steps (None: never), once the agent learns; rarer work of its
own (MEGA's OMEGA mixing weight) goes in further methods of `learn`'s signature that
`scheduled` names with their periods. All are pure and jit-able; `state` is any pytree,
and `hp` all traced hyperparameters by section (`hp["pcl"]`, the agent's
`hp[config.agent]`).

To add a curriculum: one file whose class subclasses `Curriculum` under
`@register("name")`, and its module in the `CURRICULA` line below.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax

from envs.base import GoalEnv
from pcljax.config import TrainConfig
from pcljax.registry import Registry

Policy = Callable[[jax.Array, jax.Array], jax.Array]
Value = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]


class AgentView(NamedTuple):
    """What a curriculum sees of the agent: its deterministic goal-conditioned policy
    `policy(obs [M, O], goals [M, G]) -> actions [M, A]` and its value
    `value(obs, goals, actions) -> Q [M]` (`Agent.value`), both at its current
    parameters."""

    policy: Policy
    value: Value

#: the curricula by name; their modules register them when imported (this one's too)
CURRICULA = Registry("curriculum", ("pcljax.pcl", "pcljax.mega", "pcljax.vds"))
register = CURRICULA.register


def make_curriculum(config: TrainConfig, env: GoalEnv) -> Curriculum:
    """The curriculum `config.curriculum` names, for `env`."""
    return CURRICULA.get(config.curriculum).from_config(config, env)


class Curriculum:
    """Base class: the uniform curriculum's no-op state handling."""

    #: env steps (per seed) between `learn` calls; None when the curriculum has no model
    learn_every: int | None = None

    def __init__(self, env: GoalEnv):
        self.env = env

    @classmethod
    def from_config(cls, config: TrainConfig, env: GoalEnv) -> Curriculum:
        """The curriculum of `config` (its own section, if it has one) for `env`."""
        return cls(env)

    def init(self, key: jax.Array, hp: dict) -> Any:
        return ()

    def prepare(self, state: Any, key: jax.Array, s0: jax.Array, agent: AgentView,
                hp: dict) -> Any:
        """The costly, order-free part of a proposal (any pytree of arrays)."""
        raise NotImplementedError

    def choose(self, state: Any, prepared: Any, key: jax.Array,
               hp: dict) -> tuple[Any, jax.Array, dict]:
        """(state, goal [G], diagnostics dict of scalars) from `prepare`'s result."""
        raise NotImplementedError

    def propose(
        self, state: Any, key: jax.Array, s0: jax.Array, agent: AgentView, hp: dict
    ) -> tuple[Any, jax.Array, dict]:
        """One goal for an episode starting at s0: (state, goal [G], diagnostics)."""
        prepare_key, choose_key = jax.random.split(key)
        return self.choose(state, self.prepare(state, prepare_key, s0, agent, hp),
                           choose_key, hp)

    def update(self, state: Any, success: jax.Array, hp: dict) -> Any:
        return state

    def learn(self, state: Any, key: jax.Array, replay: Any, agent: AgentView,
              hp: dict) -> tuple[Any, dict]:
        return state, {}

    def scheduled(self) -> dict[str, int]:
        """The curriculum's scheduled calls: method name -> env steps (per seed) between
        calls, each method of `learn`'s signature; `learn` every `learn_every`."""
        return {} if self.learn_every is None else {"learn": self.learn_every}

    def call_group(self, method: str) -> str:
        """The update group (and metrics prefix) of scheduled method `method`: the
        curriculum's name for `learn`, `<name>_<method>` for the others."""
        return self.name if method == "learn" else f"{self.name}_{method}"

    def diagnostics_template(self) -> dict:
        """Zeros of the diagnostics `propose` returns (fixes the pytree structure)."""
        return {}


@register("uniform")
class UniformCurriculum(Curriculum):
    """The paper's baseline: every goal from the env's desired goals (its goal space's
    uniform distribution unless the task names desired goals apart from it: then
    MEGA's HER baseline, training on the desired goals)."""

    def prepare(self, state, key, s0, agent, hp):
        return self.env.sample_desired_goal_for(key, s0)

    def choose(self, state, prepared, key, hp):
        return state, prepared, {}


@register("box")
class BoxCurriculum(UniformCurriculum):
    """Goals uniform over the bounding box of the env's goal space, walls and goals no
    episode can reach included (GoalGAN's setting)."""

    def prepare(self, state, key, s0, agent, hp):
        return jax.random.uniform(key, (self.env.goal_size,), minval=self.env.goal_low,
                                  maxval=self.env.goal_high)
