"""How Ev-ReconNet-S is presented the event tensor: MS-SSIM per presentation, bin duration and steps.

The converted (not retrained) ``evreconnet-c`` is simulated, spiking and as its rate
twin, under each row of the grid below, on validation pairs of world 4 (3 places of
each traverse: these pick the shipped presentation) and on the held-out pairs of
world 5 that ``run.py`` scores (2 places of each traverse). The CNN's own scores
on the same pairs are printed first. A CNN that takes one image of the window (the
event or polarity image) is simulated under every row; one on a stacked tensor of
time bins (the shipped one) under ``"static"`` only, the one presentation it admits.
Writes ``presentation.json`` beside this file (``--out`` elsewhere).

Usage (from the repository root)::

    uv run python experiments/evreconnet_s/presentation.py
    uv run python experiments/evreconnet_s/presentation.py \
        --cnn out/train_evreconnet_c/previous_polarity_image/evreconnet_c --out out/presentation_image.json
"""

from __future__ import annotations

import argparse
import json
import time
import tomllib
from pathlib import Path

from run import HERE, ROOT, input_norm, input_specs, places, recordings, renamed, world  # the experiment's helpers

#: (presentation, bin duration s, steps per bin): the grid, the shipped setting among it.
GRID = (
    ("bins", 0.010, 10),
    ("cumulative", 0.010, 10),
    ("cumulative", 0.030, 30),
    ("cumulative", 0.010, 1),
    ("cumulative", 0.020, 1),
    ("cumulative", 0.030, 1),
    ("cumulative", 0.030, 3),
    ("cumulative", 0.050, 1),
    ("static", 0.020, 1),
)


def main() -> None:
    import jax
    import torch

    from converters import ConvertConfig, convert
    from evvpr.edges.checkpoint import load_checkpoint
    from evvpr.edges.data import PairsConfig, build_pairs
    from evvpr.edges.train import evaluate_pairs
    from evvpr.io.atomic import atomic_output
    from evvpr.snn.run import Readout
    from evvpr.snn.train import evaluate

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cnn", type=Path, default=None, help="CNN checkpoint (default: config.toml's)")
    parser.add_argument("--out", type=Path, default=HERE / "presentation.json")
    args = parser.parse_args()
    started = time.perf_counter()
    cfg = renamed(tomllib.loads((HERE / "config.toml").read_text()))
    d, c = cfg["data"], cfg["convert"]
    roots = [(HERE / p).resolve() for p in cfg["worlds"]]
    cnn_path = args.cnn.resolve() if args.cnn else (HERE / cfg["cnn"]).resolve()
    checkpoint = load_checkpoint(cnn_path)
    cnn, cnn_info = checkpoint.model.eval(), {"input": checkpoint.config.get("input", {})}
    image_spec = input_specs(cnn_info, "static", d["presented_bins"], d["dt_us"])[0]
    image_kind = image_spec.kind
    grid = [row for row in GRID if row[0] == "static" or image_kind in ("event_image", "polarity_image")]
    pairs, sets = {}, {}

    def pairs_of(files, spec):
        if (files[0], spec) not in pairs:
            pairs[files[0], spec] = build_pairs(files, PairsConfig(target="edges", input=spec))
        return pairs[files[0], spec]

    # 3 and 2 places per traverse keep the grid of presentations (presentation.json) affordable
    for name, seed, per in (("validation", d["val_seed"], 3), ("held_out", d["test_seed"], 2)):
        files = recordings(world(seed, roots))
        images = pairs_of(files, image_spec)
        sets[name] = (files, places(images, per))
    torch.set_num_threads(1)
    image_pairs = {name: pairs_of(files, image_spec).subset(pick) for name, (files, pick) in sets.items()}
    rows = [{"model": "evreconnet-c", **{name: evaluate_pairs(cnn, img, batch_size=2)["score"]
                                         for name, img in image_pairs.items()}}]
    print(rows[0], flush=True)
    base = convert(cnn, ConvertConfig(neuron=c["neuron"], synapse_tau=c["synapse_tau"], max_rate=c["max_rate"],
                                      presented_bins=d["presented_bins"], pool=c["pool"],
                                      readout=Readout(0.010, "mean")))
    for presentation, bin_s, k in grid:
        net = base.with_config(presentation=presentation, steps_per_bin=k, step_s=bin_s / k,
                               input_norm=input_norm(presentation))
        row = {"presentation": presentation, "bin_s": bin_s, "steps_per_bin": k, "dt_s": bin_s / k,
               "steps": k * d["presented_bins"]}
        for name, (files, pick) in sets.items():
            spec = input_specs(cnn_info, presentation, d["presented_bins"], d["dt_us"])[1]
            tensors = pairs_of(files, spec).subset(pick)
            for mode in ("spiking", "rate"):
                row[f"{name}_{mode}"] = evaluate(net, tensors.inputs, tensors.targets, mode=mode,
                                                 key=jax.random.key(0))["score"]
        rows.append(row)
        print(row, flush=True)
    results = {
        "command": "uv run python experiments/evreconnet_s/presentation.py"
                   + (f" --cnn {args.cnn}" if args.cnn else ""),
        "pairs": {name: len(pick) for name, (_, pick) in sets.items()},
        "rows": rows,
        "seconds": time.perf_counter() - started,
        "cnn": str(cnn_path.relative_to(ROOT)) if cnn_path.is_relative_to(ROOT) else str(cnn_path),
    }
    with atomic_output(args.out, overwrite=True) as tmp:
        tmp.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
