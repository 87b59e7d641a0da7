"""Ev-ReconNet's place-recognition Tables II, III and V on the synthetic world.

    uv run python experiments/vpr_tables/run.py [--config experiments/vpr_tables/config.toml]
        [--size reduced|full|small|tiny] [--dataset synthetic|brisbane|ddd17 --root PATH]

Builds (or reuses, in the shared ``worlds_dir``) the synthetic world with
:func:`sim.scenes.synth`, then runs :func:`evvpr.vpr.evaluate.evaluate` with database
``sunset1`` and the other conditions as queries on every method, in the paper's two
regimes of the NetVLAD descriptor:

- Table II, ``off-dataset``: one NetVLAD trained on the APS images of another world
  (standing in for Pittsburgh), used for every method;
- Table III, ``on-dataset``: each method's NetVLAD trained on its own database images.

Table V (Ev-ReconNet-C against -S) is read from the same runs. Recall@1 is scored
within 70 m by ``evaluate``; Recall@1 within 25 m is scored from the same best matches
(:func:`evvpr.metrics.retrieval.ground_truth`, :func:`~evvpr.metrics.retrieval.recall_at_n`).
``OUT/<regime>/`` holds evaluate's tables and figures; ``results.json`` beside this
script holds the numbers, the target check, the runtime and the provenance
(:func:`evvpr.vpr.experiment.run_provenance`: git commit, machine, load average).

With ``--dataset brisbane|ddd17 --root PATH`` the same evaluation runs on a local copy
of Brisbane-Event-VPR or DDD17 (:mod:`evvpr.vpr.datasets` adapters) instead.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from evvpr.vpr.experiment import (
    add_source_arguments,
    evaluation_sets,
    log,
    recall_at_1_within,
    run_provenance,
    table,
    world,
    world_name,
    world_spec,
)

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]


# ================================================================= methods and descriptors
class Memoised:
    """A reconstructor that remembers its output per input (keyed by the input's bytes).

    Both regimes reconstruct the same places with the same (seeded, deterministic)
    network, so the second regime reuses the first one's edge maps instead of
    simulating the spiking network again. The outputs are those of ``inner``.
    """

    def __init__(self, inner) -> None:
        self.inner = inner
        self.name = inner.name
        self.input = inner.input
        self.hits = 0
        self._memo: dict[bytes, np.ndarray] = {}

    @property
    def settings(self) -> dict[str, Any]:
        return self.inner.settings

    def with_input(self, spec=None, **changes: Any) -> Memoised:
        return Memoised(self.inner.with_input(spec, **changes))

    def __call__(self, batch: np.ndarray) -> np.ndarray:
        import hashlib

        batch = np.ascontiguousarray(batch, dtype=np.float32)
        keys = [hashlib.sha256(item.tobytes()).digest() for item in batch]
        todo = [i for i, k in enumerate(keys) if k not in self._memo]
        self.hits += len(keys) - len(todo)
        if todo:
            for i, edges in zip(todo, self.inner(batch[todo])):
                self._memo[keys[i]] = edges
        return np.stack([self._memo[k] for k in keys]) if keys else self.inner(batch)


def snn_method(steps_per_bin: int | None) -> str:
    """The registry name under which ``evreconnet-s`` runs at ``steps_per_bin`` steps per bin,
    memoised (:class:`Memoised`).

    :func:`~evvpr.vpr.evaluate.evaluate` loads reconstructors by name without options, so
    the shipped weights at ``steps_per_bin = k``
    (:func:`evvpr.snn.reconstruct.load_snn_reconstructor`) are registered as the plug-in
    entry ``evreconnet-s-<k>step``, or ``evreconnet-s-memo`` at the network's own steps (None)."""
    from evvpr.edges.registry import RECONSTRUCTORS, ReconstructorSpec
    from evvpr.snn.reconstruct import load_snn_reconstructor

    name = "evreconnet-s-memo" if steps_per_bin is None else f"evreconnet-s-{int(steps_per_bin)}step"
    what = "its own steps" if steps_per_bin is None else f"{int(steps_per_bin)} step(s)"
    if name not in RECONSTRUCTORS:
        instance: list[Memoised] = []

        def load(weights=None, **options):
            if not instance:  # one network (and one memo) for every evaluation of this run
                instance.append(Memoised(load_snn_reconstructor(weights, name=name, steps_per_bin=steps_per_bin,
                                                                **options)))
            return instance[0]

        RECONSTRUCTORS.register(ReconstructorSpec(
            name, f"Ev-ReconNet-S simulated at {what} per bin (memoised)", RECONSTRUCTORS.get("evreconnet-s").input,
            load, "evvpr/edges/weights/evreconnet_s"))
    return name


def off_dataset_descriptor(cfg: dict, base: Path, out: Path, started: float):
    """The off-dataset NetVLAD: trained on the APS images of another world, saved in
    ``OUT/off_dataset/`` and reused by later runs with the same settings."""
    from evvpr.vpr.datasets import SamplingConfig, place_samples, synthetic_traverses
    from evvpr.vpr.evaluate import method_images
    from evvpr.vpr.registry import load_descriptor
    from evvpr.vpr.train import TrainConfig, train_descriptor, training_set_from_places

    e, w = cfg["evaluate"], cfg["world_off"]
    spec = world_spec("reduced", {k: v for k, v in w.items() if k != "seed"})
    folder = (base / cfg["worlds_dir"]).resolve() / world_name("reduced", spec, w["seed"])
    record = {"world": world_name("reduced", spec, w["seed"]),
              "spec": {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(spec).items()},
              "train": cfg["train_off"], "descriptor": e["descriptor"], "seed": e["seed"]}
    stem = out / "off_dataset" / "netvlad"
    record_path = stem.with_name("record.json")
    if record_path.is_file() and json.loads(record_path.read_text()).get("settings") == record:
        log(f"off-dataset NetVLAD: reused {stem.relative_to(ROOT)}", started)
        return load_descriptor(stem), json.loads(record_path.read_text())
    world(folder, spec, w["seed"], started)
    places = [place_samples(t, SamplingConfig(at=e["sampling"])) for t in synthetic_traverses(folder).values()]
    data = training_set_from_places(places, [method_images("raw", p) for p in places])
    d = load_descriptor(e["descriptor"], seed=e["seed"])
    rng = np.random.default_rng(e["seed"])
    d.fit(data.images, rng=rng)
    t0 = time.perf_counter()
    history = train_descriptor(d, data, TrainConfig(**cfg["train_off"]), rng=rng)
    seconds = round(time.perf_counter() - t0, 1)
    log(f"off-dataset NetVLAD: {len(data)} images, loss {history.epoch_loss[0]:.4f} -> "
        f"{history.epoch_loss[-1]:.4f} in {seconds:.0f} s", started)
    stem.parent.mkdir(parents=True, exist_ok=True)
    d.save(stem, overwrite=True)
    result = {"settings": record, "images": len(data), "epoch_loss": history.epoch_loss, "train_s": seconds}
    record_path.write_text(json.dumps(result, indent=1) + "\n")
    return d, result


# ================================================================= scoring
def target_check(r70: dict[str, dict[str, float]], labels: dict[str, str]) -> dict[str, Any]:
    """The issue's target on one regime: best event method >= Raw + 20 points in daytime
    and night, and evreconnet-s >= evreconnet-c in every condition."""
    inv = {v: k for k, v in labels.items()}
    c, s = inv.get("evreconnet-c"), inv.get("evreconnet-s")
    out: dict[str, Any] = {}
    for q in ("daytime", "night"):
        if q not in r70 or "raw" not in r70[q]:
            continue
        best = max((m for m in (c, s) if m and m in r70[q]), key=lambda m: r70[q][m], default=None)
        if best is None:
            continue
        margin = 100 * (r70[q][best] - r70[q]["raw"])
        out[q] = {"best_event_method": labels[best], "best_event": 100 * r70[q][best], "raw": 100 * r70[q]["raw"],
                  "margin_points": margin, "met": bool(margin >= 20.0 - 1e-9)}
    if c and s:
        out["s_vs_c"] = {q: {"evreconnet-c": 100 * per[c], "evreconnet-s": 100 * per[s], "met": per[s] >= per[c]}
                         for q, per in r70.items() if c in per and s in per}
    return out


# ================================================================= main
def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=HERE / "config.toml")
    add_source_arguments(parser)
    parser.add_argument("--regimes", default="off-dataset,on-dataset")
    args = parser.parse_args()
    cfg = tomllib.loads(args.config.read_text())
    base = args.config.resolve().parent
    out = (base / cfg["out_dir"]).resolve()
    started = time.perf_counter()

    from evvpr.vpr.evaluate import evaluate
    from evvpr.vpr.train import TrainConfig

    e = cfg["evaluate"]
    sets, source = evaluation_sets(cfg, base, started, dataset=args.dataset, size=args.size, root=args.root)
    steps = cfg.get("evreconnet_s", {}).get("steps_per_bin")
    labels = {snn_method(steps) if m == "evreconnet-s" else m: m for m in e["methods"]}
    if source.get("dataset"):  # real data: no ground-truth edges
        labels = {k: v for k, v in labels.items() if v != "gt-edges"}
    methods = list(labels)

    regimes = [r.strip() for r in args.regimes.split(",") if r.strip()]
    off_record = None
    extra: dict[str, dict[str, Any]] = {}
    if "off-dataset" in regimes:
        off, off_record = off_dataset_descriptor(cfg, base, out, started)
        extra["off-dataset"] = {"descriptors": {m: off for m in methods}}
    if "on-dataset" in regimes:
        extra["on-dataset"] = {"train": TrainConfig(**cfg["train_on"])}
    if "fitted" in regimes:
        extra["fitted"] = {}

    results: dict[str, Any] = {}
    for s in sets:
        for regime in regimes:
            t0 = time.perf_counter()
            folder = out / (regime if len(sets) == 1 else f"{s.name}_{regime}")
            progress = lambda stage, done, total: log(f"{regime}: {stage} ({done}/{total})", started)  # noqa: E731
            report = evaluate(s.database, s.queries, folder, methods=methods, descriptor=e["descriptor"],
                              descriptor_options={"seed": e["seed"]}, radius_m=e["radius_m"],
                              sampling=s.sampling, seed=e["seed"], overwrite=True, progress=progress,
                              **extra[regime])
            radii = {f"{e['radius_m']:g}": report.recall_at_1()}
            for radius in e.get("radius_extra_m", []):
                radii[f"{radius:g}"] = recall_at_1_within(report, s.database, s.queries, radius)
            key = regime if len(sets) == 1 else f"{s.name}, {regime}"
            results[key] = {
                "recall_at_1": {rad: {q: {labels[m]: v for m, v in per.items()} for q, per in r.items()}
                                for rad, r in radii.items()},
                "recall_at_5": {q: {labels[m]: r.recall[5] for m, r in per.items()}
                                for q, per in report.results.items()},
                "auc_threshold_sweep": {q: {labels[m]: r.pr_threshold.auc for m, r in per.items()}
                                        for q, per in report.results.items()},
                "target": target_check(report.recall_at_1(), labels),
                "places": report.places, "skipped": report.skipped,
                "seconds": round(time.perf_counter() - t0, 1),
            }
            for rad, r in radii.items():
                log(f"{key}: Recall@1 (%) within {rad} m\n" + table(r, methods, labels), started)
    record = {
        "config": cfg,
        "source": source,
        "methods": labels,
        "evreconnet_s_steps_per_bin": steps,
        "off_dataset_training": off_record,
        "results": results,
        "runtime_s": round(time.perf_counter() - started, 1),
        "provenance": run_provenance(("torch", "jax", "faiss-cpu")),
    }
    path = args.results or HERE / "results.json"
    path.write_text(json.dumps(record, indent=1) + "\n")
    log(f"wrote {path}", started)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
