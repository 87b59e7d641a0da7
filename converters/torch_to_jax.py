"""Torch CNN to JAX spiking network: weight transfer and the per-layer rules.

:func:`convert` walks a torch module with the converters of
:data:`converters.registry.CONVERTERS` and returns an
:class:`evvpr.snn.network.Network`. Built-in rules:

==================================  ==================================================
torch layer                         network ops
==================================  ==================================================
``Conv2d``                          :class:`~evvpr.snn.ops.Conv`, weights exact
                                    (OIHW to HWIO); zero padding only
``ConvTranspose2d``                 :class:`~evvpr.snn.ops.ConvTranspose`: the
                                    equivalent forward convolution (kernel flipped,
                                    in/out swapped per group, input dilated by the
                                    stride), exact
``ReLU``                            :class:`~evvpr.snn.ops.Neurons` of the chosen
                                    model (``ConvertConfig.neuron``)
``MaxPool2d``                       :class:`~evvpr.snn.ops.Pool`, ``"max"`` over
                                    the synapse-filtered rates, or ``"avg"``
                                    (``ConvertConfig.pool``)
``AvgPool2d``                       :class:`~evvpr.snn.ops.Pool` ``"avg"``
``Dropout*``, ``Identity``          removed
``Sequential``                      its children in order
``EdgeUNet``                        the U-Net of :mod:`evvpr.edges.unet`: padding to
                                    a multiple of ``2^depth``, encoder, decoder with
                                    channel concatenation of the skips, head, crop
                                    back, exactly as ``EdgeUNet.forward``
==================================  ==================================================

Anything else (``BatchNorm2d``, ``LeakyReLU``, a module whose ``forward`` is not the
one a structural rule knows ...) raises :class:`~converters.registry.ConversionError`
naming the layer by its path in the model and its type.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from converters.registry import CONVERTERS, ConversionError, LayerConverter, qualified_name
from evvpr.snn.neurons import STEP_S
from evvpr.snn.run import Readout

__all__ = ["Builder", "ConvertConfig", "conv_transpose_weight", "conv_weight", "convert", "convert_checkpoint"]


@dataclass(frozen=True)
class ConvertConfig:
    """Options of :func:`convert`.

    Parameters
    ----------
    neuron
        Neuron model replacing ReLU, a name in :data:`~evvpr.snn.neurons.NEURONS`
        (default ``spiking_rectified_linear``, the paper's NengoDL choice).
    neuron_params
        Extra neuron parameters, ``(name, value)`` pairs (e.g. LIF's ``tau_rc``).
    synapse_tau
        Lowpass synapse on every neuron output, s (default 0.010).
    max_rate
        Hz that an activation of 1 (``normalization = "scalar"``, NengoDL's
        ``scale_firing_rates = max_rate``) or the ``percentile``-th percentile of a
        layer's activations (``"data"``) fires at. Default 100.
    normalization
        ``"scalar"`` or ``"data"`` (per-layer scales from ``sample``, see
        :func:`converters.normalize.data_scales`).
    percentile
        Percentile of ``"data"`` normalisation (default 99.9).
    steps_per_bin, presented_bins, step_s, readout, input_norm, input_scale, presentation
        How the network is presented event tensors, see
        :class:`~evvpr.snn.network.SNNConfig`.
    pool
        ``"max"`` (max over filtered rates; the CNN's function) or ``"avg"`` for
        every ``MaxPool2d``.
    """

    neuron: str = "spiking_rectified_linear"
    neuron_params: tuple[tuple[str, float], ...] = ()
    synapse_tau: float = 0.010
    max_rate: float = 100.0
    normalization: str = "scalar"
    percentile: float = 99.9
    steps_per_bin: int = 10
    presented_bins: int = 10
    step_s: float = STEP_S
    readout: Readout = Readout(tau=0.010, rule="mean")
    input_norm: str = "standardize"
    input_scale: float = 1.0
    presentation: str = "bins"
    pool: str = "max"

    def __post_init__(self) -> None:
        if self.pool not in ("max", "avg"):
            raise ValueError(f"pool must be 'max' or 'avg', found {self.pool!r}")
        self.snn_config()  # validates the rest

    def snn_config(self):
        from evvpr.snn.network import SNNConfig

        return SNNConfig(
            neuron=self.neuron, neuron_params=tuple(self.neuron_params), synapse_tau=float(self.synapse_tau),
            step_s=float(self.step_s), steps_per_bin=self.steps_per_bin, presented_bins=self.presented_bins,
            readout=self.readout, input_norm=self.input_norm, input_scale=float(self.input_scale),
            presentation=self.presentation, max_rate=float(self.max_rate),
            normalization=self.normalization, percentile=float(self.percentile),
        )

    def to_dict(self) -> dict[str, Any]:
        return {**self.snn_config().to_dict(), "pool": self.pool}


@dataclass
class Builder:
    """Collects ops and weights while a model is converted (used by the converters)."""

    config: ConvertConfig
    ops: list = field(default_factory=list)
    params: dict = field(default_factory=dict)
    _names: dict = field(default_factory=dict)

    def name(self, path: str) -> str:
        """A unique op name for module ``path`` (``path#2`` for a second call)."""
        base = path or "model"
        n = self._names.get(base, 0) + 1
        self._names[base] = n
        return base if n == 1 else f"{base}#{n}"

    def add(self, op, **weights: np.ndarray) -> str:
        if weights:
            self.params[op.name] = weights
        self.ops.append(op)
        return op.name

    def convert(self, module, path: str, src: str) -> str:
        """Convert ``module`` (named ``path``) reading buffer ``src``; returns its output buffer."""
        spec = CONVERTERS.lookup(type(module))
        if spec is None:
            raise ConversionError(
                f"cannot convert layer {path or '<model>'!r} of type {type(module).__name__} "
                f"({qualified_name(type(module))}); convertible types: {', '.join(CONVERTERS.types())}"
            )
        return spec.convert(self, module, path, src)


def _pair(value, what: str, path: str) -> tuple[int, int]:
    if isinstance(value, int):
        return (value, value)
    value = tuple(int(v) for v in value)
    if len(value) != 2:
        raise ConversionError(f"layer {path!r}: {what} must have 2 values, found {value}")
    return value


def _array(tensor, path: str, what: str) -> np.ndarray:
    a = tensor.detach().cpu().double().numpy()
    if not np.isfinite(a).all():
        bad = int(a.size - np.isfinite(a).sum())
        raise ConversionError(f"layer {path!r}: {what} has {bad} non-finite value(s) (NaN or inf)")
    return a.astype(np.float32)


def conv_weight(weight: np.ndarray) -> np.ndarray:
    """torch ``Conv2d`` weight ``(O, I/g, kh, kw)`` as HWIO ``(kh, kw, I/g, O)``."""
    return np.ascontiguousarray(np.transpose(weight, (2, 3, 1, 0)))


def conv_transpose_weight(weight: np.ndarray, groups: int) -> np.ndarray:
    """torch ``ConvTranspose2d`` weight ``(I, O/g, kh, kw)`` as the HWIO kernel ``(kh, kw, I/g, O)``
    of the equivalent forward convolution (spatially flipped, input dilated by the stride)."""
    c_in, o_per, kh, kw = weight.shape
    w = weight.reshape(groups, c_in // groups, o_per, kh, kw)[..., ::-1, ::-1]
    w = np.transpose(w, (3, 4, 1, 0, 2))  # kh, kw, I/g, g, O/g
    return np.ascontiguousarray(w.reshape(kh, kw, c_in // groups, groups * o_per))


def _bias(module, path: str, n: int) -> np.ndarray:
    return np.zeros(n, np.float32) if module.bias is None else _array(module.bias, path, "bias")


def _padding_mode(module, path: str) -> None:
    if getattr(module, "padding_mode", "zeros") != "zeros":
        raise ConversionError(f"layer {path!r}: only zero padding converts, found padding_mode={module.padding_mode!r}")


def _convert_conv2d(b: Builder, m, path: str, src: str) -> str:
    from evvpr.snn.ops import Conv

    _padding_mode(m, path)
    k, d, s = _pair(m.kernel_size, "kernel_size", path), _pair(m.dilation, "dilation", path), _pair(m.stride, "stride", path)
    if isinstance(m.padding, str):
        if m.padding == "valid":
            pad = (0, 0)
        else:  # "same" (torch allows it only with stride 1)
            total = [di * (ki - 1) for di, ki in zip(d, k)]
            if any(t % 2 for t in total):
                raise ConversionError(f"layer {path!r}: padding='same' with an even kernel pads unevenly; "
                                      "only symmetric padding converts")
            pad = tuple(t // 2 for t in total)
    else:
        pad = _pair(m.padding, "padding", path)
    op = Conv(b.name(path), src, stride=s, padding=pad, dilation=d, groups=int(m.groups))
    return b.add(op, weight=conv_weight(_array(m.weight, path, "weight")), bias=_bias(m, path, m.out_channels))


def _convert_conv_transpose2d(b: Builder, m, path: str, src: str) -> str:
    from evvpr.snn.ops import ConvTranspose

    _padding_mode(m, path)
    op = ConvTranspose(
        b.name(path), src, stride=_pair(m.stride, "stride", path), padding=_pair(m.padding, "padding", path),
        output_padding=_pair(m.output_padding, "output_padding", path), dilation=_pair(m.dilation, "dilation", path),
        groups=int(m.groups),
    )
    weight = conv_transpose_weight(_array(m.weight, path, "weight"), int(m.groups))
    return b.add(op, weight=weight, bias=_bias(m, path, m.out_channels))


def _convert_relu(b: Builder, m, path: str, src: str) -> str:
    from evvpr.snn.ops import Neurons

    return b.add(Neurons(b.name(path), src))


def _pool_geometry(m, path: str):
    k = _pair(m.kernel_size, "kernel_size", path)
    s = k if m.stride is None or m.stride == () else _pair(m.stride, "stride", path)
    p = _pair(m.padding, "padding", path)
    if getattr(m, "ceil_mode", False):
        raise ConversionError(f"layer {path!r}: ceil_mode=True does not convert")
    return k, s, p


def _convert_maxpool2d(b: Builder, m, path: str, src: str) -> str:
    from evvpr.snn.ops import Pool

    if _pair(m.dilation, "dilation", path) != (1, 1) or m.return_indices:
        raise ConversionError(f"layer {path!r}: only MaxPool2d without dilation and indices converts")
    k, s, p = _pool_geometry(m, path)
    if b.config.pool == "avg" and p != (0, 0):
        raise ConversionError(f"layer {path!r}: pool='avg' replaces max pooling only without padding")
    return b.add(Pool(b.name(path), src, kernel=k, stride=s, padding=p, mode=b.config.pool))


def _convert_avgpool2d(b: Builder, m, path: str, src: str) -> str:
    from evvpr.snn.ops import Pool

    k, s, p = _pool_geometry(m, path)
    if m.divisor_override is not None or (p != (0, 0) and not m.count_include_pad):
        raise ConversionError(f"layer {path!r}: AvgPool2d converts only with count_include_pad and no divisor_override")
    return b.add(Pool(b.name(path), src, kernel=k, stride=s, padding=p, mode="avg"))


def _convert_removed(b: Builder, m, path: str, src: str) -> str:
    return src


def _convert_sequential(b: Builder, m, path: str, src: str) -> str:
    x = src
    for name, child in m.named_children():
        x = b.convert(child, f"{path}.{name}" if path else name, x)
    return x


def _same_forward(module, cls, path: str) -> None:
    if type(module).forward is not cls.forward:
        raise ConversionError(
            f"cannot convert layer {path or '<model>'!r} of type {type(module).__name__}: it overrides "
            f"{cls.__name__}.forward; register a converter for {qualified_name(type(module))}"
        )


def _convert_unet(b: Builder, m, path: str, src: str) -> str:
    from evvpr.edges.unet import DecoderBlock, EdgeUNet, EncoderBlock
    from evvpr.snn.ops import Concat, CropTo, PadTo

    _same_forward(m, EdgeUNet, path)
    pre = f"{path}." if path else ""
    x = b.add(PadTo(b.name(pre + "pad"), src, int(m.config.multiple)))
    skips = []
    for i, block in enumerate(m.encoder):
        bp = f"{pre}encoder.{i}"
        _same_forward(block, EncoderBlock, bp)
        skip = b.convert(block.relu, bp + ".relu", b.convert(block.conv, bp + ".conv", x))
        skips.append(skip)
        x = b.convert(block.drop, bp + ".drop", b.convert(block.pool, bp + ".pool", skip))
    for j, (block, skip) in enumerate(zip(m.decoder, reversed(skips))):
        bp = f"{pre}decoder.{j}"
        _same_forward(block, DecoderBlock, bp)
        h = b.convert(block.relu, bp + ".relu", b.convert(block.conv, bp + ".conv", x))
        h = b.convert(block.up, bp + ".up", b.convert(block.drop, bp + ".drop", h))
        x = b.add(Concat(b.name(bp + ".cat"), (h, skip)))
    x = b.convert(m.head, pre + "head", x)
    return b.add(CropTo(b.name(pre + "crop"), x, src))


def _register_builtins() -> None:
    from torch import nn

    from evvpr.edges.unet import EdgeUNet

    rules = [
        (nn.Conv2d, _convert_conv2d, "convolution, weights exact"),
        (nn.ConvTranspose2d, _convert_conv_transpose2d, "transposed convolution as its equivalent convolution"),
        (nn.ReLU, _convert_relu, "neurons of the chosen model"),
        (nn.MaxPool2d, _convert_maxpool2d, "max over filtered rates, or average pooling"),
        (nn.AvgPool2d, _convert_avgpool2d, "average pooling"),
        (nn.modules.dropout._DropoutNd, _convert_removed, "removed"),
        (nn.Identity, _convert_removed, "removed"),
        (nn.Sequential, _convert_sequential, "children in order"),
        (EdgeUNet, _convert_unet, "Ev-ReconNet-C U-Net, as EdgeUNet.forward"),
    ]
    for cls, fn, text in rules:
        CONVERTERS.register(LayerConverter(qualified_name(cls), cls, fn, text))


_register_builtins()


def convert(model, config: ConvertConfig = ConvertConfig(), *, sample=None):
    """Convert a torch CNN into a spiking :class:`~evvpr.snn.network.Network`.

    Parameters
    ----------
    model : torch.nn.Module
        The CNN (e.g. :class:`~evvpr.edges.unet.EdgeUNet`); its input is buffer ``"input"``.
    config
        Conversion options.
    sample : (N, C, H, W) array, optional
        Inputs of the network's first layer for ``normalization = "data"`` (for an
        event-tensor SNN, bins from :func:`converters.normalize.bins_as_images`).

    Returns
    -------
    Network
        Weights float32; every firing-rate scale ``max_rate`` (``"scalar"``) or from
        the data (``"data"``).

    Raises
    ------
    ConversionError
        If a layer has no converter, uses an option that does not convert, or has
        non-finite weights.
    """
    import jax.numpy as jnp

    from evvpr.snn.network import Network

    builder = Builder(config)
    out = builder.convert(model, "", "input")
    if not builder.ops or out == "input":
        raise ConversionError(f"model {type(model).__name__} converts to no ops")
    params = {k: {n: jnp.asarray(v) for n, v in d.items()} for k, d in builder.params.items()}
    names = [op.name for op in builder.ops if type(op).__name__ == "Neurons"]
    scales = {n: jnp.asarray(config.max_rate, jnp.float32) for n in ["input", *names]}
    net = Network(params, scales, tuple(builder.ops), config.snn_config(), out)
    if config.normalization == "data":
        from converters.normalize import normalize

        if sample is None:
            raise ValueError("normalization='data' needs sample inputs (sample=...)")
        net = normalize(net, sample, percentile=config.percentile, max_rate=config.max_rate)
    elif sample is not None:
        raise ValueError("sample is only used with normalization='data'")
    if not math.isfinite(config.max_rate):  # pragma: no cover - validated by SNNConfig
        raise ValueError("max_rate must be finite")
    return net


def convert_checkpoint(path, config: ConvertConfig = ConvertConfig(), *, sample=None, expect=None):
    """Load an Ev-ReconNet-C checkpoint (:mod:`evvpr.edges.checkpoint`) and :func:`convert` it.

    ``expect`` (a :class:`~evvpr.edges.unet.UNetConfig`) makes a checkpoint of another
    architecture raise :class:`~evvpr.edges.checkpoint.CheckpointError`.
    Returns ``(network, checkpoint)``.
    """
    from evvpr.edges.checkpoint import load_checkpoint

    checkpoint = load_checkpoint(path, expect=expect)
    return convert(checkpoint.model, config, sample=sample), checkpoint
