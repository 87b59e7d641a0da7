"""Lowpass synapse against nengo.Lowpass.filt and its analytic step response."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import nengo
import numpy as np
import pytest

from evvpr.snn.synapses import Lowpass, LowpassParams, lowpass_coefficients, lowpass_filt

DT = 0.001


@pytest.mark.parametrize("tau", [0.0, 0.002, 0.005, 0.010, 0.1])
def test_lowpass_filt_matches_nengo(tau):
    x = np.random.default_rng(0).normal(0, 100, (500, 3))
    with jax.enable_x64(True):
        ours = np.asarray(jax.jit(lowpass_filt, static_argnums=(1, 2))(x, tau, DT))
    ref = nengo.Lowpass(tau).filt(x, dt=DT, y0=0)
    # nengo takes a and b from a matrix exponential: they differ from exp(-dt/tau) in the last bit
    np.testing.assert_allclose(ours, ref, rtol=1e-12, atol=1e-12)
    if tau == 0:
        np.testing.assert_array_equal(ours, x)


def test_lowpass_filt_axis_y0_and_float32():
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 1000, (2, 400)).astype(np.float32)  # time along axis 1
    ours = np.asarray(lowpass_filt(x, 0.01, DT, axis=1, y0=5.0))
    ref = nengo.Lowpass(0.01).filt(x.astype(np.float64), dt=DT, axis=1, y0=5.0)
    assert ours.dtype == np.float32
    np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-4)


def test_lowpass_step_response_is_zero_order_hold():
    """A unit step from rest: y[n] = 1 - a**(n + 1), the input of step n entering output n."""
    with jax.enable_x64(True):
        tau, n = 0.01, 300
        y = np.asarray(lowpass_filt(jnp.ones(n), tau, DT))
        a = np.exp(-DT / tau)
        np.testing.assert_allclose(y, 1 - a ** np.arange(1, n + 1), rtol=1e-12)
        a_ours, b_ours = lowpass_coefficients(tau, DT)
        assert float(a_ours) == a and float(b_ours) == pytest.approx(-np.expm1(-DT / tau), rel=1e-15)


def test_lowpass_step_is_pure_and_vmaps():
    params = LowpassParams(0.005)
    state = Lowpass.init_state((4, 3))
    x = jnp.arange(12.0).reshape(4, 3)
    y, new = jax.jit(Lowpass.step, static_argnums=3)(x, state, params, DT)
    vstep = jax.jit(jax.vmap(Lowpass.step, in_axes=(0, 0, None, None)), static_argnums=3)
    vy, _ = vstep(x, state, params, DT)
    np.testing.assert_allclose(vy, y, rtol=1e-6)
    assert not np.asarray(state.y).any()  # input state untouched
    np.testing.assert_array_equal(new.y, y)
