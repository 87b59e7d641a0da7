"""The one checkpoint core of evvpr: tensors as safetensors, everything else as JSON.

A checkpoint ``NAME`` is two files side by side:

- ``NAME.safetensors``: the tensors, with ``format`` and ``format_version`` (and what
  the writer adds) in its metadata;
- ``NAME.json``: the document: ``format``, ``format_version``, ``sha256`` of the
  safetensors file, ``git`` (:func:`evvpr.provenance.git_state` of the code that wrote
  it, unless the writer gives one) and whatever the writer adds (architecture,
  ``input``, training record, ...).

Edge networks (``evvpr-edge-checkpoint``, :mod:`evvpr.edges.checkpoint`), spiking
networks (``evvpr-snn-checkpoint``, :mod:`evvpr.snn.checkpoint`) and NetVLAD
descriptors (``evvpr-vpr-checkpoint``, :mod:`evvpr.vpr.netvlad`) are thin layers over
:func:`save_tensors` and :func:`load_tensors`, which check existence, JSON validity,
format, version and checksum; the layers check their own architectures. Every
problem raises :class:`CheckpointError` naming the file and what was expected
against what was found. Both files are written through :mod:`evvpr.io.atomic`.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from evvpr.errors import EvvprError
from evvpr.inputs import InputSpec
from evvpr.io.atomic import atomic_output, refuse_existing

__all__ = [
    "CheckpointError",
    "checkpoint_paths",
    "file_sha256",
    "input_of",
    "load_tensors",
    "read_document",
    "save_tensors",
]


class CheckpointError(EvvprError, ValueError):
    """A checkpoint that is missing, corrupted, or does not match what was asked for."""


def checkpoint_paths(path: str | os.PathLike[str]) -> tuple[Path, Path]:
    """``(NAME.safetensors, NAME.json)`` for ``NAME``, ``NAME.safetensors`` or ``NAME.json``."""
    path = Path(path)
    if path.suffix in (".safetensors", ".json"):
        path = path.with_suffix("")
    return path.with_name(path.name + ".safetensors"), path.with_name(path.name + ".json")


def file_sha256(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a file, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _json_default(value: Any) -> Any:
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, InputSpec):
        return value.to_dict()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def _c_order(value: Any) -> np.ndarray:
    """``value`` as a C-ordered array of its own shape (0-d arrays stay 0-d)."""
    a = np.asarray(value)
    return a if a.flags.c_contiguous else a.copy(order="C")


def save_tensors(
    path: str | os.PathLike[str],
    tensors: Mapping[str, Any],
    *,
    format: str,
    format_version: int,
    document: Mapping[str, Any] | None = None,
    metadata: Mapping[str, str] | None = None,
    overwrite: bool = True,
) -> Path:
    """Write ``tensors`` and ``document`` as the checkpoint ``NAME``.

    Parameters
    ----------
    path
        ``NAME``, ``NAME.safetensors`` or ``NAME.json``; its folder must exist.
    tensors
        Name to array: numpy arrays, or torch tensors (then every value is written
        through torch; numpy values are converted without copying their bytes).
    format, format_version
        The kind of checkpoint, stored in both files.
    document
        JSON-serialisable keys of ``NAME.json`` (numpy scalars and arrays and
        :class:`~evvpr.inputs.InputSpec` values are converted). ``format``,
        ``format_version`` and ``sha256`` are filled in, ``git`` unless given.
    metadata
        Further string metadata of the safetensors header.
    overwrite
        Replace existing files; otherwise raise
        :class:`~evvpr.errors.DestinationExistsError` before writing anything.

    Returns
    -------
    pathlib.Path
        The safetensors file.
    """
    from evvpr.provenance import git_state

    st_path, json_path = checkpoint_paths(path)
    if not st_path.parent.is_dir():
        raise FileNotFoundError(f"{st_path.parent}: checkpoint folder does not exist")
    for p in (st_path, json_path):
        refuse_existing(p, overwrite)
    meta = {"format": format, "format_version": str(format_version), **(metadata or {})}
    if any(type(v).__module__.startswith("torch") for v in tensors.values()):
        import torch
        from safetensors.torch import save_file

        values = {k: (v if isinstance(v, torch.Tensor) else torch.from_numpy(_c_order(v))) for k, v in tensors.items()}
        values = {k: v.detach().cpu().contiguous() for k, v in values.items()}
    else:
        from safetensors.numpy import save_file

        values = {k: _c_order(v) for k, v in tensors.items()}
    with atomic_output(st_path, overwrite=overwrite) as tmp:
        save_file(values, os.fspath(tmp), metadata=meta)
    out = dict(document or {})
    out.update({"format": format, "format_version": format_version, "sha256": file_sha256(st_path)})
    out.setdefault("git", git_state())
    text = json.dumps(out, indent=2, default=_json_default) + "\n"
    with atomic_output(json_path, overwrite=overwrite) as tmp:
        tmp.write_text(text)
    return st_path


def read_document(
    path: str | os.PathLike[str],
    *,
    format: str | None = None,
    format_version: int | None = None,
    hints: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """The JSON document of checkpoint ``path`` (its tensors are not read).

    Parameters
    ----------
    path
        ``NAME``, ``NAME.safetensors`` or ``NAME.json``.
    format, format_version
        If given, the document's must equal them.
    hints
        Text added to the error when the document has the format of a key (e.g. how
        to convert a CNN checkpoint into the SNN one that was asked for).

    Raises
    ------
    CheckpointError
        If the JSON is missing, not valid, not an object, or of another format or version.
    """
    _, json_path = checkpoint_paths(path)
    if not json_path.is_file():
        raise CheckpointError(f"the checkpoint's JSON config {json_path.name} is missing", path=json_path)
    try:
        document = json.loads(json_path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"not valid JSON ({exc})", path=json_path) from None
    if not isinstance(document, dict):
        raise CheckpointError(f"expected a JSON object, found {type(document).__name__}", path=json_path)
    found = document.get("format")
    if format is not None and found != format:
        hint = (hints or {}).get(found, "")
        raise CheckpointError(f"expected format {format!r}, found {found!r}{hint}", path=json_path)
    if format_version is not None and document.get("format_version") != format_version:
        raise CheckpointError(
            f"expected format_version {format_version}, found {document.get('format_version')!r}", path=json_path
        )
    return document


def load_tensors(
    path: str | os.PathLike[str],
    *,
    format: str,
    format_version: int,
    framework: str = "numpy",
    hints: Mapping[str, str] | None = None,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The tensors and the document of checkpoint ``path``, checked.

    Parameters
    ----------
    path
        ``NAME``, ``NAME.safetensors`` or ``NAME.json``.
    format, format_version, hints
        As for :func:`read_document`.
    framework
        ``"numpy"`` (numpy arrays) or ``"pt"`` (torch tensors).

    Returns
    -------
    (dict, dict)
        Name to tensor, and the JSON document.

    Raises
    ------
    CheckpointError
        If a file is missing, the document is invalid or of another format, the
        weights' sha256 differs from the document's (corrupted, or another
        checkpoint's), or the safetensors file is unreadable.
    """
    from safetensors import SafetensorError

    if framework == "numpy":
        from safetensors.numpy import load_file
    elif framework == "pt":
        from safetensors.torch import load_file
    else:
        raise ValueError(f"framework must be 'numpy' or 'pt', found {framework!r}")
    st_path, json_path = checkpoint_paths(path)
    if not st_path.is_file():
        raise CheckpointError("checkpoint weights not found", path=st_path)
    document = read_document(json_path, format=format, format_version=format_version, hints=hints)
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
    return tensors, document


def input_of(document: Mapping[str, Any], path: str | os.PathLike[str]) -> InputSpec | None:
    """The :class:`~evvpr.inputs.InputSpec` stored under ``"input"`` in the document of
    checkpoint ``path``, or None if it has none; raises :class:`CheckpointError` naming
    the JSON file if the spec is invalid."""
    if "input" not in document:
        return None
    try:
        return InputSpec.from_dict(document["input"])
    except (TypeError, ValueError) as exc:
        raise CheckpointError(f"invalid input spec {document['input']!r} ({exc})",
                              path=checkpoint_paths(path)[1]) from None
