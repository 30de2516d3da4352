"""`pcljax` command line: `train`, `sweep`, `eval`, `plot` and `config show/list`.

Every refusal is one line on stderr and exit status 2, with nothing written. A run
stopped by Ctrl-C exits 130 after its checkpoint; a diverged run, and any command that
meets a file-system fault (full disk, read-only, permission, name too long), exits 1
with one line naming the path and the OS error.
"""

from __future__ import annotations

import contextlib
import functools
import inspect
import json
import sys
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console

if TYPE_CHECKING:
    from pcljax.config import TrainConfig

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Goal-conditioned RL with probabilistic curriculum learning, in JAX.")
config_app = typer.Typer(no_args_is_help=True, help="Inspect configs.")
app.add_typer(config_app, name="config")


def fail(message: str, code: int = 2) -> None:
    """Print a one-line error and exit (2: refused input)."""
    typer.echo(f"pcljax: error: {message}", err=True)
    raise typer.Exit(code)


@app.callback()
def _root() -> None:
    """Goal-conditioned RL with probabilistic curriculum learning, in JAX."""


#: the options that describe a config, declared once: `train`, `sweep` and `config show`
#: take them (`with_config_options`), each as a keyword of `resolve_options`
CONFIG_OPTIONS = {
    "env": Annotated[str | None, typer.Option(help="Environment name (default dc_motor).")],
    "curriculum": Annotated[str | None, typer.Option(help="uniform, box, pcl, mega or vds.")],
    "agent": Annotated[str | None, typer.Option(
        help="sac or td3 (its settings: the config section of that name).")],
    "steps": Annotated[int | None, typer.Option(help="Env steps per run.")],
    "seeds": Annotated[int | None, typer.Option(
        help="Seeds seed..seed+K-1: for each combination of --vary (train), for each "
             "trial (sweep).")],
    "seed": Annotated[int | None, typer.Option(help="First seed.")],
    "num_envs": Annotated[int | None, typer.Option(help="Parallel envs per run.")],
    "config": Annotated[Path | None, typer.Option(
        help="TOML or JSON config file, or the name of a packaged one (pcljax config list).")],
    "strategy": Annotated[str | None, typer.Option(
        help="PCL selection strategy: uniform, weighted or multiweighted.")],
    "adaptive_quantiles": Annotated[bool | None, typer.Option(
        "--adaptive-quantiles/--static-quantiles", help="PCL adaptive quantiles.")],
    "overrides": Annotated[list[str] | None, typer.Option(
        "--set", help="Override any config field: --set sac.learning_rate=1e-3 (repeatable).")],
    "vary": Annotated[list[str] | None, typer.Option(
        help="Vary a traced hyperparameter across runs, all in one compiled program: "
             "--vary sac.learning_rate=1e-3,3e-4 (repeatable; runs = seeds x combinations).")],
}


def split_cpu(count: int | None, runs: int, config: TrainConfig) -> None:
    """`execution.use_cpu_devices` before anything starts JAX; refuses a bad count (exit 2)."""
    from pcljax.execution import use_cpu_devices

    try:
        use_cpu_devices(count, runs, config)
    except ValueError as error:
        fail(f"--cpu-devices: {error}")


def option_flag(name: str) -> str:
    """The command-line spelling of a config option ("overrides" -> "--set")."""
    return "--set" if name == "overrides" else "--" + name.replace("_", "-")


def with_config_options(vary: bool = True) -> Callable[[Callable], Callable]:
    """Give a command the `CONFIG_OPTIONS` (less --vary unless `vary`); it receives their
    values as one dict, `options`."""
    names = [name for name in CONFIG_OPTIONS if vary or name != "vary"]

    def decorate(command: Callable) -> Callable:
        own = inspect.signature(command, eval_str=True)
        params = [p for p in own.parameters.values() if p.name != "options"]
        added = [inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=None,
                                   annotation=CONFIG_OPTIONS[name]) for name in names]

        @functools.wraps(command)
        def with_options(**values):
            return command(options={name: values.pop(name) for name in names}, **values)

        # keyword-only, so the config options can come first in --help
        params = [*added, *(p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in params)]
        with_options.__signature__ = own.replace(parameters=params)
        with_options.__annotations__ = {p.name: p.annotation for p in params}
        return with_options

    return decorate


def resolve_options(options: dict):
    """The config that `CONFIG_OPTIONS` values describe; refuses bad input (exit 2)."""
    from pcljax.config import ConfigError
    from pcljax.config_files import resolve

    options = dict(options)
    config, vary = options.pop("config"), options.pop("vary", None)
    strategy, adaptive_quantiles = options.pop("strategy"), options.pop("adaptive_quantiles")
    overrides = list(options.pop("overrides") or [])
    varied = set()
    for item in vary or []:
        name, _, values = item.partition("=")
        name = name.strip()
        try:
            numbers = [float(v) for v in values.split(",")]
        except ValueError:
            fail(f"--vary {item!r}: expected NAME=V1,V2,... with numbers")
        if name in varied:
            fail(f"--vary {name} is given twice: list all its values in one --vary")
        varied.add(name)
        overrides.append(f"vary.{name}={json.dumps(numbers)}")
    if strategy is not None:
        overrides.insert(0, f"pcl.strategy={strategy}")
    if adaptive_quantiles is not None:
        overrides.insert(0, f"pcl.adaptive_quantiles={str(adaptive_quantiles).lower()}")
    try:
        return resolve(config, overrides, **options)
    except ConfigError as error:
        fail(str(error))


def tensorboard_choice(tensorboard: bool | None) -> bool | None:
    """--tensorboard as given; refuses it when tensorboardX is missing."""
    from pcljax.runner import tensorboard_available

    if tensorboard and not tensorboard_available():
        fail("--tensorboard needs tensorboardX: pip install 'pcljax[tensorboard]'")
    return tensorboard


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
    from pcljax import runner

    try:
        yield
    except runner.DivergedError as error:
        fail(str(error), code=1)
    except KeyboardInterrupt:
        fail(f"interrupted; the newest checkpoint in {out} stays valid", code=130)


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
    from pcljax.config import ConfigError

    tensorboard = tensorboard_choice(tensorboard)
    if resume is not None:
        given = [option_flag(name) for name, value in {**options, "out": out}.items()
                 if value is not None and value != []] + (["--overwrite"] if overwrite else [])
        if given:
            fail(f"--resume continues the run with its own config; drop {given[0]}")
        try:
            cfg = io.open_run(resume)
            split_cpu(cpu_devices, cfg.runs, cfg)
            with stops_reported(resume):
                records = runner.resume(resume, progress=progress, tensorboard=tensorboard)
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
        with stops_reported(out):
            records = runner.run(cfg, out, overwrite=overwrite, progress=progress,
                                 trainer=trainer, tensorboard=tensorboard)
    if not runner.finished(cfg, records):
        raise typer.Exit(130)


@app.command()
@faults_reported()
@with_config_options(vary=False)
def sweep(
    options: dict,
    study: Annotated[str, typer.Option(help="Study name in the storage.")] = "pcljax",
    storage: Annotated[str, typer.Option(
        help="Optuna storage: an RDB URL (sqlite:///sweep.db, postgresql://...) or "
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
    sampler_seed: Annotated[int | None, typer.Option(help="Seed of the TPE sampler.")] = None,
) -> None:
    """Tune hyperparameters with Optuna's TPE over the paper's bounds table; the
    objective is final coverage. Other values come from the config and options."""
    import optuna

    from pcljax import sweep as tuning
    from pcljax.config import ConfigError
    from pcljax.runner import stop_requests

    optuna.logging.set_verbosity(optuna.logging.WARNING)  # our own lines say what happens

    base = resolve_options(options)
    console = Console(stderr=True)
    try:
        tuning.check_base(base, trials, batch, space)
        from pcljax.trainer import make_train
        make_train(base)  # refuses an unknown env/curriculum before the study is made
        opened = tuning.open_study(study, storage, base, space, prune, sampler_seed)
    except (ConfigError, ValueError) as error:
        fail(str(error))
    console.print(f"study {study!r} in {storage}: "
                  f"{tuning.finished_trials(opened)} of {trials} trials finished")
    with stop_requests(console, "stopping after this chunk (unfinished trials are queued "
                       "again)") as stop:
        try:
            tuning.sweep(base, opened, trials, batch, space, console.print, stop)
        except KeyboardInterrupt:
            fail(f"interrupted; running trials are queued again in {storage}", code=130)
    finished = tuning.finished_trials(opened)
    if finished < trials and not stop.is_set():
        console.print(f"{trials - finished} trial(s) are running in other processes (or "
                      f"were left by one that died under {tuning.STALE_SECONDS:.0f} s ago)")
    if any(t.state == optuna.trial.TrialState.COMPLETE for t in opened.trials):
        best = opened.best_trial
        console.print(f"best: trial {best.number}, final coverage {best.value:.3f}")
        typer.echo(" ".join(f"--set '{item}'" for item in tuning.best_overrides(opened)))
    if stop.is_set():
        console.print(f"stopped; continue with the same command (--study {study} "
                      f"--storage {storage})")
        raise typer.Exit(130)


def parse_goals(items: list[str]) -> list[list[float]]:
    """--goals values ("x" or "x,y") as lists of floats, all of one dimension."""
    try:
        goals = [[float(x) for x in item.split(",")] for item in items]
    except ValueError:
        fail(f"--goals {items}: expected numbers, one goal per --goals (x or x,y)")
    if len({len(goal) for goal in goals}) > 1:
        fail(f"--goals {items}: every goal must have the same number of coordinates")
    return goals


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
    from pcljax.config import ConfigError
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
                               "coverage": per_goal.mean(axis=1).tolist()}))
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
    """Draw coverage curves (runs overlaid) and each run's chosen goals, PNG and PDF."""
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
    figures = [folder / "coverage", *([folder / "coverage-iqm"] if intervals else []), *stems]
    io.check_writable([path for stem in figures for path in plots.figure_paths(stem)])
    with warnings.catch_warnings():  # a torn last line was reported above
        warnings.simplefilter("ignore", io.TornMetricsWarning)
        written = plots.plot_coverage(runs, folder)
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
    from pcljax.config import ConfigError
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
