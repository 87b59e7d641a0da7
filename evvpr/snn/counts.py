"""Energy counts of a network: firing rates and per-layer :class:`~evvpr.energy.LayerCount` rows.

Connections and neuron updates follow :mod:`evvpr.energy`'s counting rules; with the
spikes and input activity that :func:`evvpr.snn.simulation.simulate` records under
``count=True`` (see its module notes), each linear and pooling row also gets its
measured synaptic events (activity x exact fan-out) and input rate.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from evvpr.snn.network import Network, _in_channels
from evvpr.snn.ops import Conv, ConvTranspose, Neurons, Pool
from evvpr.snn.rate import _activations

__all__ = ["firing_rates", "layer_counts"]


def firing_rates(net: Network, counts: Mapping[str, Any], steps: int) -> dict[str, float]:
    """Mean firing rate, Hz, of each neuron op over a run of ``steps`` steps (mean over the batch)."""
    seconds = steps * net.config.step_s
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
    seconds = None if steps is None else steps * net.config.step_s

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
