"""One env step of one run: act, step its envs, store the transitions."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs.base import GoalEnv
from pcljax import replay as rb
from pcljax.agent import Agent
from pcljax.state import RunState


def act(env: GoalEnv, agent: Agent, warmup_action_repeat: int, run: RunState,
        key: jax.Array, random_phase: jax.Array, hp: dict | None
        ) -> tuple[jax.Array, jax.Array]:
    """The behaviour policy's action, or in the warm-up (`random_phase`) a uniform random
    action redrawn every `warmup_action_repeat` steps of the episode; after it, with
    `hp` (the agent's section; None: never), a fresh uniform one with probability
    `random_action_prob` + `go_explore_prob` x the episode's steps at a success.
    Returns (action, the held random action)."""
    policy_key, random_key = jax.random.split(key)
    state = run.env_state
    x = jnp.concatenate([state.obs, state.info["goal"]], axis=-1)
    policy_action = agent.explore(run.agent.actor_params, x, run.exploration, policy_key)
    redraw = state.info["steps"] % warmup_action_repeat == 0
    fresh = jax.random.uniform(random_key, policy_action.shape, minval=-1.0, maxval=1.0)
    held = jnp.where(redraw[:, None], fresh, run.warmup_action)
    if hp is None:
        return jnp.where(random_phase, held, policy_action), held
    # a stream of their own, so the policy's and the warm-up's draws stay as without them
    explore_key, coin_key = jax.random.split(jax.random.fold_in(key, 1))
    goal_steps = env.goal_steps(state.info)
    explore = jax.random.uniform(coin_key, goal_steps.shape) < (
        hp["random_action_prob"] + hp["go_explore_prob"] * goal_steps)
    uniform = jax.random.uniform(explore_key, policy_action.shape, minval=-1.0, maxval=1.0)
    behaviour = jnp.where(explore[:, None], uniform, policy_action)
    return jnp.where(random_phase, held, behaviour), held


def step_run(env: GoalEnv, agent: Agent, warmup_action_repeat: int, run: RunState,
             key: jax.Array, random_phase: jax.Array, hp: dict | None) -> RunState:
    """Act, step every env of one run and store the transitions (`hp`: the agent's
    section of the run's traced hyperparameters where it may act randomly, see `act`)."""
    state = run.env_state
    action, held = act(env, agent, warmup_action_repeat, run, key, random_phase, hp)
    next_state = jax.vmap(env.step)(state, action)
    replay = rb.add(run.replay, state.obs, action, next_state.reward, next_state.obs,
                    next_state.info["success"], state.info["goal"], next_state.done)
    episode_return = run.episode_return + next_state.reward
    return run._replace(env_state=next_state, replay=replay,
                        episode_return=episode_return, warmup_action=held)
