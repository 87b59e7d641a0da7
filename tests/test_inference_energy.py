"""Energy per inference of a network on a batch of its inputs (:mod:`evvpr.inference_energy`)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from evvpr import energy
from evvpr.edges.registry import load_reconstructor
from evvpr.errors import RegistryError
from evvpr.events import SensorSize
from evvpr.inference_energy import DENSE_DEVICES, SPIKING_DEVICES, inference_energy
from tests.conftest import make_events

SIZE = SensorSize(48, 64)


@pytest.fixture(scope="module")
def batch():
    """Two polarity tensors of the shipped input, float32 (2, 12, 48, 64)."""
    spec = load_reconstructor("evreconnet-c").input
    events = make_events(20_000, SIZE, seed=5, rate_hz=200e3)
    return np.stack([spec.represent(events, t) for t in (40_000, 60_000)])


def test_a_cnn_is_costed_from_one_forward_pass(batch):
    cnn = load_reconstructor("evreconnet-c").model
    cost = inference_energy(cnn, batch)
    rows = energy.count_torch(cnn, torch.from_numpy(batch))
    assert cost.layers == tuple(rows) and cost.timesteps == 1 and not cost.spiking
    assert cost.firing_rates_hz is None and cost.mean_firing_rate_hz is None
    expected = [energy.estimate(rows, d, timesteps=1, mode=m) for d in DENSE_DEVICES for m in energy.MODES]
    assert [(e.device.name, e.mode, e.total_j) for e in cost.estimates] == [
        (e.device.name, e.mode, e.total_j) for e in expected]
    # dense counts are per sample: one input costs what two do
    assert inference_energy(cnn, batch[:1], devices=["gpu"]).estimates[0].total_j == cost.estimates[2].total_j


def test_a_spiking_network_is_costed_from_its_simulated_spikes(batch):
    snn = load_reconstructor("evreconnet-s").with_steps_per_bin(1)
    cost = inference_energy(snn.net, batch, seed=snn.seed)
    assert cost.spiking and cost.timesteps == snn.net.config.presented_bins and cost.dt_s == snn.net.config.step_s
    assert all(r > 0 for r in cost.firing_rates_hz.values())
    assert cost.mean_firing_rate_hz == pytest.approx(np.mean(list(cost.firing_rates_hz.values())))
    by = {(e.device.name, e.mode): e for e in cost.estimates}
    assert list(by) == [(d, m) for d in SPIKING_DEVICES for m in energy.MODES]
    assert by["spinnaker2", "measured"].total_j > by["loihi", "measured"].total_j > 0
    assert by["loihi", "measured"].total_j == energy.estimate(cost.layers, "loihi", timesteps=cost.timesteps,
                                                              dt=cost.dt_s, mode="measured").total_j
    counts_only = inference_energy(snn.net, batch, devices=(), seed=snn.seed)
    assert counts_only.estimates == () and counts_only.layers == cost.layers  # the same seed, the same spikes


def test_bad_devices_and_modes_fail_before_any_work(batch):
    with pytest.raises(RegistryError, match="tpu"):
        inference_energy(object(), batch, devices=["tpu"])
    with pytest.raises(ValueError, match="mode"):
        inference_energy(object(), batch, modes=["exact"])
