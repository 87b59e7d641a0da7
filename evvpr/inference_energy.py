"""Energy per inference of an edge network, counted by running it on its inputs.

:func:`inference_energy` is evvpr's one path from a network and a batch of its
inputs to :class:`~evvpr.energy.EnergyEstimate` per device and mode. A CNN (a torch
module) is counted from one forward pass (:func:`evvpr.energy.count_torch`, one
timestep); a spiking network (:class:`evvpr.snn.network.Network`) is simulated with
spike counting (:func:`evvpr.snn.simulation.simulate`) and its layers are costed
from the measured activity (:func:`evvpr.snn.counts.layer_counts`). The arithmetic
is :mod:`evvpr.energy`'s; :func:`evvpr.pipeline.energy_report` runs this on windows
of a recording.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from evvpr import energy

__all__ = ["DENSE_DEVICES", "SPIKING_DEVICES", "InferenceEnergy", "inference_energy"]

#: Devices a CNN is costed on by default.
DENSE_DEVICES = ("cpu", "gpu")
#: Devices a spiking network is costed on by default.
SPIKING_DEVICES = ("loihi", "spinnaker2")


@dataclass(frozen=True, eq=False)
class InferenceEnergy:
    """Energy per inference of one network, counted on a batch of its inputs.

    Attributes
    ----------
    layers
        One :class:`~evvpr.energy.LayerCount` per layer, per inference (a spiking
        network's with its measured synaptic events and input rates).
    timesteps
        Timesteps of one inference (1 for a CNN).
    dt_s
        Length of one timestep, seconds.
    firing_rates_hz
        Mean firing rate per neuron layer, Hz; None for a CNN.
    estimates
        One estimate per device and mode, devices outer, modes inner.
    """

    layers: tuple[energy.LayerCount, ...]
    timesteps: int
    dt_s: float
    firing_rates_hz: dict[str, float] | None
    estimates: tuple[energy.EnergyEstimate, ...]

    @property
    def spiking(self) -> bool:
        """Whether the network was simulated as a spiking network."""
        return self.firing_rates_hz is not None

    @property
    def mean_firing_rate_hz(self) -> float | None:
        """The mean of :attr:`firing_rates_hz` over layers, Hz; None for a CNN."""
        return None if self.firing_rates_hz is None else float(np.mean(list(self.firing_rates_hz.values())))


def inference_energy(network: Any, batch: np.ndarray, *, devices: Sequence[str] | None = None,
                     modes: Sequence[str] = energy.MODES, seed: int = 0) -> InferenceEnergy:
    """Count the work of ``network`` on ``batch`` and cost it per device and mode.

    Parameters
    ----------
    network
        A torch module (a CNN, e.g. :class:`~evvpr.edges.unet.EdgeUNet`) or a
        spiking :class:`~evvpr.snn.network.Network`.
    batch
        float32 (N, C, H, W): N inputs of the network (for a CNN, (N, H, W) is read as
        C = 1). Counts are per inference: a CNN's from one forward pass of the batch
        (per sample), a spiking network's the mean over its N simulated inputs.
    devices
        :data:`evvpr.energy.DEVICES` names; None: :data:`DENSE_DEVICES` for a CNN,
        :data:`SPIKING_DEVICES` for a spiking network; empty: counts only.
    modes
        :func:`evvpr.energy.estimate` modes.
    seed
        Seed of the spiking simulation's initial voltages.

    Raises
    ------
    ValueError
        For an unknown mode; RegistryError for an unknown device (both before any work).
    """
    import torch

    for mode in modes:
        energy.check_mode(mode)
    for device in devices or ():
        energy.get_device(device)
    batch = np.asarray(batch)
    if isinstance(network, torch.nn.Module):
        x = torch.from_numpy(batch[:, None] if batch.ndim == 3 else batch)
        layers, timesteps, dt_s, rates = energy.count_torch(network, x.float()), 1, 0.001, None
        default = DENSE_DEVICES
    else:
        import jax

        from evvpr.snn.counts import firing_rates, layer_counts
        from evvpr.snn.simulation import simulate

        run = simulate(network, batch, key=jax.random.key(seed), count=True)
        layers = layer_counts(network, batch.shape[-2:], counts=run.counts, steps=run.steps)
        timesteps, dt_s, rates = run.steps, network.config.step_s, firing_rates(network, run.counts, run.steps)
        default = SPIKING_DEVICES
    estimates = tuple(energy.estimate(layers, device, timesteps=timesteps, dt=dt_s, mode=mode)
                      for device in (default if devices is None else devices) for mode in modes)
    return InferenceEnergy(tuple(layers), timesteps, dt_s, rates, estimates)
