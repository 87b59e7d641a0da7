"""One evaluation of a network with the rate models of its neurons and no synapses: the CNN.

:func:`rate_forward` gives the logits and :func:`activations` every buffer; both take
NCHW images ``(N, C, H, W)`` as the CNN takes them (not normalised here).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from evvpr.snn.network import Network, TensorShapeError, _in_channels, _neuron_params
from evvpr.snn.neurons import NEURONS
from evvpr.snn.ops import _evaluate

__all__ = ["activations", "rate_forward"]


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
