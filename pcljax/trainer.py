"""The training program: act, step envs, store, update SAC, train the curriculum's
model, pick new goals, evaluate coverage — all inside one `lax.scan`.

`make_train(config)` returns a `Trainer` whose functions are pure and carry an explicit
*run axis* of length K (seeds, or runs that differ in traced hyperparameters `hp`):

    trainer = make_train(config)
    state = trainer.init(keys[K], hp[K])                  # K independent runs
    state, metrics = trainer.chunk(state, hp, iterations) # `iterations` loop steps, then eval
    state, metrics = trainer.train(keys, hp)              # the whole run, one scan

Per-run work is `jax.vmap`-ed inside; work that is rare — episode boundaries, SAC and
model updates on their schedules — sits under a `lax.cond` whose predicate is reduced
over the run axis, so it is a real branch (not a select) even with many runs in one
program. Inside a boundary, resets and the costly part of goal proposals run only for
the (run, env) pairs whose episode ended (`sparse.map_marked`), since a per-env cond
under `vmap` would compute them for every env of every run. One loop iteration
advances every parallel env of every run by one step; step counts in the config are
env steps per run (over its envs).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs.base import GoalEnv, State
from pcljax import replay as rb
from pcljax.config import ConfigError, TrainConfig, hyperparameters, variants
from pcljax.curriculum import Curriculum, UniformCurriculum
from pcljax.evaluate import make_evaluate
from pcljax.pcl import PCLCurriculum
from pcljax.sac import SAC, SACState
from pcljax.sparse import map_marked

CURRICULA: dict[str, Callable[[GoalEnv, TrainConfig], Curriculum]] = {
    "uniform": lambda env, config: UniformCurriculum(env),
    "pcl": lambda env, config: PCLCurriculum(env, config.pcl),
}


class RunState(NamedTuple):
    """State of one run (leaves carry a leading run axis inside a `TrainState`)."""

    env_state: State  # [E]
    sac: SACState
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


#: `run_updates = "auto"` updates runs one after another on a CPU when the SAC update
#: is at least this large (batch size x critic multiply-adds per sample): the paper-like
#: [400, 600, 600] / batch 900 is 5.4e8, the default [256, 256] / 256 is 1.7e7
SEQUENTIAL_UPDATE_SIZE = 1e8


def sequential_sac_updates(config: TrainConfig, obs_size: int, env: GoalEnv) -> bool:
    """Whether SAC updates of the runs go one after another (`lax.map`) rather than
    vmapped: on a CPU each large update already keeps every core busy, and XLA's batched
    matmuls ran below its plain ones (paper config on 2 cores, `benchmarks/run.py` loop
    rows: square21 maze, 4 runs, 136 vs 96 env steps/s); on accelerators batching wins."""
    if config.run_updates != "auto":
        return config.run_updates == "sequential"
    widths = [obs_size + env.goal_size + env.action_size, *config.sac.hidden, 1]
    macs = sum(a * b for a, b in zip(widths, widths[1:], strict=False))
    # one CPU device only: a map over a run axis sharded across devices would gather it
    return (jax.default_backend() == "cpu" and len(jax.local_devices()) == 1
            and config.sac.batch_size * macs >= SEQUENTIAL_UPDATE_SIZE)


def make_curriculum(config: TrainConfig, env: GoalEnv) -> Curriculum:
    try:
        factory = CURRICULA[config.curriculum]
    except KeyError:
        raise ConfigError(
            f"unknown curriculum {config.curriculum!r}; choose one of {', '.join(CURRICULA)}"
        ) from None
    return factory(env, config)


def where_tree(mask: jax.Array, new: Any, old: Any) -> Any:
    """Per-env select of two pytrees with a leading env axis."""

    def select(a, b):
        return jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - mask.ndim)), a, b)

    return jax.tree.map(select, new, old)


# The run order of a batch, in one place: variant-major, seed fastest. Run r has
# variant r // seeds of `config.vary` and seed config.seed + r % seeds, so every
# variant is trained on the same seeds.
def stack_hyperparameters(config: TrainConfig) -> dict:
    """Traced hyperparameters of the `config.runs` runs, leading axis = run."""
    per_variant = [hyperparameters(c) for _, c in variants(config)]
    return jax.tree.map(lambda *v: jnp.repeat(jnp.stack(v), config.seeds), *per_variant)


def run_seeds(config: TrainConfig) -> np.ndarray:
    """The seed of each run."""
    seeds = np.arange(config.seed, config.seed + config.seeds)
    return np.tile(seeds, config.runs // config.seeds)


def run_keys(config: TrainConfig) -> jax.Array:
    """One PRNG key per run, from `run_seeds`."""
    return jax.vmap(jax.random.key)(run_seeds(config))


def run_table(config: TrainConfig) -> list[dict]:
    """What distinguishes each run: its seed and its values of the varied hyperparameters."""
    settings = [setting for setting, _ in variants(config) for _ in range(config.seeds)]
    return [{"run": r, "seed": int(seed), "vary": setting}
            for r, (seed, setting) in enumerate(zip(run_seeds(config), settings, strict=True))]


class Trainer:
    """Compiled-program builder for one static configuration (see module docstring)."""

    def __init__(self, config: TrainConfig):
        self.config = config
        self.env = envs.make(config.env, **config.env_options)
        env, sac_cfg = self.env, config.sac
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
        self.obs_size = int(env.observation_size)
        target_entropy = (env.suggested_target_entropy() if sac_cfg.target_entropy is None
                          else sac_cfg.target_entropy)
        self.sac = SAC(self.obs_size, env.goal_size, env.action_size, sac_cfg.hidden,
                       sac_cfg.learn_temperature, target_entropy, sac_cfg.exploration,
                       sac_cfg.gsde_log_std_init, sac_cfg.gsde_clip_mean)
        self.curriculum = make_curriculum(config, env)
        self.train_period, self.updates_per_call = schedule(
            sac_cfg.train_every, E, "sac.train_every")
        self.updates_per_call *= sac_cfg.gradient_steps
        self.learn_period = None
        if self.curriculum.learn_every is not None:
            self.learn_period, self.learns_per_call = schedule(
                self.curriculum.learn_every, E, "curriculum learn_every")
        # learning starts after the random warm-up, once a batch can be drawn
        self.learning_starts = max(sac_cfg.warmup_steps, sac_cfg.batch_size)
        self.iterations_per_eval = config.eval_every // E
        self.evaluate = make_evaluate(env, self.evaluation_policy)
        # HER's relabelling is compiled in if any run of the batch relabels
        self.use_her = any(c.replay.her_ratio > 0 for _, c in variants(config))
        self.sequential_updates = sequential_sac_updates(config, self.obs_size, env)

    # ------------------------------------------------------------------- pieces
    def evaluation_policy(self, policy: tuple, x: jax.Array, key: jax.Array) -> jax.Array:
        """Actions of coverage evaluations (`eval_policy`); `policy` is (actor params, the
        behaviour noise state frozen for the evaluation)."""
        actor_params, exploration = policy
        if self.config.eval_policy == "deterministic":
            return self.sac.deterministic_action(actor_params, x)
        return self.sac.policy.explore(actor_params, x, exploration, key)

    @staticmethod
    def frozen_exploration(exploration: Any, episodes: int) -> Any:
        """Per run (leading axis), its first env's noise state for every evaluation
        episode: [K, E, ...] -> [K, episodes, ...] (under gSDE one pass of a fixed
        perturbed controller, as the authors' evaluator ran)."""
        return jax.tree.map(lambda leaf: jnp.broadcast_to(
            leaf[:, :1], (leaf.shape[0], episodes, *leaf.shape[2:])), exploration)

    def policy(self, actor_params: dict) -> Callable[[jax.Array, jax.Array], jax.Array]:
        """The deterministic goal-conditioned policy a curriculum scores goals with."""
        return lambda obs, goals: self.sac.deterministic_action(
            actor_params, jnp.concatenate([obs, goals], axis=-1))

    def _choose_goals(self, curriculum: Any, prepared: Any, keys: jax.Array,
                      mask: jax.Array, hp: dict):
        """Goals of one run's masked envs from their prepared proposals, in env order
        (the cheap part of a proposal, so a per-env select costs little)."""
        template = self.curriculum.diagnostics_template()

        def per_env(cur, inputs):
            needed, prepared, key = inputs
            chosen, goal, info = self.curriculum.choose(cur, prepared, key, hp)
            return where_tree(needed, chosen, cur), (jnp.where(needed, goal, 0.0),
                                                     where_tree(needed, info, template))

        return jax.lax.scan(per_env, curriculum, (mask, prepared, keys))

    def _record_outcomes(self, curriculum: Any, success: jax.Array, mask: jax.Array,
                         hp: dict) -> Any:
        def per_env(cur, inputs):
            done, succeeded = inputs
            updated = self.curriculum.update(cur, succeeded, hp)
            return jax.tree.map(lambda a, b: jnp.where(done, a, b), updated, cur), None

        return jax.lax.scan(per_env, curriculum, (mask, success))[0]

    def _sac_batch(self, replay: rb.ReplayState, key: jax.Array, hp: dict) -> dict:
        """A SAC minibatch; with HER, a `her_ratio` share gets future achieved goals and
        recomputed reward/terminal (the env's success rule incl. its hold)."""
        env = self.env
        index_key, future_key, relabel_key = jax.random.split(key, 3)
        index = rb.sample_indices(replay, index_key, self.config.sac.batch_size)
        batch = rb.gather(replay, index)
        goal, reward, terminal = batch["goal"], batch["reward"], batch["terminal"]
        if self.use_her:
            future = rb.future_index(replay, index, future_key)
            future_goal = env.achieved_goal(replay.next_obs[future.slot, future.env])
            # lag 0 of the hold: the sampled transition itself (always stored)
            within = env.goal_reached(env.achieved_goal(batch["next_obs"]), future_goal)
            reached = within
            for lag in range(1, env.success_hold):
                earlier, valid = rb.previous_index(replay, index, lag)
                achieved = env.achieved_goal(replay.next_obs[earlier.slot, earlier.env])
                reached = reached & valid & env.goal_reached(achieved, future_goal)
            relabel = jax.random.uniform(relabel_key, reward.shape) < hp["replay"]["her_ratio"]
            goal = jnp.where(relabel[:, None], future_goal, goal)
            relabelled_reward = env.reward(batch["obs"], batch["next_obs"], future_goal, within,
                                           reached.astype(jnp.float32))
            reward = jnp.where(relabel, relabelled_reward, reward)
            terminal = jnp.where(relabel, reached.astype(jnp.float32), terminal)
        return {
            "x": jnp.concatenate([batch["obs"], goal], axis=-1),
            "action": batch["action"],
            "reward": reward,
            "next_x": jnp.concatenate([batch["next_obs"], goal], axis=-1),
            "terminal": terminal,
        }

    def _sac_batches(self, replay: rb.ReplayState, key: jax.Array, hp: dict) -> dict:
        """The minibatches of one call's `updates_per_call` updates: leading axis U."""
        keys = jax.random.split(key, self.updates_per_call)
        return jax.vmap(self._sac_batch, in_axes=(None, 0, None))(replay, keys, hp)

    def _sac_updates(self, sac_state: SACState, batches: dict, key: jax.Array,
                     hp: dict) -> tuple[SACState, dict]:
        """One call's updates, one after another, on pre-drawn minibatches."""
        def one(state, inputs):
            batch, key = inputs
            return self.sac.update(state, batch, key, hp["sac"])

        keys = jax.random.split(key, self.updates_per_call)
        sac_state, metrics = jax.lax.scan(one, sac_state, (batches, keys))
        return sac_state, jax.tree.map(jnp.mean, metrics)

    def updates_sequentially(self, runs: int) -> bool:
        """Whether a batch of `runs` runs updates SAC one run after another (only for
        several runs: a map over a single run was slower than the plain update)."""
        return self.sequential_updates and runs > 1

    def _train_all_sac(self, runs: RunState, key: jax.Array, hp: dict):
        """SAC updates of every run: minibatches are drawn vmapped over runs; the
        updates are vmapped too, or (`sequential_updates`) done one run after another."""
        batch_keys, update_keys = jnp.moveaxis(jax.vmap(jax.random.split)(key), 1, 0)
        batches = jax.vmap(self._sac_batches)(runs.replay, batch_keys, hp)
        if self.updates_sequentially(key.shape[0]):
            return jax.lax.map(lambda args: self._sac_updates(*args),
                               (runs.sac, batches, update_keys, hp))
        return jax.vmap(self._sac_updates)(runs.sac, batches, update_keys, hp)

    def _learn_curriculum(self, run: RunState, key: jax.Array, hp: dict):
        def one(cur, key):
            return self.curriculum.learn(cur, key, run.replay, hp)

        cur, metrics = jax.lax.scan(one, run.curriculum,
                                    jax.random.split(key, self.learns_per_call))
        return cur, jax.tree.map(jnp.mean, metrics)

    # --------------------------------------------------------------------- init
    def _init_run(self, key: jax.Array, hp: dict) -> RunState:
        E = self.config.num_envs
        sac_key, cur_key, reset_key, goal_key, key = jax.random.split(key, 5)
        # folded in rather than split off, so the other streams stay those of earlier
        # versions (a Gaussian policy's runs are reproduced exactly)
        noise_key = jax.random.fold_in(key, 1)
        sac_state = self.sac.init(sac_key, hp["sac"])
        curriculum = self.curriculum.init(cur_key, hp)
        env_state = jax.vmap(self.env.reset)(jax.random.split(reset_key, E))
        goal_keys = jax.random.split(goal_key, E)
        prepared = jax.vmap(self.curriculum.prepare, in_axes=(None, 0, 0, None, None))(
            curriculum, goal_keys, env_state.obs, self.policy(sac_state.actor_params), hp)
        curriculum, (goals, goal_diagnostics) = self._choose_goals(
            curriculum, prepared, goal_keys, jnp.ones(E, bool), hp)
        env_state = jax.vmap(self.env.set_goal)(env_state, goals)
        replay = rb.init(self.capacity_per_env, E, self.obs_size, self.env.action_size,
                         self.env.goal_size)
        exploration = self.sac.policy.init_exploration(noise_key, sac_state.actor_params, E)
        return RunState(env_state, sac_state, replay, curriculum, key, jnp.zeros(E),
                        jnp.zeros((E, self.env.action_size)), exploration, goal_diagnostics)

    def init(self, keys: jax.Array, hp: dict) -> TrainState:
        """K fresh runs from K keys and hyperparameters with a leading axis K
        (`run_keys(config)` and `stack_hyperparameters(config)` give them)."""
        counts = {int(leaf.shape[0]) for leaf in jax.tree.leaves(hp)}
        if counts != {keys.shape[0]}:
            raise ConfigError(f"{keys.shape[0]} run keys for hyperparameters of "
                              f"{sorted(counts)} runs: use run_keys(config) with "
                              "stack_hyperparameters(config)")
        runs = jax.vmap(self._init_run)(keys, hp)
        return TrainState(runs, jnp.zeros((), jnp.int32))

    # ---------------------------------------------------------------- iteration
    def _act(self, run: RunState, key: jax.Array, random_phase: jax.Array):
        """Policy sample, or in the warm-up a uniform random action redrawn every
        `warmup_action_repeat` steps of the episode; returns (action, held action)."""
        policy_key, random_key = jax.random.split(key)
        state = run.env_state
        x = jnp.concatenate([state.obs, state.info["goal"]], axis=-1)
        policy_action = self.sac.policy.explore(run.sac.actor_params, x, run.exploration,
                                                policy_key)
        redraw = state.info["steps"] % self.config.sac.warmup_action_repeat == 0
        fresh = jax.random.uniform(random_key, policy_action.shape, minval=-1.0, maxval=1.0)
        held = jnp.where(redraw[:, None], fresh, run.warmup_action)
        return jnp.where(random_phase, held, policy_action), held

    def _step_run(self, run: RunState, key: jax.Array, random_phase: jax.Array):
        """Act, step the envs and store the transitions of one run."""
        state = run.env_state
        action, held = self._act(run, key, random_phase)
        next_state = jax.vmap(self.env.step)(state, action)
        replay = rb.add(run.replay, state.obs, action, next_state.reward, next_state.obs,
                        next_state.info["success"], state.info["goal"], next_state.done)
        episode_return = run.episode_return + next_state.reward
        return run._replace(env_state=next_state, replay=replay,
                            episode_return=episode_return, warmup_action=held)

    def _episode_boundaries(self, runs: RunState, keys: jax.Array, hp: dict):
        """For every run: record the outcomes of finished episodes, reset those envs and
        pick their new goals. Resets and the costly part of each proposal run only for
        the envs whose episode ended (`sparse.map_marked` over all runs' envs)."""
        done = runs.env_state.done > 0  # [K, E]
        success = runs.env_state.info["success"] > 0
        K, E = done.shape
        curriculum = jax.vmap(self._record_outcomes)(runs.curriculum, success, done, hp)

        def env_keys(key):
            reset_key, goal_key = jax.random.split(key)
            return jax.random.split(reset_key, E), jax.random.split(goal_key, E)

        reset_keys, goal_keys = jax.vmap(env_keys)(keys)  # [K, E] each

        def fresh_episode(run, keys):
            curriculum, actor_params, run_hp = run
            reset_key, goal_key = keys
            state = self.env.reset(reset_key)
            prepared = self.curriculum.prepare(curriculum, goal_key, state.obs,
                                               self.policy(actor_params), run_hp)
            return state, prepared

        fresh, prepared = map_marked(fresh_episode, done, (curriculum, runs.sac.actor_params, hp),
                                     (reset_keys, goal_keys))
        curriculum, (goals, info) = jax.vmap(self._choose_goals)(
            curriculum, prepared, goal_keys, done, hp)
        fresh = jax.vmap(jax.vmap(self.env.set_goal))(fresh, goals)
        episode = {"done": done, "success": success, "return": runs.episode_return,
                   "goal": goals, "curriculum": info, "ended_goal": runs.goal_diagnostics}
        runs = runs._replace(
            env_state=where_tree(done, fresh, runs.env_state),
            curriculum=curriculum,
            episode_return=jnp.where(done, 0.0, runs.episode_return),
            goal_diagnostics=where_tree(done, info, runs.goal_diagnostics),
        )
        return runs, episode

    def _iteration(self, state: TrainState, hp: dict):
        runs, env_steps = state
        E = self.config.num_envs
        keys = jax.vmap(lambda k: jax.random.split(k, 5))(runs.key)
        runs = runs._replace(key=keys[:, 0])
        random_phase = env_steps < self.config.sac.warmup_steps
        runs = jax.vmap(self._step_run, in_axes=(0, 0, None))(runs, keys[:, 1], random_phase)
        env_steps = env_steps + E
        iteration = env_steps // E

        def boundary(runs):
            return self._episode_boundaries(runs, keys[:, 2], hp)

        # outcomes are masked by `done`, so a step without a boundary reports zeros
        runs, episode = self._maybe(jnp.any(runs.env_state.done > 0), boundary, runs, fill=0)

        learning = env_steps >= self.learning_starts

        def train(runs):
            sac_state, metrics = self._train_all_sac(runs, keys[:, 3], hp)
            return runs._replace(sac=sac_state), metrics

        train_now = learning & (iteration % self.train_period == 0)
        # new exploration noise, drawn from the policy before this call's updates
        every = self.config.sac.gsde_resample_every
        redraw_now = train_now if every is None else iteration % every == 0

        def redraw(exploration):
            return jax.vmap(self.sac.policy.redraw)(
                exploration, runs.sac.actor_params,
                jax.vmap(jax.random.fold_in, in_axes=(0, None))(keys[:, 0], 1))

        runs = runs._replace(exploration=jax.lax.cond(redraw_now, redraw, lambda e: e,
                                                      runs.exploration))
        runs, sac_metrics = self._maybe(train_now, train, runs)
        metrics = {"episode": episode, "sac": sac_metrics, "env_steps": env_steps,
                   "ran": {"sac": train_now}}
        if self.learn_period is not None:
            def learn(runs):
                cur, m = jax.vmap(self._learn_curriculum)(runs, keys[:, 4], hp)
                return runs._replace(curriculum=cur), m

            learn_now = learning & (iteration % self.learn_period == 0)
            runs, metrics["model"] = self._maybe(learn_now, learn, runs)
            metrics["ran"]["model"] = learn_now
        return TrainState(runs, env_steps), metrics

    @staticmethod
    def _maybe(predicate: jax.Array, fn, runs: RunState, fill: float = jnp.nan):
        """`fn(runs)` under a real branch; its metrics are `fill` when it did not run."""
        shapes = jax.eval_shape(fn, runs)[1]

        def skip(runs):
            return runs, jax.tree.map(lambda s: jnp.full(s.shape, fill, s.dtype), shapes)

        return jax.lax.cond(predicate, fn, skip, runs)

    # -------------------------------------------------------------------- chunks
    def chunk(self, state: TrainState, hp: dict, iterations: int, evaluate: bool = True):
        """`iterations` loop iterations, then (unless `evaluate` is False, which the
        benchmarks use to time the loop alone) a coverage evaluation; returns summaries
        (coverage NaN when not evaluated)."""
        state, trace = jax.lax.scan(lambda s, _: self._iteration(s, hp), state, None,
                                    length=iterations)
        runs = state.runs
        keys = jax.vmap(jax.random.split)(runs.key)
        runs = runs._replace(key=keys[:, 0])
        if evaluate:
            policy = (runs.sac.actor_params,
                      self.frozen_exploration(runs.exploration, self.evaluate.episodes))
            success = jax.vmap(self.evaluate)(policy, keys[:, 1])
        else:
            success = jnp.full((keys.shape[0], 1), jnp.nan)
        summary = summarise(trace, success)
        checked = {"sac": runs.sac, "model": runs.curriculum,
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

    def train(self, keys: jax.Array, hp: dict):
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


def all_finite(tree: Any) -> jax.Array:
    """Per run (leading axis), whether every float in `tree` is finite."""
    leaves = jax.tree.leaves(tree)
    flags = [jnp.all(jnp.isfinite(leaf.reshape(leaf.shape[0], -1)), axis=1)
             for leaf in leaves if jnp.issubdtype(leaf.dtype, jnp.floating)]
    return jnp.all(jnp.stack(flags), axis=0) if flags else jnp.ones(leaves[0].shape[0], bool)


def summarise(trace: dict, success: jax.Array) -> dict:
    """Per-run summaries of a chunk's per-iteration trace: arrays with leading axis K."""
    episode = trace["episode"]
    done = episode["done"].astype(jnp.float32)  # [I, K, E]
    episodes = jnp.sum(done, axis=(0, 2))
    summary = {
        "coverage": jnp.mean(success, axis=-1),
        "episodes": episodes,
        "train_success_rate": jnp.sum(done * episode["success"], axis=(0, 2))
        / jnp.maximum(episodes, 1),
        "train_return": jnp.sum(done * episode["return"], axis=(0, 2)) / jnp.maximum(episodes, 1),
    }
    # the env step of each loss's first non-finite value (0: none), per run
    summary["first_nonfinite"] = {}
    never = jnp.iinfo(jnp.int32).max
    for group in ("sac", "model"):
        for name, values in trace.get(group, {}).items():
            summary[name] = jnp.nanmean(values, axis=0)
            bad = trace["ran"][group][:, None] & ~jnp.isfinite(values)  # [I, K]
            first = jnp.min(jnp.where(bad, trace["env_steps"][:, None], never), axis=0)
            summary["first_nonfinite"][f"{group} {name}"] = jnp.where(first == never, 0, first)
    for name, values in episode["curriculum"].items():
        counted = (done > 0) & jnp.isfinite(values)
        summary[name] = jnp.sum(jnp.where(counted, values, 0.0), axis=(0, 2)) / jnp.sum(
            counted, axis=(0, 2))
    summary["chosen_goals"] = episode["goal"]  # [I, K, E, G], valid where done
    summary["chosen_mask"] = episode["done"]
    # each finished episode's outcome beside the diagnostics its goal was chosen with
    summary["ended_goal"] = episode["ended_goal"]  # {name: [I, K, E]}, valid where done
    summary["ended_success"] = episode["success"]
    return summary


def shard_runs(tree: Any, runs: int) -> Any:
    """Place a pytree whose leaves lead with the run axis across all local devices
    (leaves without that axis are replicated). With one device, or a run count the
    devices do not divide, the tree is returned as is."""
    devices = jax.local_devices()
    if len(devices) < 2 or runs % len(devices):
        return tree
    mesh = jax.sharding.Mesh(np.array(devices), ("runs",))
    split = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("runs"))
    replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())

    def place(leaf):
        leading = getattr(leaf, "ndim", 0) > 0 and leaf.shape[0] == runs
        return jax.device_put(leaf, split if leading else replicated)

    return jax.tree.map(place, tree)


def make_train(config: TrainConfig) -> Trainer:
    """The compiled-program builder for `config` (see the module docstring)."""
    return Trainer(config)
