"""The ops of a converted network's program and one evaluation of a program.

A program is a straight-line tuple of ops (:class:`Conv`, :class:`ConvTranspose`,
:class:`Neurons`, :class:`Pool`, :class:`Concat`, :class:`PadTo`, :class:`CropTo`),
each reading named buffers (``"input"`` is the network input) and writing the buffer
of its own name. :func:`_evaluate` runs a program once, given what each neuron op
computes; :class:`~evvpr.snn.network.Network` holds a program with its weights.

Layout: arrays are NHWC inside (XLA's native convolution layout); weights are HWIO,
and a transposed convolution is stored as the forward convolution it equals (kernel
flipped, input dilated by the stride).

Pooling: ``Pool(mode="max")`` takes the maximum over the synapse-filtered outputs of
the neurons it pools (for rate neurons without synapses, exactly the CNN's max
pooling). A maximum of filtered traces is not a synaptic operation: a chip
computes it off the neuron cores. ``mode="avg"`` (NengoDL's ``max_to_avg_pool``)
is a linear op with weights ``1 / k^2`` that a chip can fold into the next layer.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax.numpy as jnp
from jax import lax

__all__ = ["LINEAR", "Concat", "Conv", "ConvTranspose", "CropTo", "Neurons", "Op", "PadTo", "Pool"]

_DN = ("NHWC", "HWIO", "NHWC")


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

    ``x`` is the input, or a dict of buffers already computed (:func:`evvpr.snn.simulation._hold`), whose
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
