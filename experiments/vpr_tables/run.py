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
script holds the numbers, the target check, the runtime and the machine.

With ``--dataset brisbane|ddd17 --root PATH`` the same evaluation runs on a local copy
of Brisbane-Event-VPR or DDD17 (:mod:`evvpr.vpr.datasets` adapters) instead.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import os
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]


def log(message: str, started: float) -> None:
    print(f"[{time.perf_counter() - started:7.0f} s] {message}", flush=True)


def machine() -> dict[str, Any]:
    """benchmarks/common.py's machine description, with the load average."""
    spec = importlib.util.spec_from_file_location("evvpr_bench_common", ROOT / "benchmarks" / "common.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = module.machine(("torch", "jax", "faiss-cpu"))
    out["load_average"] = [round(x, 2) for x in os.getloadavg()]
    return out


# ================================================================= worlds
def world_spec(size: str, section: dict[str, Any]):
    """A :class:`sim.scenes.WorldSpec`: sim.scenes' own ``size``, or ``section['base']``
    with the other fields of ``section`` changed (``size = "reduced"``)."""
    from sim.scenes.world import SIZES, size_spec

    if size != "reduced":
        spec = size_spec(size)
        changes = {k: v for k, v in section.items() if k in ("window_us", "conditions")}
    else:
        spec = SIZES[section.get("base", "full")]
        changes = {k: v for k, v in section.items() if k != "base"}
    if "conditions" in changes:
        changes["conditions"] = tuple(changes["conditions"])
    return dataclasses.replace(spec, **changes)


def world(folder: Path, spec, seed: int, started: float):
    """The world of ``spec`` and ``seed`` in ``folder``: reused when its manifest records the
    same spec and seed, (re)built otherwise."""
    from sim.scenes import Manifest, synth

    wanted = {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(spec).items()}
    if (folder / "manifest.json").is_file():
        manifest = Manifest.load(folder)
        if manifest.data["spec"] == wanted and manifest.data["seed"] == seed:
            log(f"world {folder.name}: reused ({len(manifest.data['places_s_m'])} places x "
                f"{len(manifest.traverses)} traverses)", started)
            return manifest
        log(f"world {folder.name}: manifest differs from the config, rebuilding", started)
    folder.mkdir(parents=True, exist_ok=True)
    log(f"world {folder.name}: building {len(spec.places())} places x {len(spec.conditions)} traverses", started)
    manifest = synth(folder, size=spec, seed=seed, overwrite=True, workers=min(2, os.cpu_count() or 1))
    log(f"world {folder.name}: built in {manifest.data['runtime_s']:.0f} s", started)
    return manifest


def world_name(size: str, spec, seed: int) -> str:
    if size != "reduced":
        return f"{size}_w{spec.window_us // 1000}ms_seed{seed}"
    return f"r{spec.route_m:g}m_p{spec.place_spacing_m:g}m_w{spec.window_us // 1000}ms_seed{seed}"


# ================================================================= traverses
def synthetic_sets(cfg: dict, base: Path, size: str, started: float) -> tuple[list[dict], dict]:
    """One evaluation set ``{name, database, queries, sampling}`` on the synthetic world."""
    from evvpr.vpr.datasets import SamplingConfig, synthetic_traverses

    w, e = cfg["world"], cfg["evaluate"]
    spec = world_spec(size, w.get("reduced", {}))
    folder = (base / cfg["worlds_dir"]).resolve() / world_name(size, spec, w["seed"])
    manifest = world(folder, spec, w["seed"], started)
    traverses = synthetic_traverses(folder)
    info = {"folder": str(folder.relative_to(ROOT) if folder.is_relative_to(ROOT) else folder),
            "size": size, "seed": w["seed"], "spec": manifest.data["spec"],
            "places_per_traverse": len(manifest.data["places_s_m"]), "build_s": manifest.data["runtime_s"]}
    return [{"name": "synthetic", "database": traverses[e["database"]],
             "queries": [traverses[q] for q in e["queries"]], "sampling": SamplingConfig(at=e["sampling"])}], info


def dataset_sets(cfg: dict, base: Path, kind: str, root: str | None, started: float) -> tuple[list[dict], dict]:
    """Evaluation sets on a local copy of Brisbane-Event-VPR or DDD17."""
    from evvpr.vpr.datasets import SamplingConfig, brisbane_traverses, ddd17_traverses

    section = cfg[kind]
    root = root or section.get("root")
    if not root:
        raise SystemExit(f"--dataset {kind} needs --root PATH (or [{kind}] root in the config)")
    cache = (base / section["cache_dir"]).resolve()
    sampling = SamplingConfig(at=section.get("sampling", "distance"), every_m=section.get("every_m", 10.0))
    progress = lambda name: log(f"{kind}: converting {name}", started)  # noqa: E731
    if kind == "brisbane":
        names = [cfg["evaluate"]["database"], *cfg["evaluate"]["queries"]]
        if not section.get("include_night", False):
            names = [n for n in names if n != "night"]
        traverses = brisbane_traverses(root, cache, names=names, config=section.get("config") or None,
                                       include_night=section.get("include_night", False), progress=progress)
        sets = [{"name": "brisbane", "database": traverses[names[0]],
                 "queries": [traverses[n] for n in names[1:]], "sampling": sampling}]
    else:
        pairs = ddd17_traverses(root, cache, sets=section.get("sets", ("set1", "set2")), progress=progress)
        sets = [{"name": f"ddd17_{key}", "database": db, "queries": [q], "sampling": sampling}
                for key, (db, q) in pairs.items()]
    return sets, {"dataset": kind, "root": str(root), "cache_dir": str(cache)}


def evaluation_sets(cfg: dict, base: Path, args, started: float) -> tuple[list[dict], dict]:
    kind = args.dataset or cfg["dataset"]["kind"]
    if kind == "synthetic":
        return synthetic_sets(cfg, base, args.size or cfg["world"]["size"], started)
    return dataset_sets(cfg, base, kind, args.root, started)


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
        self.input_kind = inner.input_kind
        self.hits = 0
        self._memo: dict[bytes, np.ndarray] = {}

    @property
    def settings(self) -> dict[str, Any]:
        return self.inner.settings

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
            name, f"Ev-ReconNet-S simulated at {what} per bin (memoised)", "event_tensor", load,
            "evvpr/edges/weights/evreconnet_s"))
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
def recall_at_1_within(report, database, queries, radius_m: float) -> dict[str, dict[str, float]]:
    """Recall@1 within ``radius_m`` of the best matches that ``report`` found, on the places
    its evaluation sampled (the same :class:`~evvpr.vpr.datasets.SamplingConfig`)."""
    from evvpr.metrics.retrieval import ground_truth, recall_at_n
    from evvpr.vpr.datasets import SamplingConfig, place_samples

    sampling = SamplingConfig(**report.settings["sampling"])
    db_xy = place_samples(database, sampling).xy
    out: dict[str, dict[str, float]] = {}
    for q in queries:
        if q.name not in report.results:
            continue
        gt = ground_truth(place_samples(q, sampling).xy, db_xy, radius_m=radius_m)
        for m, r in report.results[q.name].items():
            out.setdefault(q.name, {})[m] = float(recall_at_n(r.best[:, None], gt, ns=(1,)).recall[0])
    return out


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


def table(r: dict[str, dict[str, float]], methods: list[str], labels: dict[str, str]) -> str:
    queries = list(r)
    lines = ["| method | " + " | ".join(queries) + " |", "|---|" + "---:|" * len(queries)]
    for m in methods:
        lines.append(f"| {labels[m]} | " + " | ".join(f"{100 * r[q][m]:.1f}" for q in queries) + " |")
    return "\n".join(lines)


# ================================================================= main
def source_arguments(parser: argparse.ArgumentParser) -> None:
    """The options that pick the traverses and the results file (shared with ``sweep_t_dt``)."""
    parser.add_argument("--size", choices=["reduced", "full", "small", "tiny"], default=None,
                        help="synthetic world size (default: the config's)")
    parser.add_argument("--dataset", choices=["synthetic", "brisbane", "ddd17"], default=None)
    parser.add_argument("--root", default=None, help="local copy of Brisbane-Event-VPR or DDD17")
    parser.add_argument("--results", type=Path, default=None, help="results file (default: results.json here)")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=HERE / "config.toml")
    source_arguments(parser)
    parser.add_argument("--regimes", default="off-dataset,on-dataset")
    args = parser.parse_args()
    cfg = tomllib.loads(args.config.read_text())
    base = args.config.resolve().parent
    out = (base / cfg["out_dir"]).resolve()
    started = time.perf_counter()

    from evvpr.vpr.evaluate import evaluate
    from evvpr.vpr.train import TrainConfig

    e = cfg["evaluate"]
    sets, source = evaluation_sets(cfg, base, args, started)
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
            folder = out / (regime if len(sets) == 1 else f"{s['name']}_{regime}")
            progress = lambda stage, done, total: log(f"{regime}: {stage} ({done}/{total})", started)  # noqa: E731
            report = evaluate(s["database"], s["queries"], folder, methods=methods, descriptor=e["descriptor"],
                              descriptor_options={"seed": e["seed"]}, radius_m=e["radius_m"],
                              sampling=s["sampling"], seed=e["seed"], overwrite=True, progress=progress,
                              **extra[regime])
            radii = {f"{e['radius_m']:g}": report.recall_at_1()}
            for radius in e.get("radius_extra_m", []):
                radii[f"{radius:g}"] = recall_at_1_within(report, s["database"], s["queries"], radius)
            key = regime if len(sets) == 1 else f"{s['name']}, {regime}"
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
        "machine": machine(),
    }
    path = args.results or HERE / "results.json"
    path.write_text(json.dumps(record, indent=1) + "\n")
    log(f"wrote {path}", started)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
