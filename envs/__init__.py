"""Goal-conditioned environments in pure JAX (brax Env API), usable without pcljax.

    import envs
    env = envs.make("dc_motor", success_tolerance=0.025)
    state = env.reset(jax.random.key(0))
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

from envs.base import GoalEnv, State
from envs.dc_motor import DCMotor
from envs.point_maze import PointMaze
from envs.toy_maze import ToyMaze

__all__ = ["GoalEnv", "State", "make", "register", "registered"]

_REGISTRY: dict[str, Callable[..., GoalEnv]] = {}


def register(name: str, factory: Callable[..., GoalEnv]) -> None:
    """Make `factory(**overrides)` available as `make(name, **overrides)`."""
    if name in _REGISTRY:
        raise ValueError(f"environment {name!r} is already registered")
    _REGISTRY[name] = factory


def registered() -> list[str]:
    """Names accepted by `make`, sorted."""
    return sorted(_REGISTRY)


def make(name: str, **overrides) -> GoalEnv:
    """Build a registered environment; `overrides` are its constructor arguments."""
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise ValueError(
            f"unknown environment {name!r}; choose one of {', '.join(registered())}"
        ) from None
    try:
        return factory(**overrides)
    except TypeError as error:
        raise ValueError(f"bad option for environment {name!r}: {error}") from None


register("dc_motor", DCMotor)
register("point_maze/u", partial(PointMaze, "u"))
register("point_maze/medium", partial(PointMaze, "medium"))
register("point_maze/large", partial(PointMaze, "large"))
register("point_maze/u_diverse_g", partial(PointMaze, "u_diverse_g"))
register("point_maze/medium_diverse_g", partial(PointMaze, "medium_diverse_g"))
register("point_maze/large_diverse_g", partial(PointMaze, "large_diverse_g"))
register("point_maze/bidirectional", partial(PointMaze, "bidirectional"))
register("point_maze/square21", partial(PointMaze, "square21"))
register("toy_maze", ToyMaze)
