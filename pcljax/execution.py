"""How a batch of runs executes on the local devices: whether its agent updates are
vmapped or go one run after another, and into how many JAX devices a CPU's cores are
split. These choices change how fast a batch trains, not what it computes; they are
heuristics from measurements (docs/performance.md), kept apart from the agent seam
(`pcljax.agent`) and the run axis (`pcljax.runs`).
"""

from __future__ import annotations

import os
from typing import Any

import jax

from pcljax.agent import Agent, agent_config, update_many
from pcljax.config import TrainConfig
from pcljax.optim import CONSTANT, LearningRate

# ------------------------------------------------------------- updates of many runs
#: `run_updates = "auto"` updates runs one after another on a CPU when the update is at
#: least this large (`update_size`): the paper-like [400, 600, 600] / batch 900 is 5.4e8,
#: the default [256, 256] / 256 is 1.7e7
SEQUENTIAL_UPDATE_SIZE = 1e8


def update_size(config: TrainConfig) -> int:
    """Batch size x the critic's multiply-adds per sample past its input layer (whose
    width, the env's obs + goal + action, is not known before the env is built): known
    from the config alone, before any env or device exists. Against the 1e8 threshold
    the input layer, a few numbers wide in our envs, does not change a decision."""
    settings = agent_config(config)
    widths = [*settings.hidden, 1]
    return settings.batch_size * sum(a * b for a, b in zip(widths, widths[1:], strict=False))


def large_updates(config: TrainConfig) -> bool:
    """Whether the agent's update is large enough (`SEQUENTIAL_UPDATE_SIZE`) to keep every
    CPU core busy on its own: then a CPU batch's runs update one after another on one
    device, neither vmapped nor split over devices (`cpu_devices`)."""
    return update_size(config) >= SEQUENTIAL_UPDATE_SIZE


def sequential_updates(config: TrainConfig) -> bool:
    """Whether the agent updates of a batch's runs go one after another (`lax.map`)
    rather than vmapped: on a CPU each large update already keeps every core busy, and
    XLA's batched matmuls ran slower than its plain ones there; on accelerators batching
    wins."""
    if config.run_updates != "auto":
        return config.run_updates == "sequential"
    # one CPU device only: a map over a run axis sharded across devices would gather it
    return (jax.default_backend() == "cpu" and len(jax.local_devices()) == 1
            and large_updates(config))


def in_turn(sequential: bool, runs: int) -> bool:
    """Whether a batch of `runs` runs under the `sequential_updates` choice updates one run
    after another: only for several runs (a map over a single run was slower than the
    plain update)."""
    return sequential and runs > 1


def update_runs(agent: Agent, states: Any, batches: dict, keys: jax.Array, hp: dict,
                sequential: bool, learning_rate: LearningRate = CONSTANT
                ) -> tuple[Any, dict]:
    """`agent.update_many` (under the `learning_rate` schedule) for every run (leading
    axis K): vmapped, or one run after another (`in_turn(sequential, K)`)."""
    def one(args):
        return update_many(agent, *args, learning_rate)

    if in_turn(sequential, keys.shape[0]):
        return jax.lax.map(one, (states, batches, keys, hp))
    return jax.vmap(lambda *args: one(args))(states, batches, keys, hp)


# ------------------------------------------------------------- CPU devices
def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS reports one:
    a container's or taskset's share, not the host's count)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def cpu_devices(runs: int, config: TrainConfig, cores: int | None = None) -> int:
    """How many CPU devices a batch of `runs` runs of `config` trains fastest on: the
    most, up to the core count (`usable_cores`), that divide the runs; 1 where the
    agent's updates are large (`large_updates`), since those, one run after another on
    one device, already keep every core busy.

    XLA runs a device's elementwise work on one core, and at small networks much of the
    work is elementwise, so several devices keep several cores busy; the gain shrinks as
    the networks grow (docs/performance.md)."""
    cores = cores or usable_cores()
    if runs < 2 or large_updates(config):
        return 1
    return max(d for d in range(1, min(runs, cores) + 1) if runs % d == 0)


def use_cpu_devices(count: int | None, runs: int, config: TrainConfig) -> None:
    """Split the CPU into `count` JAX devices for a batch of `runs` runs (None:
    `cpu_devices`' choice, unless XLA_FLAGS' --xla_force_host_platform_device_count,
    JAX_NUM_CPU_DEVICES or `jax_num_cpu_devices` already sets a count). It must come
    before JAX starts its backends; after that an explicit `count` other than the one
    in effect raises ValueError, and None leaves the devices as they are. A `count`
    that does not divide the runs raises ValueError too (the runs would not be split).
    Accelerators are not affected: their devices stay the local ones."""
    chosen = ("--xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", "")
              or jax.config.jax_num_cpu_devices >= 0)
    if count is None and chosen:
        return
    if count is not None and count < 1:
        raise ValueError(f"the CPU device count must be >= 1, got {count}")
    if count is not None and runs % count:
        raise ValueError(f"{count} CPU devices do not divide the {runs} runs")
    try:
        jax.config.update("jax_num_cpu_devices", count or cpu_devices(runs, config))
    except RuntimeError:
        started = len(jax.devices("cpu"))
        if count is not None and count != started:
            raise ValueError(f"{count} CPU devices asked for after JAX started with "
                             f"{started}") from None
