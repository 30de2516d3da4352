"""Maximum entropy gain exploration (MEGA; Pitis, Chan, Zhao, Stadie and Ba, ICML 2020)
as a `Curriculum`: pursue the achieved goal the agent has been to least often, among
those it can still reach.

At each refit (`learn`, from the replay) a sample of P achieved goals f(s) is drawn and
standardised by its own mean and std (+1e-4); it is both the points of a Gaussian
kernel density estimate (bandwidth h on the standardised goals) and the pool the
candidates come from. At an episode start, M candidates are drawn from that pool and
scored by their KDE log-density. The agent's value of each, Q(s0, pi(s0, g), g), is
mapped to mrl's units, where each step before the one that reaches the goal is paid -1
and that one 0, so a goal first reached at step j is worth -(1 - gamma^(j-1)) /
(1 - gamma). Our agents are paid R at success (after the success hold H) or at every
step within tolerance, so an episode within tolerance from step j on returns
Q = V1 gamma^(j-1), V1 the return of one within tolerance from its first step
(`GoalEnv.arrival_value`), and q = (Q / V1 - 1) / (1 - gamma): exact where the agent
stays within tolerance once it arrives. Under SAC, Q is the soft value (it includes
the entropy bonus, which mrl's DDPG/TD3 critics do not), so q is shifted by the
discounted bonus while the temperature is high. Candidates with q below the cutoff are
dropped; the goal is the least dense of the rest, or the candidate of highest value
when none is left (mrl's scores: a dropped candidate's score is -1e-8 q, above every
kept one's).

The cutoff adapts to the success rate of the last `cutoff_window` episodes, checked at
each proposal once the window is full: at or above `success_high` it moves down by
`cutoff_step` (more goals kept), but not below the lowest candidate value seen nor the
floor -(1 - r^(0.8 T)) / (1 - r) (r = min(gamma, 0.99), T the episode length); at or
below `success_low` it moves up, not above `initial_cutoff`; each move empties the
window. The cutoff starts at the larger of `initial_cutoff` and the floor. Before the
first refit, goals are the env's desired goals and the cutoff stays put.

The P-point pool replaces mrl's draw from the whole replay at each proposal (a proposal
sees no replay here): a uniform draw from a uniform sample of the replay, redrawn at
every refit.

OMEGA (`mega.omega`; mrl's --transition_to_dg) moves from MEGA's goals to the env's
desired goals as the achieved goals come to cover them: the episode keeps the env's goal with
probability alpha, unless its value is below the cutoff, else takes MEGA's. Every
`omega_every` env steps (`omega`, a scheduled call of its own; by default 100 refits,
mrl's every 100 optimisation steps while `refit_every` is unset, and like every
scheduled call from the agent's first update on), D goals d_i are drawn from the env's
desired goals and
standardised as the achieved goals are; with a Gaussian KDE of the d_i themselves
(log p_dg) and the achieved goals' KDE (log p_ag), both of bandwidth h,
alpha = 1 / max(beta + mean_i [log p_dg(d_i) - log p_ag(d_i)], 1): with the mean an
estimate of KL(env goals || achieved goals), 1 / (1 + KL) at beta = 1; mrl's beta of -3
gives alpha = 1 (only the env's goals) once the estimate is below 4. mrl draws the
d_i from the replay's record of the env's goals, which the env's desired goals sample
afresh here (`GoalEnv.sample_desired_goal`, without the clearance from one episode's start);
alpha is 0 (MEGA's goals) until the first estimate after the first refit.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs.base import GoalEnv
from pcljax import replay as rb
from pcljax.config import TrainConfig
from pcljax.config_curricula import MEGAConfig
from pcljax.config_fields import ConfigError
from pcljax.curriculum import Curriculum, register

#: added to the sample's std before standardising (mrl's density.py)
STD_FLOOR = 1e-4
#: the cutoff's floor is the value of a goal this share of an episode away (mrl)
FLOOR_HORIZON = 0.8
#: OMEGA's default period in refits (curiosity.py CuriosityAlphaMixtureModule
#: optimize_every=100, in mrl's optimisation steps, each one a refit of its KDE)
OMEGA_REFITS = 100


class MEGAState(NamedTuple):
    #: the achieved goals drawn at the last refit [P, G], their mean and std [G]
    points: jax.Array
    mean: jax.Array
    std: jax.Array
    #: whether a refit has happened (before it, goals are the env's)
    fitted: jax.Array  # bool
    cutoff: jax.Array
    #: the lowest the cutoff may go: the lowest candidate value seen, above the floor
    min_cutoff: jax.Array
    #: outcomes since the cutoff last moved (a ring of `cutoff_window`)
    outcomes: jax.Array  # [W]
    outcome_count: jax.Array  # int32
    #: OMEGA's probability of keeping the env's goal (None without OMEGA, so a MEGA
    #: state keeps its structure)
    alpha: jax.Array | None


# ------------------------------------------------------------ pure building blocks
def kde_log_density(x: jax.Array, points: jax.Array, bandwidth: jax.Array) -> jax.Array:
    """log of the Gaussian KDE (1/P) sum_j N(x; p_j, h^2 I) at points x [M, G], from
    kernel centres `points` [P, G], in log space."""
    G = x.shape[-1]
    squared = jnp.sum((x[:, None, :] - points[None, :, :]) ** 2, axis=-1)  # [M, P]
    log_kernel = -0.5 * squared / bandwidth**2
    return (jax.scipy.special.logsumexp(log_kernel, axis=1) - math.log(points.shape[0])
            - 0.5 * G * jnp.log(2 * jnp.pi * bandwidth**2))


def steps_value(q: jax.Array, gamma: jax.Array, arrival_value: jax.Array) -> jax.Array:
    """An agent value Q = V1 gamma^(j-1) (the goal first within tolerance at step j;
    V1 = `arrival_value`) in mrl's units, where each step before the one reaching the
    goal is paid -1: -(1 - gamma^(j-1)) / (1 - gamma)."""
    return (q / arrival_value - 1.0) / (1.0 - gamma)


def cutoff_floor(gamma: jax.Array, episode_length: int) -> jax.Array:
    """The lowest cutoff: the value (mrl's units) of a goal 0.8 episodes away."""
    r = jnp.minimum(gamma, 0.99)
    return -(1.0 - r ** (FLOOR_HORIZON * episode_length)) / (1.0 - r)


def mixing_weight(env_goals: jax.Array, achieved: jax.Array, bandwidth: jax.Array,
                  beta: jax.Array) -> tuple[jax.Array, jax.Array]:
    """OMEGA's alpha = 1 / max(beta + D, 1) and D = mean_i [log p_dg(d_i) -
    log p_ag(d_i)], from env goals d_i [D, G] (p_dg: their own KDE) and the achieved
    goals [P, G] (p_ag: their KDE), both standardised alike."""
    divergence = jnp.mean(kde_log_density(env_goals, env_goals, bandwidth)
                          - kde_log_density(env_goals, achieved, bandwidth))
    return 1.0 / jnp.maximum(beta + divergence, 1.0), divergence


def choose_index(log_density: jax.Array, value: jax.Array, cutoff: jax.Array) -> jax.Array:
    """The least dense candidate whose value reaches the cutoff; the candidate of
    highest value when none does."""
    viable = value >= cutoff
    least_dense = jnp.argmin(jnp.where(viable, log_density, jnp.inf))
    return jnp.where(jnp.any(viable), least_dense, jnp.argmax(value))


def adapt_cutoff(cutoff: jax.Array, min_cutoff: jax.Array, success_rate: jax.Array,
                 floor: jax.Array, hp: dict) -> tuple[jax.Array, jax.Array]:
    """The cutoff after a full window of episodes with `success_rate`: down by
    `cutoff_step` (not below `min_cutoff`) at or above `success_high`, up (not above
    `initial_cutoff`, not below `floor`) at or below `success_low`. Also whether it
    moved (which empties the window)."""
    down = success_rate >= hp["success_high"]
    up = ~down & (success_rate <= hp["success_low"])
    lowered = jnp.maximum(min_cutoff, cutoff - hp["cutoff_step"])
    raised = jnp.maximum(jnp.minimum(hp["initial_cutoff"], cutoff + hp["cutoff_step"]), floor)
    return jnp.where(down, lowered, jnp.where(up, raised, cutoff)), down | up


# ----------------------------------------------------------------- the curriculum
@register("mega")
class MEGACurriculum(Curriculum):
    def __init__(self, env: GoalEnv, config: MEGAConfig, agent: str, learn_every: int,
                 omega_every: int | None = None):
        super().__init__(env)
        self.config = config
        #: the config section of the agent (its gamma sets the cutoff's units)
        self.agent = agent
        self.learn_every = learn_every
        #: env steps between OMEGA's estimates of alpha (None: no OMEGA)
        self.omega_every = omega_every
        if config.use_cutoff and env.reward_type == "dense":
            raise ConfigError("mega.use_cutoff reads the agent's value as steps to the goal, "
                              "which a dense reward does not give: set mega.use_cutoff=false "
                              "or a sparse env_options.reward")

    @classmethod
    def from_config(cls, config: TrainConfig, env: GoalEnv) -> MEGACurriculum:
        m = config.mega
        every = m.refit_every or getattr(config, config.agent).train_every
        omega_every = (m.omega_every or OMEGA_REFITS * every) if m.omega else None
        if omega_every is not None and omega_every % every:
            raise ConfigError(f"mega.omega_every ({omega_every}) must be a multiple of the "
                              f"refit period ({every} env steps), so a refit comes first")
        return cls(env, m, config.agent, every, omega_every)

    def scheduled(self):
        calls = super().scheduled()
        if self.omega_every is not None:
            calls["omega"] = self.omega_every
        return calls

    def init(self, key, hp):
        c, G = self.config, self.env.goal_size
        floor = cutoff_floor(hp[self.agent]["gamma"], self.env.episode_length)
        start = jnp.maximum(jnp.asarray(hp["mega"]["initial_cutoff"], jnp.float32), floor)
        return MEGAState(
            points=jnp.zeros((c.kde_samples, G), jnp.float32),
            mean=jnp.zeros((G,), jnp.float32), std=jnp.ones((G,), jnp.float32),
            fitted=jnp.zeros((), bool), cutoff=start, min_cutoff=start,
            outcomes=jnp.zeros((c.cutoff_window,), jnp.float32),
            outcome_count=jnp.zeros((), jnp.int32),
            alpha=None if self.omega_every is None else jnp.zeros((), jnp.float32))

    def diagnostics_template(self):
        zero = jnp.zeros((), jnp.float32)
        return {"cutoff": zero, "viable": zero, "chosen_log_density": zero,
                "chosen_value": zero, "proposed_by_model": zero,
                **({"kept_env_goal": zero} if self.omega_every is not None else {})}

    def prepare(self, state, key, s0, agent, hp):
        """Candidates from the pool, their KDE log-densities and values (mrl's units),
        and the env's desired goal (before the first refit, and OMEGA's) with its value."""
        pick_key, env_key = jax.random.split(key)
        M = self.config.num_candidates
        goals = state.points[jax.random.randint(pick_key, (M,), 0, state.points.shape[0])]
        log_density = kde_log_density((goals - state.mean) / state.std,
                                      (state.points - state.mean) / state.std,
                                      hp["mega"]["bandwidth"])
        env_goal = self.env.sample_desired_goal_for(env_key, s0)
        omega = self.omega_every is not None
        scored = jnp.concatenate([goals, env_goal[None]]) if omega else goals
        obs = jnp.broadcast_to(s0, (scored.shape[0],) + s0.shape)
        gamma = hp[self.agent]["gamma"]
        value = steps_value(agent.value(obs, scored, agent.policy(obs, scored)), gamma,
                            self.env.arrival_value(gamma))
        prepared = {"goals": goals, "log_density": log_density, "value": value[:M],
                    "env_goal": env_goal}
        return {**prepared, "env_value": value[M]} if omega else prepared

    def choose(self, state, prepared, key, hp):
        c, log_density, value = self.config, prepared["log_density"], prepared["value"]
        cutoff = state.cutoff
        if c.use_cutoff:
            # before the first refit the candidates are placeholders: nothing adapts
            full = state.fitted & (state.outcome_count >= c.cutoff_window)
            floor = cutoff_floor(hp[self.agent]["gamma"], self.env.episode_length)
            min_cutoff = jnp.where(full, jnp.maximum(floor, jnp.minimum(
                jnp.min(value), state.min_cutoff)), state.min_cutoff)
            moved_cutoff, moved = adapt_cutoff(cutoff, min_cutoff, jnp.mean(state.outcomes),
                                               floor, hp["mega"])
            cutoff = jnp.where(full, moved_cutoff, cutoff)
            state = state._replace(cutoff=cutoff, min_cutoff=min_cutoff, outcome_count=jnp.where(
                full & moved, 0, state.outcome_count))
        else:
            cutoff = jnp.full((), -jnp.inf)
        index = choose_index(log_density, value, cutoff)
        keep = jnp.zeros((), bool)
        if self.omega_every is not None:  # the env's goal with probability alpha, if viable
            keep = (jax.random.uniform(key) < state.alpha) & (prepared["env_value"] >= cutoff)
        by_model = state.fitted & ~keep
        goal = jnp.where(by_model, prepared["goals"][index], prepared["env_goal"])
        nan = jnp.full((), jnp.nan)
        info = {"cutoff": state.cutoff if c.use_cutoff else nan,
                "viable": jnp.where(state.fitted, jnp.mean(value >= cutoff), nan),
                "chosen_log_density": jnp.where(by_model, log_density[index], nan),
                "chosen_value": jnp.where(by_model, value[index], nan),
                "proposed_by_model": by_model.astype(jnp.float32)}
        if self.omega_every is not None:
            info["kept_env_goal"] = jnp.where(state.fitted, keep.astype(jnp.float32), nan)
        return state, goal, info

    def update(self, state, success, hp):
        W = self.config.cutoff_window
        outcomes = state.outcomes.at[state.outcome_count % W].set(success.astype(jnp.float32))
        return state._replace(outcomes=outcomes, outcome_count=state.outcome_count + 1)

    def learn(self, state, key, replay, agent, hp):
        """Refit: a fresh uniform sample of the replay's achieved goals."""
        index = rb.sample_indices(replay, key, self.config.kde_samples)
        points = self.env.achieved_goal(replay.next_obs[index.slot, index.env])
        std = jnp.std(points, axis=0) + STD_FLOOR
        state = state._replace(points=points, mean=jnp.mean(points, axis=0), std=std,
                               fitted=jnp.ones((), bool))
        return state, {"achieved_std": jnp.mean(std)}

    def omega(self, state, key, replay, agent, hp):
        """OMEGA's alpha re-estimated from `omega_samples` fresh env goals (after the
        first refit, which its period, a multiple of the refit's, never runs before)."""
        goals = jax.vmap(self.env.sample_desired_goal)(
            jax.random.split(key, self.config.omega_samples))
        alpha, divergence = mixing_weight((goals - state.mean) / state.std,
                                          (state.points - state.mean) / state.std,
                                          hp["mega"]["bandwidth"], hp["mega"]["omega_beta"])
        state = state._replace(alpha=jnp.where(state.fitted, alpha, state.alpha))
        return state, {"alpha": state.alpha, "divergence": divergence}
