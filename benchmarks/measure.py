"""Our side of the benchmark suite: this machine's matmul peak, the time and FLOPs of each
compiled update (the roofline), and env steps/s of the full training loop.

FLOPs are the matmul FLOPs of the program, counted from its jaxpr (2 x M x N x K per
`dot_general`, times any batch dimensions and scan lengths): the same count on every
backend (XLA's own cost analysis leaves out the GPU's library matmuls), and the work
the matmul peak bounds. Elementwise work is not counted, so "of peak" is a fraction of
the matmul ceiling.
"""

from __future__ import annotations

import math
import os
import platform
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from pcljax.agent import update_many
from pcljax.boundary import agent_view
from pcljax.config_files import resolve
from pcljax.loop import ChunkResult, Program, drive
from pcljax.runs import run_keys, shard_runs, stack_hyperparameters
from pcljax.trainer import Trainer, make_train

#: SAC settings compared across libraries: (hidden layers, batch size, env steps per update)
SAC_SETTINGS = {
    "small": ([64, 64], 256, 1),
    "medium": ([256, 256], 256, 1),
    "paper": ([400, 600, 600], 900, 14),
}



def cpu_name() -> str:
    """The CPU's model name (from /proc/cpuinfo where there is one)."""
    if os.path.exists("/proc/cpuinfo"):
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
        if names:
            return names[0]
    return platform.processor() or platform.machine()


def machine() -> dict:
    """The hardware and software a measurement ran on."""
    device = jax.devices()[0]
    return {"platform": device.platform, "device": device.device_kind,
            "devices": len(jax.local_devices()), "cpu": cpu_name(), "cores": os.cpu_count(),
            "jax": jax.__version__}


def overrides(name: str, agent: str = "sac", curriculum: str = "uniform") -> list[str]:
    """Config overrides of setting `name` for `agent`'s section, plus the timing
    overrides: learning from the first step a batch can be drawn (and PCL's MDN
    proposing from the first episode)."""
    hidden, batch_size, train_every = SAC_SETTINGS[name]
    return [f"agent={agent}", f"{agent}.hidden={hidden}", f"{agent}.batch_size={batch_size}",
            f"{agent}.train_every={train_every}", f"{agent}.warmup_steps=0",
            *(["pcl.warmup_episodes=0"] if curriculum == "pcl" else [])]


def best_seconds(fn: Callable[[], object], repeats: int = 5) -> float:
    """Fastest of `repeats` calls of `fn` (its result blocked on), after one warm call."""
    jax.block_until_ready(fn())
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t0)
    return best


def _jaxpr_matmul_flops(jaxpr) -> float:
    total = 0.0
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "dot_general":
            (lhs_contract, _), (lhs_batch, _) = eqn.params["dimension_numbers"]
            lhs, rhs = (v.aval.shape for v in eqn.invars)
            out = eqn.outvars[0].aval.shape
            total += 2.0 * math.prod(out) * math.prod(lhs[d] for d in lhs_contract)
            del rhs, lhs_batch  # the output shape already holds the batch dims
        repeats = eqn.params.get("length", 1) if eqn.primitive.name == "scan" else 1
        subs = list(jax.extend.core.jaxprs_in_params(eqn.params))
        if eqn.primitive.name == "cond":  # the costliest branch
            total += max((_jaxpr_matmul_flops(j) for j in subs), default=0.0)
        else:
            total += repeats * sum(_jaxpr_matmul_flops(j) for j in subs)
    return total


def matmul_flops(fn: Callable, *args) -> float:
    """Matmul FLOPs of one call of `fn(*args)`, from its jaxpr (see the module doc)."""
    return _jaxpr_matmul_flops(jax.make_jaxpr(fn)(*args).jaxpr)


@jax.jit
def _matmul_chain(a: jax.Array, b: jax.Array) -> jax.Array:
    """a @ b @ b ... (8 products in one program, so dispatch overhead stays negligible)."""
    return jax.lax.scan(lambda x, _: (x @ b, None), a, None, length=8)[0]


def matmul_peak(sizes: tuple[int, ...] | None = None, repeats: int = 5) -> dict:
    """Best float32 GFLOP/s of a chain of square matmuls on the default device (at
    jax's default matmul precision, which the training program uses too)."""
    if sizes is None:
        sizes = (1024, 2048) if jax.default_backend() == "cpu" else (4096, 8192)
    best = 0.0
    for n in sizes:
        a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
        b = jax.random.normal(jax.random.key(1), (n, n), jnp.float32) / n**0.5
        seconds = best_seconds(lambda a=a, b=b: _matmul_chain(a, b), repeats)
        best = max(best, 8 * 2 * n**3 / seconds / 1e9)
    return {"matmul_peak_gflops": best, "matmul_sizes": list(sizes)}


def _one_run(env: str, curriculum: str, settings: list[str]):
    """A built trainer, its one-run state and hyperparameters (run axis removed)."""
    config = resolve(env=env, curriculum=curriculum, seeds=1, overrides=settings)
    trainer = make_train(config)
    hp = stack_hyperparameters(config)
    state = jax.jit(trainer.init)(jax.random.split(jax.random.key(0), 1), hp)
    run = jax.tree.map(lambda a: a[0], state.runs)
    return config, trainer, run, jax.tree.map(lambda v: v[0], hp)


#: the curricula whose proposal and learning costs the components section measures
TIMED_CURRICULA = ("pcl", "mega", "vds")


def component_costs(env: str, config_name: str, peak_gflops: float, fused: int = 10,
                    agent: str = "sac", curricula: tuple[str, ...] = TIMED_CURRICULA) -> list:
    """Time, FLOPs and fraction of the matmul peak of the agent's update and one acting
    step (per env), and of each curriculum's goal proposal ("<curriculum>_proposal") and
    model update ("<curriculum>_learn", on the fresh run's replay) and any other call it
    schedules ("<curriculum>_<method>"), each at
    `config_name` on `env` (one run)."""
    config, trainer, run, hp = _one_run(env, "uniform", overrides(config_name, agent))
    agent = trainer.agent
    B = trainer.settings.batch_size
    obs, goal = int(trainer.env.observation_size), trainer.env.goal_size
    action = trainer.env.action_size
    keys = jax.random.split(jax.random.key(1), 3)
    agent_batch = {"x": jax.random.normal(keys[0], (B, obs + goal)),
                 "action": jax.random.uniform(keys[1], (B, action), minval=-1, maxval=1),
                 "reward": jnp.zeros(B), "next_x": jax.random.normal(keys[2], (B, obs + goal)),
                 "terminal": jnp.zeros(B)}

    def agent_update(state, key):
        """One update as the loop makes it (its learning-rate schedule and the actor's
        moving average included)."""
        batches = jax.tree.map(lambda v: v[None], agent_batch)
        return update_many(agent, state, batches, key, hp[config.agent],
                           trainer.updates.learning_rate)[0]

    def act(params, key):
        x = jnp.concatenate([run.env_state.obs, run.env_state.info["goal"]], axis=-1)
        return agent.explore(params, x + 1e-3 * jax.random.normal(key, x.shape),
                             run.exploration, key)

    timed = [(f"{config.agent}_update", agent_update, run.agent, True),
             ("act", act, run.agent.actor_params, False)]
    for name in curricula:
        timed += curriculum_calls(env, config_name, agent.name, name)
    rows = []
    for name, fn, arg, carries in timed:
        flops = matmul_flops(fn, arg, jax.random.key(0))
        if name == "act":
            flops /= config.num_envs  # per env step

        def repeated(arg, key, fn=fn, carries=carries):
            """`fused` calls in one program: an update carries its state on; any other
            call's outputs are all kept, so none of its work can be dropped."""
            def body(x, k):
                out = fn(x, k)
                return (out, None) if carries else (x, out)
            return jax.lax.scan(body, arg, jax.random.split(key, fused))

        program = jax.jit(repeated)
        seconds = best_seconds(lambda program=program, arg=arg: program(arg, jax.random.key(2)))
        per_call = seconds / fused
        rows.append({"config": config_name, "env": env, "component": name,
                     "ms": 1e3 * per_call, "per_s": 1 / per_call, "gflop": flops / 1e9,
                     "gflops": flops / per_call / 1e9,
                     "peak_fraction": flops / per_call / 1e9 / peak_gflops})
    return rows


#: settings that switch on a curriculum's optional scheduled calls; `curriculum_calls`
#: times those calls beside the curriculum's own (its proposal and calls as configured)
OPTIONAL_CALLS = {"mega": ["mega.omega=true"]}


def curriculum_calls(env: str, config_name: str, agent: str, curriculum: str) -> list:
    """(name, call(curriculum state, key), its first argument, whether it carries its
    state on) of `curriculum`'s goal proposal and of each of its scheduled calls
    (`learn` where it has a model), then of the calls only its `OPTIONAL_CALLS` schedule
    (MEGA's `omega`)."""
    settings = overrides(config_name, agent, curriculum)
    calls = _proposal_and_scheduled(env, curriculum, settings)
    if curriculum in OPTIONAL_CALLS:
        known = {name for name, *_ in calls}
        calls += [call for call in _proposal_and_scheduled(
            env, curriculum, settings + OPTIONAL_CALLS[curriculum]) if call[0] not in known]
    return calls


def _proposal_and_scheduled(env: str, curriculum: str, settings: list[str]) -> list:
    _, trainer, run, hp = _one_run(env, curriculum, settings)
    cur, view = trainer.curriculum, agent_view(trainer.agent, run.agent)
    s0 = run.env_state.obs[0]

    # inputs moved by the key, so no repeated call is loop-invariant work XLA could hoist
    def proposal(state, key):
        start = s0 + 1e-3 * jax.random.normal(key, s0.shape)
        return cur.propose(state, key, start, view, hp)[1]

    def scheduled(method):
        def call(state, key):
            return getattr(cur, method)(state, key, run.replay, view, hp)[0]
        return call

    return [(f"{curriculum}_proposal", proposal, run.curriculum, False)] + [
        (f"{curriculum}_{method}", scheduled(method), run.curriculum, True)
        for method in cur.scheduled()]


def flops_per_env_step(components: list, loop: dict) -> float:
    """The loop's FLOPs per env step (per run): the agent's and the curriculum model's
    updates at their schedules, a proposal per episode and the acting step."""
    by_name = {row["component"]: row["gflop"] * 1e9 for row in components}
    every = loop["schedule"]
    agent_update = by_name[f"{loop.get('agent', 'sac')}_update"]
    flops = (agent_update * every["gradient_steps"] / every["sac_train_every"]
             + by_name["act"])
    curriculum = loop["curriculum"]
    if f"{curriculum}_proposal" in by_name:
        flops += by_name[f"{curriculum}_proposal"] / every["episode_length"]
    # result files before `curriculum_calls` list `learn_every` alone
    calls = every.get("curriculum_calls") or {"learn": every.get("learn_every")}
    for method, period in calls.items():
        if f"{curriculum}_{method}" in by_name and period:
            flops += by_name[f"{curriculum}_{method}"] / period
    return flops


class LoopProgram(NamedTuple):
    """The training loop's program (chunks without evaluation, donating their input
    state) and what it was built from."""

    config: Any
    program: Program
    hp: dict
    keys: jax.Array
    iterations: int
    compile_s: float

    @property
    def trainer(self) -> Trainer:
        return self.program.trainer

    def step(self, state):
        """One chunk of `iterations` loop iterations."""
        return self.program.compiled(state, self.hp, self.iterations, False)(state, self.hp)

    def timed(self, state) -> ChunkResult:
        """One chunk through the host loop (`loop.drive`), its seconds measured there."""
        results = []
        drive(self.program, state, self.hp, [self.iterations], 0, [results.append],
              evaluate=False)
        return results[0]

    def warm(self, desynchronise: bool = False):
        """A fresh state, run until learning has been on for a full chunk.

        `desynchronise`: then set each env's step count within its episode at random, so
        episodes end at different steps, as success makes them do in training (runs
        that start together otherwise all time out at the same steps)."""
        config, trainer = self.config, self.trainer
        state = self.program.init(self.keys, self.hp)
        while int(state.env_steps) < (trainer.learning_starts
                                      + self.iterations * config.num_envs):
            state, _ = self.step(state)
        if desynchronise:
            env_state = state.runs.env_state
            steps = env_state.info["steps"]
            offset = jax.random.randint(jax.random.key(0), steps.shape, 0,
                                        trainer.env.episode_length).astype(steps.dtype)
            env_state = env_state.replace(info={**env_state.info, "steps": offset})
            state = state._replace(runs=state.runs._replace(env_state=env_state))
            state, _ = self.step(state)  # the chunk in which the offsets take hold
        return jax.block_until_ready(state)


def loop_program(env: str, curriculum: str, config_name: str, seeds: int,
                 total_steps: int, hp_batch: Callable | None = None,
                 extra: tuple[str, ...] = (), agent: str = "sac") -> LoopProgram:
    """The loop of `seeds` runs compiled for chunks of about `total_steps` env steps of
    all runs together (a whole number of update periods, and at least one episode per
    run, so each chunk holds its goal proposals).

    `hp_batch(config) -> hp`: hyperparameters that differ per run (default: the same);
    `extra`: further config overrides; `agent`: the agent the setting is applied to."""
    config = resolve(env=env, curriculum=curriculum, seeds=seeds,
                     overrides=[*overrides(config_name, agent, curriculum), *extra])
    trainer = make_train(config)
    period = math.lcm(*trainer.update_periods().values())
    per_run = max(total_steps // seeds, trainer.env.episode_length)
    iterations = -(-per_run // (period * config.num_envs)) * period
    hp = shard_runs(hp_batch(config) if hp_batch else stack_hyperparameters(config), seeds)
    keys = shard_runs(run_keys(config), seeds)
    t0 = time.perf_counter()
    program = Program(trainer, donate=True)
    program.compiled(program.init(keys, hp), hp, iterations, False)
    return LoopProgram(config, program, hp, keys, iterations, time.perf_counter() - t0)


def loop_throughput(env: str, curriculum: str, config_name: str, seeds: int,
                    total_steps: int, hp_batch: Callable | None = None,
                    extra: tuple[str, ...] = (), desynchronise: bool = False,
                    agent: str = "sac", repeats: int = 1) -> dict:
    """Aggregate env steps/s of the training loop (coverage evaluation excluded) over
    about `total_steps` env steps of all `seeds` runs, once learning has started
    (arguments as `loop_program`'s; `desynchronise` as `LoopProgram.warm`'s): the median
    of `repeats` chunks timed one after another."""
    program = loop_program(env, curriculum, config_name, seeds, total_steps, hp_batch, extra,
                           agent)
    config, trainer = program.config, program.trainer
    state, timings = program.warm(desynchronise), []
    for _ in range(repeats):
        result = program.timed(state)
        state = result.state
        timings.append(result.seconds)
    seconds = float(np.median(timings))
    steps = seeds * program.iterations * config.num_envs
    return {"env": env, "config": config_name, "curriculum": curriculum, "runs": seeds,
            "hp_batch": hp_batch is not None, "extra": list(extra),
            "desynchronised": desynchronise,
            "run_updates": "sequential" if trainer.updates_sequentially(seeds) else "vmapped",
            "steps_per_s": steps / seconds,
            "per_run_steps_per_s": steps / seconds / seeds, "compile_s": program.compile_s,
            "timed_steps": steps, "repeats": repeats, "devices": len(jax.local_devices()),
            "agent": config.agent,
            # "sac_train_every": the agent's, named as in earlier result files
            "schedule": {"sac_train_every": trainer.settings.train_every,
                         "gradient_steps": trainer.settings.gradient_steps,
                         "mdn_train_every": config.pcl.mdn.train_every,
                         "learn_every": trainer.curriculum.learn_every,
                         "curriculum_calls": trainer.curriculum.scheduled(),
                         "num_envs": config.num_envs,
                         "episode_length": trainer.env.episode_length}}
