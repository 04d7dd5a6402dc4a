"""The two conventions every component follows: a `Registry` of named implementations, and `merge_conf`,
which merges a component's `default_conf` with the caller's options. Both fail with the valid names."""

from __future__ import annotations

import copy
from collections.abc import Iterator
from importlib import import_module
from types import SimpleNamespace
from typing import Generic, TypeVar

from .errors import ConfigError

T = TypeVar("T")


class Registry(Generic[T]):
    """Names -> implementations of one kind. An entry may be a "module:attribute" string, imported on first
    use, so that an optional dependency (pymilvus, ray) is only needed by whoever picks it."""

    def __init__(self, what: str, entries: dict[str, T | str], aliases: dict[str, str] | None = None):
        self.what, self._entries, self.aliases = what, dict(entries), dict(aliases or {})

    def names(self) -> tuple[str, ...]:
        """The valid names, registration order first, then the aliases."""
        return (*self._entries, *self.aliases)

    def __contains__(self, name: object) -> bool:
        return name in self._entries or name in self.aliases

    def __iter__(self) -> Iterator[str]:
        return iter(self._entries)

    def items(self):
        return ((name, self.get(name)) for name in self._entries)

    def get(self, name: str) -> T:
        """The implementation registered under name (or an alias of it); ConfigError listing the names."""
        name = self.aliases.get(name, name)
        if name not in self._entries:
            raise ConfigError(f"unknown {self.what} {name!r}; valid: {{{','.join(self.names())}}}")
        entry = self._entries[name]
        if isinstance(entry, str):
            module, _, attr = entry.partition(":")
            entry = self._entries[name] = getattr(import_module(module), attr)
        return entry


def merge_conf(default_conf: dict, conf: dict | None, what: str) -> SimpleNamespace:
    """default_conf updated with conf, as attributes; an unknown key fails naming the valid ones."""
    conf = conf or {}
    unknown = set(conf) - set(default_conf)
    if unknown:
        raise ConfigError(f"unknown {what} options {sorted(unknown)}; valid: {sorted(default_conf)}")
    return SimpleNamespace(**{**default_conf, **conf})


def merge(base: dict, override: dict, what: str = "configuration") -> dict:
    """Recursive dict merge; override's keys must exist in base (typos fail loudly, naming the valid ones)."""
    out = copy.deepcopy(base)
    if not isinstance(override, dict):
        raise ConfigError(f"{what} overrides must be an object, got {override!r}")
    for key, value in override.items():
        if key not in out:
            raise ConfigError(f"unknown {what} key {key!r}; valid: {sorted(out)}")
        both = isinstance(value, dict) and isinstance(out[key], dict)
        out[key] = merge(out[key], value, what) if both else value
    return out
