"""Model conversion: torch CNNs to JAX spiking networks (:mod:`evvpr.snn.network`).

:func:`convert` and :class:`ConvertConfig` (:mod:`converters.torch_to_jax`), the
converter registry :data:`CONVERTERS` (:mod:`converters.registry`) and firing-rate
scaling (:mod:`converters.normalize`). Importing this package imports torch only
when a conversion runs.
"""

from converters.registry import CONVERTERS, ConversionError, LayerConverter, TypeRegistry

__all__ = [
    "CONVERTERS",
    "ConversionError",
    "ConvertConfig",
    "LayerConverter",
    "TypeRegistry",
    "convert",
    "convert_checkpoint",
]


def __getattr__(name):
    if name in ("ConvertConfig", "convert", "convert_checkpoint"):
        from converters import torch_to_jax

        return getattr(torch_to_jax, name)
    raise AttributeError(f"module 'converters' has no attribute {name!r}")
