"""Configs from files and back: TOML/JSON files (packaged ones by name) and their
`extends`, `--set` overrides, conversion between plain dicts and the config classes of
`pcljax.config`, and `resolve`, which lays them over the defaults and validates.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import types
import typing
from pathlib import Path
from typing import Any

import tomli_w

from pcljax.config import TrainConfig
from pcljax.config_fields import ConfigError, field_types
from pcljax.traced import curriculum_section_reason, validate_vary, variants

#: fields that were renamed, with what to write instead (old configs are refused, not
#: read with another meaning)
RENAMED = {
    "sac.gsde_resample_every": "it counted steps of each env; write sac.gsde_redraw_every "
                               "= its value x num_envs (env steps per run, as every schedule)",
}


#: the integers JAX holds without 64-bit mode (seeds beyond it would wrap onto others)
INT32 = (-2**31, 2**31 - 1)


def check_number(value: Any, where: str) -> Any:
    """`value`, refused (ConfigError) if it is a number JAX cannot take: non-finite, or
    an integer outside its 32-bit range; lists and tables are checked item by item."""
    if isinstance(value, dict):
        return {k: check_number(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(check_number(v, where) for v in value)
    if isinstance(value, bool) or not isinstance(value, int | float):
        return value
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{where}: expected a finite number, got {value!r}")
    if isinstance(value, int) and not INT32[0] <= value <= INT32[1]:
        raise ConfigError(f"{where}: {value} is out of range (JAX's integers are 32-bit: "
                          f"{INT32[0]} to {INT32[1]})")
    return value


def _unknown_key(key: str) -> ConfigError:
    """The error for a key no config field has (naming its replacement if renamed)."""
    if key in RENAMED:
        return ConfigError(f"config key {key!r} is no longer read: {RENAMED[key]}")
    return ConfigError(f"unknown config key {key!r}")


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
        return check_number(dict(value), where)
    if annotation is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if annotation is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return check_number(value, where)
    if annotation is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if annotation is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported field type {annotation!r}")


def from_dict(data: dict, cls: type = TrainConfig, prefix: str = "") -> Any:
    """Build a (nested) config from a plain dict; unknown keys are an error."""
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix.rstrip('.') or 'config'}: expected a table, got {data!r}")
    types_ = field_types(cls)
    unknown = sorted(set(data) - set(types_))
    if unknown:
        raise _unknown_key(f"{prefix}{unknown[0]}")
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


#: the ready configs of the paper's experiments, packaged with pcljax
CONFIG_DIR = Path(__file__).parent / "configs"


def packaged_configs() -> list[str]:
    """Names of the packaged configs (`pcljax train --config NAME`)."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.toml"))


def find_config(name: str | Path) -> Path:
    """A config file path, or the packaged config of that name (with or without
    `.toml`) when no such file exists."""
    path = Path(name)
    packaged = CONFIG_DIR / f"{path.name.removesuffix('.toml')}.toml"
    if not path.exists() and path.parent == Path(".") and packaged.is_file():
        return packaged
    return path


def to_toml(config: TrainConfig) -> str:
    """The config as a TOML file that `load_file` reads back to the same config. TOML
    has no null: unset optional values (None: the default applies, e.g. the env's
    suggestion) are left out and named in a comment at the top."""
    unset: list[str] = []

    def written(data: dict, prefix: str) -> dict:
        out = {}
        for key, value in data.items():
            if value is None:
                unset.append(prefix + key)
            else:
                out[key] = written(value, f"{prefix}{key}.") if isinstance(value, dict) else value
        return out

    text = tomli_w.dumps(written(to_dict(config), ""))
    return (f"# unset, so the default applies: {', '.join(unset)}\n\n" if unset else "") + text


def merge(base: dict, override: dict) -> dict:
    """`base` with `override` laid over it, table by table (neither is changed)."""
    merged = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict) and key != "vary":
            merged[key] = merge(merged[key], value)
        else:
            merged[key] = value
    return merged


#: the deepest nesting of tables and lists a config file may have
MAX_NESTING = 64


def _depth(value: Any) -> int:
    """How deep tables and lists nest in `value` (counted without recursion)."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, dict | list):
            deepest = max(deepest, depth)
            stack.extend((v, depth + 1) for v in (item.values() if isinstance(item, dict)
                                                  else item))
    return deepest


def _json_table(pairs: list[tuple[str, Any]]) -> dict:
    """A JSON object as a dict, refusing a key given twice (as TOML does)."""
    table: dict = {}
    for key, value in pairs:
        if key in table:
            raise ConfigError(f"key {key!r} is given twice")
        table[key] = value
    return table


def load_file(path: str | Path, _seen: tuple[Path, ...] = ()) -> dict:
    """Parse a TOML or JSON config file (or a packaged config by name) into a dict
    (not yet validated). `extends = "name"` (or a list of names) in a file lays it over
    those configs, in order: packaged names, or paths relative to the file."""
    path = find_config(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as error:
        raise ConfigError(f"cannot read config file {path}: {error.strerror} (packaged "
                          f"configs: {', '.join(packaged_configs())})") from None
    except UnicodeDecodeError as error:
        raise ConfigError(f"config file {path} is not UTF-8 text (byte {error.start}: "
                          f"{error.object[error.start:error.start + 1]!r})") from None
    try:
        data = (json.loads(text, object_pairs_hook=_json_table) if path.suffix == ".json"
                else tomllib.loads(text))
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as error:
        raise ConfigError(f"malformed config file {path}: {error}") from None
    except ConfigError as error:
        raise ConfigError(f"malformed config file {path}: {error}") from None
    except RecursionError:  # deeper than the parser's recursion takes
        data = None
    if data is None or _depth(data) > MAX_NESTING:
        raise ConfigError(f"config file {path} nests its values more than {MAX_NESTING} "
                          "deep")
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a table of config values, got "
                          f"{type(data).__name__} {data!r}"[:200])
    bases = data.pop("extends", [])
    bases = [bases] if isinstance(bases, str) else bases
    if not (isinstance(bases, list) and all(isinstance(b, str) for b in bases)):
        raise ConfigError(f"{path}: extends must be a config name or a list of them")
    if path.resolve() in _seen:
        raise ConfigError(f"{path}: extends itself (through {' -> '.join(map(str, _seen))})")
    merged: dict = {}
    for base in bases:
        local = path.parent / base
        merged = merge(merged, load_file(local if local.is_file() else base,
                                         (*_seen, path.resolve())))
    return merge(merged, data)


def _parse_literal(text: str) -> Any:
    """An override's value: JSON/TOML-like literal, else the bare string."""
    lowered = text.strip()
    if lowered in ("true", "false"):
        return lowered == "true"
    if lowered in ("none", "null"):
        return None
    if lowered.lower().lstrip("+-") in ("nan", "inf", "infinity"):
        return float(lowered)  # a number (refused where it must be finite), not a word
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
            if cls is dict:  # free-form keys: the rest of the dotted name is the key
                node[".".join(parts[depth:])] = _parse_literal(raw)
                break
            types_ = field_types(cls)
            if part not in types_:
                raise _unknown_key(key)
            annotation = types_[part]
            if last:
                if dataclasses.is_dataclass(annotation) or annotation is dict:
                    raise ConfigError(f"{key!r} is a section; set one of its keys")
                node[part] = _parse_literal(raw)
            else:
                if not (dataclasses.is_dataclass(annotation) or annotation is dict):
                    raise _unknown_key(key)
                node = node.setdefault(part, {})
                if not isinstance(node, dict):
                    raise ConfigError(f"{'.'.join(parts[:depth + 1])}: expected a table, "
                                      f"got {node!r}")
                cls = annotation
    return data


def validate(config: TrainConfig) -> TrainConfig:
    """Reject values that cannot run, with the field named (each section's `check`);
    return the config. With `vary`, every combination is checked as the config its runs
    use."""
    if config.vary:
        validate_vary(config)
        variants(config)  # each combination is checked as the config of its runs
    else:
        config.check()
    return config


def resolve(file: str | Path | None = None, overrides: list[str] | None = None,
            **fields: Any) -> TrainConfig:
    """Defaults <- config file <- `fields` (top-level) <- dotted overrides, validated."""
    data = load_file(file) if file is not None else {}
    data.update({k: v for k, v in fields.items() if v is not None})
    data = apply_overrides(data, overrides or [])
    config = from_dict(data)
    for item in overrides or []:
        key = item.split("=", 1)[0].strip()
        needs = curriculum_section_reason(config, key)
        if needs is not None:
            raise ConfigError(f"{key} has no effect without {needs} (the curriculum is "
                              f"{config.curriculum})")
    return validate(config)
