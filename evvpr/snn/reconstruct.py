"""``evreconnet-s``: the retrained spiking Ev-ReconNet as an edge reconstructor.

:data:`evvpr.edges.registry.RECONSTRUCTORS` lists ``evreconnet-s`` with
:func:`load_snn_reconstructor` as its loader (imported on first use), and routes SNN
checkpoint paths here by their format. The reconstructor reads the
:class:`~evvpr.inputs.InputSpec` its checkpoint stores: event tensors ``(N, T, H, W)``
(polarity tensors ``(N, 2T, H, W)`` for a network converted from a CNN on polarity
images; under the ``"static"`` presentation the CNN's own input, for the shipped
network its 6-bin polarity tensor ``(N, 12, H, W)``) and returns edge probabilities
from the spiking network (:func:`evvpr.snn.simulation.predict`), with the initial
voltages drawn from ``seed``. Its default weights are the checkpoint
``evvpr/edges/weights/evreconnet_s`` (:func:`evvpr.snn.checkpoint.save_network`
format), written by ``experiments/evreconnet_s/run.py --ship``.

This module imports no JAX until a reconstructor is loaded.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from evvpr.inputs import InputSpec, window_change

__all__ = ["NAME", "SHIPPED_WEIGHTS", "SNNReconstructor", "load_snn_reconstructor"]

NAME = "evreconnet-s"
SHIPPED_WEIGHTS = Path(__file__).resolve().parents[1] / "edges" / "weights" / "evreconnet_s"
"""Default checkpoint of ``evreconnet-s`` (``.safetensors`` + ``.json``)."""


class SNNReconstructor:
    """A converted spiking network behind the :class:`~evvpr.edges.registry.Reconstructor` protocol.

    Parameters
    ----------
    net : evvpr.snn.network.Network
    input
        What the network reads (an event :class:`~evvpr.inputs.InputSpec`). Under
        ``presentation = "static"`` it is the CNN's input, shown in each of the
        network's ``config.presented_bins`` presented bins: its channels must be the network's
        input channels. Otherwise it is a tensor of the network's ``config.presented_bins`` bins
        and ``in_channels`` channels per bin (2: the polarity tensor, 1: the event tensor).
    name
        Name recorded with outputs.
    batch_size
        Tensors simulated together.
    seed
        Seed of the initial voltages (the same seed gives the same edges).
    mode
        ``"spiking"`` (default) or ``"rate"`` (the rate twin).
    steps_per_bin
        Simulation steps per input bin (None: the network's own; the shipped
        ``evreconnet-s`` takes one 20 ms step per bin); the bin duration is kept
        (:meth:`~evvpr.snn.network.Network.with_steps_per_bin`), so cost grows with the steps.
    metadata
        The checkpoint's JSON document.

    Raises
    ------
    ValueError
        If ``input`` is not an event input the network can take, or an option is invalid.
    """

    __slots__ = ("net", "name", "input", "batch_size", "seed", "mode", "metadata")

    def __init__(self, net, *, input: InputSpec, name: str = NAME, batch_size: int = 1, seed: int = 0,
                 mode: str = "spiking", steps_per_bin: int | None = None,
                 metadata: dict[str, Any] | None = None) -> None:
        if mode not in ("spiking", "rate"):
            raise ValueError(f"mode must be 'spiking' or 'rate', found {mode!r}")
        if not isinstance(input, InputSpec) or not input.is_events:
            raise ValueError(f"a spiking network reads an event input (InputSpec), found {input!r}")
        if steps_per_bin is not None:
            if isinstance(steps_per_bin, bool) or int(steps_per_bin) != steps_per_bin or steps_per_bin < 1:
                raise ValueError(f"steps_per_bin must be an integer >= 1, found {steps_per_bin!r}")
            net = net.with_steps_per_bin(int(steps_per_bin))
        if net.config.presentation == "static":
            if input.channels != net.in_channels:
                raise ValueError(f"{name} (static presentation) takes its CNN's input of {net.in_channels} "
                                 f"channel(s); {input} has {input.channels}")
        else:
            per_bin = {"event_tensor": 1, "polarity_tensor": 2}.get(input.kind)
            if per_bin != net.in_channels or input.bins != net.config.presented_bins:
                want = "polarity_tensor" if net.in_channels == 2 else "event_tensor"
                raise ValueError(f"{name} takes the {want} in {net.config.presented_bins} bin(s) "
                                 f"({net.config.presentation} presentation); found {input}")
        self.net = net
        self.name = name
        self.input = input
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.mode = mode
        self.metadata = dict(metadata or {})

    @property
    def settings(self) -> dict[str, Any]:
        return {
            "input": self.input.to_dict(),
            "snn": self.net.config.to_dict(),
            "mode": self.mode,
            "seed": self.seed,
            "git": self.metadata.get("git"),
            "sha256": self.metadata.get("sha256"),
        }

    def _replace(self, **changes: Any) -> SNNReconstructor:
        kw = {"net": self.net, "input": self.input, "name": self.name, "batch_size": self.batch_size,
              "seed": self.seed, "mode": self.mode, "metadata": self.metadata, **changes}
        return SNNReconstructor(kw.pop("net"), **kw)

    def with_input(self, spec: InputSpec | None = None, **changes: Any) -> SNNReconstructor:
        """The same network reading ``spec``, or its input with ``changes`` (e.g.
        ``dt_us=15_000``); only the window half-width may change (ValueError otherwise)."""
        return self._replace(input=window_change(self.input, spec, name=self.name, **changes))

    def with_steps_per_bin(self, steps_per_bin: int) -> SNNReconstructor:
        """The same reconstructor simulated with ``steps_per_bin`` steps per bin."""
        return self._replace(steps_per_bin=steps_per_bin)

    def __call__(self, batch: np.ndarray) -> np.ndarray:
        import jax

        from evvpr.snn.simulation import predict

        batch = np.asarray(batch, dtype=np.float32)
        key = jax.random.key(self.seed)
        out = [predict(self.net, batch[i:i + self.batch_size], key=key, mode=self.mode)
               for i in range(0, len(batch), self.batch_size)]
        return np.concatenate(out) if out else np.zeros((0, *batch.shape[2:]), np.float32)


def load_snn_reconstructor(weights: str | os.PathLike[str] | None = None, *, name: str = NAME,
                           **options: Any) -> SNNReconstructor:
    """The ``evreconnet-s`` reconstructor from ``weights`` (default: the shipped checkpoint),
    reading the checkpoint's ``input``.

    Raises
    ------
    CheckpointError
        If the checkpoint is missing, corrupted, not an SNN checkpoint, or has no valid
        ``input``.
    ValueError
        If its ``input`` does not fit the network, or an option is invalid.
    """
    from evvpr.checkpoint import CheckpointError, checkpoint_paths, input_of
    from evvpr.snn.checkpoint import load_network

    path = SHIPPED_WEIGHTS if weights is None else Path(weights)
    st_path, json_path = checkpoint_paths(path)
    if weights is None and not st_path.is_file():
        raise CheckpointError(
            "evvpr ships no evreconnet-s weights in this installation; make them with "
            "`python experiments/evreconnet_s/run.py --ship` and pass the checkpoint path",
            path=st_path,
        )
    net, document = load_network(path)
    spec = input_of(document, json_path)
    if spec is None:
        raise CheckpointError("has no 'input' (the representation and window the network was trained on)",
                              path=json_path)
    return SNNReconstructor(net, input=spec, name=name, metadata=document, **options)
