"""The time loop: a one-step cell scanned over time with ``jax.lax.scan`` (or unrolled).

A *cell* is a pure function ``cell(x, state, params) -> (output, state)`` that
advances a network (or one population) by one simulation step of ``step_s`` seconds;
it uses the same ``step_s`` that :func:`run` is given (:func:`neuron_cell` builds one from a
:class:`~evvpr.snn.neurons.NeuronModel`). :func:`run` presents the input's bins one
after another, each held for ``steps_per_bin`` steps, passes the cell's output
through an output :data:`~evvpr.snn.synapses.Lowpass` synapse, and reads one value
per bin by the :class:`Readout` rule:

- ``"last"``: the synapse output at the last step of the bin;
- ``"mean"``: the mean of the synapse output over the last ``mean_steps`` steps of
  the bin (all of its steps when ``mean_steps`` is None).

The cell state and the synapse state carry over from one bin to the next (nothing
is reset between bins), so the output of bin ``i`` depends on the earlier bins
through the synapse, as it would on a chip. The inference's output is
``outputs[-1]``.

Spike counting: ``count(output, state, params)`` is called after every step and its
result (a pytree of arrays, e.g. ``{"conv1": spikes, ...}``) is summed over all steps
in the loop's carry, so per-layer spike counts for :mod:`evvpr.energy` cost no memory
per step. A cell whose output is a tuple ``(y, taps)`` gives ``select=lambda o: o[0]``
to choose what the output synapse filters.

Callables and settings are static arguments of the compiled loop: pass the same
function objects between calls (define them once, or use :func:`neuron_cell`, which
caches) to reuse the compiled code.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp

from evvpr.snn.neurons import STEP_S, NeuronModel, spike_counts
from evvpr.snn.synapses import LowpassParams, LowpassState, lowpass_init, lowpass_step

__all__ = ["Readout", "RunResult", "run", "neuron_cell", "count_spikes", "identity"]

Cell = Callable[[Any, Any, Any], tuple[Any, Any]]


@dataclass(frozen=True)
class Readout:
    """How the network output is read.

    Attributes
    ----------
    tau
        Time constant of the output lowpass synapse, s; 0 reads the raw output.
    rule
        ``"last"``: synapse output at the last step of each bin. ``"mean"``: mean of
        the synapse output over the last ``mean_steps`` steps of each bin.
    mean_steps
        Steps averaged by ``"mean"``; None averages every step of the bin.
    """

    tau: float = 0.010
    rule: Literal["last", "mean"] = "last"
    mean_steps: int | None = None


class RunResult(NamedTuple):
    """What :func:`run` returns.

    Attributes
    ----------
    outputs : (n_bins, ...) array
        Readout of each bin; ``outputs[-1]`` is the output of the inference.
    trace : (n_bins, steps_per_bin, ...) array or None
        Synapse output at every step (only with ``record_steps=True``).
    counts : pytree
        Per-step ``count`` results summed over all steps (``{}`` without ``count``).
    state : pytree
        Cell state after the last step.
    synapse_state : LowpassState
        Output synapse state after the last step.
    steps : int
        Steps simulated: ``n_bins * steps_per_bin``.
    """

    outputs: jax.Array
    trace: jax.Array | None
    counts: Any
    state: Any
    synapse_state: LowpassState
    steps: int


def identity(output):
    """Default ``select``: the output synapse filters the whole cell output."""
    return output


def _no_count(output, state, params):
    return {}


@functools.partial(
    jax.jit,
    static_argnames=("cell", "steps_per_bin", "readout", "step_s", "select", "count", "record_steps", "unroll"),
)
def _run(cell, inputs, state, params, syn_state, *, steps_per_bin, readout, step_s, select, count,
         record_steps, unroll):
    scan = _unrolled_scan if unroll else jax.lax.scan
    syn_params = LowpassParams(readout.tau)
    first_mean = steps_per_bin - (readout.mean_steps or steps_per_bin)
    counts0 = jax.tree.map(
        lambda s: jnp.zeros(s.shape, s.dtype),
        jax.eval_shape(lambda x, st, p: count(*cell(x, st, p), p),
                       jax.tree.map(lambda a: a[0], inputs), state, params),
    )

    def step(carry, i, x):
        state, syn_state, counts, acc = carry
        out, state = cell(x, state, params)
        counts = jax.tree.map(jnp.add, counts, count(out, state, params))
        y, syn_state = lowpass_step(select(out), syn_state, syn_params, step_s)
        if readout.rule == "mean":
            acc = acc + jnp.where(i >= first_mean, y, 0).astype(acc.dtype)
        return (state, syn_state, counts, acc), (y if record_steps else None)

    def present(carry, x):
        state, syn_state, counts = carry
        acc = jnp.zeros_like(syn_state.y)
        (state, syn_state, counts, acc), ys = scan(
            lambda c, i: step(c, i, x), (state, syn_state, counts, acc), jnp.arange(steps_per_bin)
        )
        if readout.rule == "mean":
            value = acc / (steps_per_bin - first_mean)
        else:
            value = syn_state.y
        return (state, syn_state, counts), (value, ys)

    (state, syn_state, counts), (outputs, trace) = scan(
        present, (state, syn_state, counts0), inputs
    )
    return outputs, trace, counts, state, syn_state


def _unrolled_scan(f, init, xs):
    """``jax.lax.scan(f, init, xs)`` as straight-line code (one copy of ``f`` per element)."""
    carry, ys = init, []
    for i in range(jax.tree.leaves(xs)[0].shape[0]):
        carry, y = f(carry, jax.tree.map(lambda a: a[i], xs))
        ys.append(y)
    return carry, jax.tree.map(lambda *a: jnp.stack(a), *ys)


def run(
    cell: Cell,
    inputs,
    state,
    params,
    *,
    steps_per_bin: int,
    readout: Readout = Readout(),
    step_s: float = STEP_S,
    select: Callable[[Any], jax.Array] = identity,
    count: Callable[[Any, Any, Any], Any] | None = None,
    record_steps: bool = False,
    synapse_state: LowpassState | None = None,
    unroll: bool = False,
) -> RunResult:
    """Present ``inputs`` bin by bin to ``cell`` and read the filtered output (jitted).

    Parameters
    ----------
    cell
        ``cell(x, state, params) -> (output, state)``, one step of ``step_s`` seconds.
    inputs : (n_bins, ...) array or pytree of such arrays
        One input per bin; bin ``i`` is the cell's input for steps
        ``[i * steps_per_bin, (i + 1) * steps_per_bin)``.
    state
        Initial cell state (e.g. from ``NeuronModel.init_state`` with a key).
    params
        Cell parameters (weights, neuron parameters), a pytree.
    steps_per_bin
        Steps each bin is held, >= 1.
    readout
        Output synapse and readout rule, see :class:`Readout`.
    step_s
        Simulation time step, s; used by the output synapse (the cell must use the same).
    select
        ``select(output) -> array`` picks what the output synapse filters.
    count
        ``count(output, state, params) -> pytree`` evaluated after each step and
        summed over all steps (e.g. spike counts per layer).
    record_steps
        Also return the synapse output at every step.
    synapse_state
        Initial output synapse state; zeros by default.
    unroll
        Trace every step as straight-line code instead of a ``lax.scan`` (same
        result). XLA on CPU differentiates a network unrolled over its steps several
        times faster than the scan of it (4.6x for the edge U-Net in
        ``benchmarks/bench_snn.py``), at the cost of compiling one copy of the cell
        per step: for training on short presentations.

    Returns
    -------
    RunResult
    """
    if not isinstance(steps_per_bin, int) or steps_per_bin < 1:
        raise ValueError(f"steps_per_bin must be an integer >= 1; found {steps_per_bin!r}")
    if readout.rule not in ("last", "mean"):
        raise ValueError(f"readout.rule must be 'last' or 'mean'; found {readout.rule!r}")
    if readout.mean_steps is not None and not 1 <= readout.mean_steps <= steps_per_bin:
        raise ValueError(
            f"readout.mean_steps must be in [1, steps_per_bin = {steps_per_bin}]; "
            f"found {readout.mean_steps!r}"
        )
    if not readout.tau >= 0:
        raise ValueError(f"readout.tau must be >= 0 s; found {readout.tau!r}")
    if not step_s > 0:
        raise ValueError(f"step_s must be > 0 s; found {step_s!r}")
    leaves = jax.tree.leaves(inputs)
    if not leaves or any(jnp.ndim(a) < 1 or jnp.shape(a)[0] < 1 for a in leaves):
        raise ValueError("inputs must have a leading bins axis of length >= 1")
    n_bins = {jnp.shape(a)[0] for a in leaves}
    if len(n_bins) != 1:
        raise ValueError(f"inputs disagree on the number of bins: {sorted(n_bins)}")
    if synapse_state is None:
        shape = jax.eval_shape(lambda x, st, p: select(cell(x, st, p)[0]),
                               jax.tree.map(lambda a: a[0], inputs), state, params)
        synapse_state = lowpass_init(shape.shape, dtype=shape.dtype)
    outputs, trace, counts, state, syn_state = _run(
        cell, inputs, state, params, synapse_state, steps_per_bin=steps_per_bin, readout=readout,
        step_s=float(step_s), select=select, count=count or _no_count, record_steps=record_steps, unroll=bool(unroll),
    )
    return RunResult(outputs, trace, counts, state, syn_state, n_bins.pop() * steps_per_bin)


@functools.cache
def neuron_cell(model: NeuronModel, step_s: float = STEP_S) -> Cell:
    """A cell of one population of ``model`` neurons driven by the input (cached per model, step)."""

    def cell(x, state, params):
        return model.step(x, state, params, step_s)

    cell.__name__ = f"{model.name}_cell"
    return cell


@functools.cache
def count_spikes(step_s: float = STEP_S) -> Callable[[Any, Any, Any], jax.Array]:
    """A ``count`` hook for :func:`neuron_cell`: spikes per neuron this step (cached per step)."""

    def count(output, state, params):
        return spike_counts(output, params, step_s)

    return count
