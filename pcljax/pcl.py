"""Probabilistic curriculum learning (Algorithm 1 of the paper) as a `Curriculum`.

At each episode start after the warm-up: draw M candidate goals from D, form
a_i = pi(s0, G_i) with the current (deterministic) policy, score p_i = P(G_i | s0, a_i)
under the MDN (box probability by default, density as an option), keep the band
quantile(p, Q_lower) <= p_i <= quantile(p, Q_upper) as a mask over the fixed-size
candidate array, and pick one goal with the selection strategy:

- uniform: uniformly among the band;
- weighted: proportional to p_i (eq. 7), uniform fallback when sum p < 1e-12;
- multiweighted: S = b1 p(1-p) + b2 |p - p_old| + b3 min_j ||g - g_j||, normalised as
  weighted. p_old scores the candidate under the MDN of the previous goal choice; g_j
  are the last `recent_goals` chosen goals (ring buffer).

Adaptive quantiles (section 3.2.2): the last N outcomes give the success rate sr and
the streak s of equal outcomes at the end; cf = (1 - |sr - sr_target|) alpha^s. On
success both quantiles move down by lambda cf, on failure up; each is clamped to its
[min, max] (the paper's min/max are swapped in print; clamping is the evident intent)
and Q_lower stays below Q_upper.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs.base import GoalEnv
from pcljax import mdn as mdn_lib
from pcljax import replay as rb
from pcljax.config import TrainConfig
from pcljax.config_curricula import PCLConfig
from pcljax.curriculum import Curriculum, Policy, register

#: the minimum gap kept between Q_lower and Q_upper
QUANTILE_GAP = 0.01
#: below this total weight, weighted selection falls back to uniform (eq. 7)
WEIGHT_FLOOR = 1e-12


class PCLState(NamedTuple):
    mdn: mdn_lib.MDNState
    #: MDN variables at the previous goal choice (for the learning-progress term)
    previous_params: dict
    previous_batch_stats: dict
    #: whether the MDN learned since the previous goal choice
    model_changed: jax.Array  # bool
    recent_goals: jax.Array  # [R, G]
    recent_count: jax.Array  # int32, goals written so far
    outcomes: jax.Array  # [N] ring of 0/1 episode outcomes
    outcome_count: jax.Array  # int32, finished episodes (also gates the warm-up)
    q_lower: jax.Array
    q_upper: jax.Array


# ------------------------------------------------------------ pure building blocks
def band_mask(scores: jax.Array, q_lower: jax.Array, q_upper: jax.Array) -> jax.Array:
    """quantile(scores, Q_lower) <= scores <= quantile(scores, Q_upper)."""
    low = jnp.quantile(scores, q_lower)
    high = jnp.quantile(scores, q_upper)
    return (scores >= low) & (scores <= high)


def selection_logits(weights: jax.Array, mask: jax.Array) -> jax.Array:
    """Categorical logits proportional to `weights` over the masked set; uniform over
    the set when the masked weights sum below 1e-12 (eq. 7's fallback)."""
    weights = jnp.where(mask, jnp.maximum(weights, 0.0), 0.0)
    degenerate = jnp.sum(weights) < WEIGHT_FLOOR
    chosen = jnp.where(degenerate, mask.astype(jnp.float32), weights)
    return jnp.where(chosen > 0, jnp.log(jnp.where(chosen > 0, chosen, 1.0)), -jnp.inf)


def novelty(goals: jax.Array, recent: jax.Array, recent_valid: jax.Array) -> jax.Array:
    """min_j ||g - g_j|| over the valid remembered goals (0 when none is valid)."""
    distance = jnp.linalg.norm(goals[:, None, :] - recent[None, :, :], axis=-1)
    distance = jnp.where(recent_valid[None, :], distance, jnp.inf)
    nearest = jnp.min(distance, axis=1)
    return jnp.where(jnp.any(recent_valid), nearest, 0.0)


def multiweighted_score(p: jax.Array, p_old: jax.Array, novel: jax.Array,
                        hp: dict) -> jax.Array:
    """S = b1 U + b2 LP + b3 N with U = p(1-p), LP = |p - p_old|, N = novelty."""
    return hp["beta1"] * p * (1 - p) + hp["beta2"] * jnp.abs(p - p_old) + hp["beta3"] * novel


def streak(outcomes: jax.Array, count: jax.Array) -> jax.Array:
    """Length of the run of equal outcomes ending at the newest of `count` outcomes
    stored in the ring `outcomes` (window N = ring size)."""
    N = outcomes.shape[0]
    valid = jnp.minimum(count, N)
    newest = outcomes[(count - 1) % N]
    ages = jnp.arange(N)  # 0 = newest
    same = (outcomes[(count - 1 - ages) % N] == newest) & (ages < valid)
    return jnp.argmin(jnp.concatenate([same, jnp.array([False])]))  # first break


def adapt_quantiles(q_lower: jax.Array, q_upper: jax.Array, outcomes: jax.Array,
                    count: jax.Array, hp: dict) -> tuple[jax.Array, jax.Array]:
    """One adaptive-quantile update after the newest outcome (see module docstring)."""
    N = outcomes.shape[0]
    valid = jnp.minimum(count, N)
    in_window = jnp.arange(N) < valid
    success_rate = jnp.sum(jnp.where(in_window, outcomes, 0.0)) / jnp.maximum(valid, 1)
    s = streak(outcomes, count)
    cf = (1.0 - jnp.abs(success_rate - hp["success_target"])) * hp["alpha"] ** s
    step = jnp.where(outcomes[(count - 1) % N] > 0, -1.0, 1.0) * hp["quantile_lr"] * cf
    q_upper = jnp.clip(q_upper + step, hp["q_upper_min"], hp["q_upper_max"])
    q_lower = jnp.clip(q_lower + step, hp["q_lower_min"], hp["q_lower_max"])
    return jnp.minimum(q_lower, q_upper - QUANTILE_GAP), q_upper


# ----------------------------------------------------------------- the curriculum
@register("pcl")
class PCLCurriculum(Curriculum):
    def __init__(self, env: GoalEnv, config: PCLConfig):
        super().__init__(env)
        self.config = config
        m = config.mdn
        self.model = mdn_lib.MDNModel(
            int(env.observation_size), env.action_size, env.goal_size, m.hidden,
            m.num_mixtures, m.activation, m.dropout, m.min_scale, m.optimizer,
            m.max_grad_norm, m.kl_samples)
        self.learn_every = m.train_every
        self.half_width = (env.success_tolerance if config.box_half_width is None
                           else config.box_half_width)

    @classmethod
    def from_config(cls, config: TrainConfig, env: GoalEnv) -> PCLCurriculum:
        return cls(env, config.pcl)

    def init(self, key, hp):
        mdn_state = self.model.init(key, hp["mdn"]["learning_rate"])
        c = self.config
        return PCLState(
            mdn=mdn_state,
            previous_params=mdn_state.params,
            previous_batch_stats=mdn_state.batch_stats,
            model_changed=jnp.zeros((), bool),
            recent_goals=jnp.zeros((c.recent_goals, self.env.goal_size), jnp.float32),
            recent_count=jnp.zeros((), jnp.int32),
            outcomes=jnp.zeros((c.window,), jnp.float32),
            outcome_count=jnp.zeros((), jnp.int32),
            q_lower=jnp.asarray(hp["pcl"]["q_lower"], jnp.float32),
            q_upper=jnp.asarray(hp["pcl"]["q_upper"], jnp.float32),
        )

    def diagnostics_template(self):
        zero = jnp.zeros((), jnp.float32)
        return {"band_size": zero, "chosen_score": zero, "chosen_quantile": zero,
                "q_lower": zero, "q_upper": zero, "proposed_by_model": zero}

    # ---------------------------------------------------------------- scoring
    def score(self, mdn_state: mdn_lib.MDNState, s0: jax.Array, goals: jax.Array,
              actions: jax.Array) -> jax.Array:
        """log P(G_i in C | s0, a_i) (box) or log p(G_i | s0, a_i) (density)."""
        obs = jnp.broadcast_to(s0, (goals.shape[0],) + s0.shape)
        mixture = self.model.mixture(mdn_state, obs, actions)
        if self.config.score == "box":
            return mdn_lib.log_box_probability(mixture, goals, self.half_width)
        return mdn_lib.log_density(mixture, goals)

    def success_probability(self, state: PCLState, s0: jax.Array, goals: jax.Array,
                            policy: Policy) -> jax.Array:
        """The model's p_i = P(G_i in C | s0, pi(s0, G_i)) for goals [M, G] from one start
        observation s0 (the score a proposal filters and weights; the density under
        `score = "density"`): what the curriculum believes the agent reaches."""
        obs = jnp.broadcast_to(s0, (goals.shape[0],) + s0.shape)
        return jnp.exp(self.score(state.mdn, s0, goals, policy(obs, goals)))

    def candidates(self, state: PCLState, key: jax.Array, s0: jax.Array,
                   policy: Policy) -> jax.Array:
        """M candidate goals from D: the env's uniform goal space, or the MDN."""
        M = self.config.num_samples
        uniform_key, model_key = jax.random.split(key)
        uniform = jax.vmap(self.env.sample_goal_for, in_axes=(0, None))(
            jax.random.split(uniform_key, M), s0)
        if self.config.candidates == "uniform":
            return uniform
        obs = jnp.broadcast_to(s0, (M,) + s0.shape)
        mixture = self.model.mixture(state.mdn, obs, policy(obs, uniform))
        drawn = mdn_lib.sample(mixture, model_key)
        return jnp.clip(drawn, self.env.goal_low, self.env.goal_high)

    def prepare(self, state, key, s0, agent, hp):
        """Candidates, their log scores and band, the warm-up goal and (multiweighted)
        the scores under the MDN of the previous choice, for one start s0."""
        candidate_key, warm_key = jax.random.split(key)
        goals = self.candidates(state, candidate_key, s0, agent.policy)
        obs = jnp.broadcast_to(s0, (goals.shape[0],) + s0.shape)
        actions = agent.policy(obs, goals)
        log_p = self.score(state.mdn, s0, goals, actions)
        prepared = {"goals": goals, "log_p": log_p,
                    "band": band_mask(log_p, state.q_lower, state.q_upper),
                    "warm_goal": self.env.sample_goal_for(warm_key, s0)}
        if self.config.strategy == "multiweighted":
            previous = state.mdn._replace(params=state.previous_params,
                                          batch_stats=state.previous_batch_stats)
            prepared["log_p_old"] = self.score(previous, s0, goals, actions)
        return prepared

    def choose(self, state, prepared, key, hp):
        c = self.config
        goals, log_p, mask = prepared["goals"], prepared["log_p"], prepared["band"]
        p = jnp.exp(log_p)
        if c.strategy == "uniform":
            weights = jnp.ones_like(p)
        elif c.strategy == "weighted":
            weights = p
        else:
            # `prepare` scored under the MDN of the choice before this step's; once a
            # choice is made, "previous" is the current MDN until it learns again
            p_old = jnp.exp(jnp.where(state.model_changed, prepared["log_p_old"], log_p))
            R = state.recent_goals.shape[0]
            recent_valid = jnp.arange(R) < jnp.minimum(state.recent_count, R)
            weights = multiweighted_score(p, p_old, novelty(goals, state.recent_goals,
                                                             recent_valid), hp["pcl"])
        index = jax.random.categorical(key, selection_logits(weights, mask))
        # uniform goals until the warm-up's episodes have passed and the MDN has learned
        # (its updates wait for the agent's): an untrained model's choice is no signal
        warm = (state.outcome_count < c.warmup_episodes) | (state.mdn.updates == 0)
        goal = jnp.where(warm, prepared["warm_goal"], goals[index])
        R = state.recent_goals.shape[0]
        state = state._replace(
            previous_params=state.mdn.params,
            previous_batch_stats=state.mdn.batch_stats,
            model_changed=jnp.zeros((), bool),
            recent_goals=state.recent_goals.at[state.recent_count % R].set(goal),
            recent_count=state.recent_count + 1,
        )
        info = {
            "band_size": jnp.sum(mask).astype(jnp.float32),
            "chosen_score": jnp.where(warm, jnp.nan, p[index]),
            # where the chosen score sits among the candidates' scores (0 lowest, 1 highest)
            "chosen_quantile": jnp.where(warm, jnp.nan, jnp.mean(log_p <= log_p[index])),
            "q_lower": state.q_lower,
            "q_upper": state.q_upper,
            "proposed_by_model": 1.0 - warm.astype(jnp.float32),
        }
        return state, goal, info

    def update(self, state, success, hp):
        N = state.outcomes.shape[0]
        outcomes = state.outcomes.at[state.outcome_count % N].set(success.astype(jnp.float32))
        count = state.outcome_count + 1
        state = state._replace(outcomes=outcomes, outcome_count=count)
        if self.config.adaptive_quantiles:
            q_lower, q_upper = adapt_quantiles(state.q_lower, state.q_upper, outcomes, count,
                                               hp["pcl"])
            state = state._replace(q_lower=q_lower, q_upper=q_upper)
        return state

    def learn(self, state, key, replay, agent, hp):
        """One MDN step on (s_t, a_t) -> f(s_{t+k}) (same episode) or f(s_{t+1})."""
        index_key, future_key, update_key = jax.random.split(key, 3)
        index = rb.sample_indices(replay, index_key, self.config.mdn.batch_size)
        if self.config.mdn.target == "future":
            target = rb.future_index(replay, index, future_key)
        else:
            target = index
        batch = {
            "obs": replay.obs[index.slot, index.env],
            "action": replay.action[index.slot, index.env],
            "goal": self.env.achieved_goal(replay.next_obs[target.slot, target.env]),
        }
        mdn_state, metrics = self.model.update(state.mdn, batch, update_key, hp["mdn"])
        return state._replace(mdn=mdn_state, model_changed=jnp.ones((), bool)), metrics
