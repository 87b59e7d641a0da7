"""The one place that chains stages: conversion, inspection and the demo.

Each function takes plain values (paths, dataclass configs), never CLI objects, and
returns a small summary that the CLI prints.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from evvpr.events import Events, SensorSize
from evvpr.io import h5
from evvpr.io.formats import open_source
from evvpr.io.gps import attach_gps
from evvpr.io.source import Chunk, Gps

__all__ = ["Summary", "convert", "summarise", "edge_scores", "DemoReport", "demo"]


@dataclass
class Summary:
    """Counts of what a recording holds or what a stage produced."""

    path: Path
    size: SensorSize
    sensor: str = ""
    format: str = ""
    n_events: int = 0
    n_on: int = 0
    t_first_us: int | None = None
    t_last_us: int | None = None
    counts: dict[str, int] = field(default_factory=lambda: {"frames": 0, "imu": 0, "triggers": 0, "gps": 0})

    @property
    def duration_s(self) -> float:
        return 0.0 if self.t_first_us is None else (self.t_last_us - self.t_first_us) / 1e6

    @property
    def rate_hz(self) -> float:
        return self.n_events / self.duration_s if self.duration_s > 0 else 0.0

    def add(self, chunk: Chunk) -> None:
        events = chunk.events
        if events is not None and len(events):
            self.n_events += len(events)
            self.n_on += int(np.count_nonzero(events.p > 0))
            if self.t_first_us is None:
                self.t_first_us = int(events.t_us[0])
            self.t_last_us = int(events.t_us[-1])
        for name in self.counts:
            value = getattr(chunk, name)
            if value is not None:
                self.counts[name] += len(value)

    def lines(self) -> list[str]:
        """Human-readable ``key: value`` lines."""
        out = [
            f"file: {self.path}",
            f"format: {self.format}" if self.format else None,
            f"sensor: {self.sensor}" if self.sensor else None,
            f"size: {self.size} (height x width)",
            f"events: {self.n_events:,} (on {self.n_on:,}, off {self.n_events - self.n_on:,})",
        ]
        if self.t_first_us is not None:
            out += [
                f"time: {self.t_first_us} us to {self.t_last_us} us",
                f"duration: {self.duration_s:.6f} s",
                f"rate: {self.rate_hz / 1e6:.3f} M events/s",
            ]
        out += [f"{name}: {count:,}" for name, count in self.counts.items()]
        return [line for line in out if line is not None]


def convert(
    src: str | os.PathLike[str],
    dst: str | os.PathLike[str],
    *,
    format: str | None = None,
    size: SensorSize | None = None,
    gps: Gps | None = None,
    overwrite: bool = False,
    options: h5.H5Options = h5.H5Options(),
    progress: Callable[[Chunk], None] | None = None,
    **reader_options: Any,
) -> Summary:
    """Convert any readable recording to the native HDF5 layout, streaming.

    Parameters
    ----------
    src, dst
        Input recording and output ``.h5`` path (written atomically).
    format, size, reader_options
        Passed to :func:`evvpr.io.open_source`.
    gps
        GPS fixes to store with the events (e.g. from :func:`evvpr.io.gps.read_nmea`).
    progress
        Called with each chunk once it is written.
    """
    source = open_source(src, format=format, size=size, **reader_options)
    if gps is not None:
        source = attach_gps(source, gps)
    summary = Summary(Path(dst), source.size, source.sensor, source.format)

    def step(chunk: Chunk) -> None:
        summary.add(chunk)
        if progress is not None:
            progress(chunk)

    h5.write(dst, source, overwrite=overwrite, options=options, progress=step)
    return summary


def summarise(
    path: str | os.PathLike[str],
    *,
    format: str | None = None,
    size: SensorSize | None = None,
    progress: Callable[[Chunk], None] | None = None,
    **reader_options: Any,
) -> Summary:
    """Summarise a recording. Native HDF5 files are summarised from their metadata
    alone; other formats are decoded once, streaming."""
    source = open_source(path, format=format, size=size, **reader_options)
    if source.format == "h5":
        with h5.H5Reader(path, size=size) as reader:
            info = reader.info()
            n_on = reader.count_by_polarity()[1]
        attrs = info.attrs
        return Summary(
            Path(path), info.size, str(attrs.get("sensor", "")), "h5", info.n_events, n_on,
            info.t_first_us, info.t_last_us, dict(info.counts),
        )
    summary = Summary(Path(path), source.size, source.sensor, source.format)
    for chunk in source.chunks():
        summary.add(chunk)
        if progress is not None:
            progress(chunk)
    return summary


def edge_scores(world: str | os.PathLike[str], models: dict[str, Any], work_dir: str | os.PathLike[str], *,
                progress: Callable[[str, int, int], None] | None = None) -> dict[str, dict[str, float]]:
    """MS-SSIM of edge reconstructors against a synthetic world's ground-truth edges.

    Parameters
    ----------
    world
        Folder written by :func:`sim.scenes.synth`.
    models
        Display name -> registry name, checkpoint path or loaded reconstructor.
    work_dir
        Where the edge images are written (``<traverse>_<name>.h5``).

    Returns
    -------
    dict
        Traverse name -> {"condition": ..., model name: mean MS-SSIM over its places}.
    """
    import h5py

    from evvpr.edges import read_edges, reconstruct_recording
    from evvpr.metrics.ssim import ms_ssim
    from sim.scenes import Manifest

    manifest = Manifest.load(world)
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    rows: dict[str, dict[str, float]] = {}
    for k, traverse in enumerate(manifest.traverses):
        name = traverse["name"]
        with h5py.File(manifest.edges_file(name), "r") as f:
            times, truth = f["edges/t_us"][()], f["edges/data"][()].astype(np.float64)
        row: dict[str, Any] = {"condition": traverse["condition"]}
        for label, model in models.items():
            dst = work_dir / f"{name}_{label}.h5"
            reconstruct_recording(manifest.file(name), dst, model=model, times_us=times, overwrite=True)
            edges = read_edges(dst)["data"].astype(np.float64) / 255.0
            row[label] = float(np.mean(ms_ssim(edges, truth, data_range=1.0, reduction="none")))
        rows[name] = row
        if progress is not None:
            progress("edges", k + 1, len(manifest.traverses))
    return rows


@dataclass
class DemoReport:
    """What :func:`demo` produced."""

    outdir: Path
    traverses: list[dict[str, Any]]
    edge_scores: dict[str, dict[str, float]]
    recall_at_1: dict[str, dict[str, float]]
    seconds: float

    def lines(self) -> list[str]:
        out = [f"synthetic world in {self.outdir / 'world'}: {len(self.traverses)} traverses"]
        for t in self.traverses:
            out.append(f"  {t['name']:8s} {t['n_events']:>9,} events  {t['n_frames']:>3} APS frames  "
                       f"{t['n_gps']:>4} GPS fixes")
        models = [k for k in next(iter(self.edge_scores.values()), {}) if k != "condition"]
        out.append("edge reconstruction, MS-SSIM against the ground-truth edges:")
        out.append("  " + f"{'traverse':10s}" + "".join(f"{m:>14s}" for m in models))
        for name, row in self.edge_scores.items():
            out.append("  " + f"{name:10s}" + "".join(f"{row[m]:14.3f}" for m in models))
        means = {m: np.mean([row[m] for row in self.edge_scores.values()]) for m in models}
        out.append("  " + f"{'mean':10s}" + "".join(f"{means[m]:14.3f}" for m in models))
        methods = list(next(iter(self.recall_at_1.values()), {}))
        out.append(f"place recognition (netvlad-small), Recall@1 within 70 m, database {self.traverses[0]['name']}:")
        out.append("  " + f"{'query':10s}" + "".join(f"{m:>14s}" for m in methods))
        for query, row in self.recall_at_1.items():
            out.append("  " + f"{query:10s}" + "".join(f"{100 * row[m]:14.1f}" for m in methods))
        out.append(f"finished in {self.seconds:.0f} s; outputs in {self.outdir}")
        return out


def demo(outdir: str | os.PathLike[str], *, seed: int = 0, size: str = "tiny",
         conditions: Sequence[str] | None = None,
         progress: Callable[[str, int, int], None] | None = None) -> DemoReport:
    """The built-in end-to-end job on the synthetic world.

    Builds the seeded synthetic world (``outdir/world``, replacing an earlier demo
    run), then reconstructs edges of every traverse at its places with the shipped
    ``evreconnet-c`` and with ``canny-aps`` and scores them against the ground truth,
    and evaluates place recognition (``netvlad-small`` on APS frames and on both kinds
    of edges) of every other traverse against the first, writing tables and figures
    to ``outdir/evaluation``.
    """
    import time

    from sim.scenes import synth

    started = time.perf_counter()
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    manifest = synth(outdir / "world", size=size, seed=seed, conditions=conditions, overwrite=True,
                     progress=progress)
    scores = edge_scores(outdir / "world", {"evreconnet-c": "evreconnet-c", "canny-aps": "canny-aps"},
                         outdir / "edges", progress=progress)
    from evvpr.vpr.datasets import SamplingConfig
    from evvpr.vpr.evaluate import evaluate

    files = [manifest.file(t["name"]) for t in manifest.traverses]
    recall: dict[str, dict[str, float]] = {}
    if len(files) > 1:
        report = evaluate(files[0], files[1:], outdir / "evaluation", methods=("raw", "canny-aps", "evreconnet-c"),
                          descriptor="netvlad-small", sampling=SamplingConfig(at="frames"), seed=seed,
                          overwrite=True, progress=progress)
        recall = report.recall_at_1()
    return DemoReport(outdir, list(manifest.traverses), scores, recall, time.perf_counter() - started)
