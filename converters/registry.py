"""Layer converters keyed by torch layer type, looked up along the class hierarchy.

A :class:`LayerConverter` turns one torch module into ops of an
:class:`evvpr.snn.network.Network`. :data:`CONVERTERS` holds them by name (the
one :class:`evvpr.registry.Registry` pattern: duplicates raise, unknown names list
what is there, other packages add entries through the ``evvpr.layer_converters``
entry-point group) and by type: :meth:`TypeRegistry.lookup` walks the module
class's MRO, as nengo's builder does, so a subclass of ``nn.Conv2d`` is converted
as a ``Conv2d``. A module that no converter covers raises :class:`ConversionError`
naming it. The built-in converters (:mod:`converters.torch_to_jax`) are
registered on first look-up, so importing this module does not import torch.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from evvpr.errors import EvvprError
from evvpr.registry import Registry

__all__ = ["CONVERTERS", "ConversionError", "LayerConverter", "TypeRegistry", "qualified_name"]


class ConversionError(EvvprError, ValueError):
    """A layer that cannot be converted, or weights that cannot be carried over."""


def qualified_name(cls: type) -> str:
    """``module.QualName`` of a class, as converters are named (``torch.nn.modules.conv.Conv2d``)."""
    return f"{cls.__module__}.{cls.__qualname__}"


@dataclass(frozen=True)
class LayerConverter:
    """How one torch layer type becomes network ops.

    Attributes
    ----------
    name
        Registry name, by convention :func:`qualified_name` of ``layer_type``.
    layer_type
        The torch module class it converts (and, unless a closer entry exists, its subclasses).
    convert
        ``convert(builder, module, path, src) -> str``: adds ops reading buffer ``src``
        to ``builder`` (:class:`converters.torch_to_jax.Builder`) and returns the name of
        the buffer holding the module's output. ``path`` is the module's name in the model.
    description
        What it maps the layer to, one line.
    """

    name: str
    layer_type: type
    convert: Callable[[Any, Any, str, str], str]
    description: str = ""


class TypeRegistry(Registry[LayerConverter]):
    """A :class:`~evvpr.registry.Registry` of converters that is also searched by type."""

    def __init__(self, kind: str, entry_point_group: str | None = None) -> None:
        super().__init__(kind, entry_point_group)
        self._by_type: dict[type, LayerConverter] = {}
        self._builtins_loaded = False

    def register(self, spec: LayerConverter) -> LayerConverter:
        if spec.layer_type in self._by_type:
            raise_from = self._by_type[spec.layer_type].name
            from evvpr.errors import RegistryError

            raise RegistryError(f"{self.kind} for {qualified_name(spec.layer_type)} is already registered "
                                f"(as {raise_from!r})")
        super().register(spec)
        self._by_type[spec.layer_type] = spec
        return spec

    def _load_plugins(self) -> None:
        if not self._builtins_loaded:
            self._builtins_loaded = True
            import converters.torch_to_jax  # noqa: F401  (registers the built-in converters)
        super()._load_plugins()

    def lookup(self, layer_type: type) -> LayerConverter | None:
        """The converter of the nearest class in ``layer_type.__mro__``, or None."""
        self._load_plugins()
        for cls in layer_type.__mro__:
            spec = self._by_type.get(cls)
            if spec is not None:
                return spec
        return None

    def types(self) -> list[str]:
        """Names of the layer types that can be converted (for messages)."""
        self._load_plugins()
        return sorted(cls.__name__ for cls in self._by_type)


CONVERTERS: TypeRegistry = TypeRegistry("layer converter", "evvpr.layer_converters")
"""Converters of torch layers; other packages add theirs through ``evvpr.layer_converters``."""
