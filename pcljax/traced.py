"""The traced hyperparameters, read from their declarations in the config schema: which
values they are (`TRACED`), when each acts (`inactive_reason`), their values as the
arrays a compiled program takes (`hyperparameters`), and `vary`, the grid of them that
one batch of runs trains: its checks (`validate_vary`) and the config of each of its
combinations (`variants`).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Iterator
from typing import Any

import jax.numpy as jnp

from pcljax.config import TrainConfig
from pcljax.config_agents import AgentConfig
from pcljax.config_fields import Condition, ConfigError, field_types


def _section_condition(name: str, section: type) -> Condition | None:
    """When the values of section `name` act: an agent's section while that agent is
    in use, another section while its `WHEN` holds (always, without one)."""
    if issubclass(section, AgentConfig):
        return Condition(lambda c: c.agent == name, f"agent {name}")
    return getattr(section, "WHEN", None)


def _fields(cls: type, prefix: str = "",
            conditions: tuple[Condition, ...] = ()) -> Iterator[tuple[str, Any, tuple]]:
    """(dotted name, field, the conditions under which it acts) of every value field of
    a config class, sections walked depth first."""
    types_ = field_types(cls)
    for f in dataclasses.fields(cls):
        annotation = types_[f.name]
        if dataclasses.is_dataclass(annotation):
            when = _section_condition(f.name, annotation)
            yield from _fields(annotation, f"{prefix}{f.name}.",
                               conditions + ((when,) if when else ()))
        else:
            own = f.metadata.get("when")
            yield f"{prefix}{f.name}", f, conditions + ((own,) if own else ())


#: dotted names of the values that enter the compiled program as traced arrays (the
#: fields declared with `config_fields.traced`)
TRACED = tuple(name for name, f, _ in _fields(TrainConfig) if f.metadata.get("traced"))


def inactive_reason(config: TrainConfig, dotted: str) -> str | None:
    """None if the value `dotted` acts under `config`'s static choices, else what it
    needs ("curriculum pcl")."""
    for name, _, conditions in _fields(TrainConfig):
        if name == dotted:
            return next((c.needs for c in conditions if not c.holds(config)), None)
    raise ConfigError(f"unknown config key {dotted!r}")


def curriculum_section_reason(config: TrainConfig, dotted: str) -> str | None:
    """For a value of a curriculum's section (`pcl.q_lower`, `mega.bandwidth`): what it
    needs ("curriculum mega") when another curriculum *with a section of its own* is in
    use; else None. The uniform curriculum has none and lets any curriculum's values
    stand, so one list of settings serves a baseline and its curriculum."""
    types_ = field_types(TrainConfig)
    when = getattr(types_.get(dotted.split(".", 1)[0]), "WHEN", None)
    if (getattr(types_.get(config.curriculum), "WHEN", None) is None or when is None
            or when.holds(config)):
        return None
    return when.needs


def get(config: Any, dotted: str) -> Any:
    """The value of a dotted field name, e.g. get(config, "sac.tau")."""
    for part in dotted.split("."):
        config = getattr(config, part)
    return config


def replace(config: Any, dotted: str, value: Any) -> Any:
    """`config` with the field of dotted name `dotted` set to `value` (not checked)."""
    head, _, rest = dotted.partition(".")
    inner = replace(getattr(config, head), rest, value) if rest else value
    return dataclasses.replace(config, **{head: inner})


def hyperparameters(config: TrainConfig) -> dict[str, dict[str, jnp.ndarray]]:
    """The traced hyperparameters as float32 scalars, grouped by section:
    {"sac": {"learning_rate": ...}, "td3": {...}, "replay": {...}, "pcl": {...},
    "mdn": {...}} (every agent's section, the one in use reads its own). An unset value
    (None, which the checks allow only where it does not act) is NaN."""
    groups: dict[str, dict[str, jnp.ndarray]] = {}
    for name in TRACED:
        *section, key = name.split(".")
        value = get(config, name)
        groups.setdefault(section[-1], {})[key] = jnp.float32(
            math.nan if value is None else value)
    return groups


def validate_vary(config: TrainConfig) -> None:
    """`vary` names traced hyperparameters that act in this config, each with a list of
    distinct finite numbers."""
    for name, values in config.vary.items():
        if name not in TRACED:
            hint = (" (quote dotted names in TOML: \"sac.learning_rate\" = [...])"
                    if isinstance(values, dict) else "")
            raise ConfigError(f"vary: {name!r} is not a traced hyperparameter{hint}; "
                              f"choose from {', '.join(TRACED)}")
        if not (isinstance(values, list) and values and all(
                isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                for v in values)):
            raise ConfigError(f"vary.{name}: expected a non-empty list of finite numbers, "
                              f"got {values!r}")
        if len(set(values)) != len(values):
            raise ConfigError(f"vary.{name}: values repeat in {values!r}")
        needs = inactive_reason(config, name)
        if needs is not None:
            raise ConfigError(f"vary: {name} has no effect without {needs}")


def variants(config: TrainConfig) -> list[tuple[dict, TrainConfig]]:
    """Every combination of `config.vary` (in the order given, the last name fastest) as
    (its values by name, the config with them set and nothing left to vary), each
    checked (`TrainConfig.check`)."""
    names = list(config.vary)
    base = dataclasses.replace(config, vary={})
    out = []
    for values in itertools.product(*(config.vary[name] for name in names)):
        setting = dict(zip(names, values, strict=True))
        variant = base
        for name, value in setting.items():
            variant = replace(variant, name, float(value))  # traced values are floats
        try:
            variant.check()
        except ConfigError as error:
            label = ", ".join(f"{k}={v}" for k, v in setting.items())
            raise ConfigError(f"vary combination {label}: {error}") from None
        out.append((setting, variant))
    return out
