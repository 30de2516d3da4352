"""Value disagreement sampling (VDS; Zhang, Abbeel and Pinto, NeurIPS 2020) as a
`Curriculum`: pursue goals on which an ensemble of value functions disagrees most, the
frontier of what the agent can reach.

An ensemble of N Q functions Q_n(s, a, g) learns beside the agent (`learn`): each
member on its own replay minibatch (HER-relabelled for a `her_ratio` share, through
`replay.her_batch`), towards y = r + gamma (1 - terminal) Q'_n(s', pi(s', g), g) with
the agent's deterministic policy for the next action and the agent's gamma, then its
Polyak target Q'_n. At an episode start, M candidates are drawn from the env's goal
distribution, a_i = pi(s0, g_i), and the disagreement is the standard deviation over
members of Q_n(s0, a_i, g_i), each prediction first clipped to the range of returns
[0, V1] (V1 = `GoalEnv.arrival_value`, the return of an episode within tolerance from
its first step; the authors clip to their rewards' [-1 / (1 - gamma), 0]; no clip under
a dense reward); the goal is drawn with probability proportional to it (uniform when
the disagreements sum to about 0, as the authors' sampler does). Before the ensemble's
first update (the agent's warm-up) goals come from the env's goal distribution.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from envs.base import GoalEnv
from pcljax import replay as rb
from pcljax.config import TrainConfig
from pcljax.config_curricula import VDSConfig
from pcljax.curriculum import Curriculum, register
from pcljax.networks import QNetwork
from pcljax.optim import adam_init, adam_step
from pcljax.traced import variants

#: below this total disagreement the draw is uniform (numpy's allclose(sum, 0), as in
#: the authors' goal_sampler.py)
DISAGREEMENT_FLOOR = 1e-8


class VDSState(NamedTuple):
    #: the members' parameters, stacked on a leading ensemble axis, their targets and
    #: Adam states
    params: Any
    target_params: Any
    opt: Any
    #: whether the ensemble has been updated (before, goals are the env's)
    learned: jax.Array  # bool


def disagreement(values: jax.Array) -> jax.Array:
    """Standard deviation over the ensemble (axis 0) of values [N, M]."""
    return jnp.std(values, axis=0)


def sampling_probabilities(disagreements: jax.Array) -> jax.Array:
    """Each candidate's chance: its share of the total disagreement, or 1/M when the
    total is below `DISAGREEMENT_FLOOR`."""
    total = jnp.sum(disagreements)
    uniform = jnp.full_like(disagreements, 1.0 / disagreements.shape[0])
    return jnp.where(total > DISAGREEMENT_FLOOR, disagreements / jnp.maximum(total, 1e-30),
                     uniform)


@register("vds")
class VDSCurriculum(Curriculum):
    def __init__(self, env: GoalEnv, config: VDSConfig, agent: str, hidden: tuple[int, ...],
                 learn_every: int, relabel: bool):
        super().__init__(env)
        self.config = config
        #: the config section of the agent (its gamma discounts the ensemble's targets)
        self.agent = agent
        self.network = QNetwork(tuple(hidden))
        self.learn_every = learn_every
        #: whether HER's relabelling is compiled in (any run of the batch relabels)
        self.relabel = relabel

    @classmethod
    def from_config(cls, config: TrainConfig, env: GoalEnv) -> VDSCurriculum:
        agent = getattr(config, config.agent)
        return cls(env, config.vds, config.agent, config.vds.hidden or agent.hidden,
                   config.vds.train_every or agent.train_every,
                   any(c.vds.her_ratio > 0 for _, c in variants(config)))

    def values(self, params: Any, x: jax.Array, actions: jax.Array) -> jax.Array:
        """Every member's Q(x, a): [N, batch]."""
        return jax.vmap(self.network.apply, in_axes=(0, None, None))(params, x, actions)

    def init(self, key, hp):
        x = jnp.zeros((1, int(self.env.observation_size) + self.env.goal_size))
        a = jnp.zeros((1, self.env.action_size))
        keys = jax.random.split(key, self.config.ensemble_size)
        params = jax.vmap(lambda k: self.network.init(k, x, a))(keys)
        opt = jax.vmap(adam_init, in_axes=(0, None))(params, hp["vds"]["learning_rate"])
        return VDSState(params, params, opt, jnp.zeros((), bool))

    def diagnostics_template(self):
        zero = jnp.zeros((), jnp.float32)
        return {"chosen_disagreement": zero, "mean_disagreement": zero,
                "chosen_probability": zero}

    def prepare(self, state, key, s0, agent, hp):
        """Candidates from the env's goal distribution and the ensemble's disagreement
        on each."""
        M = self.config.num_candidates
        goals = jax.vmap(self.env.sample_goal_for, in_axes=(0, None))(
            jax.random.split(key, M), s0)
        obs = jnp.broadcast_to(s0, (M,) + s0.shape)
        values = self.values(state.params, jnp.concatenate([obs, goals], axis=-1),
                             agent.policy(obs, goals))
        if self.env.reward_type != "dense":
            values = jnp.clip(values, 0.0, self.env.arrival_value(hp[self.agent]["gamma"]))
        return {"goals": goals, "disagreement": disagreement(values)}

    def choose(self, state, prepared, key, hp):
        spread = prepared["disagreement"]
        p = jnp.where(state.learned, sampling_probabilities(spread), 1.0 / spread.shape[0])
        index = jax.random.categorical(key, jnp.log(p))
        # relative to uniform: 1 for a uniform draw, M for a certain one
        info = {"chosen_disagreement": spread[index], "mean_disagreement": jnp.mean(spread),
                "chosen_probability": p[index] * p.shape[0]}
        return state, prepared["goals"][index], info

    def learn(self, state, key, replay, agent, hp):
        """One step of every member on its own minibatch, then the Polyak targets."""
        c, obs_size = self.config, int(self.env.observation_size)
        gamma = hp[self.agent]["gamma"]

        def batch(key):
            return rb.her_batch(replay, self.env, key, c.batch_size, hp["vds"]["her_ratio"],
                                self.relabel)

        batches = jax.vmap(batch)(jax.random.split(key, c.ensemble_size))
        next_x = batches["next_x"]
        next_action = agent.policy(next_x[..., :obs_size], next_x[..., obs_size:])

        def member_loss(params, target_params, batch, next_action):
            next_q = self.network.apply(target_params, batch["next_x"], next_action)
            target = jax.lax.stop_gradient(
                batch["reward"] + gamma * (1.0 - batch["terminal"]) * next_q)
            q = self.network.apply(params, batch["x"], batch["action"])
            return jnp.mean((q - target) ** 2), q

        def member_step(params, target_params, opt, batch, next_action):
            (loss, q), grads = jax.value_and_grad(member_loss, has_aux=True)(
                params, target_params, batch, next_action)
            params, opt = adam_step(grads, opt, params)
            target = optax.incremental_update(params, target_params, hp["vds"]["tau"])
            return params, target, opt, loss, jnp.mean(q)

        params, target, opt, loss, q = jax.vmap(member_step)(
            state.params, state.target_params, state.opt, batches, next_action)
        metrics = {"ensemble_loss": jnp.mean(loss), "ensemble_q": jnp.mean(q)}
        return VDSState(params, target, opt, jnp.ones((), bool)), metrics
