"""Run configuration: nested frozen dataclasses, loaded from TOML/JSON and overrides.

Two kinds of values live here. *Static* ones (sizes, names, counts) shape the compiled
program. *Numeric hyperparameters* (`TRACED` below) are passed into it as traced arrays
(`hyperparameters`), so runs that differ only in them can share one compiled program
and be vmapped together.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax.numpy as jnp


class ConfigError(ValueError):
    """A configuration that cannot run; the message says which field and why."""


@dataclass(frozen=True)
class SACConfig:
    hidden: tuple[int, ...] = (256, 256)
    batch_size: int = 256
    learning_rate: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    init_temperature: float = 1.0
    learn_temperature: bool = True
    #: None: -|A|
    target_entropy: float | None = None
    #: env steps (per env) of uniformly random actions before the policy acts and learns
    warmup_steps: int = 1000
    #: `gradient_steps` updates every `train_every` env steps (per env)
    train_every: int = 1
    gradient_steps: int = 1


@dataclass(frozen=True)
class ReplayConfig:
    #: transitions stored per seed (over all parallel envs)
    capacity: int = 1_000_000
    #: fraction of each SAC batch relabelled with a future achieved goal (HER "future")
    her_ratio: float = 0.0


@dataclass(frozen=True)
class TrainConfig:
    env: str = "dc_motor"
    #: constructor arguments of the env, e.g. {"success_tolerance": 0.025}
    env_options: dict = field(default_factory=dict)
    curriculum: str = "uniform"
    #: env steps per seed (per parallel env)
    steps: int = 150_000
    seeds: int = 1
    #: seed of the first run; run k uses seed + k
    seed: int = 0
    num_envs: int = 1
    #: env steps (per env) between coverage evaluations
    eval_every: int = 5000
    sac: SACConfig = field(default_factory=SACConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)


#: dotted names of the values that enter the compiled program as traced arrays
TRACED = (
    "sac.learning_rate",
    "sac.gamma",
    "sac.tau",
    "sac.init_temperature",
    "replay.her_ratio",
)


def get(config: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        config = getattr(config, part)
    return config


def hyperparameters(config: TrainConfig) -> dict[str, jnp.ndarray]:
    """The traced hyperparameters, keyed by their last name ("learning_rate", ...)."""
    return {name.split(".")[-1]: jnp.float32(get(config, name)) for name in TRACED}


# ------------------------------------------------------------------- conversion
def _coerce(value: Any, annotation: Any, where: str) -> Any:
    """Check/convert a parsed value to the field's annotated type."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(annotation)
        if value is None and type(None) in options:
            return None
        (annotation,) = [a for a in options if a is not type(None)]
        return _coerce(value, annotation, where)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list of integers, got {value!r}")
        item_type = typing.get_args(annotation)[0]
        return tuple(_coerce(v, item_type, where) for v in value)
    if annotation is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table of options, got {value!r}")
        return dict(value)
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported field type {annotation!r}")


def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def from_dict(data: dict, cls: type = TrainConfig, prefix: str = "") -> Any:
    """Build a (nested) config from a plain dict; unknown keys are an error."""
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix or 'config'}: expected a table, got {data!r}")
    types_ = _field_types(cls)
    unknown = sorted(set(data) - set(types_))
    if unknown:
        raise ConfigError(f"unknown config key '{prefix}{unknown[0]}'")
    values = {}
    for name, value in data.items():
        annotation = types_[name]
        where = f"{prefix}{name}"
        if dataclasses.is_dataclass(annotation):
            values[name] = from_dict(value, annotation, where + ".")
        else:
            values[name] = _coerce(value, annotation, where)
    return cls(**values)


def to_dict(config: Any) -> dict:
    """Plain, JSON-serialisable dict of a config (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


def load_file(path: str | Path) -> dict:
    """Parse a TOML or JSON config file into a dict (not yet validated)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as error:
        raise ConfigError(f"cannot read config file {path}: {error.strerror}") from None
    try:
        if path.suffix == ".json":
            return json.loads(text)
        return tomllib.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as error:
        raise ConfigError(f"malformed config file {path}: {error}") from None


def _parse_literal(text: str) -> Any:
    """An override's value: JSON/TOML-like literal, else the bare string."""
    lowered = text.strip()
    if lowered in ("true", "false"):
        return lowered == "true"
    if lowered in ("none", "null"):
        return None
    try:
        return json.loads(lowered)
    except json.JSONDecodeError:
        return lowered


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """Apply `section.key=value` overrides to a config dict (copied, not mutated).

    Keys of `env_options` are free-form (the env constructor checks them); every
    other key must be a config field.
    """
    data = json.loads(json.dumps(data))
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not of the form key=value")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        cls, node = TrainConfig, data
        for depth, part in enumerate(parts):
            last = depth == len(parts) - 1
            if cls is dict:
                if not last:
                    raise ConfigError(f"unknown config key {key!r}")
                node[part] = _parse_literal(raw)
                break
            types_ = _field_types(cls)
            if part not in types_:
                raise ConfigError(f"unknown config key {key!r}")
            annotation = types_[part]
            if last:
                if dataclasses.is_dataclass(annotation) or annotation is dict:
                    raise ConfigError(f"{key!r} is a section; set one of its keys")
                node[part] = _parse_literal(raw)
            else:
                if not (dataclasses.is_dataclass(annotation) or annotation is dict):
                    raise ConfigError(f"unknown config key {key!r}")
                node = node.setdefault(part, {})
                cls = annotation
    return data


def validate(config: TrainConfig) -> TrainConfig:
    """Reject values that cannot run, with the field named; return the config."""
    sac, replay = config.sac, config.replay

    def require(condition: bool, message: str) -> None:
        if not condition:
            raise ConfigError(message)

    require(config.steps > 0, f"steps must be > 0, got {config.steps}")
    require(config.seeds > 0, f"seeds must be > 0, got {config.seeds}")
    require(config.num_envs > 0, f"num_envs must be > 0, got {config.num_envs}")
    require(config.eval_every > 0, f"eval_every must be > 0, got {config.eval_every}")
    require(len(sac.hidden) > 0 and all(w > 0 for w in sac.hidden),
            f"sac.hidden must be positive layer widths, got {list(sac.hidden)}")
    require(sac.batch_size > 0, f"sac.batch_size must be > 0, got {sac.batch_size}")
    require(sac.learning_rate > 0, f"sac.learning_rate must be > 0, got {sac.learning_rate}")
    require(0 <= sac.gamma < 1, f"sac.gamma must be in [0, 1), got {sac.gamma}")
    require(0 < sac.tau <= 1, f"sac.tau must be in (0, 1], got {sac.tau}")
    require(sac.init_temperature > 0,
            f"sac.init_temperature must be > 0, got {sac.init_temperature}")
    require(sac.warmup_steps >= 0, f"sac.warmup_steps must be >= 0, got {sac.warmup_steps}")
    require(sac.train_every > 0, f"sac.train_every must be > 0, got {sac.train_every}")
    require(sac.gradient_steps > 0, f"sac.gradient_steps must be > 0, got {sac.gradient_steps}")
    require(0 <= replay.her_ratio <= 1,
            f"replay.her_ratio must be in [0, 1], got {replay.her_ratio}")
    require(replay.capacity >= config.num_envs,
            f"replay.capacity ({replay.capacity}) is below num_envs ({config.num_envs})")
    require(sac.batch_size <= replay.capacity,
            f"sac.batch_size ({sac.batch_size}) is larger than replay.capacity "
            f"({replay.capacity})")
    return config


def resolve(file: str | Path | None = None, overrides: list[str] | None = None,
            **fields: Any) -> TrainConfig:
    """Defaults <- config file <- `fields` (top-level) <- dotted overrides, validated."""
    data = load_file(file) if file is not None else {}
    data.update({k: v for k, v in fields.items() if v is not None})
    data = apply_overrides(data, overrides or [])
    return validate(from_dict(data))
