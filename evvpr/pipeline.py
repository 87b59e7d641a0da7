"""The one place that chains stages: conversion, inspection and the demo.

Each function takes plain values (paths, dataclass configs), never CLI objects, and
returns a small summary that the CLI prints.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from evvpr.events import Events, SensorSize
from evvpr.io import h5
from evvpr.io.formats import open_source
from evvpr.io.gps import attach_gps
from evvpr.io.source import Chunk, Gps

__all__ = ["Summary", "convert", "summarise", "demo"]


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


def moving_bars(size: SensorSize, duration_us: int, *, rng: np.random.Generator, rate_hz: float = 2e6) -> Events:
    """A small synthetic recording: two bars sweeping across the sensor plus 5 % noise.

    Each bar's leading edge emits ON events and its trailing edge OFF events.
    """
    n = int(rate_hz * duration_us / 1e6)
    t = np.sort(rng.integers(0, duration_us, n)).astype(np.int64)
    phase = t / duration_us
    bar = rng.integers(0, 2, n)
    edge = rng.integers(0, 2, n)
    width = size.width // 8
    x = np.where(bar == 0, phase * size.width, (1 - phase) * size.width) + edge * width
    y = rng.integers(0, size.height, n)
    noise = rng.random(n) < 0.05
    x = np.where(noise, rng.integers(0, size.width, n), x).astype(np.int64) % size.width
    p = np.where(noise, rng.integers(0, 2, n), 1 - edge)
    return Events.from_arrays(t, x, y, p, size)


def demo(outdir: str | os.PathLike[str], *, seed: int = 0) -> list[Summary]:
    """The built-in end-to-end job on synthetic data; returns what it wrote.

    Writes a synthetic DAVIS346 recording to ``outdir/demo.h5`` (replacing an earlier
    demo output) and summarises it read back from disk.
    """
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    size = SensorSize(260, 346)
    events = moving_bars(size, 2_000_000, rng=np.random.default_rng(seed))
    path = outdir / "demo.h5"
    with h5.H5Writer(path, size, sensor="synthetic moving bars", overwrite=True) as writer:
        for start in range(0, len(events), 500_000):
            writer.append(events[start : start + 500_000])
    return [summarise(path)]
