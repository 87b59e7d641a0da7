"""Simulation into files: a frame source (or a video, image folder or array file) to one HDF5 file.

:func:`simulate_to_h5` steps a frame source with :mod:`sim.simulator` and writes the
native HDF5 layout (events, the input frames as APS frames, GPS); :func:`simulate_file`
opens a file with a pixel preset for it (``evvpr simulate``).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from evvpr.errors import EventFormatError, EvvprError, SensorSizeError
from evvpr.events import Events, SensorSize
from evvpr.io.source import Chunk, Frames, Gps
from sim.frames import open_frames, to_uint8
from sim.pixel import PixelConfig
from sim.pixel import preset as preset_config
from sim.simulator import Windows, _items, _Stepper, simulate_windows

__all__ = ["SimSummary", "simulate_file", "simulate_to_h5"]


@dataclass
class SimSummary:
    """What a simulation wrote."""

    path: Path
    size: SensorSize
    frames: int = 0
    steps: int = 0
    events: int = 0
    n_on: int = 0
    t_first_us: int | None = None
    t_last_us: int | None = None
    total_frames: int | None = None
    wall_s: float = 0.0

    @property
    def duration_s(self) -> float:
        """Time from the first to the last frame, seconds."""
        return 0.0 if self.t_first_us is None else (self.t_last_us - self.t_first_us) / 1e6

    @property
    def rate_hz(self) -> float:
        """Events per second of simulated time."""
        return self.events / self.duration_s if self.duration_s > 0 else 0.0

    def lines(self) -> list[str]:
        """Human-readable ``key: value`` lines."""
        out = [
            f"file: {self.path}",
            f"size: {self.size} (height x width)",
            f"frames: {self.frames:,} (simulated steps {self.steps:,})",
            f"events: {self.events:,} (on {self.n_on:,}, off {self.events - self.n_on:,})",
            f"duration: {self.duration_s:.6f} s",
            f"rate: {self.rate_hz / 1e6:.3f} M events/s",
        ]
        if self.wall_s > 0 and self.frames:
            out.append(f"speed: {self.frames / self.wall_s:.1f} frames/s wall time")
        return out


def _source_of(frames_source, size: SensorSize | None):
    if isinstance(frames_source, (str, os.PathLike)):
        frames_source = open_frames(frames_source)
    if size is None:
        size = getattr(frames_source, "size", None)
    return frames_source, size


def simulate_to_h5(
    frames_source,
    dst: str | os.PathLike[str],
    *,
    config: PixelConfig,
    rng: np.random.Generator,
    gps: Gps | None = None,
    store_frames: bool = True,
    overwrite: bool = False,
    progress: Callable[[SimSummary], None] | None = None,
    upsample: str | None = "adaptive",
    size: SensorSize | None = None,
    windows: Windows | None = None,
    sensor: str = "evvpr.sim",
    options=None,
) -> SimSummary:
    """Simulate a frame source and write events, APS frames and GPS to one HDF5 file.

    Parameters
    ----------
    frames_source
        A frame source (:mod:`sim.frames`), a path for :func:`sim.frames.open_frames`,
        or any iterable of ``(t_us, radiance[, aps])`` (then give ``size``).
    dst
        Output ``.h5``; written to a temporary file and renamed at the end, so an
        error leaves no partial file.
    config, rng
        The pixel model and its random generator.
    gps
        GPS fixes stored with the events.
    store_frames
        Store the input frames as ``/frames`` (the item's ``aps`` when it has one,
        else :func:`sim.frames.to_uint8` of the radiance).
    progress
        Called with the running summary after each input frame.
    upsample
        See :func:`sim.simulator.simulate`.
    windows
        Simulate only these windows (:func:`~sim.simulator.simulate_windows`); the events of
        overlapping windows are written once, and frames are stored only at the
        sample times.
    sensor, options
        Root attribute ``sensor`` and :class:`evvpr.io.h5.H5Options`.

    Returns
    -------
    SimSummary
    """
    from evvpr.io.h5 import H5Options, H5Writer

    source, size = _source_of(frames_source, size)
    if size is None:
        raise SensorSizeError("give size= for a frame iterable without a size attribute")
    path = getattr(source, "path", None)
    summary = SimSummary(Path(dst), size, total_frames=getattr(source, "n_frames", None))
    attrs = {f"sim_{k}": v for k, v in asdict(config).items()}
    attrs["sim_upsample"] = str(upsample)
    started = time.perf_counter()
    frame_t: list[int] = []
    frame_data: list[np.ndarray] = []
    with H5Writer(dst, size, sensor=sensor, source_file="" if path is None else os.fspath(path),
                  overwrite=overwrite, options=options or H5Options(), attrs=attrs) as writer:
        if gps is not None and len(gps):
            writer.append(Chunk(gps=gps))

        def flush_frames() -> None:
            if frame_t:
                writer.append(_frames_chunk(frame_t, frame_data))
                frame_t.clear()
                frame_data.clear()

        def record(events: Events) -> None:
            if len(events):
                writer.append(events)
                summary.events += len(events)
                summary.n_on += int(np.count_nonzero(events.p > 0))

        def keep_frame(t: int, radiance: np.ndarray, aps: np.ndarray | None) -> None:
            if summary.t_first_us is None:
                summary.t_first_us = t
            summary.t_last_us = t
            summary.frames += 1
            if store_frames:
                frame_t.append(t)
                frame_data.append(aps if aps is not None else to_uint8(radiance, white_level=config.white_level))
                if len(frame_t) >= 64:
                    flush_frames()

        try:
            if windows is None:
                stepper = _Stepper(size, config, rng, upsample, 0.5, 64)
                for index, (t, radiance, aps) in enumerate(_items(source)):
                    record(stepper.advance(t, radiance, index))
                    keep_frame(int(t), radiance, aps)
                    summary.steps = stepper.steps
                    if progress is not None:
                        progress(summary)
                if summary.frames < 2:
                    raise EventFormatError(f"simulation needs at least two frames, found {summary.frames}",
                                           path=path)
            else:
                wanted = set(windows.sample_times_us.tolist())
                aps_at: dict[int, tuple] = {}

                def tee():
                    for t, radiance, aps in _items(source):
                        if int(t) in wanted:
                            aps_at[int(t)] = (radiance, aps)
                        summary.frames += 1
                        if summary.t_first_us is None:
                            summary.t_first_us = int(t)
                        summary.t_last_us = int(t)
                        yield t, radiance

                written_until = np.iinfo(np.int64).min
                for t_s, events in simulate_windows(tee(), size, config, windows, rng=rng, upsample=upsample):
                    record(events.window(max(written_until, t_s - windows.window_us), t_s))  # overlaps once
                    written_until = t_s
                    if store_frames and t_s in aps_at:
                        radiance, aps = aps_at.pop(t_s)
                        frame_t.append(t_s)
                        frame_data.append(aps if aps is not None else to_uint8(radiance,
                                                                               white_level=config.white_level))
                    if progress is not None:
                        progress(summary)
            flush_frames()
        except EvvprError as exc:
            if path is None or exc.path is not None:
                raise
            raise type(exc)(exc.message, path=path, offset=exc.offset, index=exc.index, unit=exc.unit) from None
    summary.wall_s = time.perf_counter() - started
    return summary


def _frames_chunk(t: list[int], data: list[np.ndarray]) -> Chunk:
    return Chunk(frames=Frames(np.asarray(t, dtype=np.int64), np.stack(data).astype(np.uint8, copy=False)))


def simulate_file(
    input_path: str | os.PathLike[str],
    dst: str | os.PathLike[str],
    *,
    preset: str = "davis346",
    threshold: float | None = None,
    fps_in: float | None = None,
    upsample: str | None = "adaptive",
    seed: int = 0,
    overwrite: bool = False,
    progress: Callable[[SimSummary], None] | None = None,
    timestamps: str | os.PathLike[str] | None = None,
    transfer: str | float = "srgb",
) -> SimSummary:
    """Simulate a video, image folder or array file into an HDF5 file (``evvpr simulate``).

    Parameters
    ----------
    input_path
        Video file, image folder (with ``timestamps.txt`` or ``fps_in``) or ``.npy`` / ``.npz``.
    dst
        Output ``.h5``.
    preset
        Pixel model name (:data:`sim.pixel.PRESETS`).
    threshold
        ON and OFF threshold in log units, replacing the preset's.
    fps_in
        Input frame rate, replacing the file's timestamps.
    upsample
        ``"adaptive"``, ``"flow"`` or ``"none"``.
    seed
        Seed of the random generator (sensor mismatch and noise).
    timestamps
        Text file of frame times in seconds, one per line.
    transfer
        8-bit conversion, ``"srgb"`` or ``"linear"`` (see :mod:`sim.frames`).
    """
    config = preset_config(preset)
    if threshold is not None:
        config = config.replace(threshold_on=float(threshold), threshold_off=float(threshold))
    source = open_frames(input_path, fps=fps_in, timestamps=timestamps, transfer=transfer,
                         white_level=config.white_level)
    return simulate_to_h5(source, dst, config=config, rng=np.random.default_rng(seed), overwrite=overwrite,
                          progress=progress, upsample=None if upsample == "none" else upsample,
                          sensor=f"evvpr.sim ({preset})")

