"""The one plug-in registry pattern of evvpr.

Formats, edge reconstructors, descriptors and layer converters each keep a
:class:`Registry` of frozen specs with a ``name``. Duplicate names raise, unknown
names raise and list what is available, and other packages add entries through an
entry-point group (each entry point is a callable that receives the registry).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterator
from importlib.metadata import entry_points
from typing import Any, Generic, Protocol, TypeVar

from evvpr.errors import RegistryError

__all__ = ["Registry", "resolve"]


def resolve(ref: Callable[..., Any] | str) -> Callable[..., Any]:
    """``ref`` itself if callable, else the ``"module:function"`` it names, imported now.

    Registry entries name their loaders this way so that listing them imports nothing
    heavy. Raises :class:`RegistryError` for a malformed or missing reference.
    """
    if callable(ref):
        return ref
    module, sep, attr = str(ref).partition(":")
    if not sep or not module or not attr:
        raise RegistryError(f"expected a callable or 'module:function', found {ref!r}")
    try:
        return getattr(importlib.import_module(module), attr)
    except AttributeError:
        raise RegistryError(f"module {module!r} has no {attr!r} (from {ref!r})") from None


class _Named(Protocol):
    name: str


T = TypeVar("T", bound=_Named)


class Registry(Generic[T]):
    """Specs of one kind, by name, in registration order.

    Parameters
    ----------
    kind
        What the entries are, used in messages (e.g. ``"format"``).
    entry_point_group
        Entry-point group scanned once, on first look-up, for third-party entries.
    """

    def __init__(self, kind: str, entry_point_group: str | None = None) -> None:
        self.kind = kind
        self._group = entry_point_group
        self._specs: dict[str, T] = {}
        self._plugins_loaded = entry_point_group is None

    def register(self, spec: T) -> T:
        """Add ``spec``; raises :class:`RegistryError` if its name is taken."""
        if spec.name in self._specs:
            raise RegistryError(f"{self.kind} {spec.name!r} is already registered")
        self._specs[spec.name] = spec
        return spec

    def _load_plugins(self) -> None:
        if not self._plugins_loaded:
            self._plugins_loaded = True
            for point in entry_points(group=self._group):
                point.load()(self)

    def get(self, name: str) -> T:
        """The spec called ``name``; raises :class:`RegistryError` listing the known names."""
        self._load_plugins()
        try:
            return self._specs[name]
        except KeyError:
            known = ", ".join(self._specs) or "none"
            raise RegistryError(f"unknown {self.kind} {name!r}; available: {known}") from None

    def names(self) -> list[str]:
        self._load_plugins()
        return list(self._specs)

    def __iter__(self) -> Iterator[T]:
        self._load_plugins()
        return iter(list(self._specs.values()))

    def __contains__(self, name: object) -> bool:
        self._load_plugins()
        return name in self._specs

    def __len__(self) -> int:
        self._load_plugins()
        return len(self._specs)
