"""Model conversion: torch CNNs to JAX spiking networks (:mod:`evvpr.snn.network`), and export.

:func:`convert` and :class:`ConvertConfig` (:mod:`converters.torch_to_jax`), the
converter registry :data:`CONVERTERS` (:mod:`converters.registry`), firing-rate
scaling (:mod:`converters.normalize`) and export of the CNN to ONNX
(:func:`to_onnx`, :mod:`converters.onnx_export`) and of the spiking network to NIR
(:func:`to_nir`, :func:`write_nir`, :mod:`converters.nir_export`), dispatched by
:func:`export_model` (:mod:`converters.export`). Importing this package imports torch
only when a conversion or an ONNX export runs.
"""

from converters.registry import CONVERTERS, ConversionError, LayerConverter, TypeRegistry

__all__ = [
    "CONVERTERS",
    "ConversionError",
    "ConvertConfig",
    "ExportError",
    "LayerConverter",
    "NIRExport",
    "NIRUnsupportedError",
    "TypeRegistry",
    "Unsupported",
    "convert",
    "convert_checkpoint",
    "export_model",
    "to_nir",
    "to_onnx",
    "write_nir",
]

_LAZY = {
    "ConvertConfig": "converters.torch_to_jax",
    "convert": "converters.torch_to_jax",
    "convert_checkpoint": "converters.torch_to_jax",
    "ExportError": "converters.export_common",
    "NIRExport": "converters.nir_export",
    "NIRUnsupportedError": "converters.nir_export",
    "Unsupported": "converters.nir_export",
    "export_model": "converters.export",
    "to_nir": "converters.nir_export",
    "to_onnx": "converters.onnx_export",
    "write_nir": "converters.nir_export",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'converters' has no attribute {name!r}")
