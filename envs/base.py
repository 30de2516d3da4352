"""The goal-conditioned environment interface shared by every task.

A `GoalEnv` is a brax `Env` (pure `reset`/`step` on an explicit `State`) plus what a
goal curriculum needs: the goal space and its bounds, the map f(s) from observation to
achieved goal, the success rule, the baseline uniform goal sampler, the task's
desired goals (by default the goal space itself) and the fixed evaluation goal set
drawn from them. Subclasses only provide the physics (`_reset_physics`,
`_physics_step`); the goal bookkeeping — reward, the "held for N steps" success rule,
termination on success and truncation at the time limit — lives here once so every
task follows the same rules.

The goal lives in `state.info["goal"]`, never inside `state.obs`: an agent sees
`concat(obs, goal)`, and a curriculum can replace the goal of a fresh state with
`set_goal` after looking at its first observation.

Rewards (`reward`): "hold" pays `sparse_reward` on the step that completes the success
hold (the default; where episodes run on after success, on every step that keeps it);
"per_step" pays it on every step within tolerance (the paper's eq. 2);
"dense" is the task's own shaped reward (where it defines one, `dense_reward`). The
episode ends on success under every reward, unless `end_at_success` is off: then it
runs on to its time limit and counts as a success from its first success on (mrl's
`--first_visit_succ`, which MEGA's point-maze runs use, so that the agent can explore
beyond a goal it reached); each step's `success` flag (the terminal the replay stores)
still says whether that step is at the goal.
"""

from __future__ import annotations

import abc
import contextlib
import io
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

# brax imports MJX, which prints a notice to stdout when its optional warp backend is
# missing; keep stdout clean for machine-readable output (`pcljax eval --json`)
with contextlib.redirect_stdout(io.StringIO()):
    from brax.envs.base import Env, State

__all__ = ["GoalEnv", "State", "load_goal_set"]

DATA = Path(__file__).parent / "data"


def load_goal_set(name: str) -> np.ndarray:
    """The committed goal set `envs/data/<name>.csv` ('#' lines are comments; one goal
    a line, its coordinates separated by commas) as float32 [num_goals, goal_size]."""
    return np.loadtxt(DATA / f"{name}.csv", delimiter=",", comments="#",
                      dtype=np.float32, ndmin=2)


class GoalEnv(Env, abc.ABC):
    """Base class of the goal-conditioned tasks; see the module docstring.

    `state.info` holds: `goal` [goal_size], `steps` (int32, steps taken this episode),
    `hold` (int32, consecutive steps within tolerance; 0 at reset, so the hold is
    counted in steps taken), `success` and `truncation`
    (float32 0/1 flags of the step that produced the state); with `end_at_success` off
    also `reached` (float32, 1 from the episode's first success on) and `goal_steps`
    (int32, the episode's steps at a success so far).
    """

    #: reward modes every task has; a task with a `dense_reward` adds "dense"
    REWARDS = ("hold", "per_step")

    def __init__(
        self,
        goal_low: np.ndarray,
        goal_high: np.ndarray,
        success_tolerance: float,
        episode_length: int,
        eval_attempts: int = 4,
        success_hold: int = 1,
        reward: str = "hold",
        sparse_reward: float = 1.0,
        end_at_success: bool = True,
    ):
        """`success_hold`: consecutive within-tolerance steps that count as success (1:
        reach once); `reward`: see the module docstring; `sparse_reward`: what the
        "hold" and "per_step" rewards pay; `end_at_success`: whether an episode ends at
        its first success (else it runs to `episode_length`)."""
        goal_low = np.asarray(goal_low, np.float32)
        goal_high = np.asarray(goal_high, np.float32)
        if goal_low.shape != goal_high.shape or goal_low.ndim != 1:
            raise ValueError("goal_low and goal_high must be 1-D arrays of one shape")
        if not np.all(goal_low < goal_high):
            raise ValueError("goal_low must be below goal_high in every dimension")
        if not success_tolerance > 0:
            raise ValueError(f"success_tolerance must be > 0, got {success_tolerance}")
        if success_hold < 1:
            raise ValueError(f"success_hold must be >= 1, got {success_hold}")
        if episode_length < success_hold:
            raise ValueError(
                f"episode_length ({episode_length}) is shorter than the success hold "
                f"({success_hold} steps): no episode could ever succeed"
            )
        if reward not in self.REWARDS:
            raise ValueError(f"unknown reward {reward!r} for {type(self).__name__}; choose "
                             f"one of {', '.join(self.REWARDS)}")
        if not (np.isfinite(sparse_reward) and sparse_reward > 0):
            raise ValueError(f"sparse_reward must be a finite number > 0, got {sparse_reward}")
        if eval_attempts < 1:
            raise ValueError(f"eval_attempts must be >= 1, got {eval_attempts}")
        if not isinstance(end_at_success, bool):
            raise ValueError(f"end_at_success must be true or false, got {end_at_success!r}")
        self.goal_low = goal_low
        self.goal_high = goal_high
        self.success_tolerance = float(success_tolerance)
        self.episode_length = int(episode_length)
        self.eval_attempts = int(eval_attempts)
        self.success_hold = int(success_hold)
        self.reward_type = reward
        self.sparse_reward = float(sparse_reward)
        self.end_at_success = end_at_success

    # ----------------------------------------------------------------- physics hooks
    @abc.abstractmethod
    def _reset_physics(self, rng: jax.Array) -> tuple[Any, jax.Array]:
        """Sample an initial physics state; return (pipeline_state, observation)."""

    @abc.abstractmethod
    def _physics_step(
        self, pipeline_state: Any, action: jax.Array, steps: jax.Array
    ) -> tuple[Any, jax.Array]:
        """Advance one env step; `steps` is the step count after this step."""

    @abc.abstractmethod
    def achieved_goal(self, obs: jax.Array) -> jax.Array:
        """The paper's f(s): the goal an observation achieves (a row selection)."""

    @abc.abstractmethod
    def eval_goals(self) -> np.ndarray:
        """The fixed evaluation goal set, points of the desired-goal distribution, shape
        [num_goals, goal_size]."""

    def heldout_goals(self) -> np.ndarray | None:
        """A fixed held-out goal set [num_goals, goal_size] drawn once from the training
        goal distribution and committed (`envs/data/heldout-<env>.csv`), never the
        evaluation set: options and defaults are chosen on it, results reported on
        `eval_goals`. None where the task has none."""
        return None

    # ------------------------------------------------------------------ goal space
    @property
    def goal_size(self) -> int:
        return int(self.goal_low.shape[0])

    @property
    def backend(self) -> str:
        return "jax"

    def sample_goal(self, rng: jax.Array) -> jax.Array:
        """The baseline curriculum's goal distribution (uniform over the goal space)."""
        return jax.random.uniform(
            rng, (self.goal_size,), minval=self.goal_low, maxval=self.goal_high
        )

    def sample_goal_for(self, rng: jax.Array, obs0: jax.Array) -> jax.Array:
        """A baseline goal for an episode whose first observation is `obs0` (a task whose
        goals must keep away from the start overrides this)."""
        return self.sample_goal(rng)

    def sample_desired_goal(self, rng: jax.Array) -> jax.Array:
        """A goal of the task's desired-goal distribution: the goals it asks for, which
        `eval_goals` are drawn from and the `uniform` curriculum trains on, beside the
        goal space a curriculum may choose behaviour goals from (MEGA's desired vs
        behaviour goals). By default the goal space's own distribution (`sample_goal`):
        every goal is a desired one."""
        return self.sample_goal(rng)

    def sample_desired_goal_for(self, rng: jax.Array, obs0: jax.Array) -> jax.Array:
        """A desired goal for an episode whose first observation is `obs0` (a task whose
        goals must keep away from the start overrides this, as `sample_goal_for`)."""
        return self.sample_desired_goal(rng)

    def suggested_target_entropy(self) -> float:
        """Policy entropy an entropy-regularised agent (SAC) should aim for: the usual
        -|A| unless the task needs more precise actions than that allows."""
        return -float(self.action_size)

    def goal_distance(self, achieved: jax.Array, goal: jax.Array) -> jax.Array:
        """The distance of an achieved goal from the goal that the success rule compares
        with the tolerance: the max-norm by default (the DC motor's |w - g|); the maze
        overrides it with the Euclidean distance."""
        return jnp.max(jnp.abs(achieved - goal), axis=-1)

    def goal_reached(self, achieved: jax.Array, goal: jax.Array) -> jax.Array:
        """Whether an achieved goal is within tolerance of the goal (one step):
        `goal_distance` < tolerance."""
        return self.goal_distance(achieved, goal) < self.success_tolerance

    def dense_reward(self, obs: jax.Array, next_obs: jax.Array, goal: jax.Array) -> jax.Array:
        """The task's shaped reward of a step obs -> next_obs (tasks with "dense")."""
        raise NotImplementedError(f"{type(self).__name__} has no dense reward")

    def reward(self, obs: jax.Array, next_obs: jax.Array, goal: jax.Array,
               within: jax.Array, success: jax.Array) -> jax.Array:
        """The reward of a step obs -> next_obs under `reward_type`; `within` / `success`:
        whether next_obs is within tolerance / completes the hold. Also what HER
        relabelling pays for a relabelled goal."""
        if self.reward_type == "dense":
            return self.dense_reward(obs, next_obs, goal)
        paid = success if self.reward_type == "hold" else within
        return jnp.asarray(paid, jnp.float32) * self.sparse_reward

    def arrival_value(self, gamma: jax.Array) -> jax.Array:
        """The discounted return of an episode within tolerance from its first step on
        until it succeeds: R gamma^(H-1) under "hold", R (1 - gamma^H) / (1 - gamma)
        under "per_step" (H the success hold, R `sparse_reward`). An episode first
        within tolerance at step j, and staying, returns this times gamma^(j-1); a
        value's curriculum (MEGA's cutoff, VDS's range) reads steps to the goal off it."""
        if self.reward_type == "dense":
            raise ValueError("a dense reward's return does not count steps to the goal")
        H = self.success_hold
        if self.reward_type == "hold":
            return self.sparse_reward * gamma ** (H - 1)
        return self.sparse_reward * (1.0 - gamma**H) / (1.0 - gamma)

    # -------------------------------------------------------------------- brax API
    def reset(self, rng: jax.Array) -> State:
        """Initial state with a desired goal."""
        rng_physics, rng_goal = jax.random.split(rng)
        return self._initial_state(rng_physics, self.sample_desired_goal(rng_goal))

    def reset_with_goal(self, rng: jax.Array, goal: jax.Array) -> State:
        """Initial state pursuing the given goal."""
        return self._initial_state(rng, goal)

    def set_goal(self, state: State, goal: jax.Array) -> State:
        """Replace the goal of an episode's initial state (a curriculum's choice)."""
        return state.replace(info={**state.info, "goal": jnp.asarray(goal, jnp.float32)})

    def _initial_state(self, rng: jax.Array, goal: jax.Array) -> State:
        return self._episode_start(*self._reset_physics(rng), goal)

    def _episode_start(self, pipeline_state: Any, obs: jax.Array, goal: jax.Array) -> State:
        """The first state of an episode from its physics state and goal."""
        zero = jnp.zeros((), jnp.float32)
        info = {
            "goal": jnp.asarray(goal, jnp.float32),
            "steps": jnp.zeros((), jnp.int32),
            "hold": jnp.zeros((), jnp.int32),
            "success": zero,
            "truncation": zero,
        }
        if not self.end_at_success:
            info.update(reached=zero, goal_steps=jnp.zeros((), jnp.int32))
        return State(pipeline_state, obs, zero, zero, {}, info)

    def episode_success(self, info: dict) -> jax.Array:
        """The outcome of the episode of `info` (a state's) so far: 1 where it has
        succeeded (its last step's success when episodes end at success)."""
        return info["success"] if self.end_at_success else info["reached"]

    def goal_steps(self, info: dict) -> jax.Array:
        """The steps of the episode of `info` spent at a success so far (0 when episodes
        end at success: none is taken after one)."""
        return info.get("goal_steps", jnp.zeros_like(info["steps"]))

    def step(self, state: State, action: jax.Array) -> State:
        """One step: physics, then the reward, terminate on success (with
        `end_at_success`), truncate at `episode_length`."""
        steps = state.info["steps"] + 1
        pipeline_state, obs = self._physics_step(state.pipeline_state, action, steps)
        goal = state.info["goal"]
        within = self.goal_reached(self.achieved_goal(obs), goal)
        hold = jnp.where(within, state.info["hold"] + 1, 0)
        success = (hold >= self.success_hold).astype(jnp.float32)
        reward = self.reward(state.obs, obs, goal, within, success)
        time_up = (steps >= self.episode_length).astype(jnp.float32)
        info = {**state.info, "steps": steps, "hold": hold, "success": success}
        if self.end_at_success:
            truncation = jnp.where(success > 0, 0.0, time_up)
            done = jnp.maximum(success, truncation)
        else:
            truncation = done = time_up
            info.update(reached=jnp.maximum(state.info["reached"], success),
                        goal_steps=state.info["goal_steps"] + (success > 0))
        info["truncation"] = truncation
        return state.replace(
            pipeline_state=pipeline_state, obs=obs, reward=reward, done=done, info=info
        )
