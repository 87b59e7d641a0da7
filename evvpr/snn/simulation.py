"""A network in time: the one-step cell, its initial state and the presentation of bins.

Presentation (:func:`simulate`): the ``T`` bins of an event tensor are normalised
(:func:`~evvpr.snn.presentation.prepare_input`) and presented one after another, each
held for ``steps_per_bin`` steps of ``SNNConfig.step_s``; nothing is reset between bins. The ops
that read the input through no neurons (padding and the first convolution) are
constant while a bin is held and are computed once per bin (once per presentation
when static). Each presented bin holds that bin's events (``presentation = "bins"``),
the running mean of the bins so far (``"cumulative"``: the input accumulates the
window's events, and the last bin is what the CNN sees), or the CNN's own input in
every bin (``"static"``: NengoDL's way of presenting an image for ``T`` steps; the
network then takes any input the CNN takes, a stacked tensor of several time bins
included). A bin has as many channels as the first layer takes: one for the event
tensor, two (OFF, ON) for the polarity tensor of a network converted from a CNN on
polarity images. The output (the final convolution's logit) goes through the output
synapse of ``SNNConfig.readout`` (:class:`~evvpr.snn.run.Readout`); the default rule
is the mean of the synapse output over every step of a bin, and the inference's logit
is that of the last bin. ``sigmoid`` of it is the edge probability. The time loop is
:func:`evvpr.snn.run.run`'s ``lax.scan``.

Counting (``count=True``): per neuron op its spikes, and per linear or pooling op
the *activity* of its input summed over all steps, from which
:func:`~evvpr.snn.counts.layer_counts` makes :class:`~evvpr.energy.LayerCount` rows
(synaptic events = activity x exact fan-out). Activity is the number of spikes an
input element sent; an input that is not a spike train counts as the spikes it would
be at its rate scale (``|x| * s * step_s`` per step): the network input at
``scales["input"]``, and a transposed convolution's output (read by the next
convolution without neurons in between) at the scale of the neurons that feed it. A
convolution after a pooling op receives every spike of the pooled window (exact for
average pooling, an upper bound for max pooling).
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from evvpr.snn.network import Network, SNNConfig, _in_channels, _neuron_params
from evvpr.snn.neurons import NEURONS, NeuronModel
from evvpr.snn.ops import (
    Concat,
    Conv,
    ConvTranspose,
    CropTo,
    Neurons,
    Op,
    PadTo,
    Pool,
    _evaluate,
    _pool,
    _source_map,
)
from evvpr.snn.presentation import prepare_input
from evvpr.snn.rate import _activations
from evvpr.snn.run import run
from evvpr.snn.synapses import LowpassParams, lowpass_init, lowpass_step

__all__ = ["MODES", "SimResult", "init_state", "make_cell", "predict", "simulate"]

MODES = ("spiking", "rate", "surrogate")
"""Simulation modes: spiking neurons; their rate models; spiking forward with the rate derivative backward."""


class SimResult(NamedTuple):
    """What :func:`simulate` returns.

    Attributes
    ----------
    logits : (N, 1, H, W) jax.Array
        Readout of the last bin (the inference's output).
    outputs : (T, N, 1, H, W) jax.Array
        Readout of every bin.
    counts : dict
        With ``count=True``: ``"spikes/<op>"`` spikes per neuron and ``<op>`` input
        activity of each linear and pooling op, summed over all steps, NHWC; else ``{}``.
    steps : int
        Steps simulated (``T * steps_per_bin``).
    trace : (T, steps_per_bin, N, 1, H, W) jax.Array or None
        Readout synapse output at every step (``record_steps=True``).
    """

    logits: jax.Array
    outputs: jax.Array
    counts: dict
    steps: int
    trace: jax.Array | None = None


def simulate(net: Network, tensor, *, key: jax.Array | None = None, mode: str = "spiking", count: bool = False,
             steps_per_bin: int | None = None, record_steps: bool = False, remat: bool = False,
             prepared: bool = False, unroll: bool = False) -> SimResult:
    """Present event tensors to the network over time (see the module notes).

    Parameters
    ----------
    net
        The network.
    tensor : (N, T C, H, W) or (T C, H, W) array
        Event tensors (:func:`~evvpr.snn.presentation.prepare_input`); with
        ``prepared=True`` already its output.
    key
        JAX key of the initial voltages (uniform in [0, 1)); None starts them at 0.
    mode
        ``"spiking"``, ``"rate"`` (the rate models in the same loop, synapses
        included) or ``"surrogate"`` (spiking forward, rate derivative backward).
    count
        Record spikes and input activity (:func:`~evvpr.snn.counts.layer_counts` uses them).
    steps_per_bin
        Overrides ``net.config.steps_per_bin``.
    record_steps
        Also return the readout at every step.
    remat
        Recompute steps in the backward pass (training memory).
    prepared
        ``tensor`` is already :func:`~evvpr.snn.presentation.prepare_input`'s output
        ``(T, N, H, W, C)``.
    unroll
        Straight-line time loop (:func:`evvpr.snn.run.run`): faster gradients on CPU.

    Returns
    -------
    SimResult
    """
    x = tensor if prepared else prepare_input(net, tensor)
    k = net.config.steps_per_bin if steps_per_bin is None else int(steps_per_bin)
    cell = make_cell(net.program, net.config, mode, count, remat)
    state = init_state(net, x.shape[1:4], key=key, mode=mode)
    held = _hold(net.program, net.params, x, net.config.presentation == "static")
    res = run(cell, held, state, (net.params, net.scales), steps_per_bin=k, readout=net.config.readout,
              step_s=net.config.step_s, select=_select if count else _identity, count=_count if count else None,
              record_steps=record_steps, unroll=unroll)
    outputs = jnp.transpose(res.outputs, (0, 1, 4, 2, 3))
    trace = None if res.trace is None else jnp.transpose(res.trace, (0, 1, 2, 5, 3, 4))
    return SimResult(outputs[-1], outputs, res.counts, res.steps, trace)


def _identity(output):
    return output


def predict(net: Network, tensor, *, key: jax.Array | None = None, mode: str = "spiking") -> np.ndarray:
    """Edge probabilities ``sigmoid(logit)`` of event tensors, float32 numpy ``(N, H, W)``."""
    logits = simulate(net, tensor, key=key, mode=mode).logits
    return np.asarray(jax.nn.sigmoid(logits)[:, 0], dtype=np.float32)


@functools.cache
def make_cell(program: tuple[Op, ...], config: SNNConfig, mode: str = "spiking", count: bool = False,
              remat: bool = False):
    """The one-step cell of a network for :func:`evvpr.snn.run.run` (cached).

    ``cell(x, state, params) -> (output, state)`` with ``x`` the buffers of one held
    bin (``{"input": (N, H, W, C), ...}``, :func:`_hold`: the ops that read the input
    through no neurons are computed once per bin, not per step), ``state`` from
    :func:`init_state` and ``params = (weights, scales)``. The output is the logit ``(N, H, W, 1)``, or ``(logit, taps)`` with
    ``count=True`` (spikes per neuron op as ``"spikes/<op>"``, input activity per
    linear and pooling op under the op's name). ``mode``: see :data:`MODES`.
    ``remat`` recomputes the step in the backward pass instead of storing it.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, found {mode!r}")
    spiking_model = config.model
    rate_model = NEURONS.get(spiking_model.rate_model)
    if mode == "rate" or not spiking_model.spiking:
        model, step = rate_model, functools.partial(_step, rate_model, config.step_s)
    elif mode == "surrogate":
        model, step = spiking_model, _spiking_rate_grad(spiking_model, rate_model, config.step_s)
    else:
        model, step = spiking_model, functools.partial(_step, spiking_model, config.step_s)
    syn = LowpassParams(config.synapse_tau)
    dt = config.step_s
    sources = _source_map(program)

    def body(x, state, params):
        weights, scales = params
        new_state, raw = {}, {}

        def neuron_fn(op, v):
            s = scales[op.name]
            nstate, sstate = state[op.name]
            out, nstate = step(v, nstate, _neuron_params(model, config, s))
            raw[op.name] = out
            y, sstate = lowpass_step(out, sstate, syn, dt) if config.synapse_tau > 0 else (out, sstate)
            new_state[op.name] = (nstate, sstate)
            return y

        bufs = _evaluate(program, weights, x, neuron_fn, collect=True)
        y = bufs[program[-1].name]
        if not count:
            return y, new_state
        taps = _taps(program, bufs, raw, scales, dt, model.spiking and mode != "rate", sources)
        return (y, taps), new_state

    cell = jax.checkpoint(body) if remat else body
    return cell


def _step(model, dt, x, state, params):
    return model.step(x, state, params, dt)


def _spiking_rate_grad(model: NeuronModel, rate_model: NeuronModel, dt: float):
    """``model.step`` forward, the derivative of ``rate_model.rates`` backward (KerasSpiking's rule)."""

    @jax.custom_vjp
    def inner(x, state, params):
        return model.step(x, state, params, dt)

    def fwd(x, state, params):
        return model.step(x, state, params, dt), (x, state, params)

    def bwd(res, cotangent):
        x, state, params = res
        g_out, _ = cotangent
        _, vjp = jax.vjp(lambda v: rate_model.rates(v, params), x)
        (g_x,) = vjp(g_out)
        return g_x, jax.tree.map(jnp.zeros_like, state), jax.tree.map(jnp.zeros_like, params)

    inner.defvjp(fwd, bwd)

    def step(x, state, params):
        return inner(x, state, jax.tree.map(lambda v: jnp.asarray(v, x.dtype), params))

    return step


def _select(output):
    return output[0]


def _count(output, state, params):
    return output[1]


def _scale_of(program, sources, scales, name):
    """Rate scale at which buffer ``name`` counts as spikes."""
    ops = {op.name: op for op in program}
    while True:
        src = sources[name][0]
        if src == "input" or isinstance(ops[src], Neurons):
            return scales[src]
        name = ops[src].inputs[0]


def _taps(program, bufs, raw, scales, dt, spiking, sources):
    ops = {op.name: op for op in program}
    activity: dict[str, jax.Array] = {}

    def act(name):
        if name in activity:
            return activity[name]
        op = ops.get(name)
        if name == "input":
            a = jnp.abs(bufs[name]) * (scales["input"] * dt)
        elif isinstance(op, Neurons):
            a = jnp.abs(raw[name]) * (scales[name] * dt)
            a = jnp.round(a) if spiking else a
        elif isinstance(op, Pool):
            a = _pool(act(op.src), op, "sum")
        elif isinstance(op, Concat):
            a = jnp.concatenate([act(s) for s in op.srcs], axis=-1)
        elif isinstance(op, PadTo):
            a = jnp.pad(act(op.src), ((0, 0), (0, bufs[name].shape[1] - bufs[op.src].shape[1]),
                                      (0, bufs[name].shape[2] - bufs[op.src].shape[2]), (0, 0)))
        elif isinstance(op, CropTo):
            a = act(op.src)[:, : bufs[name].shape[1], : bufs[name].shape[2], :]
        else:  # a linear op's output read without neurons in between
            a = jnp.abs(bufs[name]) * (_scale_of(program, sources, scales, op.src) * dt)
        activity[name] = a
        return a

    taps = {}
    for op in program:
        if isinstance(op, (Conv, ConvTranspose, Pool)):
            taps[op.name] = act(op.src)
        elif isinstance(op, Neurons):
            taps["spikes/" + op.name] = act(op.name)
    return taps


def init_state(net: Network, shape: tuple[int, int, int], *, key: jax.Array | None, mode: str = "spiking"):
    """Initial cell state for inputs of ``(N, H, W)``: neuron voltages uniform in [0, 1)
    from ``key`` (zeros without a key; one draw of every layer's voltages, in program
    order), refractory times and synapses at 0. ``{op name: (neuron state, LowpassState)}``."""
    return _init_state(net, None if key is None else key, tuple(int(s) for s in shape), mode)


@functools.partial(jax.jit, static_argnames=("shape", "mode"))
def _init_state(net, key, shape, mode):
    x = jax.ShapeDtypeStruct((*shape, _in_channels(net)), jnp.float32)
    shapes = jax.eval_shape(_activations.__wrapped__, net, x)
    model = net.config.model if mode != "rate" else NEURONS.get(net.config.model.rate_model)
    ops = net.neuron_ops
    sizes = [math.prod(shapes[op.name].shape) for op in ops]
    draws = None
    if key is not None and ops and "voltage" in getattr(model.init_state((1,)), "_fields", ()):
        draws = jax.random.uniform(key, (sum(sizes),), jnp.float32, 0.0, 1.0)  # one draw for all layers
    state, start = {}, 0
    for op, size in zip(ops, sizes):
        s = shapes[op.name].shape
        neuron = model.init_state(s, dtype=jnp.float32)
        if draws is not None:
            neuron = neuron._replace(voltage=draws[start:start + size].reshape(s))
        start += size
        state[op.name] = (neuron, lowpass_init(s, dtype=jnp.float32))
    return state


def _held_ops(program) -> tuple[Op, ...]:
    """The ops that read the input through no neurons (padding, the first convolution):
    constant while a bin is held, so :func:`simulate` computes them once per bin."""
    held, ops = {"input"}, []
    for op in program:
        if not isinstance(op, Neurons) and all(src in held for src in op.inputs):
            held.add(op.name)
            ops.append(op)
    return tuple(ops)


@functools.partial(jax.jit, static_argnames=("program", "static"))
def _hold(program, weights, x, static: bool):
    """The held buffers (``"input"`` and :func:`_held_ops`) of presented bins ``x``
    ``(T, N, H, W, C)``, each ``(T, N, ...)``: computed on the first bin alone when every
    bin is the same (``static``), on all bins in one batch otherwise."""
    shown = x[:1] if static else x
    bufs = _evaluate(_held_ops(program), weights, shown.reshape(-1, *x.shape[2:]), None, collect=True)
    t, n = x.shape[:2]
    return {name: jnp.broadcast_to(v.reshape(shown.shape[0], n, *v.shape[1:]), (t, n, *v.shape[1:]))
            for name, v in bufs.items()}
