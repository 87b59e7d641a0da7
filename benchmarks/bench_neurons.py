"""Neuron step throughput: evvpr's jitted JAX steps against nengo and snntorch.

All peers run the same float32 input currents (``--steps`` x ``--neurons``, uniform
in [-0.5, 6]) on one pinned core and return the spike count of every neuron:

- evvpr: ``SpikingRectifiedLinear`` and ``LIF`` steps in one jitted ``lax.scan``;
- nengo: ``neuron_type.step`` (numpy, in place) in a Python loop, as its
  reference simulator runs it; spike counts must equal evvpr's exactly;
- snntorch: ``snn.Leaky`` under ``torch.no_grad`` in a Python loop. It is a
  different discretisation (Euler leak ``beta = exp(-dt / tau_rc)``, subtractive
  or zero reset, no refractory period, one spike per step; ``beta = 1`` with
  subtractive reset for the integrate-and-fire ReLU), so its counts are reported,
  not compared, and only its speed is.

    uv run python benchmarks/bench_neurons.py [--neurons 10000] [--steps 1000] [--repeat 5]

Prints neuron-updates per second and the ratios; writes ``bench_neurons.json``.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import argument_parser, measure, pin_one_core, write_report  # noqa: E402

DT = 0.001


def _evvpr(model_name: str, currents: np.ndarray, v0: np.ndarray):
    import jax
    import jax.numpy as jnp

    from evvpr.snn import (
        LIF,
        LIFParams,
        LIFState,
        RectifiedLinearParams,
        SpikingRectifiedLinear,
        VoltageState,
    )

    if model_name == "spiking_relu":
        model, params = SpikingRectifiedLinear, RectifiedLinearParams()
        state = VoltageState(jnp.asarray(v0))
    else:
        model, params = LIF, LIFParams()
        state = LIFState(jnp.asarray(v0), jnp.zeros_like(jnp.asarray(v0)))

    @jax.jit
    def go(state, currents):
        def body(carry, x):
            state, counts = carry
            out, state = model.step(x, state, params, DT)
            return (state, counts + out * DT), None

        return jax.lax.scan(body, (state, jnp.zeros_like(state.voltage)), currents)[0][1]

    cur = jnp.asarray(currents)
    return lambda: np.asarray(go(state, cur).block_until_ready())


def _nengo(model_name: str, currents: np.ndarray, v0: np.ndarray):
    import nengo

    def go():
        n = currents.shape[1]
        out, counts = np.zeros(n, np.float32), np.zeros(n, np.float32)
        voltage = v0.copy()
        if model_name == "spiking_relu":
            neuron = nengo.SpikingRectifiedLinear()
            for j in currents:
                neuron.step(DT, j, out, voltage)
                counts += out * DT
        else:
            neuron, ref = nengo.LIF(), np.zeros(n, np.float32)
            for j in currents:
                neuron.step(DT, j, out, voltage, ref)
                counts += out * DT
        return counts

    return go


def _snntorch(model_name: str, currents: np.ndarray, v0: np.ndarray):
    import snntorch as snn
    import torch

    torch.set_num_threads(1)
    if model_name == "spiking_relu":  # integrate-and-fire: v += J dt, subtract 1 per spike
        neuron = snn.Leaky(beta=1.0, threshold=1.0, reset_mechanism="subtract")
        drive = torch.from_numpy(np.maximum(currents, 0) * DT)
    else:  # Euler LIF towards J with time constant tau_rc, reset to zero
        beta = math.exp(-DT / 0.02)
        neuron = snn.Leaky(beta=beta, threshold=1.0, reset_mechanism="zero")
        drive = torch.from_numpy(currents * (1 - beta))

    def go():
        with torch.no_grad():
            mem = torch.from_numpy(v0.copy())
            counts = torch.zeros_like(mem)
            for x in drive:
                spk, mem = neuron(x, mem)
                counts += spk
        return counts.numpy()

    return go


def main() -> None:
    parser = argument_parser(__file__, __doc__)
    parser.add_argument("--neurons", type=int, default=10_000)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    pin_one_core()

    rng = np.random.default_rng(0)
    currents = rng.uniform(-0.5, 6.0, (args.steps, args.neurons)).astype(np.float32)
    v0 = rng.uniform(0, 1, args.neurons).astype(np.float32)
    updates = args.steps * args.neurons
    results, ratios = [], {}
    for model_name in ("spiking_relu", "lif"):
        scale = 100.0 if model_name == "spiking_relu" else 1.0  # ReLU: 0 to 600 Hz
        cur = currents * np.float32(scale)
        row, counts = {}, {}
        for peer, make in (("evvpr", _evvpr), ("nengo", _nengo), ("snntorch", _snntorch)):
            fn = make(model_name, cur, v0)
            counts[peer] = fn()
            timing = measure(fn, repeat=args.repeat)
            row[peer] = timing.row(peer, group=model_name, neuron_updates_per_s=updates / timing.median_s,
                                   spikes=float(counts[peer].sum()))
        row["nengo"]["counts_equal_evvpr"] = equal = bool(np.array_equal(counts["evvpr"], counts["nengo"]))
        for peer in ("nengo", "snntorch"):
            ratios[f"{model_name}: speedup_vs_{peer}"] = row[peer]["median_s"] / row["evvpr"]["median_s"]
        results.extend(row.values())
        print(f"{model_name:>13}: evvpr {row['evvpr']['neuron_updates_per_s'] / 1e6:8.1f} M/s | "
              f"nengo {row['nengo']['neuron_updates_per_s'] / 1e6:6.1f} M/s "
              f"(x{ratios[f'{model_name}: speedup_vs_nengo']:.1f}, counts equal: {equal}) | "
              f"snntorch {row['snntorch']['neuron_updates_per_s'] / 1e6:6.1f} M/s "
              f"(x{ratios[f'{model_name}: speedup_vs_snntorch']:.1f})")
    write_report(args.out, Path(__file__).stem, packages=("jax", "jaxlib", "nengo", "torch", "snntorch"),
                 input={"neurons": args.neurons, "steps": args.steps, "dt_s": DT, "repeat": args.repeat,
                        "dtype": "float32", "threads": 1},
                 results=results, ratios=ratios)


if __name__ == "__main__":
    main()
