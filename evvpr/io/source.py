"""What every reader returns: a :class:`Source` of time-ordered :class:`Chunk` objects.

A reader opens a file, reads its header (sensor size, sensor name) and returns a
:class:`Source`. Iterating ``source.chunks()`` decodes the file piece by piece, so a
recording larger than memory streams through :func:`evvpr.io.h5.write` or any other
consumer. :func:`read` gathers everything into one in-memory :class:`Recording`.

Side streams use SI-style units named in their fields: accelerations in m/s^2,
angular rates in rad/s, angles in degrees, positions in metres.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from evvpr.errors import EventOrderError
from evvpr.events import Events, SensorSize, concatenate

__all__ = ["Frames", "Imu", "Triggers", "Gps", "Chunk", "Source", "Recording", "gather"]


def _check_time(name: str, t_us: np.ndarray, n: int, path: str | None = None) -> None:
    if t_us.dtype != np.int64 or t_us.ndim != 1 or len(t_us) != n:
        raise TypeError(f"{name}.t_us must be int64 of shape ({n},), found {t_us.dtype} {t_us.shape}")
    if n > 1:
        dt = np.diff(t_us)
        if dt.min() < 0:
            i = int(np.flatnonzero(dt < 0)[0]) + 1
            raise EventOrderError(f"{name} timestamps must not decrease at record {i}", path=path, index=i)


class _Stream:
    """Shared behaviour of the side streams: length, slicing, concatenation."""

    t_us: np.ndarray

    def __len__(self) -> int:
        return len(self.t_us)

    def __getitem__(self, key):
        return type(self)(**{f.name: _take(getattr(self, f.name), key) for f in fields(self)})

    def window(self, t0_us: int, t1_us: int):
        """Records with ``t0_us <= t < t1_us``."""
        i0, i1 = np.searchsorted(self.t_us, [t0_us, t1_us])
        return self[int(i0) : int(i1)]

    @classmethod
    def concatenate(cls, parts: Iterable):
        parts = [p for p in parts if p is not None]
        if not parts:
            return None
        if len(parts) == 1:
            return parts[0]
        kwargs = {}
        for f in fields(cls):
            values = [getattr(p, f.name) for p in parts]
            kwargs[f.name] = np.concatenate(values) if isinstance(values[0], np.ndarray) else values[0]
        return cls(**kwargs)


def _take(value, key):
    return value[key] if isinstance(value, np.ndarray) else value


@dataclass(frozen=True, eq=False)
class Frames(_Stream):
    """Intensity frames (APS or video).

    Parameters
    ----------
    t_us
        Frame timestamps, int64 microseconds, shape (N,). For APS frames this is the
        middle of the exposure when the file gives start and end.
    data
        uint8 images, shape (N, H, W) (grey) or (N, H, W, 3) (RGB).
    """

    t_us: np.ndarray
    data: np.ndarray

    def __post_init__(self) -> None:
        _check_time("Frames", self.t_us, len(self.data))
        if self.data.dtype != np.uint8 or self.data.ndim not in (3, 4):
            raise TypeError(f"Frames.data must be uint8 (N, H, W[, 3]), found {self.data.dtype} {self.data.shape}")


@dataclass(frozen=True, eq=False)
class Imu(_Stream):
    """Inertial measurements.

    Parameters
    ----------
    t_us
        int64 microseconds, shape (N,).
    accel_mps2
        Linear acceleration in m/s^2, float32 (N, 3), axes x, y, z of the IMU.
    gyro_rads
        Angular rate in rad/s, float32 (N, 3).
    """

    t_us: np.ndarray
    accel_mps2: np.ndarray
    gyro_rads: np.ndarray

    def __post_init__(self) -> None:
        _check_time("Imu", self.t_us, len(self.accel_mps2))
        for name in ("accel_mps2", "gyro_rads"):
            value = getattr(self, name)
            if value.shape != (len(self.t_us), 3):
                raise TypeError(f"Imu.{name} must have shape ({len(self.t_us)}, 3), found {value.shape}")


@dataclass(frozen=True, eq=False)
class Triggers(_Stream):
    """External trigger signals.

    Parameters
    ----------
    t_us
        int64 microseconds, shape (N,).
    source
        Trigger source code as the file gives it (e.g. AEDAT 4's ``TriggerSource``), int8 (N,).
    """

    t_us: np.ndarray
    source: np.ndarray

    def __post_init__(self) -> None:
        _check_time("Triggers", self.t_us, len(self.source))


@dataclass(frozen=True, eq=False)
class Gps(_Stream):
    """GPS fixes with their UTM projection.

    Parameters
    ----------
    t_us
        int64 microseconds on the recording's clock, shape (N,).
    lat_deg, lon_deg
        WGS84 latitude and longitude in degrees, float64 (N,).
    easting_m, northing_m
        UTM coordinates in metres, float64 (N,), all in zone :attr:`utm_zone`.
    utm_zone
        Zone number and letter, e.g. ``"56J"`` (Brisbane).
    """

    t_us: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    easting_m: np.ndarray
    northing_m: np.ndarray
    utm_zone: str

    def __post_init__(self) -> None:
        _check_time("Gps", self.t_us, len(self.lat_deg))


@dataclass(frozen=True, eq=False)
class Chunk:
    """One decoded piece of a file: any of events and side streams, each in time order."""

    events: Events | None = None
    frames: Frames | None = None
    imu: Imu | None = None
    triggers: Triggers | None = None
    gps: Gps | None = None


@dataclass(frozen=True, eq=False)
class Source:
    """An opened recording whose contents are decoded on demand.

    Parameters
    ----------
    path
        The file.
    size
        Sensor size, known from the header or given by the caller.
    sensor
        Camera model or file kind, e.g. ``"DAVIS346"`` or ``"Prophesee EVT3"``.
    chunks
        Callable returning a fresh iterator over the file's chunks; each call decodes
        the file again from the start.
    format
        Name of the reader in the format registry.
    """

    path: Path
    size: SensorSize
    sensor: str
    chunks: Callable[[], Iterator[Chunk]] = field(repr=False)
    format: str = ""


@dataclass(frozen=True, eq=False)
class Recording:
    """A whole recording in memory."""

    events: Events
    frames: Frames | None = None
    imu: Imu | None = None
    triggers: Triggers | None = None
    gps: Gps | None = None
    sensor: str = ""
    source_file: str = ""

    @property
    def size(self) -> SensorSize:
        return self.events.size

    def chunk(self) -> Chunk:
        """The whole recording as one :class:`Chunk`."""
        return Chunk(self.events, self.frames, self.imu, self.triggers, self.gps)


def gather(source: Source) -> Recording:
    """Decode all of ``source`` into memory."""
    parts: dict[str, list] = {"events": [], "frames": [], "imu": [], "triggers": [], "gps": []}
    for chunk in source.chunks():
        for name, items in parts.items():
            value = getattr(chunk, name)
            if value is not None:
                items.append(value)
    return Recording(
        events=concatenate(parts["events"], source.size),
        frames=Frames.concatenate(parts["frames"]),
        imu=Imu.concatenate(parts["imu"]),
        triggers=Triggers.concatenate(parts["triggers"]),
        gps=Gps.concatenate(parts["gps"]),
        sensor=source.sensor,
        source_file=os.fspath(source.path),
    )
