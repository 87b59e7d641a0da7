"""Neuron models against nengo 4.1 (the oracle) and the analytic LIF rate curve."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import nengo
import numpy as np
import pytest

from evvpr.snn import neurons as N
from evvpr.snn.neurons import (
    LIF,
    NEURONS,
    LIFParams,
    LIFRate,
    RectifiedLinear,
    RectifiedLinearParams,
    SpikingRectifiedLinear,
)

DT = 0.001
STEPS = 1000


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


def _scan(model, params, state, currents):
    """Our steps over ``currents`` (steps, n) in one jitted lax.scan: outputs and states per step."""

    @jax.jit
    def go(state, currents):
        def body(state, x):
            out, state = model.step(x, state, params, DT)
            return state, (out, state)

        return jax.lax.scan(body, state, currents)[1]

    outs, states = go(state, jnp.asarray(currents))
    return np.asarray(outs), jax.tree.map(np.asarray, states)


def _nengo_loop(neuron_type, currents, **state):
    """nengo's own ``step`` over ``currents``, states as numpy arrays updated in place."""
    out = np.zeros(currents.shape[1], currents.dtype)
    outs, states = [], {k: [] for k in state}
    for j in currents:
        neuron_type.step(DT, j, out, **state)
        outs.append(out.copy())
        for k, v in state.items():
            states[k].append(v.copy())
    return np.array(outs), {k: np.array(v) for k, v in states.items()}


# --------------------------------------------------------------------------- spiking ReLU


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_spiking_relu_spike_trains_identical_to_nengo(dtype):
    with jax.enable_x64(dtype == "float64"):
        n = 64
        rng = np.random.default_rng(0)
        state = SpikingRectifiedLinear.init_state((n,), key=jax.random.key(0), dtype=dtype)
        v0 = np.array(state.voltage)
        assert v0.dtype == dtype and v0.min() >= 0 and v0.max() < 1 and np.unique(v0).size == n
        gain = rng.uniform(0.5, 2.0, n).astype(dtype)
        bias = rng.uniform(-5, 5, n).astype(dtype)
        x = rng.uniform(-100, 1500, (STEPS, n)).astype(dtype)  # up to 2 spikes per step
        params = RectifiedLinearParams(amplitude=0.5, gain=gain, bias=bias)
        outs, states = _scan(SpikingRectifiedLinear, params, state, x)

        ref_out, ref_state = _nengo_loop(nengo.SpikingRectifiedLinear(amplitude=0.5),
                                         gain * x + bias, voltage=v0.copy())
        np.testing.assert_array_equal(outs, ref_out)
        # bit for bit: the jitted step rounds as numpy does (no fused multiply-add)
        np.testing.assert_array_equal(states.voltage, ref_state["voltage"])
        assert (ref_out * DT / 0.5).max() >= 2  # several spikes in one step did occur
        assert ref_out.sum() > 0 and (ref_out == 0).any()


def test_spiking_relu_in_nengo_simulator(x64):
    """A nengo.Simulator with the same initial voltages and direct current input emits the same spikes."""
    n = 16
    state = SpikingRectifiedLinear.init_state((n,), key=jax.random.key(7))
    v0 = np.array(state.voltage)
    currents = np.random.default_rng(1).uniform(-50, 400, (STEPS, n))
    with nengo.Network(seed=0) as net:
        node = nengo.Node(lambda t: currents[int(round(t / DT)) - 1], size_out=n)
        ens = nengo.Ensemble(n, 1, gain=np.ones(n), bias=np.zeros(n),
                             neuron_type=nengo.SpikingRectifiedLinear(initial_state={"voltage": v0}))
        nengo.Connection(node, ens.neurons, synapse=None)
        probe = nengo.Probe(ens.neurons)
    with nengo.Simulator(net, dt=DT, progress_bar=False) as sim:
        sim.run_steps(STEPS)
    outs, _ = _scan(SpikingRectifiedLinear, RectifiedLinearParams(), state, currents)
    np.testing.assert_array_equal(outs, sim.data[probe])


def test_init_state_is_keyed_and_deterministic():
    a = LIF.init_state((3, 4), key=jax.random.key(5))
    b = LIF.init_state((3, 4), key=jax.random.key(5))
    c = LIF.init_state((3, 4), key=jax.random.key(6))
    np.testing.assert_array_equal(a.voltage, b.voltage)
    assert not np.array_equal(a.voltage, c.voltage)
    assert a.voltage.dtype == jnp.float32 and not np.asarray(a.refractory_time).any()
    assert not np.asarray(SpikingRectifiedLinear.init_state((2,)).voltage).any()  # no key: zeros
    assert RectifiedLinear.init_state((2,)) == N.NoState()


# --------------------------------------------------------------------------- LIF


@pytest.mark.parametrize(
    "nengo_kwargs, low",
    [({}, 0.0), ({"tau_rc": 0.05, "tau_ref": 0.001, "amplitude": 2.0}, -1.0),
     ({"tau_ref": 0.004, "min_voltage": -np.inf}, -3.0), ({"tau_ref": 0.0, "min_voltage": -0.5}, -2.0)],
)
def test_lif_matches_nengo(x64, nengo_kwargs, low):
    n = 64
    rng = np.random.default_rng(2)
    state = LIF.init_state((n,), key=jax.random.key(1))
    v0 = np.array(state.voltage)
    x = rng.uniform(low, 6.0, (STEPS, n))
    params = LIFParams(**nengo_kwargs)
    outs, states = _scan(LIF, params, state, x)
    ref_out, ref_state = _nengo_loop(nengo.LIF(**nengo_kwargs), x, voltage=v0.copy(),
                                     refractory_time=np.zeros(n))
    np.testing.assert_array_equal(outs, ref_out)  # identical spike times
    np.testing.assert_allclose(states.voltage, ref_state["voltage"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(states.refractory_time, ref_state["refractory_time"], rtol=0, atol=1e-9)
    assert ref_out.sum() > 0 and (ref_out == 0).any()
    if np.isfinite(params.min_voltage):
        assert states.voltage.min() >= params.min_voltage


def test_lif_matches_nengo_float32():
    """In float32 the spikes still agree; voltages agree to float32 accuracy.

    The spike-time interpolation divides ``v - 1`` by ``J - 1``, so a last-bit
    difference in ``expm1`` is amplified by ``tau_rc / (J - 1)`` for currents near
    threshold; the bound reflects that conditioning, not a different model.
    """
    n = 64
    rng = np.random.default_rng(2)
    state = LIF.init_state((n,), key=jax.random.key(1), dtype="float32")
    x = rng.uniform(0.0, 6.0, (STEPS, n)).astype(np.float32)
    outs, states = _scan(LIF, LIFParams(), state, x)
    ref_out, ref_state = _nengo_loop(nengo.LIF(), x, voltage=np.array(state.voltage),
                                     refractory_time=np.zeros(n, np.float32))
    assert outs.dtype == np.float32
    np.testing.assert_array_equal(outs, ref_out)
    np.testing.assert_allclose(states.voltage, ref_state["voltage"], atol=1e-3)
    assert np.median(np.abs(states.voltage - ref_state["voltage"])) < 1e-6


def _analytic_lif_rate(j, tau_rc, tau_ref):
    j = np.asarray(j, dtype=float)
    out = np.zeros_like(j)
    above = j > 1
    out[above] = 1.0 / (tau_ref + tau_rc * np.log1p(1.0 / (j[above] - 1)))
    return out


def test_lif_rates_against_analytic_curve_and_nengo(x64):
    x = np.linspace(-2, 8, 1001)
    params = LIFParams(tau_rc=0.03, tau_ref=0.003, amplitude=1.5, gain=1.3, bias=0.2)
    ours = np.asarray(LIFRate.rates(jnp.asarray(x), params))
    j = 1.3 * x + 0.2
    np.testing.assert_allclose(ours, 1.5 * _analytic_lif_rate(j, 0.03, 0.003), rtol=1e-12, atol=0)
    ref = nengo.LIFRate(tau_rc=0.03, tau_ref=0.003, amplitude=1.5).rates(x, np.array([1.3]), np.array([0.2]))
    np.testing.assert_allclose(ours, ref[:, 0], rtol=1e-12, atol=0)
    assert LIF.rates is LIFRate.rates
    step_out, _ = LIFRate.step(jnp.asarray(x), N.NoState(), params, DT)
    np.testing.assert_array_equal(np.asarray(step_out), ours)


def test_lif_long_run_rate_is_the_analytic_rate(x64):
    """Constant currents for 2 s: spike counts equal rate x duration within one spike."""
    steps, n = 2000, 40
    currents = np.linspace(1.05, 12.0, n)
    params = LIFParams(tau_rc=0.02, tau_ref=0.002)
    state = LIF.init_state((n,), key=jax.random.key(3))
    outs, _ = _scan(LIF, params, state, np.broadcast_to(currents, (steps, n)))
    counts = (outs * DT).sum(axis=0)
    expected = _analytic_lif_rate(currents, 0.02, 0.002) * steps * DT
    assert np.all(np.abs(counts - expected) <= 1.0), np.abs(counts - expected).max()
    # below threshold: silent once the initial voltage has decayed
    silent, _ = _scan(LIF, params, LIF.init_state((5,)), np.full((steps, 5), 0.99))
    assert silent.sum() == 0


def test_spiking_relu_long_run_rate(x64):
    steps = 2000
    currents = np.array([0.0, 0.4, 7.5, 120.0, 999.0, 2500.0])
    outs, _ = _scan(SpikingRectifiedLinear, RectifiedLinearParams(),
                    SpikingRectifiedLinear.init_state((6,)), np.broadcast_to(currents, (steps, 6)))
    counts = (outs * DT).sum(axis=0)
    assert np.all(np.abs(counts - currents * steps * DT) <= 1.0)
    ref_out, _ = _nengo_loop(nengo.SpikingRectifiedLinear(), np.broadcast_to(currents, (steps, 6)),
                             voltage=np.zeros(6))
    np.testing.assert_array_equal(outs, ref_out)
    np.testing.assert_allclose(np.asarray(SpikingRectifiedLinear.rates(currents)), currents)


# --------------------------------------------------------------------------- tuning


@pytest.mark.parametrize(
    "ours, theirs",
    [(RectifiedLinear, nengo.RectifiedLinear()), (SpikingRectifiedLinear, nengo.SpikingRectifiedLinear()),
     (LIFRate, nengo.LIFRate(tau_rc=0.03, tau_ref=0.004)), (LIF, nengo.LIF(tau_rc=0.03, tau_ref=0.004))],
)
def test_gain_bias_matches_nengo(ours, theirs):
    rng = np.random.default_rng(4)
    max_rates = rng.uniform(50, 200, 30)
    intercepts = rng.uniform(-0.9, 0.9, 30)
    params = ours.params(tau_rc=0.03, tau_ref=0.004) if ours.params is LIFParams else ours.params()
    gain, bias = ours.gain_bias(max_rates, intercepts, params)
    ref_gain, ref_bias = theirs.gain_bias(max_rates, intercepts)
    np.testing.assert_array_equal(gain, ref_gain)
    np.testing.assert_array_equal(bias, ref_bias)
    back = ours.max_rates_intercepts(gain, bias, params)
    ref_back = theirs.max_rates_intercepts(ref_gain, ref_bias)
    np.testing.assert_allclose(back, ref_back, rtol=1e-12)
    np.testing.assert_allclose(back[0], max_rates, rtol=1e-9)
    # the rate at x = 1 is max_rates, and zero at the intercept
    tuned = params._replace(gain=gain, bias=bias)
    with jax.enable_x64(True):
        np.testing.assert_allclose(np.asarray(ours.rates(jnp.ones(30), tuned)), max_rates, rtol=1e-9)
        assert np.all(np.asarray(ours.rates(jnp.asarray(intercepts - 1e-6), tuned)) == 0)


def test_lif_gain_bias_rejects_rates_above_refractory_limit():
    with pytest.raises(ValueError, match=r"1 / tau_ref = 500\.000 Hz; found 600\.000"):
        LIF.gain_bias([100.0, 600.0], [0.0, 0.0], LIFParams(tau_ref=0.002))


# --------------------------------------------------------------------------- JAX behaviour


@pytest.mark.parametrize("model", [RectifiedLinear, SpikingRectifiedLinear, LIFRate, LIF])
def test_steps_vmap_and_keep_dtype(model):
    x = jnp.linspace(-1.0, 5.0, 12).reshape(3, 4)
    state = model.init_state((3, 4), key=jax.random.key(0))
    params = model.params()
    out, new = jax.jit(model.step, static_argnums=3)(x, state, params, DT)
    vout, vnew = jax.jit(jax.vmap(model.step, in_axes=(0, 0, None, None)), static_argnums=3)(
        x, state, params, DT)
    np.testing.assert_array_equal(out, vout)
    jax.tree.map(np.testing.assert_array_equal, new, vnew)
    assert out.shape == (3, 4) and out.dtype == jnp.float32
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(new))


def test_rate_gradients_are_finite_everywhere():
    x = jnp.array([-1.0, 0.0, 0.5, 1.0, 1.5, 3.0])
    g = jax.jit(jax.vmap(jax.grad(lambda v: LIFRate.rates(v, LIFParams()))))(x)
    assert np.isfinite(np.asarray(g)).all() and float(g[-1]) > 0 and float(g[0]) == 0
    voltage = jax.grad(lambda v: LIF.step(v, LIF.init_state(()), LIFParams(), DT)[1].voltage)
    assert np.isfinite(np.asarray(jax.jit(jax.vmap(voltage))(x))).all()


def test_registry_and_rate_models():
    assert NEURONS.names() == ["rectified_linear", "spiking_rectified_linear", "lif_rate", "lif"]
    for model in NEURONS:
        rate = NEURONS.get(model.rate_model)
        assert not rate.spiking and rate.rates is model.rates


def test_spike_counts_from_output():
    p = RectifiedLinearParams(amplitude=0.3)
    step = jax.jit(lambda x, s: N.spike_counts(SpikingRectifiedLinear.step(x, s, p, DT)[0], p, DT))
    np.testing.assert_array_equal(step(jnp.array([0.0, 1500.0, 2999.0]), N.VoltageState(jnp.zeros(3))),
                                  [0, 1, 2])
