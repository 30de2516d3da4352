"""Named registries of the classes that plug into the trainer (agents, curricula): each
class registers itself where it is defined, under the name a config gives."""

from __future__ import annotations

import importlib
from collections.abc import Callable

from pcljax.config_fields import ConfigError


class Registry:
    """Classes by name. `modules` are imported before any lookup, so the classes they
    define have registered themselves; `kind` names them in errors."""

    def __init__(self, kind: str, modules: tuple[str, ...]):
        self.kind, self.modules = kind, modules
        self.classes: dict[str, type] = {}

    def register(self, name: str) -> Callable[[type], type]:
        """Class decorator: make the class available under `name` (also set as its
        `name` attribute)."""

        def add(cls: type) -> type:
            if name in self.classes:
                raise ValueError(f"{self.kind} {name!r} is already registered")
            cls.name = name
            self.classes[name] = cls
            return cls

        return add

    def names(self) -> list[str]:
        """The registered names, sorted."""
        for module in self.modules:
            importlib.import_module(module)
        return sorted(self.classes)

    def get(self, name: str) -> type:
        """The class registered as `name`; ConfigError naming the choices otherwise."""
        names = self.names()
        if name not in names:
            raise ConfigError(f"unknown {self.kind} {name!r}; choose one of {', '.join(names)}")
        return self.classes[name]
