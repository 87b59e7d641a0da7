"""Event tensors as a network is presented them: bins checked, accumulated and normalised.

:func:`prepare_input` turns event tensors ``(N, T C, H, W)`` into the bins that
:func:`evvpr.snn.simulation.simulate` presents, ``(T, N, H, W, C)``: each presented
bin holds that bin's events (``SNNConfig.presentation = "bins"``), the running mean
of the bins so far (``"cumulative"``) or the CNN's own input (``"static"``), then
goes through ``SNNConfig.input_norm`` (standardised by :func:`input_stats`, or
scaled).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from evvpr.snn.network import Network, SNNConfig, TensorShapeError, _in_channels

__all__ = ["input_stats", "prepare_input"]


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
        return config, jnp.broadcast_to(x, (x.shape[0], config.presented_bins, *x.shape[2:]))
    if x.shape[1] != config.presented_bins * channels:
        per_bin = f" x {channels} channels" if channels > 1 else ""
        raise TensorShapeError(
            f"the network takes event tensors of T = {config.presented_bins} bins{per_bin}, found {x.shape[1]} "
            f"(shape {tuple(x.shape)})"
        )
    return config, x.astype(jnp.float32).reshape(x.shape[0], config.presented_bins, channels, *x.shape[2:])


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
