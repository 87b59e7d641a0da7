"""Checkpoints of spiking networks (format ``evvpr-snn-checkpoint``), over :mod:`evvpr.checkpoint`.

A checkpoint ``NAME`` is ``NAME.safetensors`` (``params.<op>.<weight|bias>``,
``scales.<name>``, and, for resuming, ``optim.<i>`` leaves of the optimiser state)
with ``NAME.json`` beside it (``format`` ``"evvpr-snn-checkpoint"``, the program,
the :class:`~evvpr.snn.network.SNNConfig`, ``input`` (the
:class:`~evvpr.inputs.InputSpec` the network reads), ``sha256`` of the weights,
``git`` and whatever the writer adds), written atomically. Loading checks the
checksum, that every tensor matches the program, and that weights are finite.
"""

from __future__ import annotations

import os
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np

from evvpr.checkpoint import CheckpointError, checkpoint_paths, input_of, load_tensors, read_document, save_tensors

__all__ = [
    "SNN_FORMAT",
    "SNN_FORMAT_VERSION",
    "load_network",
    "program_from_dicts",
    "read_network_config",
    "save_network",
]

SNN_FORMAT = "evvpr-snn-checkpoint"
SNN_FORMAT_VERSION = 1
_HINTS = {"evvpr-edge-checkpoint": " (a CNN checkpoint: convert it with converters.convert_checkpoint)"}


def program_from_dicts(items: list[dict[str, Any]]) -> tuple:
    """Ops from :meth:`Network.describe` dicts (raises ValueError on an unknown kind or field)."""
    from evvpr.snn.ops import Concat, Conv, ConvTranspose, CropTo, Neurons, PadTo, Pool

    kinds = {cls.__name__: cls for cls in (Conv, ConvTranspose, Neurons, Pool, Concat, PadTo, CropTo)}
    ops = []
    for item in items:
        item = dict(item)
        kind = item.pop("kind", None)
        if kind not in kinds:
            raise ValueError(f"unknown op kind {kind!r}; known: {sorted(kinds)}")
        cls = kinds[kind]
        names = {f.name for f in fields(cls)}
        if set(item) - names:
            raise ValueError(f"op {kind} has no fields {sorted(set(item) - names)}")
        ops.append(cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in item.items()}))
    return tuple(ops)


def save_network(path: str | os.PathLike[str], net, *, config: dict[str, Any] | None = None,
                 training_state: dict[str, np.ndarray] | None = None) -> Path:
    """Write ``net`` as a checkpoint ``NAME.safetensors`` + ``NAME.json`` (see the module notes).

    Parameters
    ----------
    path
        ``NAME`` or ``NAME.safetensors``; its folder must exist. Existing files are replaced.
    net : evvpr.snn.network.Network
    config
        Further JSON-serialisable keys (``input`` as an :class:`~evvpr.inputs.InputSpec`
        or its dict, ``source``, ``training``, ``data`` ...).
    training_state
        Extra arrays under keys starting with ``optim.`` (for resuming).

    Returns
    -------
    pathlib.Path
        The safetensors file.
    """
    from evvpr.snn.network import check_finite

    check_finite(net)
    tensors = {}
    for name, leaves in net.params.items():
        for key, value in leaves.items():
            tensors[f"params.{name}.{key}"] = np.ascontiguousarray(np.asarray(value, np.float32))
    for name, value in net.scales.items():
        tensors[f"scales.{name}"] = np.asarray(value, np.float32).reshape(())
    for key, value in (training_state or {}).items():
        if not key.startswith("optim."):
            raise ValueError(f"training-state keys must start with 'optim.', found {key!r}")
        tensors[key] = np.ascontiguousarray(np.asarray(value))
    document = dict(config or {})
    document.update({"program": net.describe(), "output": net.output, "snn": net.config.to_dict(),
                     "has_training_state": bool(training_state)})
    return save_tensors(path, tensors, format=SNN_FORMAT, format_version=SNN_FORMAT_VERSION, document=document)


def read_network_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The JSON sidecar of an SNN checkpoint, checked for its format."""
    return read_document(path, format=SNN_FORMAT, format_version=SNN_FORMAT_VERSION, hints=_HINTS)


def load_network(path: str | os.PathLike[str], *, expect=None, training_state: bool = False):
    """Load a network written by :func:`save_network`.

    Parameters
    ----------
    path
        ``NAME``, ``NAME.safetensors`` or ``NAME.json``.
    expect : Network, optional
        The stored program and tensor shapes must equal this network's.
    training_state
        Also return the ``optim.*`` arrays: ``(network, document, state)``.

    Returns
    -------
    (Network, dict) or (Network, dict, dict)
        The network and the JSON document.

    Raises
    ------
    CheckpointError
        If a file is missing, corrupted (checksum), not an SNN checkpoint, of another
        architecture than ``expect``, its tensors do not match its program, its input
        spec is invalid, or a weight is not finite.
    """
    import jax.numpy as jnp

    from evvpr.snn.network import Network, SNNConfig, TensorShapeError, check_finite
    from evvpr.snn.ops import LINEAR, Neurons

    st_path, json_path = checkpoint_paths(path)
    tensors, document = load_tensors(path, format=SNN_FORMAT, format_version=SNN_FORMAT_VERSION, hints=_HINTS)
    try:
        program = program_from_dicts(document["program"])
        config = SNNConfig.from_dict(document["snn"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"invalid program or settings in the config ({exc})", path=json_path) from None
    input_of(document, json_path)
    linear = [op.name for op in program if isinstance(op, LINEAR)]
    neurons = [op.name for op in program if isinstance(op, Neurons)]
    want = {f"params.{n}.{k}" for n in linear for k in ("weight", "bias")} | {f"scales.{n}" for n in ["input", *neurons]}
    have = {k for k in tensors if not k.startswith("optim.")}
    if want != have:
        raise CheckpointError(f"tensors do not match the program: missing {sorted(want - have)[:4]}, "
                              f"unexpected {sorted(have - want)[:4]}", path=st_path)
    params = {n: {k: jnp.asarray(tensors[f"params.{n}.{k}"]) for k in ("weight", "bias")} for n in linear}
    scales = {n: jnp.asarray(tensors[f"scales.{n}"]) for n in ["input", *neurons]}
    for op in program:
        if isinstance(op, LINEAR):
            w, b = params[op.name]["weight"], params[op.name]["bias"]
            if w.ndim != 4 or b.shape != (w.shape[3],):
                raise CheckpointError(f"layer {op.name!r}: weight {w.shape} and bias {b.shape} do not fit an HWIO "
                                      "kernel", path=st_path)
    net = Network(params, scales, program, config, document.get("output", ""))
    try:
        check_finite(net)
    except TensorShapeError as exc:
        raise CheckpointError(exc.message, path=st_path) from None
    if expect is not None:
        if expect.program != program:
            raise CheckpointError(
                f"holds another architecture: {len(program)} ops ({_summary(program)}), expected {len(expect.program)} "
                f"ops ({_summary(expect.program)})", path=json_path)
        for n, leaves in expect.params.items():
            for k, v in leaves.items():
                if tuple(v.shape) != tuple(params[n][k].shape):
                    raise CheckpointError(f"tensor {n}.{k} is {tuple(params[n][k].shape)}, the expected architecture "
                                          f"needs {tuple(v.shape)}", path=st_path)
    if training_state:
        state = {k: v for k, v in tensors.items() if k.startswith("optim.")}
        if not state:
            raise CheckpointError("holds weights only, no training state to resume from", path=st_path)
        return net, document, state
    return net, document


def _summary(program) -> str:
    from evvpr.snn.ops import LINEAR

    return ", ".join(op.name for op in program if isinstance(op, LINEAR))[:120]
