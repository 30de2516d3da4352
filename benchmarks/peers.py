"""Our SAC against the JAX-native SACs a JAX user would pick instead, in the same run:
brax's (`brax.training.agents.sac`, a core dependency) and rejax's (`rejax.SAC`, with
gymnax; the optional `peers` extra). Each trains on our DC motor through a thin adapter
(the agent sees obs ++ goal, as ours, through `baselines.GymGoalEnv`'s view); the row is
env steps/s of the library's whole SAC training loop, all seeds together, timed only once
learning has been on for a full chunk (compile and warm-up apart), as
`measure.loop_throughput` times ours.

What matches ours (`measure.SAC_SETTINGS`): hidden layers of the actor and of both
critics, batch size, one gradient step per `train_every` env steps, learning rate 1e-3,
gamma 0.99, tau 0.005, replay capacity 10^6 per run, learning from `batch_size` stored
transitions on, no observation (or reward) normalisation, evaluation out of the timing.

What differs, both libraries:
- `train_every` > 1: neither can update less often than once per env step of a single
  env (brax: `grad_updates_per_step` updates per `actor_step` of `num_envs` envs; rejax:
  `num_epochs` updates per `train_iteration` of `num_envs` envs), so they run
  `num_envs = train_every` parallel envs with one update per batch of steps: the same
  env steps per update, but acting batched where ours takes the steps one by one.
- no HER relabelling (ours relabels 80% of each batch: more work per update for ours);
  temperature starts at 1 (ours 0.1) with target entropy -|A| (rejax) or -|A|/2 (brax)
  where ours takes the env's suggestion (-6.6 for the DC motor at its tolerance).
brax: `train()` is a host loop over pmapped epochs, so seeds cannot be vmapped: `seeds`
  runs go one after another (each compiling anew) and the rate is all their timed steps
  over all their timed seconds. Its `AutoResetWrapper` restores each env's first reset
  state, so every episode of an env repeats one start and goal (ours draws both anew);
  the adapter ends episodes on success only and brax's `EpisodeWrapper` truncates at the
  time limit (masking truncated transitions out of the critic loss, where ours
  bootstraps them). Its temperature learns at a fixed 3e-4; its twin critics are two
  separate MLPs (ours: one vmapped ensemble); it updates observation statistics on
  every step even with normalisation off. Timing is brax's own epoch clock: the second
  of two training epochs; compile_s is estimated (brax compiles inside `train()`).
  brax 0.14.2 calls `jax.device_put_replicated`, which jax 0.10 removed: a public-API
  equivalent is lent to `jax` for the duration of each `train()` call.
rejax: `jax.vmap` of `SAC.train` over the seeds' states (its documented way to batch
  seeds), run in chunks so warm-up and compile stay out of the timing. Its replay
  samples without replacement by a Gumbel top-k over the whole capacity on every
  update (`ReplayBuffer.sample`), whatever the fill: at 10^6 (its default is 131072),
  work that ours, sampling indices of the filled part, does not do. It treats timeouts
  as terminal (gymnax's `done`); the temperature learns at 1e-3; its in-loop evaluation
  (128 episodes every `eval_freq` steps) is replaced by a no-op. rejax 0.1.3 unpacks
  gymnax's 5-tuple `step`, which gymnax >= 1.0 made a 6-tuple: hence gymnax < 1.
"""

from __future__ import annotations

import contextlib
import functools
import importlib.util
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from benchmarks.measure import SAC_SETTINGS
from envs.base import Env, GoalEnv, State  # brax's Env and State, imported quietly there

PEERS = ("brax", "rejax")
#: our env the peers train on
TASK = "dc_motor"
#: replay capacity per run (ours: `replay.capacity`)
CAPACITY = 1_000_000
LEARNING_RATE, GAMMA, TAU = 1e-3, 0.99, 0.005


def available() -> dict[str, bool]:
    """Which peer libraries are importable."""
    def have(name: str) -> bool:
        return importlib.util.find_spec(name) is not None

    return {"brax": have("brax"), "rejax": have("rejax") and have("gymnax")}


def _agent_view(state: State):
    """(obs ++ goal, reward, success, truncation) of one of our states: the view the
    SB3/sbx comparison gives its agents (`GymGoalEnv._view`)."""
    from benchmarks.baselines import GymGoalEnv

    return GymGoalEnv._view(state)[1]


def _row(notes: list[str], train_every: int, num_envs: int, batching: str, timed_steps: int,
         seconds: float, compile_s: float, settings: dict) -> dict:
    """A peer's measurement row; with parallel envs standing in for `train_every`, a note
    saying how (`batching`: the library's update schedule)."""
    if num_envs > 1:
        notes = [notes[0], f"train_every={train_every}: num_envs={num_envs} parallel envs, "
                 f"{batching}; ours: 1 env, one update per train_every steps)", *notes[1:]]
    return {"steps_per_s": timed_steps / seconds, "timed_steps": timed_steps,
            "compile_s": compile_s, "notes": "; ".join(notes), "settings": settings}


# --------------------------------------------------------------------------- brax
class BraxGoalEnv(Env):
    """One of our goal envs as a plain brax `Env` for brax's training wrappers.

    Our whole state rides in `pipeline_state`: brax's `EpisodeWrapper` writes `steps`
    and `truncation` (as floats) into `state.info`, which are keys of ours, and its
    `AutoResetWrapper` restores only `pipeline_state` and `obs`, so ours in `info` would
    keep the last episode's goal and hold count. `done` is success only: the time
    limit is the `EpisodeWrapper`'s (with `episode_length` = ours), which marks it
    `truncation` only where the env did not already say done."""

    def __init__(self, env: GoalEnv):
        self.goal_env = env

    @property
    def observation_size(self) -> int:
        return int(self.goal_env.observation_size) + self.goal_env.goal_size

    @property
    def action_size(self) -> int:
        return self.goal_env.action_size

    @property
    def backend(self) -> str:
        return "jax"

    @staticmethod
    def _fields(inner: State) -> dict:
        obs, reward, success, _ = _agent_view(inner)
        return {"pipeline_state": inner, "obs": obs, "reward": reward,
                "done": success.astype(jnp.float32)}

    def reset(self, rng: jax.Array) -> State:
        return State(**self._fields(self.goal_env.reset(rng)), metrics={}, info={})

    def step(self, state: State, action: jax.Array) -> State:
        return state.replace(**self._fields(self.goal_env.step(state.pipeline_state, action)))


def _replicated(tree, devices):
    """`tree` stacked once per device along a new leading axis, sharded over `devices`:
    what `jax.device_put_replicated` did, from public APIs."""
    mesh = jax.sharding.Mesh(np.array(devices), ("devices",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("devices"))
    return jax.tree.map(
        lambda x: jax.device_put(jnp.stack([jnp.asarray(x)] * len(devices)), sharding), tree)


@contextlib.contextmanager
def _device_put_replicated():
    """brax 0.14.2's `train()` calls `jax.device_put_replicated`, which jax 0.10 removed
    (google/brax#671): lend a public-API equivalent for the call where jax lacks it."""
    if hasattr(jax, "device_put_replicated"):
        yield
        return
    jax.device_put_replicated = _replicated
    try:
        yield
    finally:
        del jax.device_put_replicated


def _brax_throughput(hidden, batch_size, train_every, seeds, steps, capacity) -> dict:
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as brax_sac

    env = BraxGoalEnv(envs.make(TASK))
    num_envs = train_every
    per_run = -(-max(steps // seeds, 1) // num_envs) * num_envs  # whole actor steps
    prefill = -(-batch_size // num_envs) * num_envs
    settings = {"num_envs": num_envs, "grad_updates_per_step": 1, "batch_size": batch_size,
                "hidden_layer_sizes": list(hidden), "learning_rate": LEARNING_RATE,
                "discounting": GAMMA, "tau": TAU, "min_replay_size": batch_size,
                "max_replay_size": capacity, "normalize_observations": False,
                "reward_scaling": 1.0, "episode_length": env.goal_env.episode_length,
                "action_repeat": 1, "num_evals": 3, "num_eval_envs": 1,
                "max_devices_per_host": 1, "num_timesteps": prefill + 2 * per_run}
    network_factory = functools.partial(sac_networks.make_sac_networks,
                                        hidden_layer_sizes=tuple(hidden))
    seconds = compile_s = 0.0
    for seed in range(seeds):
        log = []
        with _device_put_replicated():
            brax_sac.train(environment=env, seed=seed, network_factory=network_factory,
                           progress_fn=lambda _, metrics, log=log: log.append(metrics),
                           **{k: v for k, v in settings.items() if k != "hidden_layer_sizes"})
        # progress after the initial evaluation, epoch 1 (compile + a full epoch of
        # learning: the warm-up) and epoch 2 (timed); walltime counts prefill + epochs
        first, timed = log[-2]["training/walltime"], log[-1]["training/walltime"]
        seconds += timed - first
        compile_s += first - (timed - first)
    timed_steps = seeds * per_run
    notes = [f"seeds: sequential, {seeds} train() calls one after another (a host loop "
             "over pmapped epochs: not vmappable), each compiling anew; compile_s sums "
             "their estimates (prefill + warm-up epoch - timed epoch)",
             "timed: the 2nd of 2 training epochs by brax's own clock (evaluation between "
             "epochs, 1 env, untimed)",
             "episodes: AutoResetWrapper restores each env's first reset state (one start "
             "and goal per env); truncation by EpisodeWrapper, masked out of the critic loss",
             "temperature: learned at brax's fixed 3e-4, initial 1, target entropy -|A|/2",
             "twin critics: two separate MLPs; observation statistics updated every step "
             "(unused: normalize_observations=False)", "no HER"]
    return _row(notes, train_every, num_envs, "grad_updates_per_step=1 (brax updates per "
                "batch of num_envs env steps", timed_steps, seconds, compile_s, settings)


# -------------------------------------------------------------------------- rejax
@functools.cache
def _gymnax_class():
    from gymnax.environments import environment, spaces

    class GymnaxGoalEnv(environment.Environment):
        """One of our goal envs as a gymnax `Environment` (rejax's env interface).

        The gymnax state is our env's `State`; observation obs ++ goal; `done` is ours
        (success or the time limit), on which gymnax's `step` auto-resets with a fresh
        key, so each episode draws a new start and goal as ours."""

        def __init__(self, env: GoalEnv):
            super().__init__()
            self.goal_env = env

        @property
        def default_params(self) -> environment.EnvParams:
            return environment.EnvParams(max_steps_in_episode=self.goal_env.episode_length)

        def reset_env(self, key: jax.Array, params: environment.EnvParams):
            state = self.goal_env.reset(key)
            return _agent_view(state)[0], state

        def step_env(self, key: jax.Array, state: State, action: jax.Array,
                     params: environment.EnvParams):
            state = self.goal_env.step(state, action)
            obs, reward, success, truncation = _agent_view(state)
            return obs, state, reward, state.done > 0, {"success": success,
                                                         "truncation": truncation}

        def observation_space(self, params: environment.EnvParams) -> spaces.Box:
            size = int(self.goal_env.observation_size) + self.goal_env.goal_size
            return spaces.Box(-jnp.inf, jnp.inf, (size,), jnp.float32)

        def action_space(self, params: environment.EnvParams) -> spaces.Box:
            return spaces.Box(-1.0, 1.0, (self.goal_env.action_size,), jnp.float32)

        @property
        def name(self) -> str:
            return f"pcljax-{TASK}"

    return GymnaxGoalEnv


def gymnax_env(name: str = TASK, **options):
    """Our goal env `name` (with `envs.make` options) as a gymnax environment; its
    `done` is the success flag, so episodes that run on after success are refused."""
    env = envs.make(name, **options)
    if not env.end_at_success:
        raise ValueError("a gymnax env here ends its episodes at success: "
                         "end_at_success=false is not supported")
    return _gymnax_class()(env)


def _no_evaluation(algo, ts, rng):
    """rejax's `eval_callback` slot, emptied: evaluation is not part of the timing."""
    return ()


def _rejax_throughput(hidden, batch_size, train_every, seeds, steps, capacity) -> dict:
    from importlib.metadata import version

    import rejax

    if int(version("gymnax").split(".")[0]) >= 1:
        raise RuntimeError(f"rejax {version('rejax')} needs gymnax < 1 (it unpacks a "
                           f"5-tuple env.step; gymnax {version('gymnax')} returns 6): "
                           "pip install 'gymnax<1'")
    env = gymnax_env(TASK)
    num_envs = train_every
    per_run = -(-max(steps // seeds, 1) // num_envs) * num_envs  # whole iterations
    settings = {"num_envs": num_envs, "num_epochs": 1, "batch_size": batch_size,
                "hidden_layer_sizes": list(hidden), "learning_rate": LEARNING_RATE,
                "gamma": GAMMA, "polyak": 1 - TAU, "target_update_freq": 1,
                "fill_buffer": batch_size, "buffer_size": capacity,
                "normalize_observations": False, "normalize_rewards": False,
                "total_timesteps": per_run, "eval_freq": per_run,
                "skip_initial_evaluation": True}
    algo = rejax.SAC.create(env=env, env_params=env.default_params,
                            agent_kwargs={"activation": "relu"}, **settings)
    algo = algo.replace(eval_callback=_no_evaluation)

    t0 = time.perf_counter()
    state = jax.jit(jax.vmap(algo.init_state))(jax.random.split(jax.random.PRNGKey(0), seeds))
    chunk = jax.jit(jax.vmap(lambda ts: algo.train(train_state=ts)[0]), donate_argnums=0)
    compiled = chunk.lower(state).compile()
    compile_s = time.perf_counter() - t0
    while int(state.global_step[0]) < batch_size + per_run:  # learning on for a chunk
        state = compiled(state)
    jax.block_until_ready(state)
    t0 = time.perf_counter()
    state = jax.block_until_ready(compiled(state))
    seconds = time.perf_counter() - t0
    timed_steps = seeds * per_run
    notes = [f"seeds: vmapped, jax.vmap(SAC.train) over {seeds} seeds' states (init_state "
             "vmapped too), in chunks of total_timesteps env steps per seed",
             f"replay: sampled without replacement by a Gumbel top-k over all {capacity} "
             "slots per update, whatever the fill (a cost that grows with capacity; "
             "rejax's default is 131072)",
             "timeouts treated as terminal (critic target uses 1 - done)",
             "temperature: learned at 1e-3, initial 1, target entropy -|A|",
             "evaluation: eval_callback replaced by a no-op", "no HER"]
    return _row(notes, train_every, num_envs, "num_epochs=1 (rejax updates per batch of "
                "num_envs env steps", timed_steps, seconds, compile_s, settings)


def sac_throughput(library: str, config_name: str, seeds: int, steps: int,
                   capacity: int = CAPACITY) -> dict:
    """Env steps/s (all `seeds` runs together) of `library`'s whole SAC training loop on
    our DC motor at SAC setting `config_name` (a key of `measure.SAC_SETTINGS`), over
    about `steps` env steps of all runs together, once learning has been on for a full
    chunk. `capacity`: replay transitions per run. See the module docstring for what
    matches ours and what differs; the row's "notes" says it per setting."""
    if library not in PEERS:
        raise ValueError(f"unknown peer {library!r}; choose one of {', '.join(PEERS)}")
    if seeds < 1 or steps < 1:
        raise ValueError(f"seeds and steps must be >= 1, got {seeds} and {steps}")
    hidden, batch_size, train_every = SAC_SETTINGS[config_name]
    measure = _brax_throughput if library == "brax" else _rejax_throughput
    row = measure(hidden, batch_size, train_every, seeds, steps, capacity)
    if not math.isfinite(row["steps_per_s"]):
        raise RuntimeError(f"{library}: non-finite steps/s {row['steps_per_s']}")
    return {"library": library, "config": config_name, "seeds": seeds, **row}
