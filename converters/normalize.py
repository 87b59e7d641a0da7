"""Firing-rate scaling of a converted network, by a scalar or from data.

A neuron op with scale ``s`` receives ``s * x`` and emits ``1 / s`` per unit of rate
(NengoDL's ``scale_firing_rates``): a rectified-linear rate network computes the
same function for any ``s``, while a spiking one fires ``s`` times more often and
so approximates its rate twin better at a higher energy cost.

- :func:`scale_firing_rates`: one scale for every layer, or one per layer (NengoDL
  accepts both): activation ``a`` fires at ``s * a`` Hz.
- :func:`data_scales` / :func:`normalize`: data-based normalisation (Diehl et al.
  2015, with Rueckauer et al. 2017's robust percentile): per layer ``s = max_rate /
  p``, ``p`` the ``percentile``-th percentile of the layer's positive activations on
  sample inputs, so that ``percentile`` % of its active neurons fire at most at
  ``max_rate`` Hz. Only positive activations enter the percentile (a rectified layer
  is mostly zeros, which would drag it down); a layer that never activates keeps
  ``max_rate``. For a rectified-linear network this is the same as their weight
  rescaling ``W_l * p_{l-1} / p_l``, written as rate scales.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax.numpy as jnp
import numpy as np

__all__ = ["bins_as_images", "data_scales", "normalize", "scale_firing_rates"]


def scale_firing_rates(net, scale: float | Mapping[str, float]):
    """``net`` with firing-rate scales set: one ``scale`` (Hz per unit) for all, or ``{name: scale}``.

    A mapping may name ``"input"`` and any neuron op; the others are kept.
    """
    if isinstance(scale, Mapping):
        values = {k: float(v) for k, v in scale.items()}
    else:
        values = {k: float(scale) for k in net.scales}
    for key, value in values.items():
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"firing-rate scale {key!r} must be finite and > 0 Hz per unit, found {value!r}")
    return net.with_scales(values)


def data_scales(net, sample, *, percentile: float = 99.9, max_rate: float = 100.0) -> dict[str, float]:
    """Per-layer scales ``max_rate / p`` from the activations of ``sample`` (see the module notes).

    Parameters
    ----------
    net : evvpr.snn.network.Network
    sample : (N, C, H, W) array
        Inputs of the first layer (event images, or :func:`bins_as_images`).
    percentile
        In (0, 100].
    max_rate
        Hz at the percentile.

    Returns
    -------
    dict
        ``{"input": s, <neuron op>: s, ...}``; the input's percentile is of ``|x| > 0``.
    """
    from evvpr.snn.rate import activations

    if not 0 < percentile <= 100:
        raise ValueError(f"percentile must be in (0, 100], found {percentile!r}")
    if not (np.isfinite(max_rate) and max_rate > 0):
        raise ValueError(f"max_rate must be > 0 Hz, found {max_rate!r}")
    bufs = activations(net, sample)
    out = {}
    for name in ["input", *(op.name for op in net.neuron_ops)]:
        values = np.abs(np.asarray(bufs[name], np.float64)).ravel()
        values = values[values > 0]
        p = float(np.percentile(values, percentile)) if values.size else 0.0
        out[name] = max_rate / p if p > 0 else max_rate
    return out


def normalize(net, sample, *, percentile: float = 99.9, max_rate: float = 100.0):
    """``net`` with :func:`data_scales` from ``sample`` and ``normalization = "data"`` recorded."""
    scales = data_scales(net, sample, percentile=percentile, max_rate=max_rate)
    out = net.with_scales(scales)
    return out.with_config(normalization="data", percentile=float(percentile), max_rate=float(max_rate))


def bins_as_images(net, tensor) -> jnp.ndarray:
    """Event tensors ``(N, T C, H, W)`` as the network sees them, one image per bin: ``(T N, C, H, W)``."""
    from evvpr.snn.presentation import prepare_input

    x = prepare_input(net, tensor)  # (T, N, H, W, C)
    return jnp.transpose(x.reshape(-1, *x.shape[2:]), (0, 3, 1, 2))
