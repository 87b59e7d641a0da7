"""Firing rate against edge quality: the shipped evreconnet-s under other rate scales.

A rectified-linear network computes the same function at any firing-rate scale
(:mod:`converters.normalize`); its spiking twin fires in proportion to the scale and
approximates the rate network the better, the faster it fires. This script takes the
shipped ``evreconnet-s`` (weights as trained, nothing retrained) and, for each scale
below, scores it with MS-SSIM on the held-out world of ``run.py`` (world 5, all 54
places), measures its mean firing rate on 2 held-out frames and its energy per
inference on Loihi (:func:`evvpr.energy.estimate`, both modes). Scales are either
one scalar in Hz per unit of activation for every layer (the shipped kind) or
per-layer scales from data (:func:`converters.normalize.data_scales`: the
``percentile`` of each layer's positive activations on 9 validation frames of
world 4 fires at ``max_rate``). Writes ``rates.json`` beside this file.

Usage (from the repository root)::

    uv run python experiments/evreconnet_s/rates.py
"""

from __future__ import annotations

import argparse
import json
import os
import time
import tomllib
from pathlib import Path

from run import HERE, ROOT, places, recordings, spikes, world  # the experiment's helpers

SCALARS = (100.0, 50.0, 25.0, 12.5, 6.25)  #: Hz per unit of activation, every layer
DATA = ((99.9, 1000.0), (99.9, 3000.0), (99.0, 300.0))  #: (percentile, max_rate Hz) per layer from data


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", type=Path, default=ROOT / "evvpr" / "edges" / "weights" / "evreconnet_s")
    parser.add_argument("--out", type=Path, default=HERE / "rates.json")
    args = parser.parse_args()
    started = time.perf_counter()
    cfg = tomllib.loads((HERE / "config.toml").read_text())
    d = cfg["data"]
    roots = [(HERE / p).resolve() for p in cfg["worlds"]]

    from converters.normalize import data_scales, scale_firing_rates
    from evvpr import energy
    from evvpr.edges.data import PairsConfig, build_pairs
    from evvpr.inputs import InputSpec
    from evvpr.io.atomic import atomic_output
    from evvpr.provenance import machine
    from evvpr.snn.checkpoint import load_network
    from evvpr.snn.train import evaluate

    net, doc = load_network(args.weights)
    pairs_cfg = PairsConfig(target="edges", input=InputSpec.from_dict(doc["input"]))
    test_all = build_pairs(recordings(world(d["test_seed"], roots)), pairs_cfg)
    test = test_all.subset(places(test_all, d["test_places"]))
    val = build_pairs(recordings(world(d["val_seed"], roots)), pairs_cfg)
    sample = val.inputs[:: max(1, len(val) // 9)][:9]
    nf = int(cfg["energy"]["frames"])

    variants = [("scalar", {"hz_per_unit": s}, scale_firing_rates(net, s)) for s in SCALARS]
    variants += [("data", {"percentile": p, "max_rate_hz": m},
                  net.with_scales(data_scales(net, sample, percentile=p, max_rate=m))) for p, m in DATA]
    rows = []
    for kind, setting, scaled in variants:
        t0 = time.perf_counter()
        score = evaluate(scaled, test.inputs, test.targets)["score"]
        counts, _, mean_rate, steps = spikes(scaled, test.inputs[:nf])
        joules = {mode: energy.estimate(counts, "loihi", timesteps=steps, dt=scaled.config.step_s, mode=mode).total_j
                  for mode in ("keras-spiking", "measured")}
        rows.append({"scales": kind, **setting, "ms_ssim": score, "mean_firing_rate_hz": mean_rate,
                     "spikes_per_neuron_step": mean_rate * scaled.config.step_s,
                     "loihi_j_keras_spiking": joules["keras-spiking"], "loihi_j_measured": joules["measured"],
                     "layer_scales": {k: float(v) for k, v in scaled.scales.items()}})
        print(f"{kind:6s} {setting}: MS-SSIM {score:.4f}, {mean_rate:.1f} Hz, Loihi {joules['measured']:.3f} J "
              f"measured ({time.perf_counter() - t0:.0f} s)", flush=True)
    out = {
        "command": "uv run python experiments/evreconnet_s/rates.py",
        "weights": os.path.relpath(args.weights, ROOT),
        "shipped_hz_per_unit": float(doc["conversion"]["max_rate"]),
        "held_out_pairs": len(test), "energy_frames": nf,
        "steps": int(net.config.presented_bins * net.config.steps_per_bin),
        "rows": rows,
        "total_s": time.perf_counter() - started,
        "machine": {**machine(("jax",)), "load_average": os.getloadavg()},
    }
    with atomic_output(args.out, overwrite=True) as tmp:
        tmp.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
