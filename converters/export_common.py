"""What the ONNX and NIR exporters share: :class:`ExportError`, the default image size, checks.

Nothing here imports torch, onnx or nir.
"""

from __future__ import annotations

import re

import numpy as np

from evvpr.errors import EvvprError

__all__ = ["DEFAULT_IMAGE_SIZE", "ExportError"]

DEFAULT_IMAGE_SIZE = (260, 346)
"""``(height, width)`` of a DAVIS346, the sensor the shipped networks were trained for."""


class ExportError(EvvprError, ValueError):
    """A model that cannot be exported as asked (non-finite weights, an exporter failure, ...)."""


def _image_size(image_size) -> tuple[int, int]:
    if hasattr(image_size, "height") and hasattr(image_size, "width"):
        image_size = (image_size.height, image_size.width)
    try:
        size = tuple(image_size)
    except TypeError:
        raise TypeError(f"image_size must be (height, width), found {type(image_size).__name__}") from None
    if len(size) != 2 or any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1 for v in size):
        raise ExportError(f"image_size must be two positive integers (height, width), found {image_size!r}")
    return int(size[0]), int(size[1])


def _is_torch_module(obj) -> bool:
    return any(c.__module__.startswith("torch.nn") and c.__name__ == "Module" for c in type(obj).__mro__)


def _import(module: str, what: str):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise ExportError(f"{what} needs the {module!r} package: pip install 'evvpr[export]'") from None


def _first_line(exc: BaseException) -> str:
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(exc)).strip()
    return text.splitlines()[0] if text else type(exc).__name__
