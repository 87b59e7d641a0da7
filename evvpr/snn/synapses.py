"""Synapse models as pure JAX step functions, with Nengo's discretisation.

:data:`Lowpass` is the first-order lowpass ``tau dy/dt = x - y`` (impulse response
``exp(-t / tau) / tau``), discretised by zero-order hold as ``nengo.Lowpass`` is::

    a = exp(-dt / tau)
    y[n] = a * y[n - 1] + (1 - a) * x[n]

The input of the *current* step enters the output of the same step (nengo's
``LinearFilter`` one-state step without delay), so a constant input ``x`` from
``y = 0`` gives ``y[n] = x * (1 - a ** (n + 1))``. ``tau = 0`` passes the input
through. The coefficients are the exact ZOH values (``1 - a`` computed as
``-expm1(-dt / tau)``); nengo obtains them from a matrix exponential and may differ in
the last bit.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from evvpr.snn.neurons import STEP_S, rounded

__all__ = [
    "LowpassParams",
    "LowpassState",
    "lowpass_coefficients",
    "lowpass_init",
    "lowpass_step",
    "lowpass_filt",
    "SynapseModel",
    "Lowpass",
]


class LowpassParams(NamedTuple):
    """Parameters of :data:`Lowpass`.

    Attributes
    ----------
    tau
        Time constant, s; 0 passes the input through.
    """

    tau: Any = 0.005


class LowpassState(NamedTuple):
    """State of :data:`Lowpass`.

    Attributes
    ----------
    y
        Filter output of the previous step (units of the input).
    """

    y: jax.Array


def lowpass_coefficients(tau, dt: float = STEP_S):
    """ZOH coefficients ``(a, b)`` of ``y[n] = a y[n-1] + b x[n]`` for time constant ``tau`` s.

    ``a = exp(-dt / tau)``, ``b = 1 - a``; ``(0, 1)`` for ``tau = 0``.
    """
    tau = jnp.asarray(tau, dtype=jnp.result_type(float))
    ratio = -dt / jnp.where(tau > 0, tau, 1)
    a = jnp.where(tau > 0, jnp.exp(ratio), 0)
    b = jnp.where(tau > 0, -jnp.expm1(ratio), 1)
    return a, b


def lowpass_init(shape, *, y0=0.0, dtype=None) -> LowpassState:
    """Initial state with output ``y0`` (the steady state of a constant input ``y0``)."""
    dtype = jnp.result_type(float) if dtype is None else jnp.dtype(dtype)
    return LowpassState(jnp.broadcast_to(jnp.asarray(y0, dtype), shape))


def lowpass_step(x, state: LowpassState, params: LowpassParams, dt: float = STEP_S):
    """One step of :data:`Lowpass`.

    Parameters
    ----------
    x : array, any shape
        Input of this step.
    state : LowpassState
    params : LowpassParams
    dt : float
        Time step, s.

    Returns
    -------
    y : array, shape of ``x``
        Filtered output of this step (it includes ``x``).
    state : LowpassState
    """
    a, b = lowpass_coefficients(params.tau, dt)
    a = a.astype(state.y.dtype)
    b = b.astype(state.y.dtype)
    y = rounded(a * state.y) + rounded(b * x)
    return y, LowpassState(y)


def lowpass_filt(x, tau, dt: float = STEP_S, *, axis: int = 0, y0=0.0):
    """Filter a whole signal along ``axis``, as ``nengo.Lowpass(tau).filt(x, dt=dt, y0=y0)``.

    Parameters
    ----------
    x : array, time along ``axis``
    tau : float
        Time constant, s.
    dt : float
        Sample interval, s.
    axis : int
        Time axis.
    y0 : float or array
        Output before the first sample.

    Returns
    -------
    array, shape and dtype of ``x`` (floating)
    """
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    moved = jnp.moveaxis(x, axis, 0)
    params = LowpassParams(tau)

    def body(state, xi):
        y, state = lowpass_step(xi, state, params, dt)
        return state, y

    _, ys = jax.lax.scan(body, lowpass_init(moved.shape[1:], y0=y0, dtype=x.dtype), moved)
    return jnp.moveaxis(ys, 0, axis)


@dataclass(frozen=True)
class SynapseModel:
    """One synapse model: parameter and state tuples and pure functions.

    Attributes
    ----------
    name
        Name of the model.
    params
        Parameter NamedTuple class.
    init_state
        ``init_state(shape, *, y0=0.0, dtype=None) -> state``.
    step
        ``step(x, state, params, dt=STEP_S) -> (y, state)``.
    """

    name: str
    params: type
    init_state: Callable[..., Any]
    step: Callable[..., tuple[Any, Any]]


Lowpass = SynapseModel("lowpass", LowpassParams, lowpass_init, lowpass_step)
"""First-order lowpass synapse (``nengo.Lowpass``), zero-order hold."""
