"""Ev-ReconNet-S inference time per edge image at 346x260, T = 10 bins, on one CPU core.

Same input for every method in one run: a tensor of 10 bins at 346x260 with the
network's channels per bin (two, OFF and ON, for the shipped polarity network; Poisson
counts scaled to [0, 255], as :func:`evvpr.represent.polarity_tensor` makes them),
normalised once by :func:`evvpr.snn.presentation.prepare_input`. Measured:

- ``jax_snn``: the converted network (``evreconnet-c`` weights, or random weights
  of the same architecture when no checkpoint is shipped; weights do not change the
  speed), spiking rectified-linear neurons, 10 ms synapses, ``--steps`` steps per
  bin, jitted (``evvpr.snn.simulation.simulate``, the compiled loop is reused);
- ``snntorch``: the same network written with snntorch (``snntorch.Leaky`` with
  ``beta = 1``, threshold 1, reset by subtraction, fed ``relu(s x) dt`` per step:
  the integrate-and-fire neuron of nengo's ``SpikingRectifiedLinear`` up to its
  several-spikes-per-step rule; the same lowpass synapses and readout), the torch
  convolutions of the CNN, eager, ``torch.no_grad``;
- ``cnn``: one forward pass of the torch CNN on the mean bin (one image);
- training steps (``train_*``): loss and weight gradients (binary cross-entropy of the
  logit) on one 176x176 crop at the shipped ``evreconnet-s`` discretisation (one step
  per bin, 10 steps), spiking forward and surrogate backward: JAX through
  ``lax.scan`` and unrolled (``FitConfig.unroll``, the default) with
  :func:`evvpr.snn.train.loss_fn`, and snntorch by backpropagation through time
  (its default arctan surrogate; the derivative differs, the work is the same).

Both simulations start from zero voltages, so their outputs are compared
(``max_abs_logit_diff``, and the fraction of pixels within 0.05): they differ where
a neuron is driven above ``1 / dt`` = 1000 Hz (the standardised input of sparse
events reaches that in the first layer), because ``snntorch.Leaky`` emits at most
one spike per step while nengo's rule emits several (the trained biases alone drive
some neurons that fast), and each spike that differs changes every later layer. They
are compared again on the input scaled down 20 times, and on a small U-Net with zero
biases (16x16, 30 steps per bin), where the two must agree to float rounding. Targets of the issue: the JAX SNN at least 2x faster
than snntorch, and its cost per simulated step within 1.5x of one CNN forward (the
training timings have no target).
Each timing is the median of ``--repeat`` runs after one warm-up, in CPU seconds of
the process (robust to other processes on the machine); median wall times are
recorded too. Results go to ``bench_snn.json`` next to this script.

Usage::

    uv run python benchmarks/bench_snn.py [--steps 10] [--repeat 3]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_var] = "1"
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

from common import argument_parser, measure, pin_one_core, write_report  # noqa: E402


def timed(fn, repeat: int):
    """:func:`common.measure` in process CPU seconds; the warm-up compiles."""
    return measure(fn, repeat=repeat, clock="cpu")


def snntorch_network(net, model):
    """The converted ``net`` as a torch/snntorch step function over the CNN's own modules."""
    import snntorch
    import torch
    import torch.nn.functional as F

    from evvpr.snn.ops import Concat, Conv, ConvTranspose, CropTo, Neurons, PadTo, Pool

    cfg = net.config
    a = float(np.exp(-cfg.step_s / cfg.synapse_tau))
    scales = {k: float(v) for k, v in net.scales.items()}
    neurons = {op.name: snntorch.Leaky(beta=1.0, threshold=1.0, reset_mechanism="subtract") for op in net.neuron_ops}

    def step(x, state):
        bufs = {"input": x}
        for op in net.program:
            if isinstance(op, (Conv, ConvTranspose)):
                out = model.get_submodule(op.name)(bufs[op.src])
            elif isinstance(op, Neurons):
                s = scales[op.name]
                mem, syn = state[op.name]
                spk, mem = neurons[op.name](F.relu(bufs[op.src] * s) * cfg.step_s, mem)
                syn = a * syn + (1 - a) * (spk / (s * cfg.step_s))
                state[op.name] = (mem, syn)
                out = syn
            elif isinstance(op, Pool):
                out = F.max_pool2d(bufs[op.src], op.kernel, op.stride, op.padding)
            elif isinstance(op, Concat):
                out = torch.cat([bufs[s] for s in op.srcs], dim=1)
            elif isinstance(op, PadTo):
                v = bufs[op.src]
                out = F.pad(v, (0, (-v.shape[3]) % op.multiple, 0, (-v.shape[2]) % op.multiple))
            elif isinstance(op, CropTo):
                like = bufs[op.like]
                out = bufs[op.src][..., : like.shape[2], : like.shape[3]]
            bufs[op.name] = out
        return bufs[net.output]

    def init(x):
        with torch.no_grad():
            shapes = {}
            probe = {op.name: (torch.zeros(1), torch.zeros(1)) for op in net.neuron_ops}

            def record(xx, st):
                return step(xx, st)

            record(x, probe)
            for op in net.neuron_ops:
                shapes[op.name] = probe[op.name][1].shape
        return {k: (torch.zeros(v), torch.zeros(v)) for k, v in shapes.items()}

    def simulate(bins, steps_per_bin, grad=False):
        """bins (T, 1, C, H, W) torch; returns the readout logit of the last bin (mean over its steps)."""
        with torch.set_grad_enabled(grad):
            state = init(bins[0])
            readout = torch.zeros(())  # takes the output's shape (1, 1, H, W) at the first step
            ra = float(np.exp(-cfg.step_s / cfg.readout.tau))
            for x in bins:
                acc = 0.0
                for _ in range(steps_per_bin):
                    y = step(x, state)
                    readout = ra * readout + (1 - ra) * y
                    acc += readout
                value = acc / steps_per_bin
            return value

    return simulate


def train_steps(net, model, x, repeat: int) -> dict:
    """Timings of one training step (see the module notes) on a 176x176 crop of ``x``."""
    import jax
    import torch

    from evvpr.snn.train import loss_fn

    net1 = net.with_steps_per_bin(1)
    xc = x[:, :, :176, :176, :]
    target = (np.random.default_rng(1).random((1, 176, 176)) < 0.1).astype(np.float32)
    key = jax.random.key(0)
    out = {}
    for name, unroll in (("train_jax_scan", False), ("train_jax_unrolled", True)):
        step = jax.jit(jax.value_and_grad(lambda p, u=unroll: loss_fn(p, net1, xc, target, key, mode="surrogate",
                                                                       loss="bce", unroll=u)))
        out[name] = timed(lambda: jax.block_until_ready(step(net1.params)), max(1, repeat - 1))
    snnt = snntorch_network(net1, model)
    bins = torch.from_numpy(np.transpose(np.asarray(xc), (0, 1, 4, 2, 3)).copy())
    y = torch.from_numpy(target[:, None])

    def torch_step():
        model.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(snnt(bins, 1, grad=True), y)
        loss.backward()
        return loss

    out["train_snntorch"] = timed(torch_step, max(1, repeat - 1))
    return out


def main() -> None:
    parser = argument_parser(__file__, __doc__)
    parser.add_argument("--steps", type=int, default=10, help="steps per bin")
    parser.add_argument("--bins", type=int, default=10)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    pin_one_core()

    import jax
    import torch

    torch.set_num_threads(1)
    from converters import ConvertConfig, convert
    from evvpr.edges.registry import SHIPPED_WEIGHTS
    from evvpr.edges.unet import UNetConfig, build_unet
    from evvpr.snn.presentation import prepare_input
    from evvpr.snn.simulation import simulate

    weights = "random (seed 0)"
    if SHIPPED_WEIGHTS.with_name(SHIPPED_WEIGHTS.name + ".safetensors").is_file():
        from evvpr.edges.checkpoint import load_checkpoint

        model = load_checkpoint(SHIPPED_WEIGHTS).model
        weights = "evreconnet-c (shipped)"
    else:
        model = build_unet(UNetConfig(), seed=0)
    model.eval()
    net = convert(model, ConvertConfig(presented_bins=args.bins, steps_per_bin=args.steps))
    h, w = 260, 346
    rng = np.random.default_rng(0)
    counts = rng.poisson(0.3, (1, args.bins * net.in_channels, h, w)).astype(np.float32)
    tensor = counts * (255.0 / counts.max())  # bin-major, the network's channels per bin
    x = prepare_input(net, tensor)  # (T, 1, H, W, C)
    x.block_until_ready()
    steps = args.bins * args.steps

    def jax_run():
        return simulate(net, x, key=None, prepared=True).logits.block_until_ready()

    bins_t = torch.from_numpy(np.transpose(np.asarray(x), (0, 1, 4, 2, 3)).copy())  # (T, 1, C, H, W)
    image = bins_t.mean(dim=0)
    snnt = snntorch_network(net, model)

    def torch_run():
        return snnt(bins_t, args.steps)

    def cnn_run():
        with torch.inference_mode():
            return model(image)

    gap = np.abs(np.asarray(jax_run()) - torch_run().numpy())
    diff, close = float(gap.max()), float(np.mean(gap < 0.05))
    # the same check where no neuron needs a second spike in a step: inputs scaled down 20x
    quiet = simulate(net, x * 0.05, key=None, prepared=True).logits
    quiet_gap = float(np.abs(np.asarray(quiet) - snnt(bins_t * 0.05, args.steps).numpy()).max())
    # and on a small U-Net with zero biases (random weights), 16x16, 30 steps per bin
    small = build_unet(UNetConfig(widths=(4, 8)), seed=0).eval()
    small_net = convert(small, ConvertConfig(presented_bins=2, steps_per_bin=30))
    xs = prepare_input(small_net, rng.poisson(0.3, (1, 2, 16, 16)).astype(np.float32) * 100)
    small_jax = np.asarray(simulate(small_net, xs, key=None, prepared=True).logits)
    small_torch = snntorch_network(small_net, small)(
        torch.from_numpy(np.transpose(np.asarray(xs), (0, 1, 4, 2, 3)).copy()), 30).numpy()
    small_gap = float(np.abs(small_jax - small_torch).max())
    timings = {"jax_snn": timed(jax_run, args.repeat), "snntorch": timed(torch_run, max(1, args.repeat - 1)),
               "cnn": timed(cnn_run, max(5, args.repeat)), **train_steps(net, model, x, args.repeat)}
    cpu = {name: t.cpu_s for name, t in timings.items()}
    per_step = cpu["jax_snn"] / steps
    ratios = {
        "snntorch_over_jax": cpu["snntorch"] / cpu["jax_snn"],
        "train_scan_over_unrolled": cpu["train_jax_scan"] / cpu["train_jax_unrolled"],
        "train_snntorch_over_jax_unrolled": cpu["train_snntorch"] / cpu["train_jax_unrolled"],
        "jax_step_over_cnn_forward": per_step / cpu["cnn"],
        "jax_inference_over_cnn_forward": cpu["jax_snn"] / cpu["cnn"],
    }
    targets = {
        "jax_at_least_2x_faster_than_snntorch": ratios["snntorch_over_jax"] >= 2.0,
        "jax_step_within_1.5x_of_cnn_forward": ratios["jax_step_over_cnn_forward"] <= 1.5,
    }
    for name, t in timings.items():
        print(f"{name:10s} cpu {t.cpu_s * 1e3:10.1f} ms   wall {t.wall_s * 1e3:10.1f} ms")
    print(f"per simulated step (jax): {per_step * 1e3:.2f} ms CPU over {steps} steps")
    for name, value in ratios.items():
        print(f"{name}: {value:.2f}")
    for name, ok in targets.items():
        print(f"target {name}: {'met' if ok else 'MISSED'}")
    print(f"max |logit(jax) - logit(snntorch)| = {diff:.3g}; pixels within 0.05: {close:.1%}; "
          f"with inputs / 20: {quiet_gap:.3g}; small U-Net, zero biases: {small_gap:.3g}")
    write_report(
        args.out, Path(__file__).stem, packages=("jax", "jaxlib", "torch", "snntorch"),
        input={"height": h, "width": w, "bins": args.bins, "steps_per_bin": args.steps, "steps": steps,
               "batch": 1, "weights": weights, "neuron": net.config.neuron, "synapse_tau_s": net.config.synapse_tau,
               "max_rate_hz": net.config.max_rate, "threads": 1, "repeat": args.repeat},
        results=[t.row(name, **({"per_step_cpu_s": per_step} if name == "jax_snn" else {}))
                 for name, t in timings.items()],
        ratios=ratios,
        targets=targets,
        notes={
            "max_abs_logit_diff_jax_vs_snntorch": diff,
            "fraction_of_pixels_within_0.05_jax_vs_snntorch": close,
            "max_abs_logit_diff_inputs_over_20": quiet_gap,
            "max_abs_logit_diff_small_unet_zero_biases": small_gap,
            "note": ("snntorch.Leaky emits at most one spike per step; nengo's SpikingRectifiedLinear several. "
                     "The JAX network computes its first convolution once per held bin, the snntorch loop every "
                     "step"),
        },
    )
    _ = jax


if __name__ == "__main__":
    main()
