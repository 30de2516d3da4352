"""The one host loop: compile a trainer's chunk once per size, drive the chunks, and
hand each chunk's outcome to callbacks.

`pcljax train` (metrics log, checkpoints, progress, TensorBoard), the sweep (pruning)
and the benchmarks (timing) all drive their programs through `drive`. A callback gets
a `ChunkResult`; it may raise to end the run (the state before the chunk is in the
result), or return the indices of the runs to keep (a pruner), which `drive` then
trains on alone.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable
from typing import NamedTuple

import jax
import numpy as np

from pcljax.runs import shard_runs, take_runs
from pcljax.trainer import Trainer, TrainState


class ChunkResult(NamedTuple):
    """One chunk as the callbacks see it."""

    #: env steps per run at the chunk's end
    step: int
    iterations: int
    seconds: float
    #: the chunk's summaries, on the host (`summary.summarise`)
    summary: dict
    #: the state before the chunk (deleted if the program donates it) and after
    before: TrainState
    state: TrainState
    runs: int


#: a callback: None to go on, or the indices (into the batch's runs) of those to keep
Callback = Callable[[ChunkResult], "np.ndarray | None"]


class Program:
    """A trainer's `init` and its chunks, each chunk compiled ahead of time once per
    (iterations, evaluate, batch shapes and shardings: a chunk's output may be laid out
    over several devices unlike its input, and a compiled chunk takes only the layout it
    was compiled for). `donate`: chunks reuse their input state's buffers (one copy of the state
    on the device; the state before a chunk is then gone)."""

    def __init__(self, trainer: Trainer, donate: bool = False):
        self.trainer = trainer
        self._init = jax.jit(trainer.init)
        self._chunk = jax.jit(trainer.chunk, static_argnums=(2, 3),
                              donate_argnums=0 if donate else ())
        self._compiled: dict[tuple, Callable] = {}

    def init(self, keys: jax.Array, hp: dict) -> TrainState:
        """The first state of runs with these keys, laid out as a chunk's output is (on
        several devices, split over the run axis: left to XLA, the leaves that do not
        depend on the keys come out replicated, and the second chunk compiled again)."""
        return shard_runs(self._init(keys, hp), int(keys.shape[0]))

    def compiled(self, state: TrainState, hp: dict, iterations: int,
                 evaluate: bool = True) -> Callable[[TrainState, dict], tuple]:
        """The compiled chunk of `iterations` iterations for this batch's shapes and
        device layout."""
        shapes = jax.tree.map(lambda x: (np.shape(x), x.dtype, _layout(x)), (state, hp))
        key = (iterations, evaluate, jax.tree.structure(shapes), tuple(jax.tree.leaves(shapes)))
        if key not in self._compiled:
            self._compiled[key] = self._chunk.lower(state, hp, iterations, evaluate).compile()
        return self._compiled[key]

    def compile_all(self, state: TrainState, hp: dict, sizes: Iterable[int]) -> None:
        """Compile the chunks of every size in `sizes` now (so none compiles mid-run)."""
        for n in sorted(set(sizes)):
            self.compiled(state, hp, n)


def drive(program: Program, state: TrainState, hp: dict, sizes: Iterable[int], step: int,
          callbacks: Iterable[Callback] = (), stop: threading.Event | None = None,
          evaluate: bool = True) -> tuple[TrainState, dict, int]:
    """Run chunks of `sizes` iterations from env step `step`, each handed to every
    callback in turn; returns (state, hp, step) at the end or once `stop` is set (checked
    before each chunk). When callbacks keep only some runs, the batch goes on with those
    (state and hp cut to them); when none is kept, the loop ends."""
    num_envs = program.trainer.config.num_envs
    callbacks = list(callbacks)
    for n in sizes:
        if stop is not None and stop.is_set():
            break
        runs = int(jax.tree.leaves(hp)[0].shape[0])
        chunk = program.compiled(state, hp, n, evaluate)  # compiled outside the timing
        t0 = time.perf_counter()
        new_state, summary = chunk(state, hp)
        summary = jax.device_get(summary)
        seconds = time.perf_counter() - t0
        result = ChunkResult(step + n * num_envs, n, seconds, summary, state, new_state, runs)
        keep = None
        for callback in callbacks:
            kept = callback(result)
            if kept is not None:
                keep = kept if keep is None else np.intersect1d(keep, kept)
        state, step = new_state, result.step
        if keep is not None and len(keep) < runs:
            if not len(keep):
                break
            state = shard_runs(take_runs(state, runs, keep), len(keep))
            hp = shard_runs(take_runs(hp, runs, keep), len(keep))
    return state, hp, step


def _layout(leaf) -> jax.sharding.Sharding | None:
    """How a leaf is spread over several devices; None on one device (host arrays and
    single-device arrays both serve a chunk compiled for one device)."""
    sharding = getattr(leaf, "sharding", None)
    return sharding if sharding is not None and len(sharding.device_set) > 1 else None
