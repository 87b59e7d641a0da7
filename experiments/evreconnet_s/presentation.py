"""How Ev-ReconNet-S is presented the event tensor: MS-SSIM per presentation, bin duration and steps.

The converted (not retrained) ``evreconnet-c`` is simulated, spiking and as its rate
twin, under each row of the grid below, on validation pairs of world 4 (3 places of
each traverse: these pick the shipped presentation) and on the held-out pairs of
world 5 that ``run.py`` scores (2 places of each traverse). The CNN's own scores
on the same pairs are printed first. Writes ``presentation.json`` beside this file.

Usage (from the repository root)::

    uv run python experiments/evreconnet_s/presentation.py
"""

from __future__ import annotations

import json
import time
import tomllib


from run import HERE, ROOT, input_kinds, places, recordings, world  # the experiment's helpers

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
)


def main() -> None:
    import jax
    import torch

    from converters import ConvertConfig, convert
    from evvpr.edges.checkpoint import load_checkpoint
    from evvpr.edges.data import PairsConfig, build_pairs
    from evvpr.edges.train import evaluate_pairs
    from evvpr.snn.run import Readout
    from evvpr.snn.train import evaluate

    started = time.perf_counter()
    cfg = tomllib.loads((HERE / "config.toml").read_text())
    d, c = cfg["data"], cfg["convert"]
    roots = [(HERE / p).resolve() for p in cfg["worlds"]]
    cnn = load_checkpoint((HERE / cfg["cnn"]).resolve()).model.eval()
    image_kind, tensor_kind = input_kinds(cnn)
    tensor_cfg = PairsConfig(target="edges", input_kind=tensor_kind, dt_us=d["dt_us"], bins=d["bins"])
    image_cfg = PairsConfig(target="edges", input_kind=image_kind, dt_us=d["dt_us"])
    sets = {}
    # 3 and 2 places per traverse keep the grid of presentations (presentation.json) affordable
    for name, seed, per in (("validation", d["val_seed"], 3), ("held_out", d["test_seed"], 2)):
        files = recordings(world(seed, roots))
        tensors = build_pairs(files, tensor_cfg)
        pick = places(tensors, per)
        sets[name] = (tensors.subset(pick), build_pairs(files, image_cfg).subset(pick))
    torch.set_num_threads(1)
    rows = [{"model": "evreconnet-c", **{name: evaluate_pairs(cnn, img, batch_size=2)["score"]
                                         for name, (_, img) in sets.items()}}]
    print(rows[0], flush=True)
    base = convert(cnn, ConvertConfig(neuron=c["neuron"], synapse_tau=c["synapse_tau"], max_rate=c["max_rate"],
                                      bins=d["bins"], pool=c["pool"], readout=Readout(0.010, "mean")))
    for presentation, bin_s, k in GRID:
        net = base.with_config(presentation=presentation, steps_per_bin=k, dt=bin_s / k)
        row = {"presentation": presentation, "bin_s": bin_s, "steps_per_bin": k, "dt_s": bin_s / k,
               "steps": k * d["bins"]}
        for name, (tensors, _) in sets.items():
            for mode in ("spiking", "rate"):
                row[f"{name}_{mode}"] = evaluate(net, tensors.inputs, tensors.targets, mode=mode,
                                                 key=jax.random.key(0))["score"]
        rows.append(row)
        print(row, flush=True)
    results = {
        "command": "uv run python experiments/evreconnet_s/presentation.py",
        "pairs": {name: len(t) for name, (t, _) in sets.items()},
        "rows": rows,
        "seconds": time.perf_counter() - started,
        "cnn": str((HERE / cfg["cnn"]).resolve().relative_to(ROOT)),
    }
    (HERE / "presentation.json").write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
