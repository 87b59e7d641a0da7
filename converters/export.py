"""Export a reconstructor's network: what ``evvpr export`` calls.

:func:`load_model` finds the network behind a reconstructor name or checkpoint path and
:func:`export_model` writes it as ONNX (the CNN, :mod:`converters.onnx_export`) or NIR
(the spiking network, :mod:`converters.nir_export`). Both formats need the ``export``
extra (``pip install 'evvpr[export]'``); nothing here imports torch, onnx or nir until
a function runs.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from converters.export_common import DEFAULT_IMAGE_SIZE, ExportError, _image_size, _is_torch_module
from converters.nir_export import NIRExport, write_nir
from converters.onnx_export import to_onnx

__all__ = ["FORMATS", "ExportReport", "export_model", "load_model"]

FORMATS = ("onnx", "nir")
"""File formats of :func:`export_model`."""


@dataclass(frozen=True)
class ExportReport:
    """What :func:`export_model` wrote.

    Attributes
    ----------
    path
        The file written.
    format
        ``"onnx"`` or ``"nir"``.
    model
        The model name or checkpoint path exported.
    summary
        One line describing the file.
    nir
        The :class:`~converters.nir_export.NIRExport` for ``format = "nir"``, else None.
    """

    path: Path
    format: str
    model: str
    summary: str
    nir: NIRExport | None = None

    def lines(self) -> list[str]:
        """What ``evvpr export`` prints."""
        out = [f"wrote {self.path}: {self.summary}"]
        if self.nir is not None:
            if self.nir.unsupported:
                out.append(f"NIR cannot express {len(self.nir.unsupported)} op(s), left out of the graph:")
                groups: dict[tuple[str, str], list[str]] = {}
                for u in self.nir.unsupported:
                    groups.setdefault((u.kind, u.reason), []).append(u.name)
                out += [f"  {kind} {', '.join(names)}: {reason}" for (kind, reason), names in groups.items()]
            if self.nir.skipped:
                out.append(f"left out as they depend on those: {', '.join(self.nir.skipped)}")
            out += [f"note: {n}" for n in self.nir.notes]
        return out


def load_model(model: str | os.PathLike[str]):
    """The network behind a reconstructor name or checkpoint path, for export.

    Parameters
    ----------
    model
        A name in :data:`evvpr.edges.registry.RECONSTRUCTORS` whose reconstructor holds a
        network (``evreconnet-c``: the torch U-Net; ``evreconnet-s``: the spiking
        network), or the path of an edge (CNN) or SNN checkpoint.

    Returns
    -------
    torch.nn.Module or evvpr.snn.network.Network

    Raises
    ------
    RegistryError
        If ``model`` is neither a known name nor an existing checkpoint (lists the names).
    ExportError
        If the reconstructor holds no network (``canny-aps``).
    CheckpointError
        If the checkpoint is missing, corrupted or of an unknown format.
    """
    from evvpr.edges.registry import load_reconstructor
    from evvpr.snn.network import Network

    reconstructor = load_reconstructor(model)
    net = getattr(reconstructor, "net", None)
    if isinstance(net, Network):
        return net
    cnn = getattr(reconstructor, "model", None)
    if _is_torch_module(cnn):
        import torch

        return cnn.to(memory_format=torch.contiguous_format).eval()
    raise ExportError(f"reconstructor {os.fspath(model)!r} holds no network to export "
                      "(exportable: evreconnet-c, evreconnet-s, or a checkpoint path)")


def export_model(model: str | os.PathLike[str], out: str | os.PathLike[str], *, format: str = "onnx",
                 strict: bool = True, image_size: Sequence[int] = DEFAULT_IMAGE_SIZE,
                 overwrite: bool = False) -> ExportReport:
    """Export a reconstructor's network to ONNX or NIR (what ``evvpr export`` runs).

    Parameters
    ----------
    model
        ``evreconnet-c``, ``evreconnet-s`` or a checkpoint path (:func:`load_model`).
    out
        The file to write.
    format
        ``"onnx"`` (a CNN only; dynamic batch, height and width, traced at
        ``image_size``) or ``"nir"`` (a spiking network, or a CNN converted first with
        :func:`converters.convert` and its default :class:`~converters.ConvertConfig`).
    strict
        NIR only: raise if an op cannot be expressed (False: export the part that can,
        see :func:`~converters.nir_export.to_nir`).
    image_size
        ``(height, width)``: the NIR graph's input size, the ONNX example input's size.
    overwrite
        Replace an existing ``out``.

    Returns
    -------
    ExportReport
    """
    from evvpr.io.atomic import refuse_existing
    from evvpr.snn.network import Network

    if format not in FORMATS:
        raise ExportError(f"unknown export format {format!r}; available: {', '.join(FORMATS)}")
    h, w = _image_size(image_size)
    out = refuse_existing(out, overwrite)
    source = load_model(model)
    name = os.fspath(model)
    if format == "onnx":
        if isinstance(source, Network):
            raise ExportError(f"{name!r} is a spiking network; ONNX export takes the CNN (evreconnet-c or an "
                              "edge checkpoint); export the spiking network with --format nir")
        channels = getattr(getattr(source, "config", None), "in_channels", 1)
        to_onnx(source, out, example_shape=(1, int(channels), h, w), dynamic=True, overwrite=overwrite)
        summary = (f"ONNX graph, input 'image' (batch, {int(channels)}, height, width), output 'logit', "
                   "dynamic batch, height and width")
        return ExportReport(out, format, name, summary)
    if not isinstance(source, Network):
        from converters.torch_to_jax import convert

        source = convert(source)
    export = write_nir(source, out, strict=strict, image_size=(h, w), overwrite=overwrite)
    graph = export.graph
    summary = (f"NIR graph of {len(graph.nodes)} nodes and {len(graph.edges)} edges, input {export.input_shape} "
               f"(C, H, W), {'complete' if export.complete else 'partial'}")
    return ExportReport(out, format, name, summary, export)
