"""The converted spiking network: an immutable pytree, its forward passes and its counts.

A :class:`Network` is a straight-line *program* of ops (:class:`Conv`,
:class:`ConvTranspose`, :class:`Neurons`, :class:`Pool`, :class:`Concat`,
:class:`PadTo`, :class:`CropTo`), each reading named buffers (``"input"`` is the
network input) and writing the buffer of its own name, plus the arrays that the
ops use: ``params`` (per linear op ``{"weight", "bias"}``, the trainable leaves)
and ``scales`` (per neuron op its firing-rate scale ``s`` in Hz per unit of
activation, and ``"input"``, the scale at which the input counts as spikes).
The program and the :class:`SNNConfig` are static (pytree metadata), so a network
passes through ``jax.jit``, ``jax.grad`` and ``optax`` like any pytree.
:mod:`converters` builds networks from torch modules.

Layout: arrays are NHWC inside (XLA's native convolution layout); weights are HWIO,
and a transposed convolution is stored as the forward convolution it equals (kernel
flipped, input dilated by the stride). The public functions take NCHW images
``(N, C, H, W)`` and event tensors ``(N, T, H, W)`` as :mod:`evvpr.represent`
makes them.

Neurons (NengoDL's ``scale_firing_rates`` semantics): a :class:`Neurons` op with
scale ``s`` feeds its neuron the current ``J = s * x`` (``gain = s``) and emits
``amplitude = 1 / s`` per unit of rate, so a rectified-linear rate neuron computes
``relu(x)`` exactly as the CNN does and a spiking one fires at ``s * x`` Hz. In the
time loop each neuron's output passes through a :data:`~evvpr.snn.synapses.Lowpass`
synapse of ``SNNConfig.synapse_tau`` before any other op reads it (NengoDL's
converter ``synapse``).

Pooling: ``Pool(mode="max")`` takes the maximum over the synapse-filtered outputs of
the neurons it pools (for rate neurons without synapses, exactly the CNN's max
pooling). A maximum of filtered traces is not a synaptic operation: a chip
computes it off the neuron cores. ``mode="avg"`` (NengoDL's ``max_to_avg_pool``)
is a linear op with weights ``1 / k^2`` that a chip can fold into the next layer.

Presentation (:func:`simulate`): the ``T`` bins of an event tensor are normalised
(:func:`prepare_input`) and presented one after another, each held for
``steps_per_bin`` steps of ``dt``; nothing is reset between bins. The ops that read
the input through no neurons (padding and the first convolution) are constant while
a bin is held and are computed once per bin (once per presentation when static).
Each presented bin holds that bin's events (``presentation = "bins"``), the running mean of the
bins so far (``"cumulative"``: the input accumulates the window's events, and the
last bin is what the CNN sees), or the CNN's own input in every bin (``"static"``:
NengoDL's way of presenting an image for ``T`` steps; the network then takes any
input the CNN takes, a stacked tensor of several time bins included). A bin has as
many channels as the first layer takes: one for the event tensor, two (OFF, ON) for
the polarity tensor of a network converted from a CNN on polarity images. The output
(the final convolution's logit) goes through the output synapse of
``SNNConfig.readout`` (:class:`~evvpr.snn.run.Readout`); the default rule is the
mean of the synapse output over every step of a bin, and the inference's logit is
that of the last bin. ``sigmoid`` of it is the edge probability.

Counting (``count=True``): per neuron op its spikes, and per linear or pooling op
the *activity* of its input summed over all steps, from which :func:`layer_counts`
makes :class:`~evvpr.energy.LayerCount` rows (synaptic events = activity x exact
fan-out). Activity is the number of spikes an input element sent; an input that is
not a spike train counts as the spikes it would be at its rate scale
(``|x| * s * dt`` per step): the network input at ``scales["input"]``, and a
transposed convolution's output (read by the next convolution without neurons in
between) at the scale of the neurons that feed it. A convolution after a pooling op
receives every spike of the pooled window (exact for average pooling, an upper
bound for max pooling).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from evvpr.errors import EvvprError
from evvpr.snn.neurons import DT, NEURONS, NeuronModel
from evvpr.snn.run import Readout, run
from evvpr.snn.synapses import LowpassParams, lowpass_init, lowpass_step

__all__ = [
    "MODES",
    "PRESENTATIONS",
    "Concat",
    "Conv",
    "ConvTranspose",
    "CropTo",
    "Network",
    "Neurons",
    "PadTo",
    "Pool",
    "SNNConfig",
    "SimResult",
    "TensorShapeError",
    "activations",
    "check_finite",
    "firing_rates",
    "init_state",
    "input_stats",
    "layer_counts",
    "make_cell",
    "predict",
    "prepare_input",
    "rate_forward",
    "simulate",
]

_DN = ("NHWC", "HWIO", "NHWC")
PRESENTATIONS = ("bins", "cumulative", "static")
"""What each presented bin holds (:attr:`SNNConfig.presentation`)."""
MODES = ("spiking", "rate", "surrogate")
"""Simulation modes: spiking neurons; their rate models; spiking forward with the rate derivative backward."""


class TensorShapeError(EvvprError, ValueError):
    """A network input of the wrong rank, number of bins or channels, or non-finite values."""


# ============================================================================ ops


@dataclass(frozen=True)
class Conv:
    """2-d convolution (cross-correlation, as ``torch.nn.Conv2d``) of buffer ``src``.

    ``padding`` is symmetric zero padding per axis (rows, columns). Weight HWIO
    ``(kh, kw, C_in / groups, C_out)``, bias ``(C_out,)``.
    """

    name: str
    src: str
    stride: tuple[int, int] = (1, 1)
    padding: tuple[int, int] = (0, 0)
    dilation: tuple[int, int] = (1, 1)
    groups: int = 1

    @property
    def inputs(self) -> tuple[str, ...]:
        return (self.src,)


@dataclass(frozen=True)
class ConvTranspose:
    """Transposed 2-d convolution with ``torch.nn.ConvTranspose2d``'s geometry.

    Output size per axis: ``(n - 1) * stride - 2 * padding + dilation * (k - 1) +
    output_padding + 1``. The weight is stored as the equivalent forward convolution
    kernel, HWIO ``(kh, kw, C_in / groups, C_out)``, spatially flipped.
    """

    name: str
    src: str
    stride: tuple[int, int] = (1, 1)
    padding: tuple[int, int] = (0, 0)
    output_padding: tuple[int, int] = (0, 0)
    dilation: tuple[int, int] = (1, 1)
    groups: int = 1

    @property
    def inputs(self) -> tuple[str, ...]:
        return (self.src,)


@dataclass(frozen=True)
class Neurons:
    """A population of the configured neuron model, one neuron per element of ``src``."""

    name: str
    src: str

    @property
    def inputs(self) -> tuple[str, ...]:
        return (self.src,)


@dataclass(frozen=True)
class Pool:
    """2-d pooling: ``mode = "max"`` (padding counts as -inf) or ``"avg"`` (sum / k^2, padding as 0)."""

    name: str
    src: str
    kernel: tuple[int, int] = (2, 2)
    stride: tuple[int, int] = (2, 2)
    padding: tuple[int, int] = (0, 0)
    mode: str = "max"

    @property
    def inputs(self) -> tuple[str, ...]:
        return (self.src,)


@dataclass(frozen=True)
class Concat:
    """Concatenation of buffers ``srcs`` along channels (``torch.cat(dim=1)``)."""

    name: str
    srcs: tuple[str, ...]

    @property
    def inputs(self) -> tuple[str, ...]:
        return self.srcs


@dataclass(frozen=True)
class PadTo:
    """Zero rows at the bottom and columns at the right up to a multiple of ``multiple``."""

    name: str
    src: str
    multiple: int

    @property
    def inputs(self) -> tuple[str, ...]:
        return (self.src,)


@dataclass(frozen=True)
class CropTo:
    """The top-left part of ``src`` with the height and width of buffer ``like``."""

    name: str
    src: str
    like: str

    @property
    def inputs(self) -> tuple[str, ...]:
        return (self.src, self.like)


Op = Conv | ConvTranspose | Neurons | Pool | Concat | PadTo | CropTo
LINEAR = (Conv, ConvTranspose)


# ========================================================================= config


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
    dt
        Time step, s.
    steps_per_bin
        Steps each input bin is held.
    bins
        Number of bins ``T`` the network takes.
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
    dt: float = DT
    steps_per_bin: int = 10
    bins: int = 10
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
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be > 0 s, found {self.dt!r}")
        for name in ("steps_per_bin", "bins"):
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
            "dt": self.dt,
            "steps_per_bin": self.steps_per_bin,
            "bins": self.bins,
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
        d = dict(d)
        if "neuron_params" in d and isinstance(d["neuron_params"], Mapping):
            d["neuron_params"] = tuple(d["neuron_params"].items())
        return cls(**d)


# ======================================================================== network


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
        """Channels of the tensors the network takes: ``bins x in_channels``, or
        ``in_channels`` (the CNN's input) under ``presentation = "static"``."""
        return self.in_channels * (1 if self.config.presentation == "static" else self.config.bins)

    def with_config(self, **changes: Any) -> Network:
        """The same weights under a changed :class:`SNNConfig`."""
        return replace(self, config=replace(self.config, **changes))

    def with_steps_per_bin(self, steps_per_bin: int) -> Network:
        """The same continuous-time network discretised with ``steps_per_bin`` steps per bin.

        The bin duration ``dt * steps_per_bin`` is kept, so ``dt`` changes; fewer steps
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
        return self.with_config(dt=self.config.dt * self.config.steps_per_bin / k, steps_per_bin=k, readout=readout)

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


# ==================================================================== evaluation


def _pads(size: int, multiple: int) -> int:
    return (-size) % multiple


def _conv(x, w, b, op: Conv):
    y = lax.conv_general_dilated(x, w.astype(x.dtype), op.stride, [(p, p) for p in op.padding],
                                 rhs_dilation=op.dilation, feature_group_count=op.groups, dimension_numbers=_DN)
    return y + b.astype(x.dtype)


def _conv_transpose(x, w, b, op: ConvTranspose):
    if _tiles(w.shape[:2], op):
        # kernel == stride, no padding: each input pixel writes its own k x k tile, one
        # matmul instead of a convolution over the stride-dilated input (mostly zeros)
        (kh, kw), (n, h, width, _) = w.shape[:2], x.shape
        y = jnp.einsum("nijc,abco->niajbo", x, w[::-1, ::-1].astype(x.dtype))
        return y.reshape(n, h * kh, width * kw, w.shape[-1]) + b.astype(x.dtype)
    lo, hi = [], []
    for k, s, p, q, d in zip(w.shape[:2], op.stride, op.padding, op.output_padding, op.dilation):
        lo.append(d * (k - 1) - p)
        hi.append(d * (k - 1) - p + q)
    y = lax.conv_general_dilated(
        x, w.astype(x.dtype), (1, 1), [(max(a, 0), max(c, 0)) for a, c in zip(lo, hi)],
        lhs_dilation=op.stride, rhs_dilation=op.dilation, feature_group_count=op.groups, dimension_numbers=_DN,
    )
    rows = slice(max(-lo[0], 0), y.shape[1] - max(-hi[0], 0))
    cols = slice(max(-lo[1], 0), y.shape[2] - max(-hi[1], 0))
    return y[:, rows, cols, :] + b.astype(x.dtype)


def _tiles(kernel, op) -> bool:
    """Whether ``op`` cuts its input (or output) into disjoint ``kernel`` tiles exactly."""
    return (tuple(kernel) == tuple(op.stride) and not any(op.padding) and not any(getattr(op, "output_padding", ()))
            and all(d == 1 for d in getattr(op, "dilation", (1, 1))) and getattr(op, "groups", 1) == 1)


def _pool(x, op: Pool, mode: str | None = None):
    mode = op.mode if mode is None else mode
    (kh, kw), (n, h, w, c) = op.kernel, x.shape
    if _tiles(op.kernel, op) and h % kh == 0 and w % kw == 0:
        # disjoint windows: a reshape and a reduction (the same values as reduce_window;
        # a maximum's gradient is shared among tied inputs instead of going to one)
        tiles = x.reshape(n, h // kh, kh, w // kw, kw, c)
        if mode == "max":
            return tiles.max(axis=(2, 4))
        total = tiles.sum(axis=(2, 4))
        return total if mode == "sum" else total / (kh * kw)
    window = (1, *op.kernel, 1)
    strides = (1, *op.stride, 1)
    pads = ((0, 0), *((p, p) for p in op.padding), (0, 0))
    if mode == "max":
        return lax.reduce_window(x, -jnp.inf, lax.max, window, strides, pads)
    total = lax.reduce_window(x, 0.0, lax.add, window, strides, pads)
    return total if mode == "sum" else total / (op.kernel[0] * op.kernel[1])


def _evaluate(program, weights, x, neuron_fn, *, collect: bool = False):
    """Run ``program`` once; ``neuron_fn(op, value)`` gives each neuron op's output.

    ``x`` is the input, or a dict of buffers already computed (:func:`_hold`), whose
    ops are skipped."""
    bufs = dict(x) if isinstance(x, dict) else {"input": x}
    for op in program:
        if op.name in bufs:
            continue
        if isinstance(op, Conv):
            out = _conv(bufs[op.src], weights[op.name]["weight"], weights[op.name]["bias"], op)
        elif isinstance(op, ConvTranspose):
            out = _conv_transpose(bufs[op.src], weights[op.name]["weight"], weights[op.name]["bias"], op)
        elif isinstance(op, Neurons):
            out = neuron_fn(op, bufs[op.src])
        elif isinstance(op, Pool):
            out = _pool(bufs[op.src], op)
        elif isinstance(op, Concat):
            out = jnp.concatenate([bufs[s] for s in op.srcs], axis=-1)
        elif isinstance(op, PadTo):
            v = bufs[op.src]
            out = jnp.pad(v, ((0, 0), (0, _pads(v.shape[1], op.multiple)), (0, _pads(v.shape[2], op.multiple)), (0, 0)))
        elif isinstance(op, CropTo):
            like = bufs[op.like]
            out = bufs[op.src][:, : like.shape[1], : like.shape[2], :]
        else:  # pragma: no cover - programs are built from the op types above
            raise TypeError(f"unknown op {op!r}")
        bufs[op.name] = out
    return bufs if collect else bufs[program[-1].name]


def _held_ops(program) -> tuple[Op, ...]:
    """The ops that read the input through no neurons (padding, the first convolution):
    constant while a bin is held, so :func:`simulate` computes them once per bin."""
    held, ops = {"input"}, []
    for op in program:
        if not isinstance(op, Neurons) and all(src in held for src in op.inputs):
            held.add(op.name)
            ops.append(op)
    return tuple(ops)


@functools.partial(jax.jit, static_argnames=("program", "static"))
def _hold(program, weights, x, static: bool):
    """The held buffers (``"input"`` and :func:`_held_ops`) of presented bins ``x``
    ``(T, N, H, W, C)``, each ``(T, N, ...)``: computed on the first bin alone when every
    bin is the same (``static``), on all bins in one batch otherwise."""
    shown = x[:1] if static else x
    bufs = _evaluate(_held_ops(program), weights, shown.reshape(-1, *x.shape[2:]), None, collect=True)
    t, n = x.shape[:2]
    return {name: jnp.broadcast_to(v.reshape(shown.shape[0], n, *v.shape[1:]), (t, n, *v.shape[1:]))
            for name, v in bufs.items()}


def _neuron_params(model: NeuronModel, config: SNNConfig, s):
    return model.params(**dict(config.neuron_params), gain=s, amplitude=1.0 / s)


def _to_nhwc(images, what: str, channels: int | None = None):
    x = jnp.asarray(images)
    if x.ndim != 4:
        raise TensorShapeError(f"expected {what} of shape (N, C, H, W), found shape {tuple(x.shape)}")
    if channels is not None and x.shape[1] != channels:
        raise TensorShapeError(f"the network takes {channels} input channel(s), found {x.shape[1]} "
                               f"(shape {tuple(x.shape)})")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.float32)
    return jnp.transpose(x, (0, 2, 3, 1))


def _in_channels(net: Network) -> int:
    for op in net.program:
        if isinstance(op, LINEAR) and "input" in _sources(net, op.src):
            w = net.params[op.name]["weight"]
            return int(w.shape[2]) * op.groups
    return 1


@functools.cache
def _source_map(program) -> dict[str, tuple[str, ...]]:
    """For each buffer, the buffers it is a pass-through of (pad, crop, concat)."""
    out: dict[str, tuple[str, ...]] = {"input": ("input",)}
    for op in program:
        if isinstance(op, (PadTo, CropTo)):
            out[op.name] = out[op.src]
        elif isinstance(op, Concat):
            out[op.name] = tuple(s for src in op.srcs for s in out[src])
        else:
            out[op.name] = (op.name,)
    return out


def _sources(net: Network, name: str) -> tuple[str, ...]:
    return _source_map(net.program)[name]


def rate_forward(net: Network, images) -> jax.Array:
    """One evaluation with the rate models of the neurons and no synapses: the CNN.

    With rectified-linear neurons and ``mode = "max"`` pooling this is the torch
    CNN's forward pass (``(1 / s) * relu(s * x)`` in place of ``relu(x)``).

    Parameters
    ----------
    net
        The network.
    images : (N, C, H, W) array
        Inputs as the CNN takes them (not normalised here).

    Returns
    -------
    (N, 1, H, W) float32 jax.Array
        Logits.
    """
    return _rate_forward(net, _to_nhwc(images, "images", _in_channels(net)))


@jax.jit
def _rate_forward(net, x):
    model = NEURONS.get(net.config.model.rate_model)
    y = _evaluate(net.program, net.params, x,
                  lambda op, v: model.rates(v, _neuron_params(model, net.config, net.scales[op.name])))
    return jnp.transpose(y, (0, 3, 1, 2))


def activations(net: Network, images) -> dict[str, jax.Array]:
    """Every buffer of a :func:`rate_forward` pass, NHWC, by op name (plus ``"input"``)."""
    x = _to_nhwc(images, "images", _in_channels(net))
    return _activations(net, x)


@jax.jit
def _activations(net, x):
    model = NEURONS.get(net.config.model.rate_model)
    return _evaluate(net.program, net.params, x,
                     lambda op, v: model.rates(v, _neuron_params(model, net.config, net.scales[op.name])),
                     collect=True)


# ===================================================================== time loop


def prepare_input(net: Network | SNNConfig, tensor, *, stats=None) -> jax.Array:
    """Event tensors as the network is presented them: ``(T, N, H, W, C)`` float32.

    Parameters
    ----------
    net
        The network (or its config, for networks of one input channel): number of
        bins, input channels ``C`` per bin (those of its first layer) and ``input_norm``.
    tensor : (N, T C, H, W) or (T C, H, W) array
        Event tensors: :func:`evvpr.represent.event_tensor` (``C = 1``), or
        :func:`evvpr.represent.polarity_tensor` with the channels of each bin
        together (``C = 2``: OFF and ON of bin 0, then of bin 1, ...). Under
        ``presentation = "static"``, ``(N, C, H, W)``: the CNN's input, shown in each of the ``T`` bins.
    stats : (N, 2) array, optional
        ``input_norm = "standardize"`` only: the mean and standard deviation of each
        tensor's bin sum to use instead of those of ``tensor`` (:func:`input_stats` of
        the whole frames, when ``tensor`` holds crops of them).

    Raises
    ------
    TensorShapeError
        If the rank is wrong or the number of bins times channels is not the network's.
    """
    config, x = _check_tensor(net, tensor)
    if config.input_norm == "standardize":
        stats = _stats(x) if stats is None else jnp.asarray(stats, jnp.float32).reshape(-1, 2)
        if stats.shape[0] != x.shape[0]:
            raise TensorShapeError(f"stats has {stats.shape[0]} rows for {x.shape[0]} tensors")
    if config.presentation == "cumulative":
        x = _running_mean(x)
    if config.input_norm == "scale":
        return _scaled(x, float(config.input_scale))
    return _standardised(x, stats)


def _check_tensor(net: Network | SNNConfig, tensor) -> tuple[SNNConfig, jax.Array]:
    """The config and the tensors as ``(N, T, C, H, W)`` float32."""
    config, channels = (net.config, _in_channels(net)) if isinstance(net, Network) else (net, 1)
    x = jnp.asarray(tensor)
    if x.ndim == 3:
        x = x[None]
    if x.ndim != 4:
        raise TensorShapeError(f"expected event tensors of shape (N, T, H, W) or (T, H, W), found {tuple(x.shape)}")
    if config.presentation == "static":
        if x.shape[1] != channels:
            raise TensorShapeError(f"the network is shown its CNN's input of {channels} channel(s) in every bin, "
                                   f"found {x.shape[1]} (shape {tuple(x.shape)})")
        x = x.astype(jnp.float32)[:, None]
        return config, jnp.broadcast_to(x, (x.shape[0], config.bins, *x.shape[2:]))
    if x.shape[1] != config.bins * channels:
        per_bin = f" x {channels} channels" if channels > 1 else ""
        raise TensorShapeError(
            f"the network takes event tensors of T = {config.bins} bins{per_bin}, found {x.shape[1]} "
            f"(shape {tuple(x.shape)})"
        )
    return config, x.astype(jnp.float32).reshape(x.shape[0], config.bins, channels, *x.shape[2:])


def input_stats(net: Network | SNNConfig, tensor) -> jax.Array:
    """Mean and standard deviation of each tensor's bin sum ``S = sum_i b_i`` (over its
    pixels and channels): ``(N, 2)``."""
    return _stats(_check_tensor(net, tensor)[1])


@jax.jit
def _stats(x):
    total = x.sum(axis=1)
    return jnp.stack([total.mean(axis=(1, 2, 3)), total.std(axis=(1, 2, 3))], axis=1)


@jax.jit
def _running_mean(x):
    return jnp.cumsum(x, axis=1) / jnp.arange(1, x.shape[1] + 1, dtype=x.dtype)[None, :, None, None, None]


@jax.jit
def _standardised(x, stats):
    mean, std = stats[:, 0, None, None, None, None], stats[:, 1, None, None, None, None]
    x = jnp.where(std > 0, (x.shape[1] * x - mean) / jnp.where(std > 0, std, 1), 0.0)
    return jnp.transpose(x, (1, 0, 3, 4, 2))


@functools.partial(jax.jit, static_argnames=("scale",))
def _scaled(x, scale):
    return jnp.transpose(x * scale, (1, 0, 3, 4, 2))


def _spiking_rate_grad(model: NeuronModel, rate_model: NeuronModel, dt: float):
    """``model.step`` forward, the derivative of ``rate_model.rates`` backward (KerasSpiking's rule)."""

    @jax.custom_vjp
    def inner(x, state, params):
        return model.step(x, state, params, dt)

    def fwd(x, state, params):
        return model.step(x, state, params, dt), (x, state, params)

    def bwd(res, cotangent):
        x, state, params = res
        g_out, _ = cotangent
        _, vjp = jax.vjp(lambda v: rate_model.rates(v, params), x)
        (g_x,) = vjp(g_out)
        return g_x, jax.tree.map(jnp.zeros_like, state), jax.tree.map(jnp.zeros_like, params)

    inner.defvjp(fwd, bwd)

    def step(x, state, params):
        return inner(x, state, jax.tree.map(lambda v: jnp.asarray(v, x.dtype), params))

    return step


def _select(output):
    return output[0]


def _count(output, state, params):
    return output[1]


@functools.cache
def make_cell(program: tuple[Op, ...], config: SNNConfig, mode: str = "spiking", count: bool = False,
              remat: bool = False):
    """The one-step cell of a network for :func:`evvpr.snn.run.run` (cached).

    ``cell(x, state, params) -> (output, state)`` with ``x`` the buffers of one held
    bin (``{"input": (N, H, W, C), ...}``, :func:`_hold`: the ops that read the input
    through no neurons are computed once per bin, not per step), ``state`` from
    :func:`init_state` and ``params = (weights, scales)``. The output is the logit ``(N, H, W, 1)``, or ``(logit, taps)`` with
    ``count=True`` (spikes per neuron op as ``"spikes/<op>"``, input activity per
    linear and pooling op under the op's name). ``mode``: see :data:`MODES`.
    ``remat`` recomputes the step in the backward pass instead of storing it.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, found {mode!r}")
    spiking_model = config.model
    rate_model = NEURONS.get(spiking_model.rate_model)
    if mode == "rate" or not spiking_model.spiking:
        model, step = rate_model, functools.partial(_step, rate_model, config.dt)
    elif mode == "surrogate":
        model, step = spiking_model, _spiking_rate_grad(spiking_model, rate_model, config.dt)
    else:
        model, step = spiking_model, functools.partial(_step, spiking_model, config.dt)
    syn = LowpassParams(config.synapse_tau)
    dt = config.dt
    sources = _source_map(program)

    def body(x, state, params):
        weights, scales = params
        new_state, raw = {}, {}

        def neuron_fn(op, v):
            s = scales[op.name]
            nstate, sstate = state[op.name]
            out, nstate = step(v, nstate, _neuron_params(model, config, s))
            raw[op.name] = out
            y, sstate = lowpass_step(out, sstate, syn, dt) if config.synapse_tau > 0 else (out, sstate)
            new_state[op.name] = (nstate, sstate)
            return y

        bufs = _evaluate(program, weights, x, neuron_fn, collect=True)
        y = bufs[program[-1].name]
        if not count:
            return y, new_state
        taps = _taps(program, bufs, raw, scales, dt, model.spiking and mode != "rate", sources)
        return (y, taps), new_state

    cell = jax.checkpoint(body) if remat else body
    return cell


def _step(model, dt, x, state, params):
    return model.step(x, state, params, dt)


def _scale_of(program, sources, scales, name):
    """Rate scale at which buffer ``name`` counts as spikes."""
    ops = {op.name: op for op in program}
    while True:
        src = sources[name][0]
        if src == "input" or isinstance(ops[src], Neurons):
            return scales[src]
        name = ops[src].inputs[0]


def _taps(program, bufs, raw, scales, dt, spiking, sources):
    ops = {op.name: op for op in program}
    activity: dict[str, jax.Array] = {}

    def act(name):
        if name in activity:
            return activity[name]
        op = ops.get(name)
        if name == "input":
            a = jnp.abs(bufs[name]) * (scales["input"] * dt)
        elif isinstance(op, Neurons):
            a = jnp.abs(raw[name]) * (scales[name] * dt)
            a = jnp.round(a) if spiking else a
        elif isinstance(op, Pool):
            a = _pool(act(op.src), op, "sum")
        elif isinstance(op, Concat):
            a = jnp.concatenate([act(s) for s in op.srcs], axis=-1)
        elif isinstance(op, PadTo):
            a = jnp.pad(act(op.src), ((0, 0), (0, bufs[name].shape[1] - bufs[op.src].shape[1]),
                                      (0, bufs[name].shape[2] - bufs[op.src].shape[2]), (0, 0)))
        elif isinstance(op, CropTo):
            a = act(op.src)[:, : bufs[name].shape[1], : bufs[name].shape[2], :]
        else:  # a linear op's output read without neurons in between
            a = jnp.abs(bufs[name]) * (_scale_of(program, sources, scales, op.src) * dt)
        activity[name] = a
        return a

    taps = {}
    for op in program:
        if isinstance(op, (Conv, ConvTranspose, Pool)):
            taps[op.name] = act(op.src)
        elif isinstance(op, Neurons):
            taps["spikes/" + op.name] = act(op.name)
    return taps


def init_state(net: Network, shape: tuple[int, int, int], *, key: jax.Array | None, mode: str = "spiking"):
    """Initial cell state for inputs of ``(N, H, W)``: neuron voltages uniform in [0, 1)
    from ``key`` (zeros without a key; one draw of every layer's voltages, in program
    order), refractory times and synapses at 0. ``{op name: (neuron state, LowpassState)}``."""
    return _init_state(net, None if key is None else key, tuple(int(s) for s in shape), mode)


@functools.partial(jax.jit, static_argnames=("shape", "mode"))
def _init_state(net, key, shape, mode):
    x = jax.ShapeDtypeStruct((*shape, _in_channels(net)), jnp.float32)
    shapes = jax.eval_shape(_activations.__wrapped__, net, x)
    model = net.config.model if mode != "rate" else NEURONS.get(net.config.model.rate_model)
    ops = net.neuron_ops
    sizes = [math.prod(shapes[op.name].shape) for op in ops]
    draws = None
    if key is not None and ops and "voltage" in getattr(model.init_state((1,)), "_fields", ()):
        draws = jax.random.uniform(key, (sum(sizes),), jnp.float32, 0.0, 1.0)  # one draw for all layers
    state, start = {}, 0
    for op, size in zip(ops, sizes):
        s = shapes[op.name].shape
        neuron = model.init_state(s, dtype=jnp.float32)
        if draws is not None:
            neuron = neuron._replace(voltage=draws[start:start + size].reshape(s))
        start += size
        state[op.name] = (neuron, lowpass_init(s, dtype=jnp.float32))
    return state


class SimResult(NamedTuple):
    """What :func:`simulate` returns.

    Attributes
    ----------
    logits : (N, 1, H, W) jax.Array
        Readout of the last bin (the inference's output).
    outputs : (T, N, 1, H, W) jax.Array
        Readout of every bin.
    counts : dict
        With ``count=True``: ``"spikes/<op>"`` spikes per neuron and ``<op>`` input
        activity of each linear and pooling op, summed over all steps, NHWC; else ``{}``.
    steps : int
        Steps simulated (``T * steps_per_bin``).
    trace : (T, steps_per_bin, N, 1, H, W) jax.Array or None
        Readout synapse output at every step (``record_steps=True``).
    """

    logits: jax.Array
    outputs: jax.Array
    counts: dict
    steps: int
    trace: jax.Array | None = None


def simulate(net: Network, tensor, *, key: jax.Array | None = None, mode: str = "spiking", count: bool = False,
             steps_per_bin: int | None = None, record_steps: bool = False, remat: bool = False,
             prepared: bool = False, unroll: bool = False) -> SimResult:
    """Present event tensors to the network over time (see the module notes).

    Parameters
    ----------
    net
        The network.
    tensor : (N, T C, H, W) or (T C, H, W) array
        Event tensors (:func:`prepare_input`); with ``prepared=True`` already
        :func:`prepare_input`'s output.
    key
        JAX key of the initial voltages (uniform in [0, 1)); None starts them at 0.
    mode
        ``"spiking"``, ``"rate"`` (the rate models in the same loop, synapses
        included) or ``"surrogate"`` (spiking forward, rate derivative backward).
    count
        Record spikes and input activity (:func:`layer_counts` uses them).
    steps_per_bin
        Overrides ``net.config.steps_per_bin``.
    record_steps
        Also return the readout at every step.
    remat
        Recompute steps in the backward pass (training memory).
    prepared
        ``tensor`` is already :func:`prepare_input`'s output ``(T, N, H, W, C)``.
    unroll
        Straight-line time loop (:func:`evvpr.snn.run.run`): faster gradients on CPU.

    Returns
    -------
    SimResult
    """
    x = tensor if prepared else prepare_input(net, tensor)
    k = net.config.steps_per_bin if steps_per_bin is None else int(steps_per_bin)
    cell = make_cell(net.program, net.config, mode, count, remat)
    state = init_state(net, x.shape[1:4], key=key, mode=mode)
    held = _hold(net.program, net.params, x, net.config.presentation == "static")
    res = run(cell, held, state, (net.params, net.scales), steps_per_bin=k, readout=net.config.readout,
              dt=net.config.dt, select=_select if count else _identity, count=_count if count else None,
              record_steps=record_steps, unroll=unroll)
    outputs = jnp.transpose(res.outputs, (0, 1, 4, 2, 3))
    trace = None if res.trace is None else jnp.transpose(res.trace, (0, 1, 2, 5, 3, 4))
    return SimResult(outputs[-1], outputs, res.counts, res.steps, trace)


def _identity(output):
    return output


def predict(net: Network, tensor, *, key: jax.Array | None = None, mode: str = "spiking") -> np.ndarray:
    """Edge probabilities ``sigmoid(logit)`` of event tensors, float32 numpy ``(N, H, W)``."""
    logits = simulate(net, tensor, key=key, mode=mode).logits
    return np.asarray(jax.nn.sigmoid(logits)[:, 0], dtype=np.float32)


# ======================================================================== counts


def firing_rates(net: Network, counts: Mapping[str, Any], steps: int) -> dict[str, float]:
    """Mean firing rate, Hz, of each neuron op over a run of ``steps`` steps (mean over the batch)."""
    seconds = steps * net.config.dt
    return {op.name: float(np.mean(np.asarray(counts["spikes/" + op.name]))) / seconds for op in net.neuron_ops}


def layer_counts(net: Network, image_size: tuple[int, int], *, counts: Mapping[str, Any] | None = None,
                 steps: int | None = None) -> list:
    """Per-layer :class:`~evvpr.energy.LayerCount` rows of one inference on ``(H, W)`` images.

    Connections and neuron updates follow :mod:`evvpr.energy`'s counting rules. With
    ``counts`` (from ``simulate(count=True)``, averaged over the batch) and
    ``steps``, each linear and pooling row also gets ``synaptic_events`` (input
    activity x exact fan-out) and ``input_rate_hz`` (mean input activity per
    element per second), for ``estimate(mode="measured")`` and
    ``estimate(mode="keras-spiking")`` on spiking devices.
    """
    from evvpr import energy

    h, w = int(image_size[0]), int(image_size[1])
    x = jax.ShapeDtypeStruct((1, h, w, _in_channels(net)), jnp.float32)
    shapes = {k: v.shape for k, v in jax.eval_shape(lambda n, v: _activations(n, v), net, x).items()}
    seconds = None if steps is None else steps * net.config.dt

    def chw(shape):
        return (int(shape[3]), int(shape[1]), int(shape[2]))

    def measured(name, fan):
        if counts is None:
            return {}
        a = np.asarray(counts[name], np.float64).mean(axis=0)  # (H, W, C) per sample
        a = np.transpose(a, (2, 0, 1))
        return {"synaptic_events": energy.synaptic_events(a, fan), "input_rate_hz": float(a.mean()) / seconds}

    rows = []
    for op in net.program:
        if isinstance(op, (Conv, ConvTranspose)):
            wgt = net.params[op.name]["weight"]
            kernel = tuple(int(k) for k in wgt.shape[:2])
            in_shape, out_shape = chw(shapes[op.src]), chw(shapes[op.name])
            if isinstance(op, Conv):
                fan = None if counts is None else energy.conv_fan_out(
                    in_shape, out_shape[0], kernel, stride=op.stride, padding=op.padding, dilation=op.dilation,
                    groups=op.groups)
                rows.append(energy.conv_count(op.name, out_shape, in_shape[0], kernel, groups=op.groups,
                                              **measured(op.name, fan)))
            else:
                fan = None if counts is None else energy.conv_transpose_fan_out(
                    in_shape, out_shape[0], kernel, stride=op.stride, padding=op.padding,
                    output_padding=op.output_padding, dilation=op.dilation, groups=op.groups)
                rows.append(energy.conv_transpose_count(op.name, in_shape, out_shape, kernel, groups=op.groups,
                                                        **measured(op.name, fan)))
        elif isinstance(op, Neurons):
            rows.append(energy.activation_count(op.name, chw(shapes[op.name])))
        elif isinstance(op, Pool):
            in_shape, out_shape = chw(shapes[op.src]), chw(shapes[op.name])
            fan = None if counts is None else energy.conv_fan_out(
                (1, *in_shape[1:]), 1, op.kernel, stride=op.stride, padding=op.padding)
            rows.append(energy.pool_count(op.name, out_shape, op.kernel, **measured(op.name, fan)))
    return rows
