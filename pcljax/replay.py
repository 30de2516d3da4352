"""Fixed-capacity transition store as a pytree, with same-episode future sampling.

Layout: time-major rings of shape [T, E, ...] for E parallel envs (T = capacity // E);
every add writes one slot for all envs. Each slot remembers its episode id and its step
within the episode; a second ring, indexed by episode id mod T, records the length of
each finished episode. That is enough to draw, for any stored transition, a *future*
transition of the same episode in O(1) — what the MDN is trained on (s_t, a_t ->
f(s_{t+k}), k >= 1) and what HER "future" relabelling uses. The length ring cannot be
overwritten while a slot of that episode is still stored: every later episode of the
env owns at least one newer slot, and there are only T of them.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs.base import GoalEnv


class ReplayState(NamedTuple):
    obs: jax.Array  # [T, E, O]
    action: jax.Array  # [T, E, A]
    reward: jax.Array  # [T, E]
    next_obs: jax.Array  # [T, E, O]
    terminal: jax.Array  # [T, E]   1 where the step succeeded (no bootstrap past it)
    goal: jax.Array  # [T, E, G]
    episode_id: jax.Array  # [T, E] int32
    step_in_episode: jax.Array  # [T, E] int32
    episode_length: jax.Array  # [T, E] int32, finished episode k's length at [k % T]
    current_episode: jax.Array  # [E] int32
    current_step: jax.Array  # [E] int32, transitions stored so far in the current episode
    pointer: jax.Array  # int32, next slot to write
    size: jax.Array  # int32, filled slots (<= T)


def init(capacity_per_env: int, num_envs: int, obs_size: int, action_size: int,
         goal_size: int) -> ReplayState:
    """An empty store of `capacity_per_env * num_envs` transitions."""
    T, E = capacity_per_env, num_envs
    zeros_i = jnp.zeros((T, E), jnp.int32)
    return ReplayState(
        obs=jnp.zeros((T, E, obs_size), jnp.float32),
        action=jnp.zeros((T, E, action_size), jnp.float32),
        reward=jnp.zeros((T, E), jnp.float32),
        next_obs=jnp.zeros((T, E, obs_size), jnp.float32),
        terminal=jnp.zeros((T, E), jnp.float32),
        goal=jnp.zeros((T, E, goal_size), jnp.float32),
        episode_id=zeros_i,
        step_in_episode=zeros_i,
        episode_length=zeros_i,
        current_episode=jnp.zeros((E,), jnp.int32),
        current_step=jnp.zeros((E,), jnp.int32),
        pointer=jnp.zeros((), jnp.int32),
        size=jnp.zeros((), jnp.int32),
    )


def nbytes(state: ReplayState) -> int:
    """Memory held by the store's arrays."""
    return sum(leaf.size * leaf.dtype.itemsize for leaf in jax.tree.leaves(state))


def add(state: ReplayState, obs: jax.Array, action: jax.Array, reward: jax.Array,
        next_obs: jax.Array, terminal: jax.Array, goal: jax.Array,
        episode_done: jax.Array) -> ReplayState:
    """Store one transition per env (leading axis E); `episode_done` closes episodes."""
    T = state.obs.shape[0]
    p = state.pointer
    env_index = jnp.arange(state.current_episode.shape[0])
    length = state.current_step + 1
    done = episode_done.astype(bool)
    finished_length = jnp.where(
        done, length, state.episode_length[state.current_episode % T, env_index]
    )
    return ReplayState(
        obs=state.obs.at[p].set(obs),
        action=state.action.at[p].set(action),
        reward=state.reward.at[p].set(reward),
        next_obs=state.next_obs.at[p].set(next_obs),
        terminal=state.terminal.at[p].set(terminal),
        goal=state.goal.at[p].set(goal),
        episode_id=state.episode_id.at[p].set(state.current_episode),
        step_in_episode=state.step_in_episode.at[p].set(state.current_step),
        episode_length=state.episode_length.at[state.current_episode % T, env_index].set(
            finished_length
        ),
        current_episode=state.current_episode + done,
        current_step=jnp.where(done, 0, length),
        pointer=(p + 1) % T,
        size=jnp.minimum(state.size + 1, T),
    )


class Sample(NamedTuple):
    """Slot coordinates of sampled transitions."""

    slot: jax.Array  # [B] int32
    env: jax.Array  # [B] int32


def sample_indices(state: ReplayState, key: jax.Array, batch_size: int) -> Sample:
    """Uniform over stored transitions (all envs fill their rings in lock-step)."""
    T, E = state.episode_id.shape
    slot_key, env_key = jax.random.split(key)
    oldest = jnp.where(state.size < T, 0, state.pointer)
    age = jax.random.randint(slot_key, (batch_size,), 0, jnp.maximum(state.size, 1))
    return Sample(slot=(oldest + age) % T, env=jax.random.randint(env_key, (batch_size,), 0, E))


def gather(state: ReplayState, index: Sample) -> dict:
    """The stored fields of the sampled transitions."""
    s, e = index.slot, index.env
    return {
        "obs": state.obs[s, e],
        "action": state.action[s, e],
        "reward": state.reward[s, e],
        "next_obs": state.next_obs[s, e],
        "terminal": state.terminal[s, e],
        "goal": state.goal[s, e],
    }


def episode_remaining(state: ReplayState, index: Sample) -> jax.Array:
    """Transitions from the sampled one to its episode's last stored one (>= 1)."""
    T = state.episode_id.shape[0]
    s, e = index.slot, index.env
    episode = state.episode_id[s, e]
    running = episode == state.current_episode[e]
    length = jnp.where(running, state.current_step[e], state.episode_length[episode % T, e])
    return jnp.maximum(length - state.step_in_episode[s, e], 1)


def future_index(state: ReplayState, index: Sample, key: jax.Array) -> Sample:
    """A uniformly drawn transition t' >= t of the same episode as each sampled t.

    Its `next_obs` is s_{t'+1}: a future state s_{t+k}, k >= 1, of the same episode.
    """
    T = state.episode_id.shape[0]
    remaining = episode_remaining(state, index)
    offset = jnp.floor(jax.random.uniform(key, remaining.shape) * remaining).astype(jnp.int32)
    offset = jnp.minimum(offset, remaining - 1)
    return Sample(slot=(index.slot + offset) % T, env=index.env)


def previous_index(state: ReplayState, index: Sample, lag: int) -> tuple[Sample, jax.Array]:
    """The transition `lag` steps earlier in the same episode and whether it is stored."""
    T = state.episode_id.shape[0]
    slot = (index.slot - lag) % T
    earlier = Sample(slot=slot, env=index.env)
    step = state.step_in_episode[index.slot, index.env]
    valid = (
        (step >= lag)
        & (state.episode_id[slot, index.env] == state.episode_id[index.slot, index.env])
        & (state.step_in_episode[slot, index.env] == step - lag)
    )
    return earlier, valid


def her_batch(state: ReplayState, env: GoalEnv, key: jax.Array, batch_size: int,
              her_ratio: jax.Array, relabel: bool = True) -> dict:
    """A goal-conditioned agent minibatch: x = obs ++ goal, action, reward, next_x,
    terminal. With `relabel` (HER "future"), a `her_ratio` share of it gets a future
    achieved goal of the same episode and the reward/terminal that `env`'s success rule
    (its hold included) gives for that goal."""
    index_key, future_key, relabel_key = jax.random.split(key, 3)
    index = sample_indices(state, index_key, batch_size)
    batch = gather(state, index)
    goal, reward, terminal = batch["goal"], batch["reward"], batch["terminal"]
    if relabel:
        future = future_index(state, index, future_key)
        future_goal = env.achieved_goal(state.next_obs[future.slot, future.env])
        # lag 0 of the hold: the sampled transition itself (always stored)
        within = env.goal_reached(env.achieved_goal(batch["next_obs"]), future_goal)
        reached = within
        for lag in range(1, env.success_hold):
            earlier, valid = previous_index(state, index, lag)
            achieved = env.achieved_goal(state.next_obs[earlier.slot, earlier.env])
            reached = reached & valid & env.goal_reached(achieved, future_goal)
        chosen = jax.random.uniform(relabel_key, reward.shape) < her_ratio
        goal = jnp.where(chosen[:, None], future_goal, goal)
        relabelled_reward = env.reward(batch["obs"], batch["next_obs"], future_goal, within,
                                       reached.astype(jnp.float32))
        reward = jnp.where(chosen, relabelled_reward, reward)
        terminal = jnp.where(chosen, reached.astype(jnp.float32), terminal)
    return {
        "x": jnp.concatenate([batch["obs"], goal], axis=-1),
        "action": batch["action"],
        "reward": reward,
        "next_x": jnp.concatenate([batch["next_obs"], goal], axis=-1),
        "terminal": terminal,
    }
