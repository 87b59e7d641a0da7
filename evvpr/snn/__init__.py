"""Spiking networks in JAX: Nengo-exact neuron and synapse models and the time loop.

:mod:`evvpr.snn.neurons` holds the neuron models (:data:`RectifiedLinear`,
:data:`SpikingRectifiedLinear`, :data:`LIFRate`, :data:`LIF`), :mod:`evvpr.snn.synapses`
the :data:`Lowpass` synapse and :mod:`evvpr.snn.run` the ``lax.scan`` loop that presents
input bins and reads the output through a synapse.

A converted network: its ops (:mod:`evvpr.snn.ops`), the :class:`~evvpr.snn.network.Network`
that holds them with their weights and config (:mod:`evvpr.snn.network`), its rate pass
(:mod:`evvpr.snn.rate`), the normalised input bins (:mod:`evvpr.snn.presentation`), its
simulation in time (:mod:`evvpr.snn.simulation`) and its energy counts (:mod:`evvpr.snn.counts`).
"""

from evvpr.snn.neurons import (
    LIF,
    NEURONS,
    STEP_S,
    LIFParams,
    LIFRate,
    LIFState,
    NeuronModel,
    NoState,
    RectifiedLinear,
    RectifiedLinearParams,
    SpikingRectifiedLinear,
    VoltageState,
    spike_counts,
)
from evvpr.snn.run import Readout, RunResult, count_spikes, neuron_cell, run
from evvpr.snn.synapses import Lowpass, LowpassParams, LowpassState, lowpass_filt

__all__ = [
    "LIF",
    "NEURONS",
    "STEP_S",
    "LIFParams",
    "LIFRate",
    "LIFState",
    "NeuronModel",
    "NoState",
    "RectifiedLinear",
    "RectifiedLinearParams",
    "SpikingRectifiedLinear",
    "VoltageState",
    "spike_counts",
    "Lowpass",
    "LowpassParams",
    "LowpassState",
    "lowpass_filt",
    "Readout",
    "RunResult",
    "count_spikes",
    "neuron_cell",
    "run",
]
