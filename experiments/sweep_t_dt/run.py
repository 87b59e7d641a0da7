"""Ev-ReconNet's Table VII: Recall@1 against the event tensor's bins T and the window dt.

    uv run python experiments/sweep_t_dt/run.py [--config experiments/sweep_t_dt/config.toml]
        [--size reduced|full|small|tiny] [--dataset synthetic|brisbane|ddd17 --root PATH]

At inference, with the shipped networks (no retraining per setting):

- ``evreconnet-s`` (the spiking network, trained at T = 10) is presented T bins
  (:meth:`evvpr.snn.network.Network.with_config`, ``presented_bins = T``, each bin held for
  ``steps_per_bin`` steps): bins of the event tensor of ``[t - dt, t + dt)`` for a
  network shown them one after another, or T presentations of the CNN's own input
  under ``presentation = "static"`` (the shipped network: its 6-bin polarity tensor);
- ``evreconnet-c`` (the CNN) takes its own input, whose bins its weights fix: only dt is swept;
- reference methods (``raw``) do not depend on either and are evaluated with each dt.

One :func:`evvpr.vpr.evaluate.evaluate` per dt, with every T as its own method
(registered as plug-in reconstructors ``evreconnet-s-T<T>-dt<ms>ms`` and
``evreconnet-c-dt<ms>ms``, each the shipped network with its input window changed by
``with_input``); the world and the traverse adapters are those of
``experiments/vpr_tables`` (:mod:`evvpr.vpr.experiment`), and the descriptor is its
off-dataset NetVLAD when it exists. ``OUT/dt<ms>ms/`` holds evaluate's outputs;
``results.json`` beside this script holds Recall@1 per setting, the runtime and the
provenance (:func:`~evvpr.vpr.experiment.run_provenance`).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

from evvpr.vpr.experiment import (
    add_source_arguments,
    evaluation_sets,
    log,
    recall_at_1_within,
    run_provenance,
    table,
)

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]


def register_settings(bins: list[int], dt_us: int, steps_per_bin: int | None) -> dict[str, dict[str, Any]]:
    """Register the reconstructors of one dt: ``{name: {"model", "T", "dt_s"}}``."""
    from evvpr.edges.registry import RECONSTRUCTORS, ReconstructorSpec, load_reconstructor
    from evvpr.snn.reconstruct import SNNReconstructor, load_snn_reconstructor

    ms = dt_us // 1000
    out: dict[str, dict[str, Any]] = {}

    def c_load(weights=None, **options):
        model = load_reconstructor("evreconnet-c", **options)
        return model.with_input(model.input.replace(dt_us=dt_us))  # the shipped CNN on [t - dt, t + dt)

    def s_load(T):
        def load(weights=None, **options):
            base = load_snn_reconstructor(weights, steps_per_bin=steps_per_bin)
            net = base.net.with_config(presented_bins=T)
            # T presentations of the CNN's own input (static), or an input of T bins
            spec = base.input if net.config.presentation == "static" else base.input.replace(bins=T)
            model = SNNReconstructor(net, input=spec, name=f"evreconnet-s-T{T}-dt{ms}ms", seed=base.seed,
                                     metadata=base.metadata, **options)
            return model.with_input(model.input.replace(dt_us=dt_us))
        return load

    name = f"evreconnet-c-dt{ms}ms"
    if name not in RECONSTRUCTORS:
        RECONSTRUCTORS.register(ReconstructorSpec(name, f"Ev-ReconNet-C, window +-{ms} ms",
                                                  RECONSTRUCTORS.get("evreconnet-c").kind, c_load))
    out[name] = {"model": "evreconnet-c", "T": None, "dt_s": dt_us / 1e6}
    for T in bins:
        name = f"evreconnet-s-T{T}-dt{ms}ms"
        if name not in RECONSTRUCTORS:
            RECONSTRUCTORS.register(ReconstructorSpec(
                name, f"Ev-ReconNet-S, T = {T} bins of the window +-{ms} ms",
                RECONSTRUCTORS.get("evreconnet-s").kind, s_load(int(T))))
        out[name] = {"model": "evreconnet-s", "T": int(T), "dt_s": dt_us / 1e6}
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=HERE / "config.toml")
    add_source_arguments(parser)
    args = parser.parse_args()
    cfg = tomllib.loads(args.config.read_text())
    base = args.config.resolve().parent
    out = (base / cfg["out_dir"]).resolve()
    started = time.perf_counter()

    from evvpr.vpr.evaluate import evaluate
    from evvpr.vpr.registry import load_descriptor

    e, sw = cfg["evaluate"], cfg["sweep"]
    sets, source = evaluation_sets(cfg, base, started, dataset=args.dataset, size=args.size, root=args.root)
    checkpoint = (base / e["descriptor_checkpoint"]).resolve() if e.get("descriptor_checkpoint") else None
    shared = None
    if checkpoint is not None and checkpoint.with_suffix(".json").is_file():
        shared = load_descriptor(checkpoint)
        regime = f"off-dataset ({checkpoint.relative_to(ROOT) if checkpoint.is_relative_to(ROOT) else checkpoint})"
    else:
        regime = "fitted (random weights, clusters fitted on each setting's database images)"
    log(f"descriptor: {e['descriptor']}, {regime}", started)

    results: dict[str, Any] = {}
    path = args.results or HERE / "results.json"

    def write(results: dict[str, Any], complete: bool) -> None:
        record = {"config": cfg, "source": source, "descriptor": regime, "complete": complete, "results": results,
                  "runtime_s": round(time.perf_counter() - started, 1),
                  "provenance": run_provenance(("torch", "jax", "faiss-cpu"))}
        path.write_text(json.dumps(record, indent=1) + "\n")

    for s in sets:
        for dt_s in sw["dt_s"]:
            dt_us = int(round(dt_s * 1e6))
            settings = register_settings(sw["bins"], dt_us, sw.get("evreconnet_s_steps_per_bin"))
            methods = [*sw.get("reference_methods", []), *settings]
            t0 = time.perf_counter()
            folder = out / (f"dt{dt_us // 1000}ms" if len(sets) == 1 else f"{s.name}_dt{dt_us // 1000}ms")
            progress = lambda stage, done, total: log(f"dt {dt_s:g} s: {stage} ({done}/{total})", started)  # noqa: E731
            report = evaluate(s.database, s.queries, folder, methods=methods, descriptor=e["descriptor"],
                              descriptor_options={"seed": e["seed"]}, radius_m=e["radius_m"], sampling=s.sampling,
                              seed=e["seed"], overwrite=True, progress=progress,
                              descriptors=None if shared is None else {m: shared for m in methods})
            radii = {f"{e['radius_m']:g}": report.recall_at_1()}
            for radius in e.get("radius_extra_m", []):
                radii[f"{radius:g}"] = recall_at_1_within(report, s.database, s.queries, radius)
            seconds = round(time.perf_counter() - t0, 1)
            for m in methods:
                info = settings.get(m, {"model": m, "T": None, "dt_s": None})
                row = {**info, "dt_s": dt_s, "set": s.name, "method": m, "seconds_dt": seconds,
                       "recall_at_1": {rad: {q: per[m] for q, per in r.items()} for rad, r in radii.items()}}
                results.setdefault(s.name, []).append(row)
            log(f"dt {dt_s:g} s ({seconds:.0f} s): Recall@1 (%) within {e['radius_m']:g} m\n"
                + table(radii[f"{e['radius_m']:g}"], methods, {m: m for m in methods}), started)
            write(results, complete=False)  # after every dt, so a stopped run keeps what it did
    write(results, complete=True)
    log(f"wrote {path}", started)
    return 0


if __name__ == "__main__":
    sys.exit(main())
