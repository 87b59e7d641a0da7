"""Recall@N of every method on every condition of the tiny synthetic world.

    uv run python experiments/vpr_tiny/run.py [--config experiments/vpr_tiny/config.toml]

Builds the tiny world (seed 0) and, for off-dataset training, a second one (seed 1)
with :func:`sim.scenes.synth` (folders reused when their manifest records the same
world, :func:`evvpr.vpr.experiment.world`), then runs
:func:`evvpr.vpr.evaluate.evaluate` with database ``sunset1`` and every other
condition as queries, in three regimes of the descriptor:

- ``fitted``: random weights, NetVLAD clusters fitted on each method's database images;
- ``on-dataset``: trained on each method's database images;
- ``off-dataset``: trained once on APS images of the other world, used for every method.

Each regime and radius writes its tables and figures into ``OUT/<regime>_<radius>m/``;
``results.json`` next to this script collects Recall@1, the runtime and the provenance.
"""

from __future__ import annotations

import argparse
import json
import time
import tomllib
from pathlib import Path

import numpy as np

from evvpr.vpr.experiment import run_provenance, world, world_spec

HERE = Path(__file__).resolve().parent


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=HERE / "config.toml")
    args = parser.parse_args()
    cfg = tomllib.loads(args.config.read_text())
    base = args.config.resolve().parent
    out = (base / cfg["out_dir"]).resolve()
    started = time.perf_counter()

    from evvpr.vpr.datasets import SamplingConfig, place_samples, synthetic_traverses
    from evvpr.vpr.evaluate import evaluate, method_images
    from evvpr.vpr.registry import load_descriptor
    from evvpr.vpr.train import TrainConfig, train_descriptor, training_set_from_places

    w, e = cfg["world"], cfg["evaluate"]
    spec = world_spec(w["size"], {})
    world(out / "world", spec, w["seed"], started)
    traverses = synthetic_traverses(out / "world")
    sampling = SamplingConfig(at=e["sampling"])
    db, queries = traverses[e["database"]], [traverses[q] for q in e["queries"]]

    # off-dataset descriptor: trained on the other world's APS images
    world(out / "world_off", spec, w["offdataset_seed"], started)
    other = synthetic_traverses(out / "world_off")
    places = [place_samples(t, sampling) for t in other.values()]
    data = training_set_from_places(places, [method_images("raw", p) for p in places])
    off = load_descriptor(e["descriptor"], seed=e["seed"])
    rng = np.random.default_rng(e["seed"])
    off.fit(data.images, rng=rng)
    t0 = time.perf_counter()
    history = train_descriptor(off, data, TrainConfig(**cfg["train_off"]), rng=rng)
    print(f"off-dataset training: {len(data)} images, loss {history.epoch_loss[0]:.3f} -> "
          f"{history.epoch_loss[-1]:.3f} in {time.perf_counter() - t0:.0f} s")

    regimes = {
        "fitted": {},
        "on-dataset": {"train": TrainConfig(**cfg["train_on"])},
        "off-dataset": {"descriptors": {m: off for m in e["methods"]}},
    }
    results: dict = {}
    for radius in e["radius_m"]:
        for regime, extra in regimes.items():
            t0 = time.perf_counter()
            report = evaluate(db, queries, out / f"{regime}_{radius:g}m", methods=e["methods"],
                              descriptor=e["descriptor"], descriptor_options={"seed": e["seed"]},
                              radius_m=radius, sampling=sampling, seed=e["seed"], overwrite=True, **extra)
            key = f"{regime}, {radius:g} m"
            results[key] = {"recall_at_1": report.recall_at_1(),
                            "recall_at_5": {q: {m: r.recall[5] for m, r in per.items()}
                                            for q, per in report.results.items()},
                            "skipped": report.skipped, "seconds": round(time.perf_counter() - t0, 1)}
            print(f"\n{key} ({results[key]['seconds']} s): Recall@1 %")
            print("method        " + " ".join(f"{q:>8s}" for q in e["queries"]))
            for m in e["methods"]:
                print(f"{m:13s} " + " ".join(f"{100 * report.recall_at_1()[q][m]:8.1f}" for q in e["queries"]))
    record = {
        "config": cfg,
        "results": results,
        "runtime_s": round(time.perf_counter() - started, 1),
        "provenance": run_provenance(("torch", "faiss-cpu")),
    }
    (HERE / "results.json").write_text(json.dumps(record, indent=1) + "\n")
    print(f"\nwrote {HERE / 'results.json'} ({record['runtime_s']} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
