"""The training program: act, step envs, store, update the agent, train the
curriculum's model, pick new goals, evaluate coverage, all inside one compiled loop.

`make_train(config)` returns a `Trainer` whose functions are pure and carry an explicit
*run axis* of length K (seeds, or runs that differ in traced hyperparameters `hp`):

    trainer = make_train(config)
    state = trainer.init(keys[K], hp[K])                  # K independent runs
    state, metrics = trainer.chunk(state, hp, iterations) # `iterations` loop steps, then eval
    state, metrics = trainer.train(keys, hp)              # the whole run, one scan

One loop iteration advances every parallel env of every run by one step
(`step.step_run`), then handles the episodes that ended (`boundary`, under a real
branch taken when any did). The agent's and the curriculum model's updates
(`updates.Updates`) run on their schedules at the ends of windows of iterations
(`schedule.periodic_scan`). Step counts in the config are env steps per run (over its
envs).
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp

import envs
from pcljax import schedule as sched
from pcljax.agent import acts_randomly, agent_config, averages_actor, evaluated_actor, make_agent
from pcljax.boundary import episode_boundaries, goal_policy, where_tree
from pcljax.config import TrainConfig
from pcljax.config_fields import ConfigError
from pcljax.curriculum import Policy, make_curriculum
from pcljax.evaluate import Episodes, Evaluate, make_evaluate
from pcljax.execution import in_turn, sequential_updates
from pcljax.optim import LearningRate
from pcljax.runs import run_keys, run_table, shard_runs, stack_hyperparameters
from pcljax.state import RunState, TrainState, init_run
from pcljax.step import step_run
from pcljax.summary import all_finite, summarise
from pcljax.traced import variants
from pcljax.updates import Updates

#: the run-order helpers stay importable from here, as the Python API has them
__all__ = ["RunState", "TrainState", "Trainer", "make_train", "run_keys", "run_table",
           "schedule", "shard_runs", "stack_hyperparameters", "where_tree"]


def schedule(every: int, num_envs: int, what: str) -> tuple[int, int]:
    """(loop iterations between calls, repeats per call) for "once every `every` env
    steps" when each iteration takes `num_envs` env steps."""
    if every % num_envs == 0:
        return every // num_envs, 1
    if num_envs % every == 0:
        return 1, num_envs // every
    raise ConfigError(
        f"{what} ({every}) and num_envs ({num_envs}) must divide one another"
    )


class Trainer:
    """Compiled-program builder for one static configuration (see module docstring)."""

    def __init__(self, config: TrainConfig):
        self.config = config
        self.env = env = envs.make(config.env, **config.env_options)
        E = config.num_envs
        if config.eval_every % E:
            raise ConfigError(f"eval_every ({config.eval_every}) must be a multiple of "
                              f"num_envs ({E})")
        self.capacity_per_env = config.replay.capacity // E
        if self.capacity_per_env < env.episode_length:
            raise ConfigError(
                f"replay.capacity ({config.replay.capacity}) holds less than one episode "
                f"({env.episode_length} steps) per env"
            )
        #: the agent's config section; `agent.name` names it, and its group of `hp`
        self.settings = settings = agent_config(config)
        self.agent = make_agent(config, env)
        #: whether the agent states keep a moving average of the actor (evaluation's)
        self.average_actor = averages_actor(config)
        #: whether policy actions may be replaced by random ones (`step.act`)
        self.random_actions = acts_randomly(config)
        self.curriculum = make_curriculum(config, env)
        # learning starts after the random warm-up, once a batch can be drawn
        self.learning_starts = max(settings.warmup_steps, settings.batch_size)
        agent_period, agent_updates = schedule(settings.train_every, E,
                                               f"{config.agent}.train_every")
        #: loop iterations between the calls of each update group: the agent's, and each
        #: call the curriculum schedules (`Curriculum.call_group`: `learn`'s named after it)
        self.periods = {self.agent.name: agent_period}
        #: per scheduled curriculum method, its update group and calls per loop call
        self.curriculum_calls, model_updates = {}, {}
        for method, every in self.curriculum.scheduled().items():
            group = self.curriculum.call_group(method)
            self.curriculum_calls[group] = method
            self.periods[group], model_updates[method] = schedule(
                every, E, f"curriculum {method} every")
        per_call = agent_updates * settings.gradient_steps
        #: the agent updates of each run over `steps` (the learning-rate schedule's span)
        self.agent_updates = per_call * self._agent_calls(agent_period)
        self.updates = Updates(
            env, self.agent, self.curriculum, settings.batch_size, per_call, model_updates,
            # HER's relabelling is compiled in if any run of the batch relabels
            any(c.replay.her_ratio > 0 for _, c in variants(config)),
            sequential_updates(config), LearningRate(settings.lr_schedule, self.agent_updates))
        self.iterations_per_eval = config.eval_every // E
        self.evaluate = make_evaluate(env, self.evaluation_policy)
        heldout = env.heldout_goals() if config.heldout else None
        #: the evaluation on the env's held-out goals (None: off, or the env has none)
        self.evaluate_heldout = (None if heldout is None
                                 else make_evaluate(env, self.evaluation_policy, heldout))

    def _agent_calls(self, period: int) -> int:
        """The agent's update calls in a run: at every `period`-th loop iteration i
        (1-based, `steps` / num_envs of them) whose env steps i x num_envs reach
        `learning_starts`."""
        E = self.config.num_envs
        first = max(1, -(-self.learning_starts // E))
        return max(0, math.ceil(self.config.steps / E) // period - (first - 1) // period)

    # ------------------------------------------------------------------- pieces
    def evaluation_policy(self, policy: tuple, x: jax.Array, key: jax.Array) -> jax.Array:
        """Actions of coverage evaluations (`eval_policy`); `policy` is (actor params, the
        behaviour noise state frozen for the evaluation)."""
        actor_params, exploration = policy
        if self.config.eval_policy == "deterministic":
            return self.agent.deterministic_action(actor_params, x)
        return self.agent.explore(actor_params, x, exploration, key)

    def evaluated_policy(self, runs: RunState, episodes: int) -> tuple:
        """Per run (leading axis), the `policy` of `evaluation_policy` for `episodes`
        evaluation episodes: the actor it evaluates (its average where one is kept:
        `agent.evaluated_actor`) and the frozen behaviour noise."""
        return (evaluated_actor(runs.agent), self.frozen_exploration(runs.exploration,
                                                                     episodes))

    @staticmethod
    def frozen_exploration(exploration: Any, episodes: int) -> Any:
        """Per run (leading axis), its first env's noise state for every evaluation
        episode: [K, E, ...] -> [K, episodes, ...] (under gSDE one pass of a fixed
        perturbed controller, as the authors' evaluator ran)."""
        return jax.tree.map(lambda leaf: jnp.broadcast_to(
            leaf[:, :1], (leaf.shape[0], episodes, *leaf.shape[2:])), exploration)

    def evaluate_all(self, evaluation: Evaluate, runs: RunState, keys: jax.Array) -> Episodes:
        """`evaluation` of every run's evaluated policy (`evaluated_policy`), one key per
        run."""
        return jax.vmap(evaluation)(self.evaluated_policy(runs, evaluation.episodes), keys)

    def policy(self, actor_params: dict) -> Policy:
        """The deterministic goal-conditioned policy a curriculum scores goals with."""
        return goal_policy(self.agent, actor_params)

    def update_periods(self) -> dict[str, int]:
        """Loop iterations between the calls of each update group (`periods`)."""
        return dict(self.periods)

    def update_levels(self) -> tuple[tuple[int, tuple[str, ...]], ...]:
        """The loop's nesting of update windows (`schedule.levels`)."""
        return sched.levels(self._periodic({}))

    def updates_sequentially(self, runs: int) -> bool:
        """Whether a batch of `runs` runs updates the agent one run after another."""
        return in_turn(self.updates.sequential, runs)

    def update_agents(self, runs: RunState, key: jax.Array, hp: dict) -> tuple[Any, dict]:
        """One call's agent updates of every run (`Updates.update_agents`)."""
        return self.updates.update_agents(runs, key, hp)

    def episode_boundaries(self, runs: RunState, keys: jax.Array,
                           hp: dict) -> tuple[RunState, dict]:
        """Every run's ended episodes recorded, reset and given goals (`boundary`)."""
        return episode_boundaries(self.env, self.agent, self.curriculum, runs, keys, hp)

    # --------------------------------------------------------------------- init
    def init(self, keys: jax.Array, hp: dict) -> TrainState:
        """K fresh runs from K keys and hyperparameters with a leading axis K
        (`run_keys(config)` and `stack_hyperparameters(config)` give them)."""
        counts = {int(leaf.shape[0]) for leaf in jax.tree.leaves(hp)}
        if counts != {keys.shape[0]}:
            raise ConfigError(f"{keys.shape[0]} run keys for hyperparameters of "
                              f"{sorted(counts)} runs: use run_keys(config) with "
                              "stack_hyperparameters(config)")
        runs = jax.vmap(lambda key, hp: init_run(
            self.env, self.agent, self.curriculum, self.config.num_envs,
            self.capacity_per_env, key, hp, self.average_actor))(keys, hp)
        return TrainState(runs, jnp.zeros((), jnp.int32))

    # ---------------------------------------------------------------- iteration
    def _step(self, state: TrainState, hp: dict) -> tuple[TrainState, dict]:
        """One loop iteration of every run: act and step every env, then the episode
        boundaries (and the behaviour noise's redraw where it has its own schedule)."""
        runs, env_steps = state
        E = self.config.num_envs
        # per run: its next key, and this iteration's step, boundary and redraw keys
        keys = jax.vmap(lambda k: jax.random.split(k, 4))(runs.key)
        runs = runs._replace(key=keys[:, 0])
        random_phase = env_steps < self.settings.warmup_steps
        runs = jax.vmap(
            lambda run, key, agent_hp: step_run(
                self.env, self.agent, self.settings.warmup_action_repeat, run, key,
                random_phase, agent_hp if self.random_actions else None)
        )(runs, keys[:, 1], hp[self.agent.name])
        env_steps = env_steps + E
        # outcomes are masked by `done`, so a step without a boundary reports zeros
        runs, episode = sched.branch(
            jnp.any(runs.env_state.done > 0),
            lambda runs: self.episode_boundaries(runs, keys[:, 2], hp), runs, fill=0)
        every = self.agent.redraw_every
        if every is not None:  # behaviour noise on its own schedule: where a multiple of
            # `every` env steps was reached during this iteration
            runs = runs._replace(exploration=jax.lax.cond(
                env_steps // every > (env_steps - E) // every, self.updates.redraw,
                lambda e, *_: e,
                runs.exploration, runs.agent.actor_params, keys[:, 3]))
        return TrainState(runs, env_steps), episode

    def _periodic(self, hp: dict) -> dict[str, sched.Periodic]:
        """The scheduled updates as periodic calls on the loop's state."""
        def call(update):
            def run(state):
                runs, env_steps = state
                runs, metrics = update(runs, hp)
                return TrainState(runs, env_steps), metrics
            return run

        def learning(state):
            return state.env_steps >= self.learning_starts

        calls = {self.agent.name: call(self.updates.agent_call)}
        for group, method in self.curriculum_calls.items():
            calls[group] = call(self.updates.model_call(method))
        return {group: sched.Periodic(period, calls[group], learning)
                for group, period in self.periods.items()}

    def _trace(self, episode: dict, calls: dict) -> dict:
        """The trace `summary.summarise` reads: episode records, and per update group
        its calls' ran flags, env steps and metrics."""
        E = self.config.num_envs
        return {"episode": episode,
                "calls": {group: {"ran": c["ran"], "env_steps": c["index"] * E,
                                  "metrics": c["out"]} for group, c in calls.items()}}

    def iteration(self, state: TrainState, hp: dict) -> tuple[TrainState, dict]:
        """One loop iteration of every run, every update checked: act and step every
        env, then the episode boundaries, agent updates and model updates that are
        due."""
        periodic = self._periodic(hp)
        state, episode = self._step(state, hp)
        state, calls = sched.call_due(periodic, sched.call_order(periodic), state,
                                      state.env_steps // self.config.num_envs)
        return state, self._trace(episode, calls)

    # -------------------------------------------------------------------- chunks
    def chunk(self, state: TrainState, hp: dict, iterations: int,
              evaluate: bool = True) -> tuple[TrainState, dict]:
        """`iterations` loop iterations (`schedule.periodic_scan`: the results of
        `iteration` called `iterations` times), then (unless `evaluate` is False, which
        the benchmarks use to time the loop alone) a coverage evaluation; returns
        summaries (coverage NaN when not evaluated)."""
        start = state.env_steps // self.config.num_envs
        state, trace = sched.periodic_scan(lambda state: self._step(state, hp),
                                           self._periodic(hp), state, start, iterations)
        runs = state.runs
        # per run: its next key, the evaluation's and the held-out evaluation's
        keys = jax.vmap(lambda k: jax.random.split(k, 3))(runs.key)
        runs = runs._replace(key=keys[:, 0])
        evaluations = {}
        if evaluate:
            evaluations["coverage"] = self.evaluate_all(self.evaluate, runs, keys[:, 1])
            if self.evaluate_heldout is not None:
                evaluations["heldout"] = self.evaluate_all(self.evaluate_heldout, runs,
                                                           keys[:, 2])
        summary = summarise(self._trace(trace["steps"], trace["calls"]), evaluations,
                            self.curriculum.name, keys.shape[0])
        checked = {self.agent.name: runs.agent, self.curriculum.name: runs.curriculum,
                   "env": (runs.env_state.obs, runs.env_state.reward), "replay": runs.replay}
        for group, tree in checked.items():
            if jax.tree.leaves(tree):
                summary["first_nonfinite"][f"{group} state"] = jnp.where(
                    all_finite(tree), 0, state.env_steps)
        return state._replace(runs=runs), summary

    def chunk_sizes(self) -> list[int]:
        """Iterations of each chunk: full eval periods, then the remainder if any."""
        total = math.ceil(self.config.steps / self.config.num_envs)
        full, rest = divmod(total, self.iterations_per_eval)
        return [self.iterations_per_eval] * full + ([rest] if rest else [])

    def train(self, keys: jax.Array, hp: dict) -> tuple[TrainState, dict]:
        """The whole run as one pure function (chunks of equal size, scanned)."""
        sizes = self.chunk_sizes()
        if len(set(sizes)) != 1:
            raise ConfigError(
                f"train() runs equal chunks: steps ({self.config.steps}) must be a multiple "
                f"of eval_every ({self.config.eval_every})")
        state = self.init(keys, hp)
        state, metrics = jax.lax.scan(
            lambda s, _: self.chunk(s, hp, sizes[0]), state, None, length=len(sizes))
        return state, metrics


def make_train(config: TrainConfig) -> Trainer:
    """The compiled-program builder for `config` (see the module docstring)."""
    return Trainer(config)
