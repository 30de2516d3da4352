"""`pcljax` command line: `train`, `sweep`, `eval`, `plot` and `config show/list`.

Every refusal is one line on stderr and exit status 2, with nothing written. A run
stopped by Ctrl-C exits 130 after its checkpoint; a diverged run, and any command that
meets a file-system fault (full disk, read-only, permission, name too long), exits 1
with one line naming the path and the OS error.
"""

from __future__ import annotations

import contextlib
import json
import sys
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from typer._click.exceptions import NoArgsIsHelpError, UsageError  # typer 0.29's own click

from pcljax.cli_options import (
    fail,
    option_flag,
    parse_goals,
    resolve_options,
    split_cpu,
    tensorboard_choice,
    wandb_choice,
    with_config_options,
)


@contextlib.contextmanager
def usage_in_one_line() -> Iterator[None]:
    """A usage error (unknown option or command, missing or malformed value) as one
    line and exit 2, as every other refusal; no arguments still print the help."""
    try:
        yield
    except NoArgsIsHelpError:
        raise
    except UsageError as error:
        where = error.ctx.command_path if error.ctx is not None else "pcljax"
        fail(f"{error.format_message().rstrip('.')}; see {where} --help")


class OneLineUsageErrors(typer.core.TyperGroup):
    """The command groups, their own and their commands' usage errors in one line."""

    def make_context(self, *args, **kwargs) -> typer.Context:
        with usage_in_one_line():
            return super().make_context(*args, **kwargs)

    def invoke(self, ctx: typer.Context):
        with usage_in_one_line():
            return super().invoke(ctx)


app = typer.Typer(add_completion=False, no_args_is_help=True, cls=OneLineUsageErrors,
                  help="Goal-conditioned RL with probabilistic curriculum learning, in JAX.")
config_app = typer.Typer(no_args_is_help=True, cls=OneLineUsageErrors,
                         help="Inspect configs.")
app.add_typer(config_app, name="config")


@app.callback()
def _root() -> None:
    """Goal-conditioned RL with probabilistic curriculum learning, in JAX."""


@contextlib.contextmanager
def faults_reported() -> Iterator[None]:
    """A file-system fault exits 1 with one line: the path and the OS error (usable as
    a decorator of a command)."""
    from pcljax import io

    try:
        yield
    except OSError as error:
        fail(io.fault_message(error), code=1)


@contextlib.contextmanager
def stops_reported(out: Path) -> Iterator[None]:
    """A diverged run exits 1, an interrupted one 130, each with its one line."""
    from pcljax import checkpoints, runner

    try:
        yield
    except runner.DivergedError as error:
        fail(str(error), code=1)
    except KeyboardInterrupt:
        steps = checkpoints.checkpoint_steps(out)
        fail(f"interrupted; checkpoint {steps[0]} in {out} stays valid" if steps else
             f"interrupted before the first checkpoint: nothing to resume in {out}",
             code=130)


@contextlib.contextmanager
def torn_metrics_reported() -> Iterator[None]:
    """Each metrics log read meanwhile that ends in a line cut short: one warning line
    (the readers leave that line out)."""
    from pcljax import io

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", io.TornMetricsWarning)
        yield
    for message in dict.fromkeys(str(w.message) for w in caught
                                 if issubclass(w.category, io.TornMetricsWarning)):
        typer.echo(f"pcljax: warning: {message}", err=True)


@app.command()
@faults_reported()
@with_config_options()
def train(
    options: dict,
    out: Annotated[Path | None, typer.Option(
        help="Run folder (default runs/<env>-<curriculum>-<time>).")] = None,
    resume: Annotated[Path | None, typer.Option(
        help="Continue the stopped run in this folder from its newest checkpoint (takes "
             "no config options).")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace a non-empty run folder.")] = False,
    progress: Annotated[bool, typer.Option(help="Show the progress bar.")] = True,
    tensorboard: Annotated[bool | None, typer.Option(
        "--tensorboard/--no-tensorboard",
        help="TensorBoard events in RUN/tensorboard (default: if tensorboardX is installed).")
    ] = None,
    wandb: Annotated[str | None, typer.Option(
        metavar="PROJECT", help="Also log to this Weights & Biases project (the wandb "
        "extra; WANDB_MODE=offline keeps it in RUN/wandb).")] = None,
    cpu_devices: Annotated[int | None, typer.Option(
        help="JAX devices the CPU is split into, the runs sharded over them (default: "
             "the most, up to the cores, that divide the runs; one where the agent's "
             "updates are large; a count XLA_FLAGS or JAX_NUM_CPU_DEVICES sets is kept; "
             "pcljax.execution.cpu_devices). No effect on a GPU.")] = None,
) -> None:
    """Train K runs of an agent (SAC by default) with a goal curriculum; write config,
    metrics, checkpoints and the coverage plot."""
    import time

    from pcljax import io, runner
    from pcljax.config_fields import ConfigError
    from pcljax.sizes import TooLargeError

    tensorboard = tensorboard_choice(tensorboard)
    wandb = wandb_choice(wandb)
    if resume is not None:
        given = [option_flag(name) for name, value in {**options, "out": out}.items()
                 if value is not None and value != []] + (["--overwrite"] if overwrite else [])
        if given:
            fail(f"--resume continues the run with its own config; drop {given[0]}")
        try:
            cfg = io.open_run(resume)
            split_cpu(cpu_devices, cfg.runs, cfg)
            with stops_reported(resume):
                records = runner.resume(resume, progress=progress, tensorboard=tensorboard,
                                        wandb=wandb)
        except (io.RunDirError, ConfigError, ValueError) as error:
            fail(str(error))
    else:
        cfg = resolve_options(options)
        split_cpu(cpu_devices, cfg.runs, cfg)
        try:
            if out is None:
                out = Path("runs") / f"{cfg.env.replace('/', '-')}-{cfg.curriculum}-" \
                    f"{time.strftime('%Y%m%d-%H%M%S')}"
            io.prepare_run_dir(out, overwrite)
            from pcljax.trainer import make_train
            trainer = make_train(cfg)  # refuses an unknown env/curriculum before writing
        except (ConfigError, io.RunDirError, ValueError) as error:
            fail(str(error))
        try:
            with stops_reported(out):
                records = runner.run(cfg, out, overwrite=overwrite, progress=progress,
                                     trainer=trainer, tensorboard=tensorboard, wandb=wandb)
        except (io.RunDirError, TooLargeError) as error:
            fail(str(error))
    if not runner.finished(cfg, records):
        raise typer.Exit(130)


@app.command()
@faults_reported()
@with_config_options(vary=False)
def sweep(
    options: dict,
    study: Annotated[str, typer.Option(help="Study name in the storage.")] = "pcljax",
    storage: Annotated[str, typer.Option(
        help="Optuna storage: an RDB URL (sqlite:///sweep.db, postgresql+psycopg://...) or "
             "journal:PATH. Processes sharing it work on one study.")
    ] = "sqlite:///pcljax-sweep.db",
    trials: Annotated[int, typer.Option(
        help="Finished (complete or pruned) trials the study should reach; run the same "
             "command again to continue a stopped sweep.")] = 20,
    batch: Annotated[int, typer.Option(
        help="Trials asked at a time; those that share their shapes train as one "
             "vmapped batch.")] = 4,
    space: Annotated[str, typer.Option(
        help="paper: the paper's bounds table; traced: only its traced values (every "
             "trial of a batch shares one compiled program).")] = "paper",
    prune: Annotated[bool, typer.Option(
        help="Stop trials below the median coverage of finished ones.")] = True,
    sampler_seed: Annotated[int | None, typer.Option(
        min=0, help="Seed of the TPE sampler (each trial draws from it and its number).")
    ] = None,
    stale_after: Annotated[float, typer.Option(
        help="Seconds without a heartbeat after which a running trial counts as "
             "abandoned (its worker died) and is queued again; heartbeats come every "
             "tenth of it.")] = 300.0,
) -> None:
    """Tune hyperparameters with Optuna's TPE over the paper's bounds table; the
    objective is final coverage. Other values come from the config and options."""
    import optuna

    from pcljax import studies
    from pcljax import sweep as tuning
    from pcljax.config_fields import ConfigError
    from pcljax.stops import stop_requests

    optuna.logging.set_verbosity(optuna.logging.WARNING)  # our own lines say what happens

    base = resolve_options(options)
    console = Console(stderr=True)
    try:
        tuning.check_base(base, trials, batch, space, stale_after)
        from pcljax.trainer import make_train
        make_train(base)  # refuses an unknown env/curriculum before the study is made
        opened = studies.open_study(study, storage, base, space, prune, sampler_seed)
    except (ConfigError, ValueError) as error:
        fail(str(error))
    console.print(f"study {study!r} in {studies.shown(storage)}: "
                  f"{studies.finished_trials(opened)} of {trials} trials finished")
    with stop_requests(console, "stopping after this chunk (unfinished trials are queued "
                       "again)") as stop:
        try:
            tuning.sweep(base, opened, trials, batch, space, console.print, stop, stale_after)
        except KeyboardInterrupt:
            fail(f"interrupted; running trials are queued again in {studies.shown(storage)}",
                 code=130)
    if any(t.state == optuna.trial.TrialState.COMPLETE for t in opened.trials):
        best = opened.best_trial
        console.print(f"best: trial {best.number}, final coverage {best.value:.3f}")
        typer.echo(" ".join(f"--set '{item}'" for item in tuning.best_overrides(opened)))
    if stop.is_set():
        console.print(f"stopped; continue with the same command (--study {study} "
                      f"--storage {studies.shown(storage)})")
        raise typer.Exit(130)


@app.command(name="eval")
@faults_reported()
def evaluate(
    run: Annotated[Path, typer.Argument(help="Run folder with a checkpoint.")],
    goals: Annotated[list[str] | None, typer.Option(
        help="A goal to evaluate, 'x' or 'x,y' (repeatable; default: the env's "
             "evaluation goals).")] = None,
    attempts: Annotated[int | None, typer.Option(
        help="Attempts per goal (default: the env's, 4).")] = None,
    seed: Annotated[int, typer.Option(help="Seed of the evaluation episodes.")] = 0,
    trajectories: Annotated[Path | None, typer.Option(
        "--trajectories", "--video",
        help="Also draw the episodes' paths (over the maze walls) into this PNG/PDF stem, "
             "e.g. RUN/trajectories.")] = None,
    run_index: Annotated[int, typer.Option("--run", help="Which run's paths to draw.")] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="Print the report as JSON.")] = False,
) -> None:
    """Load the newest checkpoint and report coverage per goal for every run."""
    import numpy as np

    from pcljax import io, plots, runner
    from pcljax.config_fields import ConfigError
    from pcljax.config_files import check_number

    try:
        check_number(seed, "--seed")
        check_number(attempts, "--attempts")
    except ConfigError as error:
        fail(str(error))
    if trajectories is not None:
        if not trajectories.parent.is_dir():
            fail(f"--trajectories {trajectories}: folder {trajectories.parent} does not exist")
        for path in plots.figure_paths(trajectories):
            if path.exists():
                fail(f"{path} exists: choose another --trajectories stem")
        io.check_writable(plots.figure_paths(trajectories))  # before the work
    try:
        config = io.open_run(run)
        if not 0 <= run_index < config.runs:
            fail(f"--run {run_index}: the folder has runs 0..{config.runs - 1}")
        report = runner.evaluate_checkpoint(
            run, None if not goals else parse_goals(goals), attempts, seed,
            record=trajectories is not None)
    except (io.RunDirError, ValueError) as error:
        fail(str(error))
    for why in report["skipped"]:
        typer.echo(f"pcljax: warning: skipped {why}", err=True)
    per_goal = report["success"].mean(axis=2)  # [K, N]
    if as_json:
        typer.echo(json.dumps({"step": report["step"], "attempts": report["attempts"],
                               "goals": report["goals"].tolist(),
                               "coverage_per_goal": per_goal.tolist(),
                               "coverage": per_goal.mean(axis=1).tolist(),
                               "tolerance": report["tolerance"],
                               "closest": io.to_jsonable(report["closest"])}))
    else:
        runs = per_goal.shape[0]
        typer.echo(f"{run}: checkpoint at env step {report['step']}, "
                   f"{report['attempts']} attempt(s) per goal")
        typer.echo("goal".ljust(18) + "".join(f"run {k}".rjust(8) for k in range(runs)))
        for n, goal in enumerate(report["goals"]):
            name = ", ".join(f"{x:.3g}" for x in goal)
            typer.echo(name.ljust(18) + "".join(f"{v:8.2f}" for v in per_goal[:, n]))
        typer.echo("coverage".ljust(18) + "".join(f"{v:8.3f}" for v in per_goal.mean(axis=1)))
    if trajectories is not None:
        import envs

        env = envs.make(config.env, **config.env_options)
        success = report["success"][run_index].reshape(-1)
        written = plots.plot_trajectories(
            env, np.repeat(report["goals"], report["attempts"], axis=0),
            report["paths"][run_index], success, trajectories,
            title=f"{run.name} run {run_index}, env step {report['step']}: "
                  f"{int(success.sum())} of {success.size} succeeded")
        for path in written:
            typer.echo(str(path), err=True)


@app.command()
@faults_reported()
def plot(
    runs: Annotated[list[Path], typer.Argument(help="Run folders to draw (overlaid).")],
    out: Annotated[Path | None, typer.Option(help="Folder for the figures (default: the "
                                             "first run folder).")] = None,
    intervals: Annotated[bool, typer.Option(
        "--intervals", help="Also draw IQM coverage over each folder's seeds with 95% "
        "bootstrap bands (coverage-iqm; needs 2+ seeds and the stats extra).")] = False,
) -> None:
    """Draw coverage curves (and held-out success where recorded; runs overlaid) and each
    run's chosen goals, PNG and PDF."""
    from pcljax import io, plots

    for run in runs:
        try:
            io.open_run(run, checkpoints=False)
            with torn_metrics_reported():
                records = io.read_metrics(run)
        except io.RunDirError as error:
            fail(str(error))
        if not records:
            fail(f"{run} has no evaluations yet: nothing to draw")
    if out is not None and out.exists() and not out.is_dir():
        fail(f"--out {out} exists and is not a folder")
    folder = out or runs[0]
    # with --out, every run's goal figure goes there, named after the run
    stems = [run / "goals" if out is None else out / f"{index}-{run.name}-goals"
             for index, run in enumerate(runs)]
    folder.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():  # a torn last line was reported above
        warnings.simplefilter("ignore", io.TornMetricsWarning)
        curves = plots.curve_figures(runs)
    figures = [*(folder / plots.CURVES[metric][0] for metric in curves),
               *([folder / "coverage-iqm"] if intervals else []), *stems]
    io.check_writable([path for stem in figures for path in plots.figure_paths(stem)])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", io.TornMetricsWarning)
        written = [path for metric in curves
                   for path in plots.plot_coverage(runs, folder, metric=metric)]
        if intervals:
            try:
                written += plots.plot_coverage_intervals(runs, folder)
            except (ImportError, ValueError) as error:
                fail(str(error))
        for run, stem in zip(runs, stems, strict=True):
            written += plots.plot_goals(run, stem)
    for path in written:
        typer.echo(str(path))


@config_app.command("show")
@with_config_options()
def config_show(
    options: dict,
    as_json: Annotated[bool, typer.Option("--json", help="JSON instead of TOML.")] = False,
) -> None:
    """Print the resolved config (defaults filled in) that `pcljax train` with the same
    options would run."""
    from pcljax.config_files import to_dict, to_toml

    cfg = resolve_options(options)
    from pcljax import io
    from pcljax.config_fields import ConfigError
    from pcljax.trainer import make_train

    try:
        make_train(cfg)  # what only the env and the program can check (as `train` does)
    except (ConfigError, io.RunDirError, ValueError) as error:
        fail(str(error))
    typer.echo(json.dumps(to_dict(cfg), indent=2) if as_json else to_toml(cfg), nl=False)


@config_app.command("list")
def config_list() -> None:
    """The packaged configs of the paper's experiments (for --config NAME)."""
    from pcljax.config_files import CONFIG_DIR, packaged_configs

    for name in packaged_configs():
        title = (CONFIG_DIR / f"{name}.toml").read_text().splitlines()[0].lstrip("# ")
        typer.echo(f"{name:40s} {title}")


def main() -> None:
    """Console-script entry point."""
    sys.exit(app())
