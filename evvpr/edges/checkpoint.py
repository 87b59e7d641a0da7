"""Checkpoints of edge models (format ``evvpr-edge-checkpoint``), over :mod:`evvpr.checkpoint`.

A checkpoint ``NAME`` is two files side by side:

- ``NAME.safetensors``: the model's tensors under ``model.<parameter name>``, and,
  in a training checkpoint, the optimiser's moments under ``optim.<index>.<key>``
  and torch's random state under ``rng.torch``. Its metadata names the format and
  the architecture.
- ``NAME.json``: ``format``, ``format_version``, ``architecture``
  (:class:`~evvpr.edges.unet.UNetConfig`), ``input`` (the
  :class:`~evvpr.inputs.InputSpec` of the representation and window),
  ``training`` (settings, epoch, history), ``data`` (manifest of the training
  files), ``git`` (commit of the code that trained it), ``sha256`` of the
  safetensors file, and any further keys the writer adds.

Loading checks the checksum, the format and that every tensor name and shape
matches the architecture the JSON describes, so a corrupted file, a wrong JSON or a
checkpoint of another architecture raise :class:`CheckpointError` saying what
differs. Both files are written to temporary names and renamed into place.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from evvpr.checkpoint import (
    CheckpointError,
    checkpoint_paths,
    file_sha256,
    input_of,
    load_tensors,
    read_document,
    save_tensors,
)
from evvpr.edges.unet import EdgeUNet, UNetConfig
from evvpr.inputs import InputSpec

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "CheckpointError",
    "Checkpoint",
    "checkpoint_paths",
    "file_sha256",
    "save_checkpoint",
    "load_checkpoint",
    "read_checkpoint_config",
    "export_checkpoint",
]

FORMAT = "evvpr-edge-checkpoint"
FORMAT_VERSION = 1


@dataclass
class Checkpoint:
    """A loaded checkpoint.

    Attributes
    ----------
    model
        The model with the stored weights, in eval mode.
    config
        The JSON sidecar's content.
    path
        The safetensors file.
    training_state
        Optimiser and random-number tensors (keys without their ``optim.``/``rng.``
        prefix kept as written), or None when the checkpoint holds weights only.
    input
        The stored ``input`` spec, or None when the checkpoint has none.
    """

    model: EdgeUNet
    config: dict[str, Any]
    path: Path
    training_state: dict[str, torch.Tensor] | None = field(default=None, repr=False)
    input: InputSpec | None = None

    @property
    def architecture(self) -> UNetConfig:
        return self.model.config


def save_checkpoint(
    path: str | os.PathLike[str],
    model: EdgeUNet,
    *,
    config: dict[str, Any] | None = None,
    training_state: dict[str, torch.Tensor] | None = None,
) -> Path:
    """Write ``model`` (and optionally its training state) as a checkpoint.

    Parameters
    ----------
    path
        ``NAME`` or ``NAME.safetensors``; its folder must exist. Existing files are replaced.
    model
        The network.
    config
        Further JSON-serialisable keys (``input`` as an :class:`~evvpr.inputs.InputSpec`
        or its dict, ``training``, ``data``, ...); ``format``, ``format_version``,
        ``architecture``, ``git`` (unless given) and ``sha256`` are filled in.
    training_state
        Extra tensors (keys prefixed ``optim.`` or ``rng.``) for resuming.

    Returns
    -------
    pathlib.Path
        The safetensors file.
    """
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    for key, value in (training_state or {}).items():
        if not key.startswith(("optim.", "rng.")):
            raise ValueError(f"training-state keys must start with 'optim.' or 'rng.', found {key!r}")
        tensors[key] = value.detach().cpu().contiguous()
    architecture = model.config.to_dict()
    document = dict(config or {})
    document.update({"architecture": architecture, "has_training_state": bool(training_state)})
    return save_tensors(path, tensors, format=FORMAT, format_version=FORMAT_VERSION, document=document,
                        metadata={"architecture": json.dumps(architecture)})


def read_checkpoint_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The JSON sidecar of a checkpoint, checked for format (not the weights)."""
    return read_document(path, format=FORMAT, format_version=FORMAT_VERSION)


def load_checkpoint(
    path: str | os.PathLike[str],
    *,
    expect: UNetConfig | None = None,
    training_state: bool = False,
) -> Checkpoint:
    """Load a checkpoint written by :func:`save_checkpoint`.

    Parameters
    ----------
    path
        ``NAME``, ``NAME.safetensors`` or ``NAME.json``.
    expect
        If given, the stored architecture must equal it.
    training_state
        Also return the optimiser and random-state tensors.

    Raises
    ------
    CheckpointError
        If a file is missing, unreadable or corrupted (checksum), the stored input spec
        is invalid, or the tensors do not match the architecture (or ``expect``); the
        message names the file and what differs.
    """
    st_path, json_path = checkpoint_paths(path)
    tensors, document = load_tensors(path, format=FORMAT, format_version=FORMAT_VERSION, framework="pt")
    try:
        architecture = UNetConfig.from_dict(document["architecture"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"invalid architecture in the config ({exc})", path=json_path) from None
    if expect is not None and architecture != expect:
        raise CheckpointError(f"holds architecture {architecture}, expected {expect}", path=json_path)
    spec = input_of(document, json_path)
    model = EdgeUNet(architecture)
    expected = model.state_dict()
    stored = {k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")}
    missing = sorted(set(expected) - set(stored))
    extra = sorted(set(stored) - set(expected))
    if missing or extra:
        raise CheckpointError(
            f"tensors do not match architecture {architecture}: missing {missing[:4]}, unexpected {extra[:4]}",
            path=st_path,
        )
    for key, value in expected.items():
        if stored[key].shape != value.shape or stored[key].dtype != value.dtype:
            raise CheckpointError(
                f"tensor {key!r} is {tuple(stored[key].shape)} {stored[key].dtype}, the architecture needs "
                f"{tuple(value.shape)} {value.dtype}",
                path=st_path,
            )
    model.load_state_dict(stored, strict=True)
    model.eval()
    state = None
    if training_state:
        state = {k: v for k, v in tensors.items() if not k.startswith("model.")}
        if not state:
            raise CheckpointError("holds weights only, no training state to resume from", path=st_path)
    return Checkpoint(model, document, st_path, state, spec)


def export_checkpoint(src: str | os.PathLike[str], dst: str | os.PathLike[str], **extra: Any) -> Path:
    """Copy the weights and config of checkpoint ``src`` to ``dst`` without training state.

    ``extra`` keys are added to (or replace those of) the JSON config.
    """
    checkpoint = load_checkpoint(src)
    config = {k: v for k, v in checkpoint.config.items() if k not in ("sha256", "has_training_state")}
    config.update(extra)
    return save_checkpoint(dst, checkpoint.model, config=config)
