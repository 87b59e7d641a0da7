"""The registry of edge reconstructors: event or frame inputs to edge maps.

Each entry is a frozen :class:`ReconstructorSpec`; its ``load`` returns an object
following the :class:`Reconstructor` protocol. Built in:

- ``evreconnet-c``: Ev-ReconNet-C (:mod:`evvpr.edges.unet`) on the polarity tensor
  (:func:`evvpr.represent.polarity_tensor`, 6 bins stacked in 12 channels), with the checkpoint shipped in
  ``evvpr/edges/weights/`` (trained by
  ``experiments/train_evreconnet_c``);
- ``canny-aps``: Canny on the APS frame, the frame-camera baseline;
- ``evreconnet-s``: the spiking network of :mod:`evvpr.snn.reconstruct`, listed
  lazily (imported on first use) when that module is installed.

Other modules add entries with ``RECONSTRUCTORS.register(ReconstructorSpec(...))``
(``load`` may be a ``"module:function"`` string, imported on first use), and other
packages through the entry-point group ``evvpr.edge_reconstructors``.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from evvpr.registry import Registry

__all__ = [
    "EVENT_INPUT_KINDS",
    "INPUT_KINDS",
    "Reconstructor",
    "ReconstructorSpec",
    "RECONSTRUCTORS",
    "UNetReconstructor",
    "SHIPPED_WEIGHTS",
    "load_reconstructor",
]

#: The event inputs a network can take: Ev-ReconNet's event image (N, 1, H, W), the
#: polarity image (N, 2, H, W), the event tensor (N, T, H, W) or the polarity tensor
#: (N, 2T, H, W: OFF and ON of bin 0, then of bin 1, ...), all float32
#: (:func:`evvpr.edges.data.represent_window`).
EVENT_INPUT_KINDS = ("event_image", "polarity_image", "event_tensor", "polarity_tensor")
#: What a reconstructor takes: an event input, or intensity frames (N, H, W) uint8.
INPUT_KINDS = (*EVENT_INPUT_KINDS, "aps")

#: The checkpoint of ``evreconnet-c`` shipped with evvpr (``.safetensors`` + ``.json``).
SHIPPED_WEIGHTS = Path(__file__).resolve().parent / "weights" / "evreconnet_c"


@runtime_checkable
class Reconstructor(Protocol):
    """What :meth:`ReconstructorSpec.load` returns.

    Attributes
    ----------
    name
        Registry name (or checkpoint path) it was loaded as.
    input_kind
        One of :data:`INPUT_KINDS`.
    settings
        JSON-serialisable settings recorded with its outputs (window ``dt_us`` and
        ``bins`` for event inputs, Canny thresholds, ...).
    """

    name: str
    input_kind: str

    @property
    def settings(self) -> dict[str, Any]: ...

    def __call__(self, batch: np.ndarray) -> np.ndarray:
        """Edge probabilities, float32 (N, H, W) in [0, 1], of a batch of inputs."""
        ...


@dataclass(frozen=True)
class ReconstructorSpec:
    """One edge reconstructor.

    Parameters
    ----------
    name
        Registry key, the value of ``evvpr edges --model``.
    description
        One line for ``--help``.
    input_kind
        One of :data:`INPUT_KINDS`.
    load
        ``load(weights=None, **options) -> Reconstructor``; ``weights`` is a checkpoint
        path replacing the default one. A ``"module:function"`` string is imported on
        first use.
    weights
        Where the default weights come from (for listings).
    """

    name: str
    description: str
    input_kind: str
    load: Callable[..., Reconstructor] | str
    weights: str = ""

    def __post_init__(self) -> None:
        if self.input_kind not in INPUT_KINDS:
            raise ValueError(f"input_kind must be one of {INPUT_KINDS}, found {self.input_kind!r}")

    def build(self, weights: str | os.PathLike[str] | None = None, **options: Any) -> Reconstructor:
        """Call :attr:`load` (importing it first if it is a string)."""
        load = self.load
        if isinstance(load, str):
            module, _, attr = load.partition(":")
            load = getattr(importlib.import_module(module), attr)
        return load(weights=weights, **options)


RECONSTRUCTORS: Registry[ReconstructorSpec] = Registry(
    "edge reconstructor", entry_point_group="evvpr.edge_reconstructors"
)


class UNetReconstructor:
    """An :class:`~evvpr.edges.unet.EdgeUNet` behind the :class:`Reconstructor` protocol.

    Parameters
    ----------
    model
        The network (put in eval mode; dropout off).
    name
        Name recorded with outputs.
    input_kind
        One of :data:`EVENT_INPUT_KINDS` (Ev-ReconNet-C: ``"event_image"``).
    dt_us, bins
        The representation window (half-width, microseconds) and time bins the model
        was trained with.
    batch_size
        Images per forward pass. On CPU one image at a time is fastest
        (``benchmarks/bench_edges.py``: larger batches overflow the caches).
    device
        torch device. The model runs in channels-last memory layout (1.3x faster on
        CPU than the default layout, same results to float rounding).
    flip_average
        Also run each image mirrored left to right and average the two edge
        probabilities (test-time augmentation, twice the compute; the training crops
        are flipped at random). On the synthetic validation world it adds 0.004 MS-SSIM
        to the shipped model (``experiments/train_evreconnet_c``).
    """

    def __init__(
        self,
        model,
        *,
        name: str = "evreconnet-c",
        input_kind: str = "event_image",
        dt_us: int = 100_000,
        bins: int = 10,
        batch_size: int = 1,
        device: str = "cpu",
        flip_average: bool = False,
        metadata: dict[str, Any] | None = None,
    ) -> None:
        import torch

        self.model = model.to(device, memory_format=torch.channels_last).eval()
        self.name = name
        self.input_kind = input_kind
        self.dt_us = int(dt_us)
        self.bins = int(bins)
        self.batch_size = int(batch_size)
        self.device = torch.device(device)
        self.flip_average = bool(flip_average)
        self.metadata = dict(metadata or {})

    @property
    def settings(self) -> dict[str, Any]:
        return {
            "dt_us": self.dt_us,
            "bins": self.bins,
            "flip_average": self.flip_average,
            "architecture": self.model.config.to_dict(),
            "git": self.metadata.get("git"),
            "sha256": self.metadata.get("sha256"),
        }

    def __call__(self, batch: np.ndarray) -> np.ndarray:
        import torch

        batch = np.asarray(batch, dtype=np.float32)
        if batch.ndim == 3:
            batch = batch[:, None]
        out = np.empty((batch.shape[0], *batch.shape[2:]), np.float32)
        with torch.inference_mode():
            for i in range(0, len(batch), self.batch_size):
                x = torch.from_numpy(batch[i : i + self.batch_size]).to(self.device)
                x = x.contiguous(memory_format=torch.channels_last)
                p = torch.sigmoid(self.model(x))
                if self.flip_average:
                    mirrored = x.flip(-1).contiguous(memory_format=torch.channels_last)
                    p = (p + torch.sigmoid(self.model(mirrored)).flip(-1)) / 2
                out[i : i + len(x)] = p[:, 0].cpu().numpy()
        return out


def _load_unet(weights: str | os.PathLike[str] | None = None, *, name: str = "evreconnet-c", **options: Any):
    from evvpr.edges.checkpoint import CheckpointError, checkpoint_paths, load_checkpoint

    path = SHIPPED_WEIGHTS if weights is None else Path(weights)
    if weights is None and not checkpoint_paths(path)[0].is_file():
        raise CheckpointError(
            "evvpr ships no evreconnet-c weights in this installation; train them with "
            "`evvpr train-edges experiments/train_evreconnet_c/config.toml` and pass the checkpoint path",
            path=checkpoint_paths(path)[0],
        )
    checkpoint = load_checkpoint(path)
    representation = checkpoint.config.get("input", {})
    return UNetReconstructor(
        checkpoint.model,
        name=name,
        input_kind=representation.get("kind", "event_image"),
        dt_us=representation.get("dt_us", 100_000),
        bins=representation.get("bins", 10),
        metadata=checkpoint.config,
        **options,
    )


def _load_canny(weights: str | os.PathLike[str] | None = None, **options: Any):
    from evvpr.edges.canny import CannyAps, CannyConfig

    if weights is not None:
        raise ValueError("canny-aps has no weights")
    return CannyAps(CannyConfig(**options))


def load_reconstructor(model: str | os.PathLike[str], **options: Any) -> Reconstructor:
    """A reconstructor by registry name, or an Ev-ReconNet-C checkpoint by path.

    Parameters
    ----------
    model
        A name in :data:`RECONSTRUCTORS` (``evreconnet-c``, ``canny-aps``, ...), or the
        path of a checkpoint (``NAME``, ``NAME.safetensors`` or ``NAME.json``).
    options
        Passed to the spec's ``load`` (``batch_size``, ``device``, Canny thresholds ...).

    Raises
    ------
    RegistryError
        If ``model`` is neither a known name nor an existing checkpoint; the message
        lists the names.
    """
    from evvpr.edges.checkpoint import checkpoint_paths

    if isinstance(model, str) and model in RECONSTRUCTORS:
        return RECONSTRUCTORS.get(model).build(**options)
    st_path, json_path = checkpoint_paths(model)
    if st_path.is_file() or json_path.is_file():
        if _checkpoint_format(json_path) == "evvpr-snn-checkpoint":
            from evvpr.snn.reconstruct import load_snn_reconstructor

            return load_snn_reconstructor(model, name=os.fspath(model), **options)
        return _load_unet(model, name=os.fspath(model), **options)
    return RECONSTRUCTORS.get(os.fspath(model)).build(**options)  # raises, listing the names


def _checkpoint_format(json_path) -> str | None:
    """The ``format`` field of a checkpoint's JSON, if it is readable."""
    import json

    try:
        document = json.loads(json_path.read_text())
    except (OSError, ValueError):
        return None
    return document.get("format") if isinstance(document, dict) else None


def _register_builtins() -> None:
    RECONSTRUCTORS.register(
        ReconstructorSpec(
            "evreconnet-c",
            "Ev-ReconNet-C: U-Net on the polarity tensor (OFF and ON counts of 6 time bins)",
            "polarity_tensor",
            _load_unet,
            "evvpr/edges/weights/evreconnet_c (trained on the synthetic world)",
        )
    )
    RECONSTRUCTORS.register(
        ReconstructorSpec(
            "canny-aps",
            "Canny edges of the APS (or video) frame nearest each time: the frame-camera baseline",
            "aps",
            _load_canny,
        )
    )
    # Ev-ReconNet-S lives in evvpr.snn (JAX); listed here lazily so that its name works
    # without importing it first. evvpr.snn.reconstruct registers the same entry when
    # imported and skips it when present.
    if (Path(__file__).resolve().parents[1] / "snn" / "reconstruct.py").is_file():
        RECONSTRUCTORS.register(
            ReconstructorSpec(
                "evreconnet-s",
                "Ev-ReconNet-S: the U-Net converted to spiking neurons and retrained, on the polarity tensor (T bins)",
                "polarity_tensor",
                "evvpr.snn.reconstruct:load_snn_reconstructor",
                "evvpr/edges/weights/evreconnet_s (converted from evreconnet-c, retrained on the synthetic world)",
            )
        )


_register_builtins()
