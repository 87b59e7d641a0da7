"""v2e's HDF5 output (``v2e ... --dvs_h5 events.h5``).

v2e's ``EventEmulator`` writes, with h5py and gzip:

- ``/events``: uint32, shape (N, 4), one row per event ``[t, x, y, p]`` with ``t`` in
  microseconds (v2e computes ``float32 seconds * 1e6`` and truncates) and ``p`` 0 (OFF)
  or 1 (ON);
- when it also stores frames: ``/frame`` uint8 (n, H, W), ``/frame_ts`` uint32
  microseconds and ``/frame_idx`` uint64 (events written up to each frame).

The file states no sensor size; it is taken from ``/frame`` when present, else it
must be given (``--size HxW``). v2e may emit slightly non-monotonic timestamps (it
logs a warning when it does); such files raise :class:`EventOrderError` at the first
decrease rather than being reordered silently.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np

from evvpr.errors import EventFormatError, EventOrderError, PolarityError, SensorSizeError
from evvpr.events import Events, SensorSize
from evvpr.io.formats import FORMATS, FormatSpec
from evvpr.io.source import Chunk, Frames, Source

__all__ = ["open_v2e"]

_HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"


def _open_file(path: Path) -> h5py.File:
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise EventFormatError(f"not a readable HDF5 file ({exc})", path=path) from None


def _events_dataset(f: h5py.File, path: Path) -> h5py.Dataset:
    events = f.get("events")
    if not isinstance(events, h5py.Dataset) or events.ndim != 2 or events.shape[1] != 4:
        found = "nothing" if events is None else (
            "a group" if isinstance(events, h5py.Group) else f"shape {events.shape}")
        raise EventFormatError(f"expected a dataset /events of shape (N, 4) (v2e), found {found}", path=path)
    if not (np.issubdtype(events.dtype, np.integer) or np.issubdtype(events.dtype, np.floating)):
        raise EventFormatError(f"/events has dtype {events.dtype}, expected numbers", path=path)
    return events


def open_v2e(path: str | os.PathLike[str], *, size: SensorSize | None = None, chunk_events: int = 1 << 20) -> Source:
    """Open a v2e HDF5 file as a streaming :class:`Source` of events and frames.

    Parameters
    ----------
    path
        The ``.h5`` file written by v2e's ``--dvs_h5``.
    size
        Sensor size; by default the shape of ``/frame``.
    chunk_events
        Events per chunk. Frames are yielded with the chunk whose events reach their time.

    Raises
    ------
    EventFormatError
        Not HDF5, no (N, 4) ``/events``, frames and frame times of different lengths.
    SensorSizeError
        No ``/frame`` and no ``size``; a coordinate outside the sensor.
    EventOrderError, PolarityError
        At the first decreasing time or a polarity other than 0/1 (global index).
    """
    path = Path(path)
    with _open_file(path) as f:
        events = _events_dataset(f, path)
        n_events = events.shape[0]
        frame = f.get("frame")
        has_frames = isinstance(frame, h5py.Dataset) and frame.ndim == 3 and frame.shape[0] > 0
        if has_frames:
            frame_ts = f.get("frame_ts")
            if not isinstance(frame_ts, h5py.Dataset) or frame_ts.shape != (frame.shape[0],):
                found = None if frame_ts is None else getattr(frame_ts, "shape", "a group")
                raise EventFormatError(
                    f"/frame holds {frame.shape[0]} frames but /frame_ts is {found}", path=path
                )
            if size is None:
                size = SensorSize(int(frame.shape[1]), int(frame.shape[2]))
    if size is None:
        raise SensorSizeError(
            "a v2e file without frames states no sensor size; pass --size HxW (v2e's --output_height x "
            "--output_width)",
            path=path,
        )

    def chunks() -> Iterator[Chunk]:
        with _open_file(path) as f:
            dataset = f["events"]
            frames_t = f["frame_ts"][()].astype(np.int64) if has_frames else np.empty(0, np.int64)
            if len(frames_t) > 1 and np.any(np.diff(frames_t) < 0):
                i = int(np.flatnonzero(np.diff(frames_t) < 0)[0]) + 1
                raise EventOrderError(f"/frame_ts decreases at frame {i}", path=path)
            next_frame = 0
            last_t: int | None = None
            for start in range(0, max(n_events, 1), chunk_events):
                block = dataset[start : start + chunk_events]
                t = block[:, 0].astype(np.int64)
                p = block[:, 3]
                if len(p) and not np.all((p == 0) | (p == 1)):
                    i = int(np.flatnonzero((p != 0) & (p != 1))[0])
                    raise PolarityError(f"polarity must be 0 or 1, found {p[i]}", path=path, index=start + i)
                for name, column in (("x", block[:, 1]), ("y", block[:, 2])):
                    if len(column) and (column.min() < 0 or column.max() > 65535):
                        i = int(np.flatnonzero((column < 0) | (column > 65535))[0])
                        raise SensorSizeError(f"{name} = {column[i]} is outside 0..65535", path=path, index=start + i)
                ev = Events(
                    t,
                    block[:, 1].astype(np.uint16),
                    block[:, 2].astype(np.uint16),
                    np.where(p > 0, np.int8(1), np.int8(-1)),
                    size,
                )
                if len(ev):
                    if last_t is not None and t[0] < last_t:
                        raise EventOrderError(
                            f"timestamps must not decrease: event {start - 1} at {last_t} us, event {start} at "
                            f"{t[0]} us",
                            path=path,
                            index=start,
                        )
                    ev.validate(first_index=start, path=os.fspath(path))
                    last_t = int(t[-1])
                last_block = start + chunk_events >= n_events
                stop = len(frames_t) if last_block else int(np.searchsorted(frames_t, last_t or 0, side="right"))
                frames = None
                if stop > next_frame:
                    frames = Frames(frames_t[next_frame:stop], f["frame"][next_frame:stop])
                    next_frame = stop
                yield Chunk(events=ev, frames=frames)

    return Source(path, size, "v2e", chunks, "v2e")


def _sniff(path: Path, head: bytes) -> bool:
    if not head.startswith(_HDF5_MAGIC):
        return False
    try:
        with h5py.File(path, "r") as f:
            events = f.get("events")
            return isinstance(events, h5py.Dataset) and events.ndim == 2 and events.shape[1] == 4
    except OSError:
        return False


FORMATS.register(FormatSpec("v2e", "v2e HDF5 output (/events (N, 4): t us, x, y, p)", (), open_v2e, _sniff))
