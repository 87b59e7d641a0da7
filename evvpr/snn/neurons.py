"""Neuron models with Nengo's semantics, as pure JAX step functions.

Each model is a :class:`NeuronModel`: a parameter tuple, a state tuple, and pure
functions ``init_state``, ``step``, ``rates``, ``gain_bias`` and
``max_rates_intercepts``. Step functions have the form
``step(x, state, params, dt) -> (output, state)``, ``dt`` being the simulation
step in seconds (nengo's name; :data:`STEP_S` by default, ``SNNConfig.step_s`` in a
network); they are jit-able, vmap-able, elementwise over any array shape and generic
in the floating dtype (run them under ``jax.enable_x64(True)`` for float64).

A neuron receives the current ``J = gain * x + bias`` (dimensionless; the firing
threshold is ``J = 1`` for LIF and ``J = 0`` for rectified-linear models). With the
default ``gain = 1`` and ``bias = 0``, ``J`` is ``x`` itself, which is how a
converted network drives its neurons. Outputs are rates in Hz times ``amplitude``;
a spiking neuron emits ``amplitude / dt`` per spike in the step it spikes, so the
output integrates to ``amplitude`` per spike and its time average is the rate.

The models match ``nengo.neurons`` (nengo 4.1) operation for operation:

- :data:`RectifiedLinear`: ``amplitude * max(J, 0)``.
- :data:`SpikingRectifiedLinear`: the voltage accumulates ``max(J, 0) * dt`` each
  step; ``floor(voltage)`` spikes are emitted (several per step are allowed) and
  subtracted. No leak, no refractory period.
- :data:`LIFRate`: ``amplitude / (tau_ref + tau_rc * log1p(1 / (J - 1)))`` for
  ``J > 1``, else 0.
- :data:`LIF`: the voltage follows ``tau_rc dv/dt = J - v``, integrated exactly over
  the part of the step not spent refractory (``v -= (J - v) * expm1(-dt_eff /
  tau_rc)``). On crossing 1 the neuron spikes, the voltage resets to 0, and the
  refractory time is set to ``tau_ref`` plus the time from the interpolated spike
  time to the end of the step, so the refractory period starts at the spike, not at
  the step boundary. Voltages below ``min_voltage`` are clipped.

Initial voltages, as in nengo, are uniform in ``[0, 1)`` (drawn from the JAX key
given to ``init_state``); refractory times start at 0. :data:`NEURONS` registers the
four models by name for the converter.

Under ``jax.enable_x64(True)`` the jitted :data:`SpikingRectifiedLinear` step is bit
for bit nengo's (see :func:`rounded`); :data:`LIF` agrees to about 1e-13 (XLA's
``expm1`` differs from numpy's in the last bit) with identical spike times.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from numpy.typing import ArrayLike

from evvpr.registry import Registry

__all__ = [
    "STEP_S",
    "RectifiedLinearParams",
    "LIFParams",
    "NoState",
    "VoltageState",
    "LIFState",
    "relu_step",
    "spiking_relu_step",
    "lif_rate_step",
    "lif_step",
    "relu_rates",
    "lif_rates",
    "relu_gain_bias",
    "relu_max_rates_intercepts",
    "lif_gain_bias",
    "lif_max_rates_intercepts",
    "spike_counts",
    "rounded",
    "NeuronModel",
    "RectifiedLinear",
    "SpikingRectifiedLinear",
    "LIFRate",
    "LIF",
    "NEURONS",
]

STEP_S = 0.001
"""Default simulation time step, in seconds (nengo's and NengoDL's ``dt``; the step
functions here take it as ``dt``, nengo's name, and :class:`~evvpr.snn.network.SNNConfig`
as ``step_s``)."""


# --------------------------------------------------------------------------- params


class RectifiedLinearParams(NamedTuple):
    """Parameters of :data:`RectifiedLinear` and :data:`SpikingRectifiedLinear`.

    Attributes
    ----------
    amplitude
        Output scale: Hz per unit of current for the rate model; the output is
        ``amplitude / dt`` per spike for the spiking model.
    gain
        Current per unit input (dimensionless), scalar or broadcastable array.
    bias
        Current added to ``gain * x`` (dimensionless), scalar or broadcastable array.
    """

    amplitude: Any = 1.0
    gain: Any = 1.0
    bias: Any = 0.0


class LIFParams(NamedTuple):
    """Parameters of :data:`LIFRate` and :data:`LIF` (nengo's defaults).

    Attributes
    ----------
    tau_rc
        Membrane RC time constant, s.
    tau_ref
        Absolute refractory period, s.
    min_voltage
        Floor of the membrane voltage (dimensionless, threshold 1); ``-inf`` for
        none. Ignored by :data:`LIFRate`.
    amplitude
        Output scale; the output is ``amplitude / dt`` per spike (rates: Hz times
        ``amplitude``).
    gain, bias
        ``J = gain * x + bias`` (dimensionless), scalars or broadcastable arrays.
    """

    tau_rc: Any = 0.02
    tau_ref: Any = 0.002
    min_voltage: Any = 0.0
    amplitude: Any = 1.0
    gain: Any = 1.0
    bias: Any = 0.0


class NoState(NamedTuple):
    """State of a rate neuron: none."""


class VoltageState(NamedTuple):
    """State of :data:`SpikingRectifiedLinear`.

    Attributes
    ----------
    voltage
        Accumulated voltage in [0, 1) between steps (dimensionless, threshold 1).
    """

    voltage: jax.Array


class LIFState(NamedTuple):
    """State of :data:`LIF`.

    Attributes
    ----------
    voltage
        Membrane voltage (dimensionless, threshold 1, reset 0).
    refractory_time
        Refractory time left, s; it keeps counting down below zero once the
        refractory period is over (as in nengo), so only ``> 0`` means refractory.
    """

    voltage: jax.Array
    refractory_time: jax.Array


def rounded(product):
    """``product``, rounded before it is added to anything.

    XLA fuses ``a * b + c`` into one fused multiply-add, which rounds once where
    nengo's numpy rounds twice; this select (the identity, NaN kept) stands between
    the multiply and the add so that jitted steps round as nengo does, bit for bit.
    """
    return jnp.where(jnp.isnan(product), jnp.nan, product)


def _current(x, params):
    return rounded(params.gain * x) + params.bias


def _per_spike(params, dt, dtype):
    """``amplitude / dt``; in float32 as ``amplitude * (1 / dt)`` so that dt's rounding does not enter."""
    if jnp.dtype(dtype) == jnp.float64:
        return params.amplitude / dt
    return params.amplitude * (1.0 / dt)


def _dtype(dtype):
    return jnp.result_type(float) if dtype is None else jnp.dtype(dtype)


# --------------------------------------------------------------------------- init


def _no_state(shape, *, key=None, dtype=None) -> NoState:
    return NoState()


def _voltage_state(shape, *, key: jax.Array | None = None, dtype=None) -> VoltageState:
    dtype = _dtype(dtype)
    if key is None:
        return VoltageState(jnp.zeros(shape, dtype))
    return VoltageState(jax.random.uniform(key, shape, dtype, 0.0, 1.0))


def _lif_state(shape, *, key: jax.Array | None = None, dtype=None) -> LIFState:
    (voltage,) = _voltage_state(shape, key=key, dtype=dtype)
    return LIFState(voltage, jnp.zeros(shape, voltage.dtype))


# --------------------------------------------------------------------------- steps


def relu_step(x, state: NoState, params: RectifiedLinearParams, dt: float = STEP_S):
    """One step of :data:`RectifiedLinear`: ``amplitude * max(J, 0)``.

    Parameters
    ----------
    x : array, any shape
        Input; the current is ``gain * x + bias``.
    state : NoState
    params : RectifiedLinearParams
    dt : float
        Time step, s (unused by a rate neuron; kept for a uniform signature).

    Returns
    -------
    output : array, shape of ``x``
        Rate, Hz times ``amplitude``.
    state : NoState
    """
    return params.amplitude * jnp.maximum(0.0, _current(x, params)), state


def spiking_relu_step(x, state: VoltageState, params: RectifiedLinearParams, dt: float = STEP_S):
    """One step of :data:`SpikingRectifiedLinear` (nengo's integrate-and-fire ReLU).

    ``v += max(J, 0) * dt``; ``n = floor(v)`` spikes; ``v -= n``.

    Returns
    -------
    output : array, shape of ``x``
        ``n * amplitude / dt`` (several spikes per step are possible).
    state : VoltageState
    """
    voltage = state.voltage + rounded(jnp.maximum(_current(x, params), 0) * dt)
    n_spikes = jnp.floor(voltage)
    return _per_spike(params, dt, voltage.dtype) * n_spikes, VoltageState(voltage - n_spikes)


def lif_rate_step(x, state: NoState, params: LIFParams, dt: float = STEP_S):
    """One step of :data:`LIFRate`: the steady-state LIF rate of ``J``, Hz times ``amplitude``."""
    return lif_rates(x, params), state


def lif_step(x, state: LIFState, params: LIFParams, dt: float = STEP_S):
    """One step of :data:`LIF`, as ``nengo.LIF.step``.

    Parameters
    ----------
    x : array, any shape
        Input; the current ``J = gain * x + bias`` is held constant over the step.
    state : LIFState
    params : LIFParams
    dt : float
        Time step, s.

    Returns
    -------
    output : array, shape of ``x``
        ``amplitude / dt`` where the neuron spiked, else 0 (at most one spike per step).
    state : LIFState
    """
    J = _current(x, params)
    refractory_time = state.refractory_time - dt
    delta_t = jnp.clip(dt - refractory_time, 0, dt)
    voltage = state.voltage - rounded((J - state.voltage) * jnp.expm1(-delta_t / params.tau_rc))
    spiked = voltage > 1
    output = jnp.where(spiked, _per_spike(params, dt, voltage.dtype), 0).astype(voltage.dtype)
    # the spike time solves v(t) = 1 within the step; guarded where nothing spiked
    denom = jnp.where(spiked, J - 1, 1)
    t_spike = dt + rounded(params.tau_rc * jnp.log1p(-jnp.where(spiked, voltage - 1, 0) / denom))
    voltage = jnp.where(voltage < params.min_voltage, params.min_voltage, voltage)
    voltage = jnp.where(spiked, 0, voltage).astype(state.voltage.dtype)
    refractory_time = jnp.where(spiked, params.tau_ref + t_spike, refractory_time)
    return output, LIFState(voltage, refractory_time.astype(state.refractory_time.dtype))


# --------------------------------------------------------------------------- rates


def relu_rates(x, params: RectifiedLinearParams | None = None):
    """Rates of the rectified-linear models, Hz times ``amplitude`` (nengo's ``rates``)."""
    params = RectifiedLinearParams() if params is None else params
    return params.amplitude * jnp.maximum(0.0, _current(x, params))


def lif_rates(x, params: LIFParams | None = None):
    """Steady-state LIF rates, Hz times ``amplitude`` (nengo's ``LIFRate.rates``).

    ``amplitude / (tau_ref + tau_rc * log1p(1 / (J - 1)))`` where ``J > 1``, else 0.
    Safe to differentiate: the branch below threshold never sees ``1 / 0``.
    """
    params = LIFParams() if params is None else params
    j = _current(x, params) - 1
    above = j > 0
    safe_j = jnp.where(above, j, 1)
    rate = params.amplitude / (params.tau_ref + rounded(params.tau_rc * jnp.log1p(1.0 / safe_j)))
    return jnp.where(above, rate, 0)


# --------------------------------------------------------------------------- gain/bias


def relu_gain_bias(max_rates: ArrayLike, intercepts: ArrayLike, params=None):
    """Gain and bias of a rectified-linear neuron from its tuning (nengo's formula).

    Parameters
    ----------
    max_rates : (n,) array_like
        Rate, Hz, at input ``x = 1``.
    intercepts : (n,) array_like
        Input ``x`` where the rate becomes positive, in (-1, 1).
    params
        Unused (the formula does not depend on amplitude).

    Returns
    -------
    gain, bias : (n,) float64 ndarray
    """
    max_rates = np.asarray(np.atleast_1d(max_rates), dtype=float)
    intercepts = np.asarray(np.atleast_1d(intercepts), dtype=float)
    gain = max_rates / (1 - intercepts)
    bias = -intercepts * gain
    return gain, bias


def relu_max_rates_intercepts(gain: ArrayLike, bias: ArrayLike, params=None):
    """Inverse of :func:`relu_gain_bias`."""
    gain = np.asarray(gain, dtype=float)
    intercepts = -np.asarray(bias, dtype=float) / gain
    return gain * (1 - intercepts), intercepts


def lif_gain_bias(max_rates: ArrayLike, intercepts: ArrayLike, params: LIFParams | None = None):
    """Gain and bias of a LIF neuron from its tuning (nengo's analytic formula).

    Parameters
    ----------
    max_rates : (n,) array_like
        Rate, Hz, at input ``x = 1``; each must be below ``1 / tau_ref``.
    intercepts : (n,) array_like
        Input ``x`` where the rate becomes positive (``J = 1``), below 1.
    params : LIFParams
        Only ``tau_rc`` and ``tau_ref`` are used.

    Returns
    -------
    gain, bias : (n,) float64 ndarray
    """
    params = LIFParams() if params is None else params
    max_rates = np.asarray(np.atleast_1d(max_rates), dtype=float)
    intercepts = np.asarray(np.atleast_1d(intercepts), dtype=float)
    tau_rc, tau_ref = float(params.tau_rc), float(params.tau_ref)
    inv_tau_ref = 1.0 / tau_ref if tau_ref > 0 else np.inf
    if not np.all(max_rates < inv_tau_ref):
        worst = float(np.max(max_rates))
        raise ValueError(
            f"max_rates must be below 1 / tau_ref = {inv_tau_ref:.3f} Hz; found {worst:.3f} Hz"
        )
    x = 1.0 / (1 - np.exp((tau_ref - (1.0 / max_rates)) / tau_rc))
    gain = (1 - x) / (intercepts - 1.0)
    bias = 1 - gain * intercepts
    return gain, bias


def lif_max_rates_intercepts(gain: ArrayLike, bias: ArrayLike, params: LIFParams | None = None):
    """Inverse of :func:`lif_gain_bias`."""
    params = LIFParams() if params is None else params
    gain = np.asarray(gain, dtype=float)
    intercepts = (1 - np.asarray(bias, dtype=float)) / gain
    with np.errstate(divide="ignore", invalid="ignore"):
        max_rates = 1.0 / (
            float(params.tau_ref)
            - float(params.tau_rc) * np.log1p(1.0 / (gain * (intercepts - 1) - 1))
        )
    return max_rates, intercepts


def spike_counts(output, params, dt: float = STEP_S):
    """Spikes per neuron in one step from a spiking model's output (``output * dt / amplitude``).

    Rounded to whole spikes (the division is not exact in floating point).
    """
    return jnp.round(output * dt / params.amplitude)


# --------------------------------------------------------------------------- models


@dataclass(frozen=True)
class NeuronModel:
    """One neuron model: its parameter and state tuples and its pure functions.

    Attributes
    ----------
    name
        Registry name.
    spiking
        Whether the output is spikes (``amplitude / dt`` per spike) or a rate.
    params
        Parameter NamedTuple class; ``model.params(...)`` builds one.
    init_state
        ``init_state(shape, *, key=None, dtype=None) -> state``; voltages uniform in
        [0, 1) from ``key`` (zeros when ``key`` is None); float32 by default, float64
        under ``jax.enable_x64(True)``.
    step
        ``step(x, state, params, dt=STEP_S) -> (output, state)``.
    rates
        ``rates(x, params) -> Hz times amplitude``: the steady-state rate curve.
    gain_bias, max_rates_intercepts
        nengo's tuning conversions, numpy float64.
    rate_model
        Name of the rate model with the same rate curve (itself for rate models).
    """

    name: str
    spiking: bool
    params: type
    init_state: Callable[..., Any]
    step: Callable[..., tuple[Any, Any]]
    rates: Callable[..., Any]
    gain_bias: Callable[..., tuple[np.ndarray, np.ndarray]]
    max_rates_intercepts: Callable[..., tuple[np.ndarray, np.ndarray]]
    rate_model: str


RectifiedLinear = NeuronModel(
    "rectified_linear", False, RectifiedLinearParams, _no_state, relu_step, relu_rates,
    relu_gain_bias, relu_max_rates_intercepts, "rectified_linear",
)
"""Rectified-linear rate neuron (``nengo.RectifiedLinear``)."""

SpikingRectifiedLinear = NeuronModel(
    "spiking_rectified_linear", True, RectifiedLinearParams, _voltage_state, spiking_relu_step,
    relu_rates, relu_gain_bias, relu_max_rates_intercepts, "rectified_linear",
)
"""Integrate-and-fire rectified-linear neuron (``nengo.SpikingRectifiedLinear``)."""

LIFRate = NeuronModel(
    "lif_rate", False, LIFParams, _no_state, lif_rate_step, lif_rates,
    lif_gain_bias, lif_max_rates_intercepts, "lif_rate",
)
"""Leaky integrate-and-fire rate neuron (``nengo.LIFRate``)."""

LIF = NeuronModel(
    "lif", True, LIFParams, _lif_state, lif_step, lif_rates,
    lif_gain_bias, lif_max_rates_intercepts, "lif_rate",
)
"""Leaky integrate-and-fire spiking neuron (``nengo.LIF``)."""

NEURONS: Registry[NeuronModel] = Registry("neuron model", "evvpr.neurons")
"""Neuron models by name; other packages add theirs through the ``evvpr.neurons`` entry points."""
for _model in (RectifiedLinear, SpikingRectifiedLinear, LIFRate, LIF):
    NEURONS.register(_model)
del _model
