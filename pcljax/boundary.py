"""Episode boundaries: record the outcomes of the episodes that ended, reset those envs
and pick their new goals.

Resets and the costly part of each goal proposal (`Curriculum.prepare`) run only for
the (run, env) pairs whose episode ended (`sparse.map_marked`): a per-env `lax.cond`
under `vmap` would compute them for every env of every run. The cheap part
(`Curriculum.choose`) and the outcome records then run per env in order, masked.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from envs.base import GoalEnv
from pcljax.agent import Agent
from pcljax.curriculum import AgentView, Curriculum, Policy
from pcljax.keys import scan_with_keys
from pcljax.sparse import map_marked


class AgentNetworks(NamedTuple):
    """The parts of an agent state that `agent_view` reads."""

    actor_params: Any
    critic_params: Any


def where_tree(mask: jax.Array, new: Any, old: Any) -> Any:
    """Per-env select of two pytrees with a leading env axis."""

    def select(a, b):
        return jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - mask.ndim)), a, b)

    return jax.tree.map(select, new, old)


def goal_policy(agent: Agent, actor_params: Any) -> Policy:
    """The deterministic goal-conditioned policy a curriculum scores goals with."""
    return lambda obs, goals: agent.deterministic_action(
        actor_params, jnp.concatenate([obs, goals], axis=-1))


def agent_view(agent: Agent, agent_state: Any) -> AgentView:
    """The curricula's view of an agent state (`Curriculum.prepare`, `learn`); any
    pytree with `actor_params` and `critic_params` fields will do."""
    return AgentView(goal_policy(agent, agent_state.actor_params),
                     lambda obs, goals, actions: agent.value(
                         agent_state.critic_params, jnp.concatenate([obs, goals], axis=-1),
                         actions))


def choose_goals(curriculum: Curriculum, state: Any, prepared: Any, key: jax.Array,
                 mask: jax.Array, hp: dict) -> tuple[Any, tuple[jax.Array, dict]]:
    """Goals of one run's masked envs from their prepared proposals, in env order (the
    cheap part of a proposal, so a per-env select costs little), each env's choice on
    a key of its own from `key`; unmasked envs get zeros and the diagnostics template."""
    template = curriculum.diagnostics_template()

    def per_env(cur, inputs, key):
        needed, prepared = inputs
        chosen, goal, info = curriculum.choose(cur, prepared, key, hp)
        return where_tree(needed, chosen, cur), (jnp.where(needed, goal, 0.0),
                                                 where_tree(needed, info, template))

    return scan_with_keys(per_env, state, (mask, prepared), key)


def record_outcomes(curriculum: Curriculum, state: Any, success: jax.Array,
                    mask: jax.Array, hp: dict) -> Any:
    """One run's curriculum state after the outcomes of its masked envs, in env order."""
    def per_env(cur, inputs):
        done, succeeded = inputs
        return where_tree(done, curriculum.update(cur, succeeded, hp), cur), None

    return jax.lax.scan(per_env, state, (mask, success))[0]


def episode_boundaries(env: GoalEnv, agent: Agent, curriculum: Curriculum, runs: Any,
                       keys: jax.Array, hp: dict) -> tuple[Any, dict]:
    """For every run of `runs` (a `RunState` with a leading run axis; `keys` one per
    run): the outcomes of finished episodes recorded, those envs reset with new goals.
    Returns the runs and the episode records (masked by "done"): each ended episode's
    success, return, goal and diagnostics (`ended_goal`), and the curriculum's
    diagnostics of the goals chosen for the episodes that follow (`curriculum`)."""
    done = runs.env_state.done > 0  # [K, E]
    success = env.episode_success(runs.env_state.info) > 0
    K, E = done.shape
    cur = jax.vmap(lambda *args: record_outcomes(curriculum, *args))(
        runs.curriculum, success, done, hp)

    def env_keys(key):  # per env its reset's and its proposal's [E]; the choices' key
        reset_key, prepare_key, choose_key = jax.random.split(key, 3)
        return jax.random.split(reset_key, E), jax.random.split(prepare_key, E), choose_key

    reset_keys, prepare_keys, choose_keys = jax.vmap(env_keys)(keys)

    def fresh_episode(run, keys):
        cur, networks, run_hp = run
        reset_key, prepare_key = keys
        state = env.reset(reset_key)
        prepared = curriculum.prepare(cur, prepare_key, state.obs,
                                      agent_view(agent, networks), run_hp)
        return state, prepared

    # the networks only: the rest of the agent state is not gathered per ended episode
    networks = AgentNetworks(runs.agent.actor_params, runs.agent.critic_params)
    fresh, prepared = map_marked(fresh_episode, done, (cur, networks, hp),
                                 (reset_keys, prepare_keys))
    cur, (goals, info) = jax.vmap(lambda *args: choose_goals(curriculum, *args))(
        cur, prepared, choose_keys, done, hp)
    fresh = jax.vmap(jax.vmap(env.set_goal))(fresh, goals)
    episode = {"done": done, "success": success, "return": runs.episode_return,
               "goal": runs.env_state.info["goal"], "curriculum": info,
               "ended_goal": runs.goal_diagnostics}
    runs = runs._replace(
        env_state=where_tree(done, fresh, runs.env_state),
        curriculum=cur,
        episode_return=jnp.where(done, 0.0, runs.episode_return),
        goal_diagnostics=where_tree(done, info, runs.goal_diagnostics),
    )
    return runs, episode
