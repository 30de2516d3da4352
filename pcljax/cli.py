"""`pcljax` command line: `pcljax train ...`.

Every refusal is one line on stderr and exit status 2, with nothing written.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Goal-conditioned RL with probabilistic curriculum learning, in JAX.")


def fail(message: str) -> None:
    typer.echo(f"pcljax: error: {message}", err=True)
    raise typer.Exit(2)


@app.callback()
def _root() -> None:
    """Goal-conditioned RL with probabilistic curriculum learning, in JAX."""


@app.command()
def train(
    env: Annotated[str | None, typer.Option(help="Environment name (default dc_motor).")] = None,
    curriculum: Annotated[str | None, typer.Option(help="uniform or pcl.")] = None,
    steps: Annotated[int | None, typer.Option(help="Env steps per run.")] = None,
    seeds: Annotated[int | None, typer.Option(
        help="Seeds seed..seed+K-1, for each combination of --vary.")] = None,
    seed: Annotated[int | None, typer.Option(help="First seed.")] = None,
    num_envs: Annotated[int | None, typer.Option(help="Parallel envs per run.")] = None,
    out: Annotated[Path | None, typer.Option(
        help="Run folder (default runs/<env>-<curriculum>-<time>).")] = None,
    config: Annotated[Path | None, typer.Option(help="TOML or JSON config file.")] = None,
    strategy: Annotated[str | None, typer.Option(
        help="PCL selection strategy: uniform, weighted or multiweighted.")] = None,
    adaptive_quantiles: Annotated[bool | None, typer.Option(
        "--adaptive-quantiles/--static-quantiles", help="PCL adaptive quantiles.")] = None,
    overrides: Annotated[list[str] | None, typer.Option(
        "--set", help="Override any config field: --set sac.learning_rate=1e-3 (repeatable).")
    ] = None,
    vary: Annotated[list[str] | None, typer.Option(
        help="Vary a traced hyperparameter across runs, all in one compiled program: "
             "--vary sac.learning_rate=1e-3,3e-4 (repeatable; runs = seeds x combinations)."
    )] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace a non-empty run folder.")] = False,
    progress: Annotated[bool, typer.Option(help="Show the progress bar.")] = True,
) -> None:
    """Train K runs of SAC with a goal curriculum; write config, metrics and checkpoint."""
    import time

    from pcljax import io
    from pcljax.config import ConfigError, resolve
    from pcljax.runner import run

    overrides = list(overrides or [])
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
        cfg = resolve(config, overrides, env=env, curriculum=curriculum, steps=steps,
                      seeds=seeds, seed=seed, num_envs=num_envs)
        if out is None:
            out = Path("runs") / f"{cfg.env.replace('/', '-')}-{cfg.curriculum}-" \
                f"{time.strftime('%Y%m%d-%H%M%S')}"
        io.prepare_run_dir(out, overwrite)
        from pcljax.trainer import make_train
        trainer = make_train(cfg)  # refuses an unknown env/curriculum before writing
    except (ConfigError, io.RunDirError, ValueError) as error:
        fail(str(error))
    run(cfg, out, overwrite=overwrite, progress=progress, trainer=trainer)


@app.command()
def plot(
    runs: Annotated[list[Path], typer.Argument(help="Run folders to draw (overlaid).")],
    out: Annotated[Path | None, typer.Option(help="Folder for the figures (default: the "
                                             "first run folder).")] = None,
) -> None:
    """Draw coverage curves (runs overlaid) and each run's chosen goals, PNG and PDF."""
    from pcljax import io, plots

    for run in runs:
        if not (run / io.METRICS_FILE).is_file():
            fail(f"{run} has no {io.METRICS_FILE}: not a run folder")
    out = out or runs[0]
    out.mkdir(parents=True, exist_ok=True)
    written = plots.plot_coverage(runs, out)
    for run in runs:
        written += plots.plot_goals(run, run)
    for path in written:
        typer.echo(str(path))


def main() -> None:
    """Console-script entry point."""
    sys.exit(app())
