"""``evreconnet-s``: the retrained spiking Ev-ReconNet as an edge reconstructor.

:func:`register` adds ``evreconnet-s`` to :data:`evvpr.edges.registry.RECONSTRUCTORS`
(importing this module calls it; it does nothing if the name is there already).
The entry takes event tensors ``(N, T, H, W)`` (polarity tensors ``(N, 2T, H, W)``
for a network converted from a CNN on polarity images; under the ``"static"``
presentation the CNN's own input, for the shipped network its 6-bin polarity tensor
``(N, 12, H, W)``) and returns edge probabilities from
the spiking network (:func:`evvpr.snn.network.predict`), with the initial voltages
drawn from ``seed``. Its default weights are the checkpoint
``evvpr/edges/weights/evreconnet_s`` (:func:`evvpr.snn.train.save_network` format),
written by ``experiments/evreconnet_s/run.py --ship``.

This module imports no JAX until a reconstructor is loaded.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from evvpr.edges.registry import EVENT_INPUT_KINDS, RECONSTRUCTORS, ReconstructorSpec

__all__ = ["NAME", "SHIPPED_WEIGHTS", "SNNReconstructor", "load_snn_reconstructor", "register"]

NAME = "evreconnet-s"
SHIPPED_WEIGHTS = Path(__file__).resolve().parents[1] / "edges" / "weights" / "evreconnet_s"
"""Default checkpoint of ``evreconnet-s`` (``.safetensors`` + ``.json``)."""


class SNNReconstructor:
    """A converted spiking network behind the :class:`~evvpr.edges.registry.Reconstructor` protocol.

    Parameters
    ----------
    net : evvpr.snn.network.Network
    name
        Name recorded with outputs.
    dt_us, bins
        Event-tensor window half-width (microseconds) and bins the network was trained with.
    input_kind
        What the network is shown (:data:`~evvpr.edges.registry.EVENT_INPUT_KINDS`);
        None: the event tensor, or the polarity tensor for two channels per bin. A
        network under ``presentation = "static"`` takes its CNN's input: its kind and
        ``bins`` (the time bins of a stacked tensor, not the presented bins) are required.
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
    """

    def __init__(self, net, *, name: str = NAME, dt_us: int = 100_000, bins: int | None = None,
                 input_kind: str | None = None, batch_size: int = 1, seed: int = 0, mode: str = "spiking",
                 steps_per_bin: int | None = None, metadata: dict[str, Any] | None = None) -> None:
        if mode not in ("spiking", "rate"):
            raise ValueError(f"mode must be 'spiking' or 'rate', found {mode!r}")
        if steps_per_bin is not None:
            if isinstance(steps_per_bin, bool) or int(steps_per_bin) != steps_per_bin or steps_per_bin < 1:
                raise ValueError(f"steps_per_bin must be an integer >= 1, found {steps_per_bin!r}")
            net = net.with_steps_per_bin(int(steps_per_bin))
        self.net = net
        self.name = name
        self.dt_us = int(dt_us)
        static = net.config.presentation == "static"
        if static and (input_kind is None or bins is None):
            raise ValueError("a network under presentation = 'static' takes its CNN's input: "
                             "give its input_kind and bins")
        if input_kind is None:
            input_kind = "polarity_tensor" if net.in_channels == 2 else "event_tensor"
        if input_kind not in EVENT_INPUT_KINDS:
            raise ValueError(f"input_kind must be one of {EVENT_INPUT_KINDS}, found {input_kind!r}")
        self.input_kind = input_kind
        self.bins = int(net.config.bins if bins is None else bins)
        if not static and self.bins != net.config.bins:
            raise ValueError(f"bins = {self.bins} but the network takes {net.config.bins}")
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.mode = mode
        self.metadata = dict(metadata or {})

    @property
    def settings(self) -> dict[str, Any]:
        return {
            "dt_us": self.dt_us,
            "bins": self.bins,
            "snn": self.net.config.to_dict(),
            "mode": self.mode,
            "seed": self.seed,
            "git": self.metadata.get("git"),
            "sha256": self.metadata.get("sha256"),
        }

    def with_steps_per_bin(self, steps_per_bin: int) -> SNNReconstructor:
        """The same reconstructor simulated with ``steps_per_bin`` steps per bin."""
        return SNNReconstructor(self.net, name=self.name, dt_us=self.dt_us, bins=self.bins,
                                input_kind=self.input_kind, batch_size=self.batch_size, seed=self.seed, mode=self.mode,
                                steps_per_bin=steps_per_bin, metadata=self.metadata)

    def __call__(self, batch: np.ndarray) -> np.ndarray:
        import jax

        from evvpr.snn.network import predict

        batch = np.asarray(batch, dtype=np.float32)
        key = jax.random.key(self.seed)
        out = [predict(self.net, batch[i:i + self.batch_size], key=key, mode=self.mode)
               for i in range(0, len(batch), self.batch_size)]
        return np.concatenate(out) if out else np.zeros((0, *batch.shape[2:]), np.float32)


def load_snn_reconstructor(weights: str | os.PathLike[str] | None = None, *, name: str = NAME,
                           **options: Any) -> SNNReconstructor:
    """The ``evreconnet-s`` reconstructor from ``weights`` (default: the shipped checkpoint).

    Raises
    ------
    CheckpointError
        If the checkpoint is missing, corrupted or not an SNN checkpoint.
    """
    from evvpr.edges.checkpoint import CheckpointError, checkpoint_paths
    from evvpr.snn.train import load_network

    path = SHIPPED_WEIGHTS if weights is None else Path(weights)
    if weights is None and not checkpoint_paths(path)[0].is_file():
        raise CheckpointError(
            "evvpr ships no evreconnet-s weights in this installation; make them with "
            "`python experiments/evreconnet_s/run.py --ship` and pass the checkpoint path",
            path=checkpoint_paths(path)[0],
        )
    net, document = load_network(path)
    source = document.get("input", {})
    options = {"input_kind": source.get("kind"), "bins": source.get("bins"), **options}
    return SNNReconstructor(net, name=name, dt_us=source.get("dt_us", 100_000), metadata=document, **options)


def register() -> None:
    """Add ``evreconnet-s`` to the reconstructor registry (once)."""
    if NAME in RECONSTRUCTORS:
        return
    RECONSTRUCTORS.register(
        ReconstructorSpec(
            NAME,
            "Ev-ReconNet-S: the U-Net converted to spiking neurons and retrained, on the CNN's polarity tensor",
            "polarity_tensor",
            load_snn_reconstructor,
            "evvpr/edges/weights/evreconnet_s (converted from evreconnet-c, retrained on the synthetic world)",
        )
    )


register()
