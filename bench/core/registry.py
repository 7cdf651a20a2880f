"""One registry type for policies, perturbations and suites.

Entries are either objects or lazy ``"module:attr"`` strings, so registering a policy never
imports its heavy dependencies.
"""

from __future__ import annotations

import difflib
import importlib
from typing import Any, Callable

from bench.core.errors import BenchError


class Registry:
    def __init__(self, kind: str):
        self.kind = kind
        self._entries: dict[str, Any] = {}
        self._help: dict[str, str] = {}

    def register(self, name: str, target: Any = None, help: str = "") -> Callable:
        """Register ``target`` (object or "module:attr") under ``name``; usable as a decorator."""

        def deco(obj):
            if name in self._entries and self._entries[name] is not obj:
                raise ValueError(f"{self.kind} {name!r} registered twice")
            self._entries[name] = obj
            self._help[name] = help or (getattr(obj, "__doc__", "") or "").strip().split("\n")[0]
            return obj

        return deco(target) if target is not None else deco

    def names(self) -> list[str]:
        return sorted(self._entries)

    def help(self, name: str) -> str:
        return self._help.get(name, "")

    def __contains__(self, name: str) -> bool:
        return name in self._entries

    def get(self, name: str) -> Any:
        if name not in self._entries:
            close = difflib.get_close_matches(name, self.names(), n=3)
            hint = f" Did you mean {', '.join(repr(c) for c in close)}?" if close else ""
            raise BenchError(
                f"Unknown {self.kind} {name!r}.{hint} Available: {', '.join(self.names())}"
            )
        entry = self._entries[name]
        if isinstance(entry, str):
            module, _, attr = entry.partition(":")
            entry = getattr(importlib.import_module(module), attr)
            self._entries[name] = entry
        return entry
