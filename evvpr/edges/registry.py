"""The registry of edge reconstructors: event or frame inputs to edge maps.

Each entry is a frozen :class:`ReconstructorSpec`; its ``load`` returns an object
following the :class:`Reconstructor` protocol, which declares the
:class:`~evvpr.inputs.InputSpec` it reads. Built in:

- ``evreconnet-c``: Ev-ReconNet-C (:mod:`evvpr.edges.unet`) on the polarity tensor
  (:data:`~evvpr.inputs.SHIPPED_INPUT`: 6 bins of ``t ± 30 ms`` stacked in 12
  channels), with the checkpoint shipped in ``evvpr/edges/weights/`` (trained by
  ``experiments/train_evreconnet_c``);
- ``canny-aps``: Canny on the APS frame, the frame-camera baseline;
- ``evreconnet-s``: the spiking network of :mod:`evvpr.snn.reconstruct` on the same
  input, imported on first use (JAX).

A checkpoint path loads through the entry whose ``checkpoint_format`` is the
``format`` of the checkpoint's JSON (:func:`load_reconstructor`), so this module
imports no model package until one is asked for.

Other modules add entries with ``RECONSTRUCTORS.register(ReconstructorSpec(...))``
(``load`` may be a ``"module:function"`` string, :func:`evvpr.registry.resolve`), and
other packages through the entry-point group ``evvpr.edge_reconstructors``.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from evvpr.inputs import EVENT_INPUT_KINDS, INPUT_KINDS, SHIPPED_INPUT, InputSpec, window_change
from evvpr.registry import Registry, resolve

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

#: The checkpoint of ``evreconnet-c`` shipped with evvpr (``.safetensors`` + ``.json``).
SHIPPED_WEIGHTS = Path(__file__).resolve().parent / "weights" / "evreconnet_c"
_EDGE_FORMAT = "evvpr-edge-checkpoint"  # evvpr.edges.checkpoint.FORMAT
_SNN_FORMAT = "evvpr-snn-checkpoint"  # evvpr.snn.checkpoint.SNN_FORMAT


@runtime_checkable
class Reconstructor(Protocol):
    """What :meth:`ReconstructorSpec.load` returns.

    Attributes
    ----------
    name
        Registry name (or checkpoint path) it was loaded as.
    input
        What it reads (:class:`~evvpr.inputs.InputSpec`): the representation, window
        half-width and bins of an event input, or ``InputSpec("aps")`` for frames.
    settings
        JSON-serialisable settings recorded with its outputs (``input`` as a dict,
        Canny thresholds, checkpoint hash, ...).
    """

    name: str
    input: InputSpec

    @property
    def settings(self) -> dict[str, Any]: ...

    def with_input(self, spec: InputSpec | None = None, **changes: Any) -> Reconstructor:
        """A new reconstructor reading ``spec`` (or its input with ``changes``); raises
        ValueError if its weights cannot take it."""
        ...

    def __call__(self, batch: np.ndarray) -> np.ndarray:
        """Edge probabilities, float32 (N, H, W) in [0, 1], of a batch of inputs (N, C, H, W)."""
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
    input
        What its default weights read: an :class:`~evvpr.inputs.InputSpec`, or just
        the kind (one of :data:`~evvpr.inputs.INPUT_KINDS`) when the window is the
        loaded model's business.
    load
        ``load(weights=None, **options) -> Reconstructor``; ``weights`` is a checkpoint
        path replacing the default one. A ``"module:function"`` string is imported on
        first use.
    weights
        Where the default weights come from (for listings).
    checkpoint_format
        The ``format`` of the checkpoints this entry loads by path
        (:func:`load_reconstructor`), or None.
    """

    name: str
    description: str
    input: InputSpec | str
    load: Callable[..., Reconstructor] | str
    weights: str = ""
    checkpoint_format: str | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.input, InputSpec) and self.input not in INPUT_KINDS:
            raise ValueError(f"input must be an InputSpec or one of {INPUT_KINDS}, found {self.input!r}")

    @property
    def kind(self) -> str:
        """The input kind (one of :data:`~evvpr.inputs.INPUT_KINDS`)."""
        return self.input.kind if isinstance(self.input, InputSpec) else self.input

    def build(self, weights: str | os.PathLike[str] | None = None, **options: Any) -> Reconstructor:
        """Call :attr:`load` (importing it first if it is a string)."""
        return resolve(self.load)(weights=weights, **options)


RECONSTRUCTORS: Registry[ReconstructorSpec] = Registry(
    "edge reconstructor", entry_point_group="evvpr.edge_reconstructors"
)


class UNetReconstructor:
    """An :class:`~evvpr.edges.unet.EdgeUNet` behind the :class:`Reconstructor` protocol.

    Parameters
    ----------
    model
        The network (put in eval mode; dropout off).
    input
        What it reads, as trained: an event :class:`~evvpr.inputs.InputSpec` whose
        channels are the network's input channels.
    name
        Name recorded with outputs.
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
    metadata
        The checkpoint's JSON document (its ``git`` and ``sha256`` go into :attr:`settings`).
    """

    __slots__ = ("model", "name", "input", "batch_size", "device", "flip_average", "metadata")

    def __init__(
        self,
        model,
        *,
        input: InputSpec,
        name: str = "evreconnet-c",
        batch_size: int = 1,
        device: str = "cpu",
        flip_average: bool = False,
        metadata: dict[str, Any] | None = None,
    ) -> None:
        import torch

        if not isinstance(input, InputSpec) or not input.is_events:
            raise ValueError(f"a U-Net reads an event input (InputSpec of {EVENT_INPUT_KINDS}), found {input!r}")
        if input.channels != model.config.in_channels:
            raise ValueError(f"{name} takes {model.config.in_channels} input channel(s); {input} has {input.channels}")
        self.model = model.to(device, memory_format=torch.channels_last).eval()
        self.name = name
        self.input = input
        self.batch_size = int(batch_size)
        self.device = torch.device(device)
        self.flip_average = bool(flip_average)
        self.metadata = dict(metadata or {})

    @property
    def settings(self) -> dict[str, Any]:
        return {
            "input": self.input.to_dict(),
            "flip_average": self.flip_average,
            "architecture": self.model.config.to_dict(),
            "git": self.metadata.get("git"),
            "sha256": self.metadata.get("sha256"),
        }

    def with_input(self, spec: InputSpec | None = None, **changes: Any) -> UNetReconstructor:
        """The same network reading ``spec``, or its input with ``changes`` (e.g.
        ``dt_us=15_000``); only the window half-width may change (ValueError otherwise)."""
        return UNetReconstructor(
            self.model, input=window_change(self.input, spec, name=self.name, **changes), name=self.name,
            batch_size=self.batch_size, device=str(self.device), flip_average=self.flip_average,
            metadata=self.metadata,
        )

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
    st_path, json_path = checkpoint_paths(path)
    if weights is None and not st_path.is_file():
        raise CheckpointError(
            "evvpr ships no evreconnet-c weights in this installation; train them with "
            "`evvpr train-edges experiments/train_evreconnet_c/config.toml` and pass the checkpoint path",
            path=st_path,
        )
    checkpoint = load_checkpoint(path)
    if checkpoint.input is None:
        raise CheckpointError("has no 'input' (the representation and window the network was trained on)",
                              path=json_path)
    return UNetReconstructor(checkpoint.model, input=checkpoint.input, name=name, metadata=checkpoint.config,
                             **options)


def _load_canny(weights: str | os.PathLike[str] | None = None, **options: Any):
    from evvpr.edges.canny import CannyAps, CannyConfig

    if weights is not None:
        raise ValueError("canny-aps has no weights")
    return CannyAps(CannyConfig(**options))


def load_reconstructor(model: str | os.PathLike[str], **options: Any) -> Reconstructor:
    """A reconstructor by registry name, or a checkpoint by path.

    Parameters
    ----------
    model
        A name in :data:`RECONSTRUCTORS` (``evreconnet-c``, ``canny-aps``, ...), or the
        path of a checkpoint (``NAME``, ``NAME.safetensors`` or ``NAME.json``), loaded by
        the entry whose ``checkpoint_format`` is the checkpoint's ``format``.
    options
        Passed to the spec's ``load`` (``batch_size``, ``device``, Canny thresholds ...).

    Raises
    ------
    RegistryError
        If ``model`` is neither a known name nor an existing checkpoint; the message
        lists the names.
    CheckpointError
        If the checkpoint is invalid, or no entry loads its format.
    """
    from evvpr.checkpoint import CheckpointError, checkpoint_paths, read_document

    if isinstance(model, str) and model in RECONSTRUCTORS:
        return RECONSTRUCTORS.get(model).build(**options)
    st_path, json_path = checkpoint_paths(model)
    if st_path.is_file() or json_path.is_file():
        found = read_document(json_path).get("format")
        specs = [spec for spec in RECONSTRUCTORS if spec.checkpoint_format is not None]
        for spec in specs:
            if spec.checkpoint_format == found:
                return spec.build(model, name=os.fspath(model), **options)
        known = ", ".join(sorted({spec.checkpoint_format for spec in specs}))
        raise CheckpointError(f"format {found!r} is not one of a reconstructor's ({known})", path=json_path)
    return RECONSTRUCTORS.get(os.fspath(model)).build(**options)  # raises, listing the names


def _register_builtins() -> None:
    RECONSTRUCTORS.register(
        ReconstructorSpec(
            "evreconnet-c",
            "Ev-ReconNet-C: U-Net on the polarity tensor (OFF and ON counts of 6 time bins)",
            SHIPPED_INPUT,
            _load_unet,
            "evvpr/edges/weights/evreconnet_c (trained on the synthetic world)",
            checkpoint_format=_EDGE_FORMAT,
        )
    )
    RECONSTRUCTORS.register(
        ReconstructorSpec(
            "canny-aps",
            "Canny edges of the APS (or video) frame nearest each time: the frame-camera baseline",
            InputSpec("aps"),
            _load_canny,
        )
    )
    RECONSTRUCTORS.register(
        ReconstructorSpec(
            "evreconnet-s",
            "Ev-ReconNet-S: the U-Net converted to spiking neurons and retrained, on the CNN's polarity tensor",
            SHIPPED_INPUT,
            "evvpr.snn.reconstruct:load_snn_reconstructor",
            "evvpr/edges/weights/evreconnet_s (converted from evreconnet-c, retrained on the synthetic world)",
            checkpoint_format=_SNN_FORMAT,
        )
    )


_register_builtins()
