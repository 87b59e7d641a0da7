"""What the place-recognition experiments share: evaluation sets from a config, Recall@1
at other radii, Markdown tables, and the provenance of a run.

``experiments/vpr_tables`` and ``experiments/sweep_t_dt`` read the same config sections
(paths relative to the config's folder ``base``):

- ``worlds_dir``: where synthetic worlds are built once and reused (:func:`world`);
- ``[dataset] kind``: ``"synthetic"``, ``"brisbane"`` or ``"ddd17"``;
- ``[world]``: ``size`` and ``seed``; for ``size = "reduced"``, ``[world.reduced]``
  names a :mod:`sim.scenes` size as ``base`` and the fields changed (:func:`world_spec`);
- ``[brisbane]`` / ``[ddd17]``: ``root``, ``cache_dir``, ``sampling``, ``every_m`` and the
  adapter's options (:mod:`evvpr.vpr.datasets`);
- ``[evaluate]``: ``database``, ``queries`` and ``sampling``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from evvpr.vpr.datasets import SamplingConfig, Traverse

__all__ = [
    "EvaluationSet",
    "add_source_arguments",
    "evaluation_sets",
    "log",
    "recall_at_1_within",
    "run_provenance",
    "table",
    "world",
    "world_name",
    "world_spec",
]


def log(message: str, started: float) -> None:
    """Print ``message`` after the seconds since ``started`` (a ``time.perf_counter()``)."""
    print(f"[{time.perf_counter() - started:7.0f} s] {message}", flush=True)


def run_provenance(packages: tuple[str, ...] = ()) -> dict[str, Any]:
    """:func:`evvpr.provenance.provenance` with the 1, 5 and 15 minute load averages
    (other work on a shared machine stretches run times)."""
    from evvpr.provenance import provenance

    load = [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None
    return {**provenance(packages), "load_average": load}


def _shown(path: Path) -> str:
    """``path`` relative to the working directory when inside it."""
    return str(path.relative_to(Path.cwd()) if path.is_relative_to(Path.cwd()) else path)


# ================================================================= worlds
def world_spec(size: str, section: Mapping[str, Any]):
    """A :class:`sim.scenes.WorldSpec`: sim.scenes' own ``size`` (with ``window_us`` and
    ``conditions`` of ``section`` where given), or for ``size = "reduced"`` the size
    ``section['base']`` (default ``"full"``) with the other fields of ``section`` changed."""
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


def world_name(size: str, spec, seed: int) -> str:
    """The folder name of the world of ``spec`` and ``seed`` (its route, spacing and window
    for a reduced size)."""
    if size != "reduced":
        return f"{size}_w{spec.window_us // 1000}ms_seed{seed}"
    return f"r{spec.route_m:g}m_p{spec.place_spacing_m:g}m_w{spec.window_us // 1000}ms_seed{seed}"


def _spec_dict(spec) -> dict[str, Any]:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(spec).items()}


def world(folder: Path, spec, seed: int, started: float):
    """The :class:`sim.scenes.Manifest` of the world of ``spec`` and ``seed`` in ``folder``:
    reused when its manifest records the same spec and seed, (re)built otherwise."""
    from sim.scenes import Manifest, synth

    if (folder / "manifest.json").is_file():
        manifest = Manifest.load(folder)
        if manifest.data["spec"] == _spec_dict(spec) and manifest.data["seed"] == seed:
            log(f"world {folder.name}: reused ({len(manifest.data['places_s_m'])} places x "
                f"{len(manifest.traverses)} traverses)", started)
            return manifest
        log(f"world {folder.name}: manifest differs from the config, rebuilding", started)
    folder.mkdir(parents=True, exist_ok=True)
    log(f"world {folder.name}: building {len(spec.places())} places x {len(spec.conditions)} traverses", started)
    manifest = synth(folder, size=spec, seed=seed, overwrite=True, workers=min(2, os.cpu_count() or 1))
    log(f"world {folder.name}: built in {manifest.data['runtime_s']:.0f} s", started)
    return manifest


# ================================================================= evaluation sets
@dataclasses.dataclass(frozen=True)
class EvaluationSet:
    """One :func:`~evvpr.vpr.evaluate.evaluate` call's traverses: a database, the queries
    matched against it, and how places are sampled on them."""

    name: str
    database: Traverse
    queries: list[Traverse]
    sampling: SamplingConfig


def _synthetic_sets(cfg: Mapping[str, Any], base: Path, size: str,
                    started: float) -> tuple[list[EvaluationSet], dict[str, Any]]:
    from evvpr.vpr.datasets import synthetic_traverses

    w, e = cfg["world"], cfg["evaluate"]
    spec = world_spec(size, w.get("reduced", {}))
    folder = (base / cfg["worlds_dir"]).resolve() / world_name(size, spec, w["seed"])
    manifest = world(folder, spec, w["seed"], started)
    traverses = synthetic_traverses(folder)
    info = {"folder": _shown(folder), "size": size, "seed": w["seed"], "spec": manifest.data["spec"],
            "places_per_traverse": len(manifest.data["places_s_m"]), "build_s": manifest.data["runtime_s"]}
    return [EvaluationSet("synthetic", traverses[e["database"]], [traverses[q] for q in e["queries"]],
                          SamplingConfig(at=e["sampling"]))], info


def _dataset_sets(cfg: Mapping[str, Any], base: Path, kind: str, root: str | None,
                  started: float) -> tuple[list[EvaluationSet], dict[str, Any]]:
    from evvpr.vpr.datasets import brisbane_traverses, ddd17_traverses

    section = cfg[kind]
    root = root or section.get("root")
    if not root:
        raise SystemExit(f"--dataset {kind} needs --root PATH (or [{kind}] root in the config)")
    cache = (base / section["cache_dir"]).resolve()
    sampling = SamplingConfig(at=section.get("sampling", "distance"), every_m=section.get("every_m", 10.0))
    progress = lambda name: log(f"{kind}: converting {name}", started)  # noqa: E731
    if kind == "brisbane":
        include_night = section.get("include_night", False)
        names = [cfg["evaluate"]["database"], *cfg["evaluate"]["queries"]]
        if not include_night:
            names = [n for n in names if n != "night"]
        traverses = brisbane_traverses(root, cache, names=names, config=section.get("config") or None,
                                       include_night=include_night, progress=progress)
        sets = [EvaluationSet("brisbane", traverses[names[0]], [traverses[n] for n in names[1:]], sampling)]
    else:
        pairs = ddd17_traverses(root, cache, sets=section.get("sets", ("set1", "set2")), progress=progress)
        sets = [EvaluationSet(f"ddd17_{key}", db, [q], sampling) for key, (db, q) in pairs.items()]
    return sets, {"dataset": kind, "root": str(root), "cache_dir": str(cache)}


def evaluation_sets(cfg: Mapping[str, Any], base: Path, started: float, *, dataset: str | None = None,
                    size: str | None = None, root: str | None = None) -> tuple[list[EvaluationSet], dict[str, Any]]:
    """The evaluation sets of an experiment's config, and a record of where they came from.

    Parameters
    ----------
    cfg
        The parsed config (the sections of this module's docstring).
    base
        The config's folder, which its paths are relative to.
    started
        ``time.perf_counter()`` at the start of the run, for :func:`log`.
    dataset, size, root
        ``--dataset``, ``--size`` and ``--root`` (:func:`add_source_arguments`); None
        takes the config's ``[dataset] kind``, ``[world] size`` and ``[<kind>] root``.

    Returns
    -------
    sets, source
        One :class:`EvaluationSet` on the synthetic world (built or reused) or on
        Brisbane-Event-VPR, one per DDD17 pair; ``source`` records the world (folder,
        spec, seed, build time) or the dataset (root, cache).
    """
    kind = dataset or cfg["dataset"]["kind"]
    if kind == "synthetic":
        return _synthetic_sets(cfg, base, size or cfg["world"]["size"], started)
    return _dataset_sets(cfg, base, kind, root, started)


def add_source_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options that pick the traverses (``--size``, ``--dataset``, ``--root``) and
    the results file (``--results``)."""
    parser.add_argument("--size", choices=["reduced", "full", "small", "tiny"], default=None,
                        help="synthetic world size (default: the config's)")
    parser.add_argument("--dataset", choices=["synthetic", "brisbane", "ddd17"], default=None)
    parser.add_argument("--root", default=None, help="local copy of Brisbane-Event-VPR or DDD17")
    parser.add_argument("--results", type=Path, default=None, help="results file (default: results.json beside run.py)")


# ================================================================= scoring
def recall_at_1_within(report, database: Traverse, queries: Sequence[Traverse],
                       radius_m: float) -> dict[str, dict[str, float]]:
    """Recall@1 (``{query: {method: fraction}}``) within ``radius_m`` of the best matches
    that ``report`` (an :class:`~evvpr.vpr.evaluate.EvaluationReport`) found, on the places
    its evaluation sampled (the same :class:`~evvpr.vpr.datasets.SamplingConfig`)."""
    from evvpr.metrics.retrieval import ground_truth, recall_at_n
    from evvpr.vpr.datasets import place_samples

    sampling = SamplingConfig.from_dict(report.settings["sampling"])
    db_xy = place_samples(database, sampling).xy
    out: dict[str, dict[str, float]] = {}
    for q in queries:
        if q.name not in report.results:
            continue
        gt = ground_truth(place_samples(q, sampling).xy, db_xy, radius_m=radius_m)
        for m, r in report.results[q.name].items():
            out.setdefault(q.name, {})[m] = float(recall_at_n(r.best[:, None], gt, ns=(1,)).recall[0])
    return out


def table(recall: Mapping[str, Mapping[str, float]], methods: Sequence[str], labels: Mapping[str, str]) -> str:
    """A Markdown table of ``recall`` (``{query: {method: fraction}}``) in percent: one row
    per method of ``methods``, named by ``labels``, one column per query."""
    queries = list(recall)
    lines = ["| method | " + " | ".join(queries) + " |", "|---|" + "---:|" * len(queries)]
    for m in methods:
        lines.append(f"| {labels[m]} | " + " | ".join(f"{100 * recall[q][m]:.1f}" for q in queries) + " |")
    return "\n".join(lines)
