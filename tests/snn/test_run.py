"""The lax.scan time loop: bins, readout rules and spike counts against nengo and a plain loop."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import nengo
import numpy as np
import pytest

from evvpr.snn.neurons import (
    LIF,
    LIFParams,
    RectifiedLinearParams,
    SpikingRectifiedLinear,
    spike_counts,
)
from evvpr.snn.run import Readout, count_spikes, neuron_cell, run

DT = 0.001
TAU = 0.01


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


def _nengo_population(currents_per_bin, steps_per_bin, v0):
    """nengo SpikingRectifiedLinear spikes, each bin's current held for steps_per_bin steps."""
    currents = np.repeat(currents_per_bin, steps_per_bin, axis=0)
    neuron, voltage = nengo.SpikingRectifiedLinear(), v0.copy()
    out, spikes = np.zeros(currents.shape[1]), []
    for j in currents:
        neuron.step(DT, j, out, voltage)
        spikes.append(out.copy())
    return np.array(spikes)


def test_readout_rules_match_nengo(x64):
    n_bins, k, n = 4, 25, 12
    currents = np.random.default_rng(0).uniform(-50, 400, (n_bins, n))
    state = SpikingRectifiedLinear.init_state((n,), key=jax.random.key(0))
    spikes = _nengo_population(currents, k, np.array(state.voltage))
    filtered = nengo.Lowpass(TAU).filt(spikes, dt=DT, y0=0)
    cell = neuron_cell(SpikingRectifiedLinear, DT)
    params = RectifiedLinearParams()

    last = run(cell, jnp.asarray(currents), state, params, steps_per_bin=k, readout=Readout(TAU, "last"),
               step_s=DT, count=count_spikes(DT), record_steps=True)
    ends = np.arange(1, n_bins + 1) * k - 1
    np.testing.assert_allclose(last.outputs, filtered[ends], rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(last.trace.reshape(-1, n), filtered, rtol=1e-12, atol=1e-9)
    np.testing.assert_array_equal(last.counts, spikes.sum(axis=0) * DT)  # spikes per neuron
    assert last.steps == n_bins * k

    mean = run(cell, jnp.asarray(currents), state, params, steps_per_bin=k,
               readout=Readout(TAU, "mean", mean_steps=10), step_s=DT)
    expected = filtered.reshape(n_bins, k, n)[:, -10:].mean(axis=1)
    np.testing.assert_allclose(mean.outputs, expected, rtol=1e-12, atol=1e-9)
    whole = run(cell, jnp.asarray(currents), state, params, steps_per_bin=k, readout=Readout(TAU, "mean"),
                step_s=DT)
    np.testing.assert_allclose(whole.outputs, filtered.reshape(n_bins, k, n).mean(axis=1), rtol=1e-12,
                               atol=1e-9)
    # the spiking state after the run is nengo's
    raw = run(cell, jnp.asarray(currents), state, params, steps_per_bin=k, readout=Readout(0.0), step_s=DT)
    np.testing.assert_array_equal(raw.outputs, spikes[ends])


def test_nengo_simulator_probe_reads_one_step_later(x64):
    """A Simulator probe with the same synapse is our trace delayed by one step (documented rule)."""
    n, steps = 8, 200
    state = SpikingRectifiedLinear.init_state((n,), key=jax.random.key(2))
    currents = np.random.default_rng(2).uniform(0, 300, (steps, n))
    with nengo.Network(seed=0) as net:
        node = nengo.Node(lambda t: currents[int(round(t / DT)) - 1], size_out=n)
        neuron_type = nengo.SpikingRectifiedLinear(initial_state={"voltage": np.array(state.voltage)})
        ens = nengo.Ensemble(n, 1, gain=np.ones(n), bias=np.zeros(n), neuron_type=neuron_type)
        nengo.Connection(node, ens.neurons, synapse=None)
        probe = nengo.Probe(ens.neurons, synapse=nengo.Lowpass(TAU))
    with nengo.Simulator(net, dt=DT, progress_bar=False) as sim:
        sim.run_steps(steps)
    res = run(neuron_cell(SpikingRectifiedLinear, DT), jnp.asarray(currents), state, RectifiedLinearParams(),
              steps_per_bin=1, readout=Readout(TAU), step_s=DT)
    np.testing.assert_allclose(sim.data[probe][1:], res.outputs[:-1], rtol=1e-12, atol=1e-9)
    assert not sim.data[probe][0].any()


def _two_layer():
    """Dense -> LIF -> dense -> spiking ReLU, with per-layer spike counts as taps."""

    def cell(x, state, params):
        h, s1 = LIF.step(params["w1"] @ x, state[0], params["lif"], DT)
        y, s2 = SpikingRectifiedLinear.step(params["w2"] @ (h * DT), state[1], params["relu"], DT)
        taps = {"hidden": spike_counts(h, params["lif"], DT), "out": spike_counts(y, params["relu"], DT)}
        return (y, taps), (s1, s2)

    def select(output):
        return output[0]

    def count(output, state, params):
        return output[1]

    return cell, select, count


def test_network_cell_with_taps_equals_a_plain_loop():
    rng = np.random.default_rng(5)
    n_in, n_hidden, n_out, n_bins, k = 6, 10, 3, 3, 20
    params = {
        "w1": jnp.asarray(rng.uniform(0, 1.5, (n_hidden, n_in)), jnp.float32),
        "w2": jnp.asarray(rng.uniform(0, 300, (n_out, n_hidden)), jnp.float32),
        "lif": LIFParams(), "relu": RectifiedLinearParams(amplitude=0.01),
    }
    inputs = jnp.asarray(rng.uniform(0, 2, (n_bins, n_in)), jnp.float32)
    key1, key2 = jax.random.split(jax.random.key(1))
    state = (LIF.init_state((n_hidden,), key=key1), SpikingRectifiedLinear.init_state((n_out,), key=key2))
    cell, select, count = _two_layer()
    res = run(cell, inputs, state, params, steps_per_bin=k, readout=Readout(TAU, "last"), step_s=DT,
              select=select, count=count, record_steps=True)

    # the same cell stepped by hand, jitted once, outside any scan
    step = jax.jit(cell)
    s, y_syn, a = state, np.zeros(n_out, np.float32), np.float32(np.exp(-DT / TAU))
    totals = {"hidden": np.zeros(n_hidden), "out": np.zeros(n_out)}
    outputs = []
    for b in range(n_bins):
        for _ in range(k):
            (y, taps), s = step(inputs[b], s, params)
            y_syn = a * y_syn + (1 - a) * np.asarray(y)
            for name in totals:
                totals[name] += np.asarray(taps[name])
        outputs.append(y_syn.copy())
    np.testing.assert_allclose(res.outputs, np.array(outputs), rtol=1e-5, atol=1e-5)
    for name in totals:
        np.testing.assert_array_equal(res.counts[name], totals[name])
    jax.tree.map(lambda p, q: np.testing.assert_allclose(p, q, rtol=1e-6, atol=1e-7), res.state, s)
    assert totals["hidden"].sum() > 0 and totals["out"].sum() > 0
    assert res.trace.shape == (n_bins, k, n_out) and res.outputs.dtype == jnp.float32


def test_state_carries_over_between_bins():
    """Two bins in one run equal two one-bin runs with the states handed on."""
    currents = jnp.asarray(np.random.default_rng(3).uniform(0, 500, (2, 5)), jnp.float32)
    cell, params = neuron_cell(SpikingRectifiedLinear, DT), RectifiedLinearParams()
    state = SpikingRectifiedLinear.init_state((5,), key=jax.random.key(4))
    both = run(cell, currents, state, params, steps_per_bin=7, step_s=DT, count=count_spikes(DT))
    first = run(cell, currents[:1], state, params, steps_per_bin=7, step_s=DT, count=count_spikes(DT))
    second = run(cell, currents[1:], first.state, params, steps_per_bin=7, step_s=DT, count=count_spikes(DT),
                 synapse_state=first.synapse_state)
    np.testing.assert_array_equal(both.outputs, np.concatenate([first.outputs, second.outputs]))
    np.testing.assert_array_equal(both.counts, first.counts + second.counts)
    assert both.trace is None


@pytest.mark.parametrize("kwargs, match", [
    ({"steps_per_bin": 0}, "steps_per_bin"),
    ({"steps_per_bin": 2.0}, "steps_per_bin"),
    ({"steps_per_bin": 4, "readout": Readout(rule="median")}, "rule"),
    ({"steps_per_bin": 4, "readout": Readout(rule="mean", mean_steps=5)}, "mean_steps"),
    ({"steps_per_bin": 4, "readout": Readout(tau=-0.1)}, "tau"),
    ({"steps_per_bin": 4, "step_s": 0.0}, "step_s"),
])
def test_run_rejects_bad_settings(kwargs, match):
    cell, state = neuron_cell(SpikingRectifiedLinear, DT), SpikingRectifiedLinear.init_state((3,))
    with pytest.raises(ValueError, match=match):
        run(cell, jnp.ones((2, 3)), state, RectifiedLinearParams(), **kwargs)


def test_run_rejects_inputs_without_bins():
    cell = neuron_cell(SpikingRectifiedLinear, DT)
    state, params = SpikingRectifiedLinear.init_state(()), RectifiedLinearParams()
    with pytest.raises(ValueError, match="leading bins axis"):
        run(cell, jnp.float32(1.0), state, params, steps_per_bin=2)
    with pytest.raises(ValueError, match="leading bins axis"):
        run(cell, jnp.ones((0,)), state, params, steps_per_bin=2)
    with pytest.raises(ValueError, match=r"disagree.*\[2, 3\]"):
        run(lambda x, s, p: (x[0] + x[1][0], s), (jnp.ones(2), jnp.ones((3, 1))), state, params,
            steps_per_bin=2)
