"""The host loop: compile the training program once, drive it chunk by chunk, and
between chunks only log, show progress and checkpoint."""

from __future__ import annotations

import time
from pathlib import Path

import jax
import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from pcljax import io
from pcljax import replay as rb
from pcljax.config import TrainConfig
from pcljax.trainer import (
    Trainer,
    make_train,
    run_keys,
    run_table,
    shard_runs,
    stack_hyperparameters,
)

#: summaries logged per evaluation as one value per run
PER_RUN = ("coverage", "episodes", "train_success_rate", "train_return")


def chosen_goals(summary: dict) -> list[list]:
    """Per run, the goals chosen at episode starts during the chunk."""
    goals = np.asarray(summary["chosen_goals"])  # [I, K, E, G]
    mask = np.asarray(summary["chosen_mask"])  # [I, K, E]
    return [goals[:, k][mask[:, k]].round(5).tolist() for k in range(goals.shape[1])]


def metrics_record(summary: dict, step: int, seconds: float, steps: int) -> dict:
    record = {"step": step, "env_steps_per_s": steps / seconds, "chunk_seconds": seconds}
    for name, value in summary.items():
        if name in ("chosen_goals", "chosen_mask"):
            continue
        record[name] = io.to_jsonable(value)
    record["chosen_goals"] = chosen_goals(summary)
    return record


def run(config: TrainConfig, out: str | Path, overwrite: bool = False,
        console: Console | None = None, progress: bool = True,
        trainer: Trainer | None = None) -> list[dict]:
    """Train `config.runs` runs (seeds x variants) into folder `out`; return the metric
    records.

    `trainer`: an already built `make_train(config)`, to avoid building it twice."""
    console = console or Console(stderr=True)
    out = io.prepare_run_dir(out, overwrite)
    trainer = trainer or make_train(config)
    io.create_run_dir(out, config, overwrite, run_table(config))
    runs = config.runs
    hp = shard_runs(stack_hyperparameters(config), runs)
    keys = shard_runs(run_keys(config), runs)

    start = time.perf_counter()
    state = jax.jit(trainer.init)(keys, hp)
    sizes = trainer.chunk_sizes()
    compiled = {
        n: jax.jit(trainer.chunk, static_argnums=2, donate_argnums=0)
        .lower(state, hp, n).compile()
        for n in sorted(set(sizes))
    }
    compile_seconds = time.perf_counter() - start
    replay_mb = rb.nbytes(state.runs.replay) / 2**20
    console.print(
        f"[bold]pcljax[/] {config.env} / {config.curriculum}: {runs} run(s) x "
        f"{config.steps} env steps on {len(jax.local_devices())} device(s), "
        f"replay {replay_mb:.1f} MiB, "
        f"compiled in {compile_seconds:.1f} s -> {out}"
    )

    records = []
    columns = [TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
               TextColumn("{task.fields[rate]} steps/s  coverage {task.fields[coverage]}"),
               TimeRemainingColumn()]
    with Progress(*columns, console=console, disable=not progress) as bar:
        task = bar.add_task("train", total=config.steps, rate="-", coverage="-")
        step, train_seconds = 0, 0.0
        for n in sizes:
            t0 = time.perf_counter()
            state, summary = compiled[n](state, hp)
            summary = jax.device_get(summary)
            seconds = time.perf_counter() - t0
            train_seconds += seconds
            chunk_steps = n * config.num_envs
            step += chunk_steps
            record = metrics_record(summary, step, seconds, chunk_steps * runs)
            records.append(record)
            io.append_metrics(out, record)
            coverage = " ".join(f"{c:.2f}" for c in record["coverage"])
            bar.update(task, completed=min(step, config.steps),
                       rate=f"{record['env_steps_per_s']:.0f}", coverage=coverage)
            bar.console.print(
                f"step {step:>8}  coverage [{coverage}]  train success "
                f"{np.mean(record['train_success_rate']):.2f}  "
                f"{record['env_steps_per_s']:.0f} env steps/s"
            )
    io.save_checkpoint(out, state)
    from pcljax import plots

    plots.plot_coverage([out], out)
    plots.plot_goals(out, out)
    total = step * runs
    console.print(
        f"done: {total} env steps in {train_seconds:.1f} s "
        f"({total / train_seconds:.0f} env steps/s over {runs} run(s)), "
        f"compile {compile_seconds:.1f} s; final coverage "
        f"{[round(c, 3) for c in records[-1]['coverage']]}"
    )
    return records
