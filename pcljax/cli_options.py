"""The command line's options: those that describe a config, declared once
(`CONFIG_OPTIONS`, given to a command by `with_config_options`) and resolved into one
(`resolve_options`), and the checks of the others; each refusal is one line and exit 2
(`fail`)."""

from __future__ import annotations

import functools
import inspect
import json
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

if TYPE_CHECKING:
    from pcljax.config import TrainConfig


def fail(message: str, code: int = 2) -> None:
    """Print a one-line error and exit (2: refused input)."""
    typer.echo(f"pcljax: error: {message}", err=True)
    raise typer.Exit(code)



#: the options that describe a config, declared once: `train`, `sweep` and `config show`
#: take them (`with_config_options`), each as a keyword of `resolve_options`
CONFIG_OPTIONS = {
    "env": Annotated[str | None, typer.Option(
        help="dc_motor (default), toy_maze (its layout: --set env_options.layout=...) or "
             "point_maze/MAZE, MAZE one of u, medium, large, u_diverse_g, "
             "medium_diverse_g, large_diverse_g, bidirectional, square21.")],
    "curriculum": Annotated[str | None, typer.Option(help="uniform, box, pcl, mega or vds.")],
    "agent": Annotated[str | None, typer.Option(
        help="sac or td3 (its settings: the config section of that name).")],
    "steps": Annotated[int | None, typer.Option(help="Env steps per run.")],
    "seeds": Annotated[int | None, typer.Option(
        help="Seeds seed..seed+K-1 for each combination of --vary.")],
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
#: --seeds of a command without --vary (sweep)
TRIAL_SEEDS = Annotated[int | None, typer.Option(
    help="Seeds seed..seed+K-1 for each trial (its objective: their mean final coverage).")]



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
    """Give a command the `CONFIG_OPTIONS` (less --vary unless `vary`, and then
    `TRIAL_SEEDS` as --seeds); it receives their values as one dict, `options`."""
    names = [name for name in CONFIG_OPTIONS if vary or name != "vary"]
    annotations = {**CONFIG_OPTIONS, **({} if vary else {"seeds": TRIAL_SEEDS})}

    def decorate(command: Callable) -> Callable:
        own = inspect.signature(command, eval_str=True)
        params = [p for p in own.parameters.values() if p.name != "options"]
        added = [inspect.Parameter(name, inspect.Parameter.KEYWORD_ONLY, default=None,
                                   annotation=annotations[name]) for name in names]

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
    from pcljax.config_fields import ConfigError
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



def wandb_choice(project: str | None) -> str | None:
    """--wandb as given; refuses it when wandb is missing, the project name empty or
    W&B cannot log in."""
    from pcljax.wandb_log import available, login_problem

    if project is None:
        return None
    if not project.strip():
        fail("--wandb needs a project name")
    if not available():
        fail("--wandb needs wandb: pip install 'pcljax[wandb]'")
    problem = login_problem()
    if problem is not None:
        fail(f"--wandb: {problem} (or set WANDB_MODE=offline)")
    return project



def tensorboard_choice(tensorboard: bool | None) -> bool | None:
    """--tensorboard as given; refuses it when tensorboardX is missing."""
    from pcljax.runner import tensorboard_available

    if tensorboard and not tensorboard_available():
        fail("--tensorboard needs tensorboardX: pip install 'pcljax[tensorboard]'")
    return tensorboard



def parse_goals(items: list[str]) -> list[list[float]]:
    """--goals values ("x" or "x,y") as lists of floats, all of one dimension."""
    try:
        goals = [[float(x) for x in item.split(",")] for item in items]
    except ValueError:
        fail(f"--goals {items}: expected numbers, one goal per --goals (x or x,y)")
    if len({len(goal) for goal in goals}) > 1:
        fail(f"--goals {items}: every goal must have the same number of coordinates")
    return goals
