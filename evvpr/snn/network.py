"""The converted spiking network: an immutable pytree of a program, its weights and its config.

A :class:`Network` is a straight-line *program* of ops (:mod:`evvpr.snn.ops`), each
reading named buffers (``"input"`` is the network input) and writing the buffer of
its own name, plus the arrays that the ops use: ``params`` (per linear op
``{"weight", "bias"}``, the trainable leaves) and ``scales`` (per neuron op its
firing-rate scale ``s`` in Hz per unit of activation, and ``"input"``, the scale at
which the input counts as spikes). The program and the :class:`SNNConfig` are static
(pytree metadata), so a network passes through ``jax.jit``, ``jax.grad`` and
``optax`` like any pytree. :mod:`converters` builds networks from torch modules.

Layout: arrays are NHWC inside; weights are HWIO (:mod:`evvpr.snn.ops`). The public
functions take NCHW images ``(N, C, H, W)`` (:mod:`evvpr.snn.rate`) and event tensors
``(N, T, H, W)`` as :mod:`evvpr.represent` makes them (:mod:`evvpr.snn.presentation`,
:mod:`evvpr.snn.simulation`); :mod:`evvpr.snn.counts` makes energy rows of a network.

Neurons (NengoDL's ``scale_firing_rates`` semantics): a :class:`~evvpr.snn.ops.Neurons`
op with scale ``s`` feeds its neuron the current ``J = s * x`` (``gain = s``) and
emits ``amplitude = 1 / s`` per unit of rate, so a rectified-linear rate neuron
computes ``relu(x)`` exactly as the CNN does and a spiking one fires at ``s * x`` Hz.
In the time loop each neuron's output passes through a
:data:`~evvpr.snn.synapses.Lowpass` synapse of ``SNNConfig.synapse_tau`` before any
other op reads it (NengoDL's converter ``synapse``).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from evvpr.errors import EvvprError
from evvpr.snn.neurons import NEURONS, STEP_S, NeuronModel
from evvpr.snn.ops import LINEAR, Neurons, Op, _source_map
from evvpr.snn.run import Readout

__all__ = ["PRESENTATIONS", "Network", "SNNConfig", "TensorShapeError", "check_finite"]

PRESENTATIONS = ("bins", "cumulative", "static")
"""What each presented bin holds (:attr:`SNNConfig.presentation`)."""

_OLD_KEYS = {"dt": "step_s", "bins": "presented_bins"}
"""Keys of :meth:`SNNConfig.to_dict` before the rename (shipped checkpoints store them)."""


class TensorShapeError(EvvprError, ValueError):
    """A network input of the wrong rank, number of bins or channels, or non-finite values."""


@dataclass(frozen=True)
class SNNConfig:
    """How a converted network runs (static; part of the network's identity).

    Parameters
    ----------
    neuron
        Name in :data:`~evvpr.snn.neurons.NEURONS` (``spiking_rectified_linear``,
        ``lif``, ``rectified_linear``, ``lif_rate``).
    neuron_params
        Extra neuron parameters as ``(name, value)`` pairs (e.g. ``(("tau_rc", 0.02),)``
        for LIF); gain and amplitude come from the firing-rate scales.
    synapse_tau
        Time constant of the lowpass synapse on every neuron output, s (0: none).
    step_s
        Simulation time step, s (Nengo's ``dt``).
    steps_per_bin
        Steps of ``step_s`` each presented bin is held.
    presented_bins
        Number of bins ``T`` presented one after another, each held for
        ``steps_per_bin`` steps. Under ``presentation = "bins"`` or ``"cumulative"``
        these are the time bins of the event tensor the network takes (its input's
        :attr:`~evvpr.inputs.InputSpec.bins`); under ``"static"`` the network's
        input, whatever time bins it has, is shown ``presented_bins`` times (the
        presentation lasts ``presented_bins * steps_per_bin`` steps).
    readout
        Output synapse and readout rule.
    input_norm
        ``"standardize"``: bin ``b_i`` of a tensor becomes ``(T b_i - mean(S)) / std(S)``
        with ``S = sum_i b_i`` over the tensor, so that the time average of the input
        is the standardised event-count image (what Ev-ReconNet-C sees); ``"scale"``:
        ``b_i * input_scale``.
    input_scale
        Factor of ``input_norm = "scale"``.
    presentation
        What bin ``i`` of the presentation shows: ``"bins"``, the events of bin ``i``
        alone; ``"cumulative"``, the running mean ``(b_0 + ... + b_i) / (i + 1)`` of
        the bins so far, before ``input_norm``, so the input holds every event seen
        since the window opened and the last bin shows the whole window at the
        CNN's scale (the standardised event-count image under ``"standardize"``);
        ``"static"``, the network's input ``(C, H, W)``, the CNN's, in every bin (so
        ``"standardize"`` standardises it over its pixels and channels, and
        ``"scale"`` with ``input_scale = 1`` presents it as it is).
    max_rate
        Firing rate, Hz, that the rate scaling aims at (recorded; the scales are in
        the network).
    normalization
        How the scales were set: ``"scalar"`` (every scale ``max_rate``, NengoDL's
        ``scale_firing_rates = max_rate``) or ``"data"`` (per layer ``max_rate`` over
        a percentile of its activations).
    percentile
        Percentile used by ``normalization = "data"``.
    """

    neuron: str = "spiking_rectified_linear"
    neuron_params: tuple[tuple[str, float], ...] = ()
    synapse_tau: float = 0.010
    step_s: float = STEP_S
    steps_per_bin: int = 10
    presented_bins: int = 10
    readout: Readout = Readout(tau=0.010, rule="mean")
    input_norm: str = "standardize"
    input_scale: float = 1.0
    presentation: str = "bins"
    max_rate: float = 100.0
    normalization: str = "scalar"
    percentile: float = 99.9

    def __post_init__(self) -> None:
        model = NEURONS.get(self.neuron)  # raises, listing the models
        known = set(model.params._fields) - {"gain", "amplitude"}
        pairs = tuple((str(k), float(v)) for k, v in self.neuron_params)
        bad = [k for k, _ in pairs if k not in known]
        if bad:
            raise ValueError(f"neuron {self.neuron!r} has no parameters {bad}; it takes {sorted(known)}")
        object.__setattr__(self, "neuron_params", pairs)
        if not (math.isfinite(self.synapse_tau) and self.synapse_tau >= 0):
            raise ValueError(f"synapse_tau must be >= 0 s, found {self.synapse_tau!r}")
        if not (math.isfinite(self.step_s) and self.step_s > 0):
            raise ValueError(f"step_s must be > 0 s, found {self.step_s!r}")
        for name in ("steps_per_bin", "presented_bins"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, found {value!r}")
            object.__setattr__(self, name, int(value))
        if isinstance(self.readout, Mapping):
            object.__setattr__(self, "readout", Readout(**self.readout))
        if self.input_norm not in ("standardize", "scale"):
            raise ValueError(f"input_norm must be 'standardize' or 'scale', found {self.input_norm!r}")
        if self.presentation not in PRESENTATIONS:
            raise ValueError(f"presentation must be one of {PRESENTATIONS}, found {self.presentation!r}")
        if not (math.isfinite(self.max_rate) and self.max_rate > 0):
            raise ValueError(f"max_rate must be > 0 Hz, found {self.max_rate!r}")
        if self.normalization not in ("scalar", "data"):
            raise ValueError(f"normalization must be 'scalar' or 'data', found {self.normalization!r}")
        if not 0 < self.percentile <= 100:
            raise ValueError(f"percentile must be in (0, 100], found {self.percentile!r}")

    @property
    def model(self) -> NeuronModel:
        return NEURONS.get(self.neuron)

    def to_dict(self) -> dict[str, Any]:
        return {
            "neuron": self.neuron,
            "neuron_params": dict(self.neuron_params),
            "synapse_tau": self.synapse_tau,
            "step_s": self.step_s,
            "steps_per_bin": self.steps_per_bin,
            "presented_bins": self.presented_bins,
            "readout": {"tau": self.readout.tau, "rule": self.readout.rule, "mean_steps": self.readout.mean_steps},
            "input_norm": self.input_norm,
            "input_scale": self.input_scale,
            "presentation": self.presentation,
            "max_rate": self.max_rate,
            "normalization": self.normalization,
            "percentile": self.percentile,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SNNConfig:
        """The config :meth:`to_dict` wrote; also reads the earlier keys ``dt`` (``step_s``)
        and ``bins`` (``presented_bins``) of checkpoints written before the rename."""
        d = dict(d)
        for old, new in _OLD_KEYS.items():
            if old in d:
                if new in d:
                    raise ValueError(f"{old!r} and {new!r} are the same setting; give {new!r} only")
                d[new] = d.pop(old)
        if "neuron_params" in d and isinstance(d["neuron_params"], Mapping):
            d["neuron_params"] = tuple(d["neuron_params"].items())
        return cls(**d)


@functools.partial(jax.tree_util.register_dataclass, data_fields=["params", "scales"],
                   meta_fields=["program", "config", "output"])
@dataclass(frozen=True)
class Network:
    """A converted network (see the module notes).

    Attributes
    ----------
    params
        ``{op name: {"weight": HWIO array, "bias": (C_out,) array}}`` of the linear ops.
    scales
        ``{neuron op name: s}`` firing-rate scales, Hz per unit, and ``"input"``.
    program
        The ops, in evaluation order.
    config
        How it runs.
    output
        Name of the output buffer (a logit map with one channel).
    """

    params: dict[str, dict[str, jax.Array]]
    scales: dict[str, jax.Array]
    program: tuple[Op, ...]
    config: SNNConfig = field(default_factory=SNNConfig)
    output: str = ""

    def __post_init__(self) -> None:
        if not self.output and self.program:
            object.__setattr__(self, "output", self.program[-1].name)

    @property
    def neuron_ops(self) -> tuple[Neurons, ...]:
        return tuple(op for op in self.program if isinstance(op, Neurons))

    @property
    def in_channels(self) -> int:
        """Channels of each input bin: those the first layer takes (2 for polarity tensors)."""
        return _in_channels(self)

    @property
    def tensor_channels(self) -> int:
        """Channels of the tensors the network takes: ``presented_bins x in_channels``, or
        ``in_channels`` (the CNN's input) under ``presentation = "static"``."""
        return self.in_channels * (1 if self.config.presentation == "static" else self.config.presented_bins)

    def with_config(self, **changes: Any) -> Network:
        """The same weights under a changed :class:`SNNConfig`."""
        return replace(self, config=replace(self.config, **changes))

    def with_steps_per_bin(self, steps_per_bin: int) -> Network:
        """The same continuous-time network discretised with ``steps_per_bin`` steps per bin.

        The bin duration ``step_s * steps_per_bin`` is kept, so ``step_s`` changes; fewer steps
        are proportionally cheaper and coarser. A readout over the last ``mean_steps``
        steps keeps its share of the bin.
        """
        k, old = int(steps_per_bin), self.config.steps_per_bin
        if k == old:
            return self
        mean_steps = self.config.readout.mean_steps
        if mean_steps is not None:
            mean_steps = max(1, round(mean_steps * k / old))
        readout = replace(self.config.readout, mean_steps=mean_steps)
        step_s = self.config.step_s * self.config.steps_per_bin / k
        return self.with_config(step_s=step_s, steps_per_bin=k, readout=readout)

    def with_scales(self, scales: Mapping[str, Any]) -> Network:
        """The same network with some firing-rate scales replaced."""
        merged = dict(self.scales)
        for key, value in scales.items():
            if key not in merged:
                raise KeyError(f"no scale {key!r}; the network has {sorted(merged)}")
            merged[key] = jnp.asarray(value, jnp.float32)
        return replace(self, scales=merged)

    def describe(self) -> list[dict[str, Any]]:
        """The program as JSON-ready dicts (``kind`` plus the op's fields)."""
        out = []
        for op in self.program:
            d = {"kind": type(op).__name__}
            for k, v in op.__dict__.items():
                d[k] = list(v) if isinstance(v, tuple) else v
            out.append(d)
        return out


def check_finite(net: Network) -> None:
    """Raise :class:`TensorShapeError` naming the first non-finite weight or scale."""
    for name, leaves in net.params.items():
        for key, value in leaves.items():
            if not bool(jnp.all(jnp.isfinite(value))):
                bad = int(np.size(value) - np.isfinite(np.asarray(value)).sum())
                raise TensorShapeError(f"layer {name!r}: {key} has {bad} non-finite value(s) (NaN or inf)")
    for name, value in net.scales.items():
        v = float(value)
        if not (math.isfinite(v) and v > 0):
            raise TensorShapeError(f"firing-rate scale {name!r} must be finite and > 0 Hz per unit, found {v!r}")


def _neuron_params(model: NeuronModel, config: SNNConfig, s):
    return model.params(**dict(config.neuron_params), gain=s, amplitude=1.0 / s)


def _in_channels(net: Network) -> int:
    for op in net.program:
        if isinstance(op, LINEAR) and "input" in _sources(net, op.src):
            w = net.params[op.name]["weight"]
            return int(w.shape[2]) * op.groups
    return 1


def _sources(net: Network, name: str) -> tuple[str, ...]:
    return _source_map(net.program)[name]
