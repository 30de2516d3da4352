"""The run axis in one place: which seed and hyperparameters each run of a batch has,
its PRNG key, and how the batch is placed on the local devices (on a CPU: how many
devices the cores are split into, `cpu_devices`).

Order: variant-major, seed fastest. Run r of a config trains variant r // seeds of
`config.vary` on seed `config.seed + r % seeds`, so every variant sees the same seeds;
a sweep's batch of trials is ordered the same way, trial-major.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from pcljax.agent import large_updates
from pcljax.config import TrainConfig, hyperparameters, variants


def batch_hyperparameters(configs: list[TrainConfig], seeds: int) -> dict:
    """Traced hyperparameters of `seeds` runs of each of `configs`, leading axis = run."""
    return jax.tree.map(lambda *v: jnp.repeat(jnp.stack(v), seeds),
                        *[hyperparameters(c) for c in configs])


def batch_seeds(first: int, seeds: int, groups: int) -> np.ndarray:
    """The seed of each run of `groups` groups (variants or trials) of `seeds` seeds."""
    return np.tile(np.arange(first, first + seeds), groups)


def seed_keys(seeds: np.ndarray) -> jax.Array:
    """One PRNG key per run, from its seed."""
    return jax.vmap(jax.random.key)(seeds)


def stack_hyperparameters(config: TrainConfig) -> dict:
    """Traced hyperparameters of the `config.runs` runs, leading axis = run."""
    return batch_hyperparameters([c for _, c in variants(config)], config.seeds)


def run_seeds(config: TrainConfig) -> np.ndarray:
    """The seed of each run."""
    return batch_seeds(config.seed, config.seeds, config.runs // config.seeds)


def run_keys(config: TrainConfig) -> jax.Array:
    """One PRNG key per run, from `run_seeds`."""
    return seed_keys(run_seeds(config))


def run_table(config: TrainConfig) -> list[dict]:
    """What distinguishes each run: its seed and its values of the varied hyperparameters."""
    settings = [setting for setting, _ in variants(config) for _ in range(config.seeds)]
    return [{"run": r, "seed": int(seed), "vary": setting}
            for r, (seed, setting) in enumerate(zip(run_seeds(config), settings, strict=True))]


def trial_batch(configs: list[TrainConfig]) -> tuple[jax.Array, dict]:
    """(PRNG keys, traced hyperparameters) of a batch of sweep trials that share one
    program: `seeds` runs per trial, trial-major, every trial on the same seeds."""
    first = configs[0]
    keys = seed_keys(batch_seeds(first.seed, first.seeds, len(configs)))
    return keys, batch_hyperparameters(configs, first.seeds)


def trial_runs(trials: list[int], seeds: int) -> np.ndarray:
    """The run indices of the given trials (positions in a `trial_batch`)."""
    return np.array([t * seeds + s for t in trials for s in range(seeds)], int)


def take_runs(tree: Any, runs: int, keep: np.ndarray) -> Any:
    """The runs `keep` of a pytree whose leaves lead with the run axis."""
    return jax.tree.map(lambda x: x[keep] if getattr(x, "ndim", 0) and x.shape[0] == runs
                        else x, tree)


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


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS reports one:
    a container's or taskset's share, not the host's count)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def cpu_devices(runs: int, config: TrainConfig, cores: int | None = None) -> int:
    """How many CPU devices a batch of `runs` runs of `config` trains fastest on: the
    most, up to the core count (`usable_cores`), that divide the runs; 1 where the
    agent's updates are large (`agent.large_updates`), since those, one run after
    another on one device, already keep every core busy.

    XLA runs a device's elementwise work on one core, and at small networks much of the
    work is elementwise: 16 PCL runs of [64, 64] / batch 256 on 2 cores gave 732 env
    steps/s on two devices and 512 on one (`python -m benchmarks.run --quick --sections
    peak loop --envs dc_motor --configs small --runs 1 16 --hp-batch 0 --repeats 3
    --host-devices 1`, then 2); at [256, 256] about 1.1x (within the noise), and at the
    paper's [400, 600, 600] / 900 two devices were slower (README, "What was changed for
    speed")."""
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
