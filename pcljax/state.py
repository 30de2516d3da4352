"""The training state of a batch of runs, and how one run starts.

A `TrainState` holds K runs (`RunState`s stacked on a leading run axis) and the env
steps taken per run so far. A run starts with fresh networks, empty replay, reset envs
and a first goal per env from its curriculum.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from envs.base import GoalEnv, State
from pcljax import replay as rb
from pcljax.agent import Agent, init_state
from pcljax.boundary import agent_view, choose_goals
from pcljax.curriculum import Curriculum


class RunState(NamedTuple):
    """State of one run (leaves carry a leading run axis inside a `TrainState`)."""

    env_state: State  # [E]
    #: the agent's state (`Agent.init`; its `actor_params` act)
    agent: Any
    replay: rb.ReplayState
    curriculum: Any
    key: jax.Array
    episode_return: jax.Array  # [E]
    #: the warm-up's current random action per env (held for `warmup_action_repeat`)
    warmup_action: jax.Array  # [E, A]
    #: the behaviour policy's noise state (gSDE: an exploration matrix per env)
    exploration: Any
    #: the curriculum's diagnostics of each env's current goal, as it was chosen (PCL: its
    #: score and quantile), reported beside that episode's outcome when it ends
    goal_diagnostics: dict  # [E] each


class TrainState(NamedTuple):
    runs: RunState  # leading axis K
    #: env steps taken per run so far (the same for every run)
    env_steps: jax.Array


def init_run(env: GoalEnv, agent: Agent, curriculum: Curriculum, num_envs: int,
             capacity_per_env: int, key: jax.Array, hp: dict,
             average_actor: bool = False) -> RunState:
    """One fresh run: networks (with the actor's average if `average_actor`), reset envs
    with their first goals, empty replay."""
    E = num_envs
    agent_key, cur_key, reset_key, prepare_key, choose_key, noise_key, key = jax.random.split(
        key, 7)
    agent_state = init_state(agent, agent_key, hp[agent.name], average_actor)
    cur = curriculum.init(cur_key, hp)
    env_state = jax.vmap(env.reset)(jax.random.split(reset_key, E))
    prepared = jax.vmap(curriculum.prepare, in_axes=(None, 0, 0, None, None))(
        cur, jax.random.split(prepare_key, E), env_state.obs, agent_view(agent, agent_state),
        hp)
    cur, (goals, goal_diagnostics) = choose_goals(curriculum, cur, prepared, choose_key,
                                                  jnp.ones(E, bool), hp)
    env_state = jax.vmap(env.set_goal)(env_state, goals)
    replay = rb.init(capacity_per_env, E, int(env.observation_size), env.action_size,
                     env.goal_size)
    exploration = agent.init_exploration(noise_key, agent_state.actor_params, E,
                                         hp[agent.name])
    return RunState(env_state, agent_state, replay, cur, key, jnp.zeros(E),
                    jnp.zeros((E, env.action_size)), exploration, goal_diagnostics)
