"""The CNN to ONNX: :func:`to_onnx` writes a torch CNN (Ev-ReconNet-C,
:class:`~evvpr.edges.unet.EdgeUNet`) as an ONNX file with dynamic batch, height and width.

It needs the ``export`` extra (``pip install 'evvpr[export]'``); nothing here imports
torch or onnx until it runs.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from converters.export_common import ExportError, _first_line, _import

__all__ = ["to_onnx"]


def to_onnx(model, path: str | os.PathLike[str], *, example_shape: Sequence[int] | None = None,
            dynamic: bool = True, overwrite: bool = False) -> Path:
    """Write a torch CNN as an ONNX file, atomically.

    The graph is made by ``torch.onnx.export(..., dynamo=True)`` (the ``torch.export``
    based exporter, which needs ``onnxscript``), opset of that exporter's default
    (20 with torch 2.15). There is no fall-back to the TorchScript exporter
    (``dynamo=False``): it traces the padding of :class:`~evvpr.edges.unet.EdgeUNet`
    as constants of the example size, so its graph would work at that size only.
    The model is exported in eval mode (dropout off) and restored to its mode after.

    ``torch.export`` follows a Python branch on the input's size the way the example
    takes it, for every size. :meth:`EdgeUNet.forward <evvpr.edges.unet.EdgeUNet.forward>`
    skips its zero padding when height and width are multiples of ``2^depth``, so with
    ``dynamic=True`` an example of such a size is traced one row taller: the graph
    always pads (by zero rows where nothing is needed) and runs at any size. A
    model of another type that branches on its input size works at the sizes that
    take the example's branch.

    Parameters
    ----------
    model : torch.nn.Module
        The network, taking one ``(N, C, H, W)`` float32 tensor (for an ``EdgeUNet``,
        any ``H, W >= 1``: it pads and crops inside).
    path
        The ``.onnx`` file to write; its folder must exist.
    example_shape
        ``(N, C, H, W)`` of the example input the exporter traces with (default
        ``(1, C, 260, 346)``, ``C`` the model's ``config.in_channels`` or 1).
    dynamic
        Make batch, height and width dynamic (named ``batch``, ``height``, ``width``
        in the file); False fixes them to ``example_shape``.
    overwrite
        Replace an existing ``path``.

    Returns
    -------
    pathlib.Path
        ``path``. The input is named ``image``, the output ``logit``
        (``(batch, 1, height, width)`` for an ``EdgeUNet``).

    Raises
    ------
    TypeError
        If ``model`` is not a torch module.
    ExportError
        If ``example_shape`` is not four positive sizes, the channels differ from the
        model's, a parameter is not finite, the exporter fails, it fixed a dimension
        that ``dynamic`` asked to keep free, or ``onnx.checker`` rejects the graph.
        Nothing is left at ``path`` (nor a temporary file beside it).
    DestinationExistsError
        If ``path`` exists and ``overwrite`` is false (checked before exporting).
    """
    import torch

    from evvpr.io.atomic import atomic_output, refuse_existing

    if not isinstance(model, torch.nn.Module):
        raise TypeError(f"to_onnx takes a torch.nn.Module, found {type(model).__name__}")
    config = getattr(model, "config", None)
    channels = getattr(config, "in_channels", None)
    if example_shape is None:
        example_shape = (1, channels if isinstance(channels, int) else 1, 260, 346)
    shape = _example_shape(example_shape)
    if isinstance(channels, int) and shape[1] != channels:
        raise ExportError(f"example_shape {shape} has {shape[1]} channel(s); the model takes {channels}")
    for name, tensor in [*model.named_parameters(), *model.named_buffers()]:
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            bad = int((~torch.isfinite(tensor)).sum())
            raise ExportError(f"parameter {name!r} has {bad} non-finite value(s) (NaN or inf)")
    onnx = _import("onnx", "ONNX export")
    _import("onnxscript", "ONNX export (torch's dynamo exporter)")
    path = refuse_existing(path, overwrite)

    from torch.export import Dim

    from evvpr.edges.unet import EdgeUNet, pad_amounts

    traced = shape
    if dynamic and isinstance(model, EdgeUNet) and pad_amounts(shape[2], shape[3], model.config.multiple) == (0, 0):
        traced = (shape[0], shape[1], shape[2] + 1, shape[3])  # so that the padding step is traced
    was_training = model.training
    model.eval()
    try:
        dims = ({0: Dim.DYNAMIC, 2: Dim.DYNAMIC, 3: Dim.DYNAMIC},) if dynamic else None
        try:
            program = torch.onnx.export(model, (torch.zeros(traced),), None, dynamo=True, dynamic_shapes=dims,
                                        input_names=["image"], output_names=["logit"], verbose=False)
        except Exception as exc:  # the exporters raise many types; one message for all
            cause = _root_cause(exc)
            raise ExportError(f"torch.onnx.export (dynamo) failed for {type(model).__name__}: "
                              f"{type(cause).__name__}: {_first_line(cause)}", path=path) from exc
    finally:
        model.train(was_training)
    proto = program.model_proto
    if dynamic:
        _name_dimensions(proto, model, path)
    from evvpr import __version__

    meta = {"producer": f"evvpr {__version__}", "example_shape": json.dumps(list(traced))}
    if config is not None and hasattr(config, "to_dict"):
        meta["architecture"] = json.dumps(config.to_dict())
    for key, value in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = f"evvpr.{key}", value
    with atomic_output(path, overwrite=overwrite) as tmp:
        onnx.save(proto, os.fspath(tmp))
        try:
            onnx.checker.check_model(os.fspath(tmp), full_check=True)
        except onnx.checker.ValidationError as exc:
            raise ExportError(f"onnx.checker rejects the exported graph: {_first_line(exc)}", path=path) from exc
    return path


def _example_shape(example_shape) -> tuple[int, int, int, int]:
    try:
        shape = tuple(example_shape)
    except TypeError:
        raise TypeError(f"example_shape must be a sequence (N, C, H, W), "
                        f"found {type(example_shape).__name__}") from None
    if len(shape) != 4 or any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1 for v in shape):
        raise ExportError(f"example_shape must be four positive integers (N, C, H, W), found {example_shape!r}")
    return tuple(int(v) for v in shape)


def _name_dimensions(proto, model, path) -> None:
    """Rename the exporter's symbols of the input's batch, height and width to those words."""
    dims = proto.graph.input[0].type.tensor_type.shape.dim
    names = {}
    for axis, word in ((0, "batch"), (2, "height"), (3, "width")):
        symbol = dims[axis].dim_param
        if not symbol:
            raise ExportError(f"the exporter fixed the input's {word} to {dims[axis].dim_value}; dynamic=True asks "
                              "for it to stay free", path=path)
        names[symbol] = word
    pattern = re.compile(r"(?<![\w])(" + "|".join(re.escape(s) for s in names) + r")(?![\w])")
    for info in (*proto.graph.input, *proto.graph.output, *proto.graph.value_info):
        for dim in info.type.tensor_type.shape.dim:
            if dim.dim_param:
                dim.dim_param = pattern.sub(lambda m: names[m.group(1)], dim.dim_param)
    from evvpr.edges.unet import EdgeUNet

    if isinstance(model, EdgeUNet):  # pads and crops back: the output has the input's size
        out = proto.graph.output[0].type.tensor_type.shape.dim
        for axis, word in ((0, "batch"), (2, "height"), (3, "width")):
            out[axis].dim_param = word


def _root_cause(exc: BaseException) -> BaseException:
    """The innermost exception of a chain (what the exporters wrap in their own errors)."""
    seen = {id(exc)}
    while True:
        inner = exc.__cause__ or exc.__context__
        if inner is None or id(inner) in seen:
            return exc
        seen.add(id(inner))
        exc = inner
