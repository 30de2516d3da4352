"""The host loop: compile the training program once, drive it chunk by chunk, and
between chunks only log, show progress, check for divergence and checkpoint.

`run` starts a run folder, `resume` continues one from its newest checkpoint that
restores; each holds the folder (`io.owned`) and first checks that the batch fits the
devices' memory (`sizes`). During the first compile a Ctrl-C (or SIGTERM) ends the
process at once (nothing is trained yet); after it, the first one stops after the
chunk in progress with a checkpoint of it, a second one stops at once, and the newest
checkpoint on disk stays valid. A disk fault (`OSError`) stops the run with the newest
checkpoint intact.
"""

from __future__ import annotations

import threading
import time
import warnings
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeRemainingColumn,
)

from pcljax import checkpoints, io, sizes
from pcljax import replay as rb
from pcljax.agent import agent_config
from pcljax.config import TrainConfig
from pcljax.loop import Callback, ChunkResult, Program, drive
from pcljax.runs import run_keys, run_table, shard_runs, stack_hyperparameters
from pcljax.stops import stop_requests, stops_at_once
from pcljax.summary import divergence, metrics_record, scalars
from pcljax.trainer import Trainer, make_train


class DivergedError(RuntimeError):
    """A loss or a network became non-finite; the last good state was checkpointed."""


class TensorBoard:
    """Scalars of each record as TensorBoard events in `<run>/tensorboard`
    (needs the `tensorboard` extra: tensorboardX)."""

    def __init__(self, out: Path, start_step: int):
        from tensorboardX import SummaryWriter

        # purge_step drops events a killed run wrote after its checkpoint
        self.writer = SummaryWriter(str(out / "tensorboard"),
                                    purge_step=start_step + 1 if start_step else None)

    def log(self, record: dict) -> None:
        for tag, value in scalars(record).items():
            self.writer.add_scalar(tag, value, record["step"])
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()


def tensorboard_available() -> bool:
    """Whether the `tensorboard` extra (tensorboardX) is installed."""
    try:
        import tensorboardX  # noqa: F401
    except ImportError:
        return False
    return True


def run(config: TrainConfig, out: str | Path, overwrite: bool = False,
        console: Console | None = None, progress: bool = True,
        trainer: Trainer | None = None, tensorboard: bool | None = None,
        wandb: str | None = None) -> list[dict]:
    """Train `config.runs` runs (seeds x variants) into a new run folder `out`; return
    the metric records. A stop request ends it early with a checkpoint (see `resume`).

    `trainer`: an already built `make_train(config)`, to avoid building it twice.
    `tensorboard`: write TensorBoard events (None: when tensorboardX is installed).
    `wandb`: log to this Weights & Biases project too (`pcljax.wandb_log`).
    Raises `DivergedError` when a loss or network turns non-finite, RunDirError when
    another process holds `out`, `sizes.TooLargeError` (before the folder is written)
    when the batch cannot fit the devices' memory."""
    out = io.prepare_run_dir(out, overwrite)
    trainer = trainer or make_train(config)
    sizes.check_training(trainer)
    with io.owned(out):
        io.check_replaceable(out, overwrite)  # again, now that no other process writes it
        io.create_run_dir(out, config, overwrite, run_table(config))
        return _drive(config, out, trainer, None, console, progress, tensorboard, wandb)


def resume(out: str | Path, console: Console | None = None, progress: bool = True,
           tensorboard: bool | None = None, wandb: str | None = None) -> list[dict]:
    """Continue the run in folder `out` from its newest checkpoint that restores to the
    end; return all its metric records. Records written after that checkpoint (by a
    killed run) are recomputed, so the result equals an uninterrupted run of the same
    seeds on the same number of devices.

    It starts from the newest checkpoint at or before the last whole record (a power
    cut may keep a checkpoint and lose the record before it). Before it starts (each
    said in one line): a last metrics line cut short is cut off, partial checkpoint
    folders of a killed write are removed, newer checkpoints that do not restore are set
    aside as `<step>.corrupt`, those past the last record as `<step>.unlogged` (the
    resume writes them again), and records that no kept checkpoint can recompute are named. Raises
    RunDirError while another process holds `out`."""
    out = Path(out)
    config = io.open_run(out)
    with io.owned(out):
        return _resume(config, out, console or Console(stderr=True), progress, tensorboard,
                       wandb)


def _resume(config: TrainConfig, out: Path, console: Console, progress: bool,
            tensorboard: bool | None, wandb: str | None) -> list[dict]:
    """`resume` of the folder this process holds."""
    if checkpoints.latest_checkpoint(out) is None:
        raise io.RunDirError(f"{out} has no checkpoint to resume from (it stopped before "
                             "its first; start it again with --out and --overwrite)")
    trainer = make_train(config)
    sizes.check_training(trainer)
    with warnings.catch_warnings():  # a torn last line is cut off and said below
        warnings.simplefilter("ignore", io.TornMetricsWarning)
        logged = io.read_metrics(out)  # refuses a malformed log before anything is changed
    last = logged[-1]["step"] if logged else 0
    state, step, skipped = restore(trainer, out, at_most=last)
    if step >= config.steps:
        raise io.RunDirError(f"the run in {out} is complete ({step} of {config.steps} steps)")
    repaired = io.repair_metrics(out)
    if repaired:
        console.print(repaired, markup=False, soft_wrap=True)
    for name in checkpoints.remove_partial_checkpoints(out):
        console.print(f"removed {out / io.CHECKPOINT_DIR / name}, a checkpoint whose write "
                      "was cut short", markup=False, soft_wrap=True)
    for skipped_step, why in skipped:
        kept = checkpoints.set_aside(out, skipped_step)
        console.print(f"skipped {why}; kept as {kept}, resuming from checkpoint {step}",
                      markup=False, soft_wrap=True)
    for unlogged in checkpoints.checkpoint_steps(out):
        if unlogged > max(step, last):
            kept = checkpoints.set_aside(out, unlogged, "unlogged")
            console.print(f"checkpoint {unlogged} is past the end of {io.METRICS_FILE} "
                          f"(step {last}); kept as {kept}, resuming from checkpoint {step}",
                          markup=False, soft_wrap=True)
    ends = np.cumsum(trainer.chunk_sizes()) * config.num_envs
    lost = [int(end) for end in ends if last < end <= step]
    if lost:
        console.print(f"the records of env steps {', '.join(map(str, lost))} are missing "
                      f"from {out / io.METRICS_FILE} and cannot be recomputed (no "
                      f"checkpoint at or before step {last} is kept)",
                      markup=False, soft_wrap=True)
    return _drive(config, out, trainer, (state, step), console, progress, tensorboard,
                  wandb)


def restore(trainer: Trainer, out: Path, at_most: int | None = None
            ) -> tuple[Any, int, list[tuple[int, str]]]:
    """(state, env step, skipped) of run folder `out`'s newest checkpoint that restores
    (`checkpoints.load_newest_checkpoint`, at env step `at_most` or before where there is one),
    in the structure `trainer.init` gives its config (host arrays, not yet sharded)."""
    config = trainer.config
    template = jax.eval_shape(trainer.init, run_keys(config), stack_hyperparameters(config))
    return checkpoints.load_newest_checkpoint(out, template, at_most)


def _remaining_chunks(trainer: Trainer, step: int) -> list[int]:
    """Chunk sizes (loop iterations) after env step `step`, a chunk boundary."""
    chunks, done = trainer.chunk_sizes(), step // trainer.config.num_envs
    ends = np.cumsum([0, *chunks])
    if done not in ends:
        raise io.RunDirError(f"checkpoint step {step} is not at an evaluation boundary")
    return chunks[int(np.searchsorted(ends, done)):]


def _drive(config: TrainConfig, out: Path, trainer: Trainer,
           restored: tuple[Any, int] | None, console: Console | None, progress: bool,
           tensorboard: bool | None, wandb: str | None) -> list[dict]:
    """Train from scratch, or from a `restored` (state, env step)."""
    console = console or Console(stderr=True)
    with stop_requests(console) as stop:
        return _train_chunks(config, out, trainer, restored, console, progress,
                             tensorboard, wandb, stop)


class FolderLog:
    """The callbacks of a run folder's loop (`loop.drive`), in order: refuse a diverged
    chunk, write its record to the metrics file and to the trackers (TensorBoard, W&B:
    those on, each with `log(record)`), show it (progress bar and console) and
    checkpoint when one is due. Chunks donate their input state, so a run stopped by a
    fault goes back to its newest checkpoint, whose later records a resume recomputes."""

    def __init__(self, config: TrainConfig, out: Path, records: list[dict], stale: int,
                 saved_step: int | None, trackers: list, bar: Progress,
                 task: TaskID, stop: threading.Event):
        self.config, self.out, self.records, self.stop = config, out, records, stop
        self.stale, self.saved_step = stale, saved_step
        self.resume_step = saved_step
        self.trackers, self.bar, self.task = trackers, bar, task
        self.train_seconds = 0.0

    def callbacks(self) -> list[Callback]:
        track = [self.track] if self.trackers else []
        return [self.refuse_divergence, self.write_record, *track, self.show, self.checkpoint]

    def intact(self) -> str:
        """What a stopped run leaves to resume from."""
        if self.saved_step is None:
            return "no checkpoint was written yet"
        return (f"checkpoint {self.saved_step} is intact; continue with: pcljax train "
                f"--resume {self.out}")

    def refuse_divergence(self, chunk: ChunkResult) -> None:
        diverged = divergence(chunk.summary)
        if diverged is None:
            return
        if self.saved_step is None:
            kept = "no checkpoint was written yet"
        else:
            kept = (f"checkpoint {self.saved_step} is intact, but --resume would diverge "
                    "at the same step (same config and seeds)")
        rate = agent_config(self.config).learning_rate
        raise DivergedError(f"non-finite {diverged}; stopped, {kept}: train again with a "
                            f"lower learning rate, e.g. --set {self.config.agent}."
                            f"learning_rate={rate / 10:g}")

    def write_record(self, chunk: ChunkResult) -> None:
        """Append the chunk's record; if the disk refuses it, stop (WriteError) at the
        newest checkpoint."""
        self.train_seconds += chunk.seconds
        record = metrics_record(chunk.summary, chunk.step, chunk.seconds,
                                chunk.iterations * self.config.num_envs * chunk.runs)
        try:
            if self.stale:  # a resumed run replaces the records past its checkpoint now
                io.keep_metrics_until(self.out, self.resume_step)
                self.stale = 0
            io.append_metrics(self.out, record)
        except OSError as error:
            raise io.WriteError(f"{io.fault_message(error)}; {self.intact()}") from None
        self.records.append(record)

    def track(self, chunk: ChunkResult) -> None:
        for tracker in self.trackers:
            tracker.log(self.records[-1])

    def show(self, chunk: ChunkResult) -> None:
        record = self.records[-1]
        coverage = " ".join(f"{c:.2f}" for c in record["coverage"])
        self.bar.update(self.task, completed=min(chunk.step, self.config.steps),
                        rate=f"{record['env_steps_per_s']:.0f}", coverage=coverage)
        heldout = ("  held-out " + " ".join(f"{c:.2f}" for c in record["heldout_success"])
                   if "heldout_success" in record else "")
        self.bar.console.print(
            f"step {chunk.step:>8}  coverage [{coverage}]{heldout}  train success "
            f"{np.mean(record['train_success_rate']):.2f}  "
            f"{record['env_steps_per_s']:.0f} env steps/s")

    def checkpoint(self, chunk: ChunkResult) -> None:
        every = self.config.checkpoint_every
        if (chunk.step // every > (self.saved_step or 0) // every or self.stop.is_set()
                or chunk.step >= self.config.steps):
            try:
                checkpoints.save_checkpoint(self.out, chunk.state, chunk.step)
            except OSError as error:
                raise io.WriteError(f"{io.fault_message(error)}; {self.intact()}") from None
            self.saved_step = chunk.step


def _train_chunks(config: TrainConfig, out: Path, trainer: Trainer,
                  restored: tuple[Any, int] | None, console: Console, progress: bool,
                  tensorboard: bool | None, wandb: str | None,
                  stop: threading.Event) -> list[dict]:
    runs = config.runs
    hp = shard_runs(stack_hyperparameters(config), runs)
    # a chunk reuses its input's buffers: one copy of the state (replay included) on the
    # device; a fault goes back to the newest checkpoint
    program = Program(trainer, donate=True)
    start = time.perf_counter()
    resume_step = None if restored is None else restored[1]
    if restored is None:
        with stops_at_once():
            state = program.init(shard_runs(run_keys(config), runs), hp)
        chunks, step, records, stale = trainer.chunk_sizes(), 0, [], 0
    else:
        state, step = shard_runs(restored[0], runs), resume_step
        chunks = _remaining_chunks(trainer, step)
        logged = io.read_metrics(out)
        records = [r for r in logged if r["step"] <= step]
        stale = len(logged) - len(records)
        console.print(f"resuming {out} at env step {step} of {config.steps}"
                      + (f" ({stale} later record(s) are recomputed)" if stale else ""))
    with stops_at_once():
        program.compile_all(state, hp, chunks)
    compile_seconds = time.perf_counter() - start
    replay_mb = rb.nbytes(state.runs.replay) / 2**20
    console.print(
        f"[bold]pcljax[/] {config.env} / {config.curriculum}: {runs} run(s) x "
        f"{config.steps} env steps on {len(jax.local_devices())} device(s), "
        f"replay {replay_mb:.1f} MiB, compiled in {compile_seconds:.1f} s -> {out}")
    if tensorboard is None:
        tensorboard = tensorboard_available()
    board = TensorBoard(out, step) if tensorboard else None
    tracker = None
    if wandb is not None:
        from pcljax.wandb_log import WandbLog

        # what a stopped process logged is left out (a resume recomputes it alike)
        logged = max((r["step"] for r in io.read_metrics(out)), default=None)
        tracker = WandbLog(wandb, out, config, logged)
    columns = [TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
               TextColumn("{task.fields[rate]} steps/s  coverage {task.fields[coverage]}"),
               TimeRemainingColumn()]
    start_step = step
    try:
        with Progress(*columns, console=console, disable=not progress) as bar:
            task = bar.add_task("train", total=config.steps, completed=step, rate="-",
                                coverage="-")
            folder = FolderLog(config, out, records, stale, resume_step,
                               [t for t in (board, tracker) if t is not None], bar, task, stop)
            state, _, step = drive(program, state, hp, chunks, step, folder.callbacks(), stop)
        if folder.saved_step != step:  # stopped before the first chunk of a new run
            checkpoints.save_checkpoint(out, state, step)
    except BaseException:
        if tracker is not None:
            tracker.finish([], failed=True)
        raise
    finally:
        if board is not None:
            board.close()
    from pcljax import plots

    figures = [*[figure for metric in plots.curve_figures([out])
                 for figure in plots.plot_coverage([out], out, metric=metric)],
               *plots.plot_goals(out, out / "goals")] if records else []
    if tracker is not None:
        tracker.finish(figures)
    total = (step - start_step) * runs
    train_seconds = folder.train_seconds
    rate = f"{total / train_seconds:.0f}" if train_seconds else "-"
    if step < config.steps:
        console.print(f"stopped at env step {step} of {config.steps}; continue with: "
                      f"pcljax train --resume {out}")
    final = [round(c, 3) for c in records[-1]["coverage"]] if records else []
    console.print(
        f"{'done' if step >= config.steps else 'so far'}: {total} env steps in "
        f"{train_seconds:.1f} s ({rate} env steps/s over {runs} run(s)), compile "
        f"{compile_seconds:.1f} s; final coverage {final}")
    return records


def finished(config: TrainConfig, records: list[dict]) -> bool:
    """Whether `records` reach the end of the run (False after a stop request)."""
    return bool(records) and records[-1]["step"] >= config.steps


def evaluate_checkpoint(out: str | Path, goals: np.ndarray | None = None,
                        attempts: int | None = None, seed: int = 0,
                        record: bool = False) -> dict:
    """Evaluate the newest checkpoint of run folder `out` with the evaluation policy of
    its config (`eval_policy`: deterministic by default) for every run: `goals` [N, G]
    (default: the env's evaluation goals), `attempts` each (default: the env's).
    Returns {"step", "goals" [N, G], "attempts", "success" [K, N, attempts], "closest"
    [K, N, attempts] (each episode's closest hold, `pcljax.evaluate`), "tolerance" (the
    success rule's), "skipped" (why each newer checkpoint did not restore)} and, with
    `record`, "paths"
    [K, T + 1, N * attempts, G] (achieved goals, goal-major like `eval_goal_set`)."""
    from pcljax.evaluate import eval_goal_set, rollout

    out = Path(out)
    config = io.open_run(out)
    trainer = make_train(config)
    env = trainer.env
    if goals is not None:
        goals = np.asarray(goals, np.float32)
        if goals.ndim != 2 or goals.shape[1] != env.goal_size:
            raise io.RunDirError(f"goals must have {env.goal_size} coordinate(s) each for "
                                 f"{config.env}")
        outside = ~np.all((goals >= env.goal_low) & (goals <= env.goal_high), axis=1)
        if outside.any():
            raise io.RunDirError(
                f"goal {goals[outside][0].tolist()} is outside the goal space "
                f"[{env.goal_low.tolist()}, {env.goal_high.tolist()}] of {config.env}")
    if attempts is not None and attempts < 1:
        raise io.RunDirError(f"attempts must be >= 1, got {attempts}")
    count = env.eval_attempts if attempts is None else attempts
    sizes.check_evaluation(env, config.runs, count * len(
        env.eval_goals() if goals is None else goals), record)
    state, step, skipped = restore(trainer, out)
    targets = eval_goal_set(env, goals, attempts)
    keys = jax.random.split(jax.random.key(seed), config.runs)

    def one(policy, key):
        return rollout(env, trainer.evaluation_policy, policy, jnp.asarray(targets), key,
                       record)

    policy = trainer.evaluated_policy(state.runs, len(targets))
    episodes = jax.device_get(jax.jit(jax.vmap(one))(policy, keys))
    count = env.eval_attempts if attempts is None else attempts
    report = {"step": step, "goals": targets[::count], "attempts": count,
              "success": np.asarray(episodes.success).reshape(config.runs, -1, count),
              "closest": np.asarray(episodes.closest).reshape(config.runs, -1, count),
              "tolerance": env.success_tolerance,
              "skipped": [why for _, why in skipped]}
    if record:
        report["paths"] = np.asarray(episodes.paths)
    return report
