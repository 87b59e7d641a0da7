"""Checkpoints of edge models: weights as safetensors, everything else as JSON.

A checkpoint ``NAME`` is two files side by side:

- ``NAME.safetensors``: the model's tensors under ``model.<parameter name>``, and,
  in a training checkpoint, the optimiser's moments under ``optim.<index>.<key>``
  and torch's random state under ``rng.torch``. Its metadata names the format.
- ``NAME.json``: ``format``, ``format_version``, ``architecture``
  (:class:`~evvpr.edges.unet.UNetConfig`), ``input`` (representation and window),
  ``training`` (settings, epoch, history), ``data`` (manifest of the training
  files), ``git`` (commit of the code that trained it), ``sha256`` of the
  safetensors file, and any further keys the writer adds.

Loading checks the checksum, the format and that every tensor name and shape
matches the architecture the JSON describes, so a corrupted file, a wrong JSON or a
checkpoint of another architecture raise :class:`CheckpointError` saying what
differs. Both files are written to temporary names and renamed into place.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from evvpr.io.atomic import atomic_output
from evvpr.edges.unet import EdgeUNet, UNetConfig
from evvpr.errors import EvvprError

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
    "git_state",
]

FORMAT = "evvpr-edge-checkpoint"
FORMAT_VERSION = 1


class CheckpointError(EvvprError, ValueError):
    """A checkpoint that is missing, corrupted, or does not match what was asked for."""


def checkpoint_paths(path: str | os.PathLike[str]) -> tuple[Path, Path]:
    """``(NAME.safetensors, NAME.json)`` for ``NAME``, ``NAME.safetensors`` or ``NAME.json``."""
    path = Path(path)
    if path.suffix in (".safetensors", ".json"):
        path = path.with_suffix("")
    return path.with_name(path.name + ".safetensors"), path.with_name(path.name + ".json")


def file_sha256(path: Path) -> str:
    """Hex SHA-256 of a file, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def git_state(where: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """``{"commit": sha or None, "dirty": bool or None}`` of the git checkout holding ``where``
    (by default the evvpr source tree); None values outside a git checkout."""
    where = Path(where) if where is not None else Path(__file__).resolve().parent
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=where, capture_output=True, text=True, timeout=10, check=True
        ).stdout.strip()
        status = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=where, capture_output=True, text=True, timeout=10, check=True,
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit or None, "dirty": bool(status.strip())}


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
    """

    model: EdgeUNet
    config: dict[str, Any]
    path: Path
    training_state: dict[str, torch.Tensor] | None = field(default=None, repr=False)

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
        Further JSON-serialisable keys (``input``, ``training``, ``data``, ...);
        ``format``, ``format_version``, ``architecture``, ``git`` (unless given)
        and ``sha256`` are filled in.
    training_state
        Extra tensors (keys prefixed ``optim.`` or ``rng.``) for resuming.

    Returns
    -------
    pathlib.Path
        The safetensors file.
    """
    from safetensors.torch import save_file

    st_path, json_path = checkpoint_paths(path)
    if not st_path.parent.is_dir():
        raise FileNotFoundError(f"{st_path.parent}: checkpoint folder does not exist")
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    for key, value in (training_state or {}).items():
        if not key.startswith(("optim.", "rng.")):
            raise ValueError(f"training-state keys must start with 'optim.' or 'rng.', found {key!r}")
        tensors[key] = value.detach().cpu().contiguous()
    architecture = model.config.to_dict()
    meta = {"format": FORMAT, "format_version": str(FORMAT_VERSION), "architecture": json.dumps(architecture)}
    with atomic_output(st_path, overwrite=True) as tmp:
        save_file(tensors, os.fspath(tmp), metadata=meta)
    document = dict(config or {})
    document.update(
        {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "architecture": architecture,
            "has_training_state": bool(training_state),
            "sha256": file_sha256(st_path),
        }
    )
    document.setdefault("git", git_state())
    text = json.dumps(document, indent=2, sort_keys=False) + "\n"
    with atomic_output(json_path, overwrite=True) as tmp:
        tmp.write_text(text)
    return st_path


def read_checkpoint_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The JSON sidecar of a checkpoint, checked for format (not the weights)."""
    st_path, json_path = checkpoint_paths(path)
    if not json_path.is_file():
        raise CheckpointError(f"the checkpoint's JSON config {json_path.name} is missing", path=json_path)
    try:
        document = json.loads(json_path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"not valid JSON ({exc})", path=json_path) from None
    if not isinstance(document, dict) or document.get("format") != FORMAT:
        found = document.get("format") if isinstance(document, dict) else type(document).__name__
        raise CheckpointError(f"expected format {FORMAT!r}, found {found!r}", path=json_path)
    if document.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"expected format_version {FORMAT_VERSION}, found {document.get('format_version')!r}", path=json_path
        )
    return document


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
        If a file is missing, unreadable or corrupted (checksum), or the tensors do not
        match the architecture (or ``expect``); the message names what differs.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    st_path, json_path = checkpoint_paths(path)
    if not st_path.is_file():
        raise CheckpointError("checkpoint weights not found", path=st_path)
    document = read_checkpoint_config(json_path)
    try:
        architecture = UNetConfig.from_dict(document["architecture"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"invalid architecture in the config ({exc})", path=json_path) from None
    if expect is not None and architecture != expect:
        raise CheckpointError(f"holds architecture {architecture}, expected {expect}", path=json_path)
    digest = file_sha256(st_path)
    if document.get("sha256") != digest:
        raise CheckpointError(
            f"weights are corrupted or belong to another config: sha256 {digest[:12]}..., "
            f"the config expects {str(document.get('sha256'))[:12]}...",
            path=st_path,
        )
    try:
        tensors = load_file(os.fspath(st_path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"not a readable safetensors file ({exc})", path=st_path) from None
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
    return Checkpoint(model, document, st_path, state)


def export_checkpoint(src: str | os.PathLike[str], dst: str | os.PathLike[str], **extra: Any) -> Path:
    """Copy the weights and config of checkpoint ``src`` to ``dst`` without training state.

    ``extra`` keys are added to (or replace those of) the JSON config.
    """
    checkpoint = load_checkpoint(src)
    config = {k: v for k, v in checkpoint.config.items() if k not in ("sha256", "has_training_state")}
    config.update(extra)
    return save_checkpoint(dst, checkpoint.model, config=config)
