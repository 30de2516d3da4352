"""The scheduled updates of a batch of runs: the agent's (on replay minibatches) and the
curriculum's (`Curriculum.learn` and any other method `Curriculum.scheduled` names),
each one call of several updates."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp

from envs.base import GoalEnv
from pcljax import replay as rb
from pcljax.agent import Agent
from pcljax.boundary import agent_view
from pcljax.curriculum import Curriculum
from pcljax.execution import update_runs
from pcljax.keys import scan_with_keys
from pcljax.optim import CONSTANT, LearningRate
from pcljax.state import RunState


@dataclass(frozen=True)
class Updates:
    """One call of each scheduled update for every run (leading run axis K)."""

    env: GoalEnv
    agent: Agent
    curriculum: Curriculum
    batch_size: int
    #: agent updates per call, and per scheduled curriculum method its calls per call
    agent_updates: int
    model_updates: dict[str, int]
    #: whether HER's relabelling is compiled in (any run of the batch relabels)
    use_her: bool
    #: the agent updates of a batch's runs go one run after another (`execution.in_turn`)
    sequential: bool
    #: the agent's learning-rate schedule
    learning_rate: LearningRate = CONSTANT

    def agent_batches(self, replay: rb.ReplayState, key: jax.Array, hp: dict) -> dict:
        """One run's minibatches of one call (leading axis `agent_updates`),
        HER-relabelled where the run relabels (`replay.her_batch`)."""
        def one(key):
            return rb.her_batch(replay, self.env, key, self.batch_size,
                                hp["replay"]["her_ratio"], self.use_her)

        return jax.vmap(one)(jax.random.split(key, self.agent_updates))

    def update_agents(self, runs: RunState, key: jax.Array, hp: dict) -> tuple[Any, dict]:
        """One call's agent updates of every run (`key`: one per run): minibatches drawn
        vmapped over runs, the updates vmapped too or one run after another."""
        keys = jax.vmap(jax.random.split)(key)
        batch_keys, update_keys = keys[:, 0], keys[:, 1]
        batches = jax.vmap(self.agent_batches)(runs.replay, batch_keys, hp)
        return update_runs(self.agent, runs.agent, batches, update_keys,
                           hp[self.agent.name], self.sequential, self.learning_rate)

    def agent_call(self, runs: RunState, hp: dict) -> tuple[RunState, dict]:
        """The agent's call: the behaviour noise redrawn from the policy first where it
        is redrawn with the updates (`Agent.redraw_every` unset), then the updates."""
        runs, (update_key, redraw_key) = split_run_keys(runs, 2)
        if self.agent.redraw_every is None:
            runs = runs._replace(exploration=self.redraw(
                runs.exploration, runs.agent.actor_params, redraw_key))
        agent_state, metrics = self.update_agents(runs, update_key, hp)
        return runs._replace(agent=agent_state), metrics

    def model_call(self, method: str) -> Callable[[RunState, dict], tuple[RunState, dict]]:
        """The call of the curriculum's scheduled `method` (`learn` or another that
        `Curriculum.scheduled` names): its `model_updates[method]` calls per run,
        metrics their means."""
        function = getattr(self.curriculum, method)

        def call(runs: RunState, hp: dict) -> tuple[RunState, dict]:
            def per_run(run, key, hp):
                agent = agent_view(self.agent, run.agent)

                def one(cur, _, key):
                    return function(cur, key, run.replay, agent, hp)

                cur, metrics = scan_with_keys(one, run.curriculum, None, key,
                                              self.model_updates[method])
                return cur, jax.tree.map(jnp.mean, metrics)

            runs, (key,) = split_run_keys(runs, 1)
            cur, metrics = jax.vmap(per_run)(runs, key, hp)
            return runs._replace(curriculum=cur), metrics

        return call

    def redraw(self, exploration: Any, actor_params: Any, keys: jax.Array) -> Any:
        """New behaviour noise of every run, drawn from its policy (`keys`: one per run)."""
        return jax.vmap(self.agent.redraw)(exploration, actor_params, keys)


def split_run_keys(runs: RunState, n: int) -> tuple[RunState, tuple[jax.Array, ...]]:
    """`n` fresh keys per run (each [K]) split off the runs' keys, which move on."""
    keys = jax.vmap(lambda k: jax.random.split(k, n + 1))(runs.key)
    return runs._replace(key=keys[:, 0]), tuple(keys[:, i] for i in range(1, n + 1))
