"""The building blocks of the config schema (`pcljax.config`): the error of a config
that cannot run, the `require` of the sections' checks, and the declaration of a traced
hyperparameter.

Two kinds of values live in the schema. *Static* ones (sizes, names, counts) shape the
compiled program. *Numeric hyperparameters*, declared with `traced`, are passed into it
as traced arrays, so runs that differ only in them can share one compiled program and be
vmapped together; a `Condition` says what static setting a value needs to act.
`pcljax.traced` reads these declarations.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Callable
from dataclasses import field
from typing import Any, NamedTuple


class ConfigError(ValueError):
    """A configuration that cannot run; the message says which field and why."""


def require(condition: bool, message: str) -> None:
    """Raise ConfigError(`message`) unless `condition` holds (the sections' `check`)."""
    if not condition:
        raise ConfigError(message)


class Condition(NamedTuple):
    """When a config value acts: `holds(config)`, else it has no effect "without
    {needs}"."""

    holds: Callable[[Any], bool]
    needs: str


def traced(default: float | None, when: Condition | None = None) -> Any:
    """A numeric hyperparameter that enters the compiled program as a traced value (so
    runs that differ in it share one program: `vary`, sweeps); `when`: the static
    setting it needs to act, beyond its section's (an agent's section acts while that
    agent is in use, another section while its `WHEN` holds; read by `pcljax.traced`).
    A None default is unset: its section's `check` requires a value where it acts."""
    return field(default=default, metadata={"traced": True, "when": when})


def field_types(cls: type) -> dict[str, Any]:
    """The annotated type of each field of a config class (class variables left out)."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}
