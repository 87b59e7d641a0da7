"""Traverses and their place samples: the synthetic world, Brisbane-Event-VPR and DDD17.

A *traverse* (:class:`Traverse`) is one evvpr HDF5 recording with GPS (``/gps``):
events, usually APS frames, and fixes in UTM. Its *places* (:class:`Places`) are
sample times with a position each:

- ``at="gps"``: the times of the GPS fixes;
- ``at="distance"``: every ``every_m`` metres of the GPS track (arc length of the
  fixes, linearly interpolated in time);
- ``at="frames"``: the times of the APS frames (the synthetic world has one frame
  per place).

Positions are the fixes' UTM coordinates linearly interpolated to each sample time.
Samples are dropped, and counted by reason in :attr:`Places.skipped`, when they lie
outside the GPS span (``outside_gps``), inside a gap between fixes longer than
``max_gap_s`` (``gps_gap``), outside the events' span (``outside_events``), or when
their event window ``[t - place_dt_us, t + place_dt_us)`` holds fewer than
``min_events`` events (``empty_window``; in an evaluation, the window of its event
methods' inputs, :func:`evvpr.vpr.evaluate.sample`). A recording without GPS, or
with no sample left, raises :class:`TraverseError`.

Adapters turn the datasets' own files into traverses (converted once into
``cache_dir``, streaming):

- :func:`synthetic_traverses`: the folder that :func:`sim.scenes.synth` wrote;
- :func:`brisbane_traverses`: Brisbane-Event-VPR's ROS bags and ``.nmea`` logs, with
  the per-traverse file names and time offsets of the versioned configuration
  ``evvpr/vpr/configs/brisbane_event_vpr.toml``; night is left out by default;
  database ``sunset1``, queries ``sunset2``, ``daytime``, ``morning``, ``sunrise``;
- :func:`ddd17_traverses`: DDD17 ``rec*.hdf5`` recordings (GPS from the vehicle's
  latitude and longitude signals), in the two pairs used for VPR (:data:`DDD17_SETS`).
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from evvpr.errors import EvvprError, SensorSizeError
from evvpr.events import SensorSize
from evvpr.inputs import SHIPPED_INPUT
from evvpr.io.source import Gps

__all__ = [
    "TraverseError",
    "Traverse",
    "SamplingConfig",
    "Places",
    "read_gps",
    "interpolate_gps",
    "distance_times",
    "place_samples",
    "check_compatible",
    "synthetic_traverses",
    "BRISBANE_CONFIG",
    "BrisbaneEntry",
    "BrisbaneConfig",
    "load_brisbane_config",
    "brisbane_gps",
    "brisbane_traverses",
    "DDD17_SETS",
    "ddd17_traverses",
]

#: The versioned configuration of Brisbane-Event-VPR shipped with evvpr.
BRISBANE_CONFIG = Path(__file__).resolve().parent / "configs" / "brisbane_event_vpr.toml"
#: DDD17 recordings used for VPR: set name -> (database, query).
DDD17_SETS: dict[str, tuple[str, str]] = {
    "set1": ("rec1487350455", "rec1487417411"),
    "set2": ("rec1487779465", "rec1487782014"),
}
_SAMPLING = ("gps", "distance", "frames")


class TraverseError(EvvprError, ValueError):
    """A traverse that cannot give places: no GPS, no samples, no overlap, missing files."""


@dataclass(frozen=True)
class Traverse:
    """One recording with GPS.

    Parameters
    ----------
    name
        Traverse name (e.g. ``"sunset1"``), used in outputs.
    path
        evvpr HDF5 recording with ``/gps`` (and ``/frames`` for intensity methods).
    condition
        Light or weather condition, if known.
    dataset
        Where it comes from (``"synthetic"``, ``"brisbane-event-vpr"``, ``"ddd17"``, ...).
    edges_path
        File of stored ground-truth edges (``/edges/t_us``, ``/edges/data``), if any.
    """

    name: str
    path: Path
    condition: str = ""
    dataset: str = ""
    edges_path: Path | None = None

    @classmethod
    def from_path(cls, path: str | os.PathLike[str], *, name: str | None = None) -> Traverse:
        """A traverse of an evvpr HDF5 file: name = file stem, condition from the root
        attribute ``condition``, edges from ``<stem>_edges.h5`` beside it if present."""
        import h5py

        path = Path(path)
        if not path.is_file():
            raise TraverseError("recording not found", path=path)
        try:
            with h5py.File(path, "r") as f:
                condition = f.attrs.get("condition", "")
        except OSError as exc:
            raise TraverseError(f"not a readable HDF5 file ({exc})", path=path) from None
        condition = condition.decode() if isinstance(condition, bytes) else str(condition)
        edges = path.with_name(path.stem + "_edges.h5")
        return cls(name or path.stem, path, condition, "", edges if edges.is_file() else None)


def _as_traverse(t: Traverse | str | os.PathLike[str]) -> Traverse:
    return t if isinstance(t, Traverse) else Traverse.from_path(t)


@dataclass(frozen=True)
class SamplingConfig:
    """Where places are sampled along a traverse.

    Parameters
    ----------
    at
        ``"gps"``, ``"distance"`` or ``"frames"`` (see the module notes).
    every_m
        Spacing of ``at="distance"``, metres.
    max_gap_s
        Longest gap between two fixes that positions are interpolated across, seconds.
    place_dt_us
        Half-width of each place's event window ``[t - place_dt_us, t + place_dt_us)``,
        microseconds: the window that ``min_events`` counts and that :mod:`evvpr.viz`
        shows. An evaluation with event methods uses their input window
        (:func:`evvpr.vpr.evaluate.sample`); the default is the shipped networks'
        (:data:`~evvpr.inputs.SHIPPED_INPUT`). Stored as ``"dt_us"``.
    min_events
        Drop samples whose window holds fewer events (0: keep all).
    """

    at: str = "gps"
    every_m: float = 10.0
    max_gap_s: float = 2.0
    place_dt_us: int = SHIPPED_INPUT.dt_us
    min_events: int = 0

    def __post_init__(self) -> None:
        if self.at not in _SAMPLING:
            raise ValueError(f"at must be one of {_SAMPLING}, found {self.at!r}")
        if not self.every_m > 0 or not self.max_gap_s > 0:
            raise ValueError(f"every_m and max_gap_s must be positive, found {self.every_m}, {self.max_gap_s}")
        if int(self.place_dt_us) < 1 or int(self.min_events) < 0:
            raise ValueError(f"place_dt_us must be positive and min_events >= 0, found {self.place_dt_us}, "
                             f"{self.min_events}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready, as evaluations store it (the window under ``"dt_us"``)."""
        return {"at": self.at, "every_m": self.every_m, "max_gap_s": self.max_gap_s,
                "dt_us": int(self.place_dt_us), "min_events": int(self.min_events)}

    @classmethod
    def from_dict(cls, document: dict[str, Any]) -> SamplingConfig:
        """The config :meth:`to_dict` stored; raises TypeError for unknown keys."""
        document = dict(document)
        if "dt_us" in document:
            document["place_dt_us"] = document.pop("dt_us")
        return cls(**document)


@dataclass(frozen=True, eq=False)
class Places:
    """Place samples of one traverse.

    Attributes
    ----------
    traverse
        Where they come from.
    t_us
        int64 (N,): sample times, microseconds on the recording's clock, increasing.
    easting_m, northing_m
        float64 (N,): UTM position, metres, zone :attr:`utm_zone`.
    lat_deg, lon_deg
        float64 (N,): WGS84 position, degrees.
    utm_zone
        e.g. ``"56J"``.
    size
        Sensor size of the recording.
    skipped
        Samples dropped, by reason (see the module notes).
    """

    traverse: Traverse
    t_us: np.ndarray
    easting_m: np.ndarray
    northing_m: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    utm_zone: str
    size: SensorSize
    skipped: dict[str, int] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.t_us)

    @property
    def name(self) -> str:
        return self.traverse.name

    @property
    def xy(self) -> np.ndarray:
        """float64 (N, 2): easting, northing in metres."""
        return np.stack([self.easting_m, self.northing_m], axis=1)

    def subset(self, keep: np.ndarray, reason: str) -> Places:
        """The samples where ``keep`` (bool (N,)) is true; the others are counted under ``reason``."""
        keep = np.asarray(keep, dtype=bool)
        skipped = dict(self.skipped)
        n_drop = int(np.count_nonzero(~keep))
        if n_drop:
            skipped[reason] = skipped.get(reason, 0) + n_drop
        return Places(self.traverse, self.t_us[keep], self.easting_m[keep], self.northing_m[keep],
                      self.lat_deg[keep], self.lon_deg[keep], self.utm_zone, self.size, skipped)

    def summary(self) -> dict[str, Any]:
        return {"traverse": self.name, "path": os.fspath(self.traverse.path), "condition": self.traverse.condition,
                "n_places": len(self), "skipped": dict(self.skipped), "utm_zone": self.utm_zone}


# ====================================================================== GPS
def read_gps(path: str | os.PathLike[str]) -> Gps:
    """The GPS fixes of an evvpr HDF5 recording; raises :class:`TraverseError` if it has none."""
    from evvpr.io.h5 import H5Reader

    with H5Reader(path) as reader:
        gps = reader.gps()
    if gps is None or len(gps) == 0:
        raise TraverseError(
            "has no GPS fixes (/gps): a traverse needs positions; add them with "
            "`evvpr convert REC OUT.h5 --gps FILE.nmea`", path=path,
        )
    ok = np.isfinite(gps.easting_m) & np.isfinite(gps.northing_m)
    if not ok.all():
        gps = gps[ok]
        if len(gps) == 0:
            raise TraverseError("has no finite GPS position", path=path)
    return gps


def interpolate_gps(gps: Gps, t_us: np.ndarray, *, max_gap_us: int) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Positions at ``t_us`` by linear interpolation between the two fixes around each time.

    Parameters
    ----------
    gps
        Fixes in time order.
    t_us
        int64 (N,) times.
    max_gap_us
        A time between two fixes further apart than this gets no position.

    Returns
    -------
    positions, valid
        ``positions``: ``easting_m``, ``northing_m``, ``lat_deg``, ``lon_deg``, float64
        (N,) each (NaN where not valid); ``valid``: bool (N,), false outside the GPS
        span and in gaps.
    """
    t = np.asarray(t_us, dtype=np.int64)
    ft = gps.t_us.astype(np.int64)
    right = np.searchsorted(ft, t, side="left")
    exact = (right < len(ft)) & (ft[np.minimum(right, len(ft) - 1)] == t)
    inside = (right > 0) & (right < len(ft))
    gap = np.zeros(len(t), dtype=bool)
    r = np.minimum(right, len(ft) - 1)
    l_idx = np.maximum(right - 1, 0)
    gap[inside] = (ft[r[inside]] - ft[l_idx[inside]]) > int(max_gap_us)
    valid = exact | (inside & ~gap)
    out = {}
    tf, ff = t.astype(np.float64), ft.astype(np.float64)
    for key in ("easting_m", "northing_m", "lat_deg", "lon_deg"):
        values = np.interp(tf, ff, getattr(gps, key).astype(np.float64))
        out[key] = np.where(valid, values, np.nan)
    return out, valid


def distance_times(gps: Gps, every_m: float) -> np.ndarray:
    """Times at which the GPS track has covered ``0, every_m, 2 every_m, ...`` metres.

    The track's arc length is the sum of the distances between consecutive fixes;
    times are linearly interpolated within each step. Stretches without motion give
    no time: the track's times jump to where motion resumes. Returns int64 (N,), increasing.
    """
    if not every_m > 0:
        raise ValueError(f"every_m must be positive, found {every_m}")
    xy = np.stack([gps.easting_m, gps.northing_m], axis=1).astype(np.float64)
    step = np.r_[0.0, np.linalg.norm(np.diff(xy, axis=0), axis=1)]
    s = np.cumsum(step)
    moves_next = np.r_[step[1:] > 0, True]  # of a stationary run, keep its last fix (motion starts there)
    s_m, t = s[moves_next], gps.t_us[moves_next].astype(np.float64)
    marks = np.arange(0.0, s_m[-1] + 1e-9, float(every_m))
    return np.unique(np.round(np.interp(marks, s_m, t)).astype(np.int64))


def _frame_times(path: Path) -> np.ndarray:
    import h5py

    with h5py.File(path, "r") as f:
        if "frames" not in f or f["frames"]["t_us"].shape[0] == 0:
            raise TraverseError("sampling at='frames' needs APS frames (/frames); the file has none", path=path)
        return f["frames"]["t_us"][()].astype(np.int64)


def place_samples(traverse: Traverse | str | os.PathLike[str], config: SamplingConfig = SamplingConfig()) -> Places:
    """The places of a traverse (see the module notes).

    Raises
    ------
    TraverseError
        No GPS, or no sample left after the drops (the message gives the counts).
    """
    from evvpr.io.h5 import H5Reader

    traverse = _as_traverse(traverse)
    path = traverse.path
    gps = read_gps(path)
    with H5Reader(path) as reader:
        info = reader.info()
        size = reader.size
        if config.at == "gps":
            times = gps.t_us.astype(np.int64)
        elif config.at == "distance":
            times = distance_times(gps, config.every_m)
        else:
            times = _frame_times(path)
        times = np.unique(times)
        positions, valid = interpolate_gps(gps, times, max_gap_us=int(round(config.max_gap_s * 1e6)))
        outside = (times < gps.t_us[0]) | (times > gps.t_us[-1])
        places = Places(traverse, times, positions["easting_m"], positions["northing_m"], positions["lat_deg"],
                        positions["lon_deg"], gps.utm_zone, size, {})
        places = places.subset(~outside, "outside_gps")
        places = places.subset(valid[~outside], "gps_gap")
        if info.n_events and config.at != "frames":
            places = places.subset((places.t_us >= info.t_first_us) & (places.t_us <= info.t_last_us),
                                   "outside_events")
        if config.min_events > 0:
            dt = int(config.place_dt_us)
            counts = np.array([np.subtract(*reader.find_window(t - dt, t + dt)[::-1]) for t in places.t_us.tolist()],
                              dtype=np.int64)
            places = places.subset(counts >= int(config.min_events), "empty_window")
    if len(places) == 0:
        raise TraverseError(f"no place sample left (at={config.at!r}; dropped: {places.skipped or 'none'})",
                            path=path)
    return places


def check_compatible(database: Places, queries: Places) -> None:
    """Raise unless ``queries`` can be matched against ``database``: the same sensor size
    (:class:`SensorSizeError`) and the same UTM zone (:class:`TraverseError`)."""
    if database.size != queries.size:
        raise SensorSizeError(
            f"query traverse {queries.name!r} has sensor {queries.size}, the database {database.name!r} has "
            f"{database.size}; convert both with the same camera", path=queries.traverse.path,
        )
    if database.utm_zone != queries.utm_zone:
        raise TraverseError(
            f"query traverse {queries.name!r} is in UTM zone {queries.utm_zone}, the database in "
            f"{database.utm_zone}", path=queries.traverse.path,
        )


# ================================================================ adapters
def synthetic_traverses(folder: str | os.PathLike[str]) -> dict[str, Traverse]:
    """The traverses of a synthetic world folder (its ``manifest.json``), by name."""
    from evvpr.io.manifest import Manifest

    folder = Path(folder)
    if not (folder / "manifest.json").is_file() and not folder.is_file():
        raise TraverseError("no manifest.json: expected a folder written by `evvpr synth`", path=folder)
    manifest = Manifest.load(folder)
    out = {}
    for entry in manifest.traverses:
        name = entry["name"]
        out[name] = Traverse(name, manifest.file(name), entry.get("condition", name), "synthetic",
                             manifest.edges_file(name))
    return out


def _find(root: Path, name: str, what: str) -> Path:
    direct = root / name
    if direct.is_file():
        return direct
    found = sorted(root.rglob(name))
    if not found:
        raise TraverseError(f"{what} {name} not found under this folder", path=root)
    return found[0]


@dataclass(frozen=True)
class BrisbaneEntry:
    """One Brisbane-Event-VPR traverse of the configuration file.

    Parameters
    ----------
    name
        ``sunset1``, ``sunset2``, ``daytime``, ``morning``, ``sunrise`` or ``night``.
    bag
        File name of its ROS bag (events, APS frames, IMU).
    nmea
        File name of its NMEA log.
    video_beginning_unix_s
        Unix time, seconds, of the start of the traverse's consumer-camera video,
        which the NMEA log shares.
    gps_offset_s
        Further shift of the fixes, seconds.
    verified
        Whether the values were checked against the data by evvpr.
    """

    name: str
    bag: str
    nmea: str
    video_beginning_unix_s: float
    gps_offset_s: float = 0.0
    verified: bool = False


@dataclass(frozen=True)
class BrisbaneConfig:
    """The Brisbane-Event-VPR configuration (:data:`BRISBANE_CONFIG`)."""

    version: int
    clock: str
    utm_zone: str
    database: str
    queries: tuple[str, ...]
    excluded: tuple[str, ...]
    traverses: dict[str, BrisbaneEntry]
    path: Path | None = None


def load_brisbane_config(path: str | os.PathLike[str] = BRISBANE_CONFIG) -> BrisbaneConfig:
    """Read a Brisbane-Event-VPR configuration file (TOML; see the shipped one)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise TraverseError(f"cannot read the Brisbane-Event-VPR configuration ({exc})", path=path) from None
    try:
        traverses = {
            name: BrisbaneEntry(name, t["bag"], t["nmea"], float(t["video_beginning_unix_s"]),
                                float(t.get("gps_offset_s", 0.0)), bool(t.get("verified", False)))
            for name, t in data["traverses"].items()
        }
        config = BrisbaneConfig(int(data["config_version"]), str(data.get("clock", "video")),
                                str(data.get("utm_zone", "56J")), str(data["database"]), tuple(data["queries"]),
                                tuple(data.get("excluded", ())), traverses, path)
    except (KeyError, TypeError, ValueError) as exc:
        raise TraverseError(f"configuration lacks or mistypes {exc}", path=path) from None
    if config.clock not in ("video", "utc"):
        raise TraverseError(f"clock must be 'video' or 'utc', found {config.clock!r}", path=path)
    for name in (config.database, *config.queries, *config.excluded):
        if name not in traverses:
            raise TraverseError(f"traverse {name!r} is named but has no [traverses.{name}] table", path=path)
    return config


def brisbane_gps(nmea_path: str | os.PathLike[str], entry: BrisbaneEntry, *, clock: str = "video",
                 zone: str = "56J") -> Gps:
    """The fixes of a Brisbane-Event-VPR NMEA log on the event camera's clock (Unix time).

    ``clock="video"``: the first fix is put at ``video_beginning_unix_s`` (the log and the
    consumer video start together), later fixes keep their UTC spacing; this is how the
    dataset authors' published code relates the log to the event recordings.
    ``clock="utc"``: the fixes' own UTC times. Both add ``gps_offset_s``.
    """
    from evvpr.io.gps import read_nmea

    gps = read_nmea(nmea_path, zone=zone)
    offset = int(round(entry.gps_offset_s * 1e6))
    if clock == "video":
        offset += int(round(entry.video_beginning_unix_s * 1e6)) - int(gps.t_us[0])
    elif clock != "utc":
        raise ValueError(f"clock must be 'video' or 'utc', found {clock!r}")
    return Gps(gps.t_us + offset, gps.lat_deg, gps.lon_deg, gps.easting_m, gps.northing_m, gps.utm_zone)


def _convert_cached(src: Path, dst: Path, *, overwrite: bool, progress, **kwargs) -> None:
    from evvpr.io.convert import convert

    if dst.is_file() and not overwrite:
        return
    convert(src, dst, overwrite=overwrite, progress=progress, **kwargs)


def brisbane_traverses(root: str | os.PathLike[str], cache_dir: str | os.PathLike[str], *,
                       names: Sequence[str] | None = None,
                       config: BrisbaneConfig | str | os.PathLike[str] | None = None, include_night: bool = False,
                       overwrite: bool = False,
                       progress: Callable[[str], None] | None = None) -> dict[str, Traverse]:
    """Brisbane-Event-VPR traverses from a local copy of the dataset.

    Parameters
    ----------
    root
        Folder holding the ``.bag`` and ``.nmea`` files (found by name, in sub-folders too).
    cache_dir
        Folder for the converted ``<name>.h5`` recordings (events, frames, GPS);
        existing conversions are reused unless ``overwrite``.
    names
        Traverses to load (default: the database and the queries of the configuration).
    config
        Configuration or its path (default: the shipped :data:`BRISBANE_CONFIG`).
    include_night
        Allow the excluded traverses (night) in ``names``; by default asking for one raises.
    progress
        Called with the traverse name before each conversion.

    Returns
    -------
    dict
        Name -> :class:`Traverse`, database first.
    """
    cfg = config if isinstance(config, BrisbaneConfig) else load_brisbane_config(config or BRISBANE_CONFIG)
    root, cache = Path(root), Path(cache_dir)
    wanted = list(names) if names is not None else [cfg.database, *cfg.queries]
    for name in wanted:
        if name not in cfg.traverses:
            raise TraverseError(f"unknown Brisbane-Event-VPR traverse {name!r}; available: "
                                f"{', '.join(cfg.traverses)}", path=cfg.path)
        if name in cfg.excluded and not include_night:
            raise TraverseError(f"traverse {name!r} is left out by default (as in the paper); pass "
                                "include_night=True to use it", path=cfg.path)
    cache.mkdir(parents=True, exist_ok=True)
    out = {}
    for name in wanted:
        entry = cfg.traverses[name]
        bag, nmea = _find(root, entry.bag, "ROS bag"), _find(root, entry.nmea, "NMEA log")
        dst = cache / f"{name}.h5"
        if progress is not None:
            progress(name)
        gps = brisbane_gps(nmea, entry, clock=cfg.clock, zone=cfg.utm_zone)
        _convert_cached(bag, dst, overwrite=overwrite, progress=None, gps=gps, format="rosbag")
        out[name] = Traverse(name, dst, name, "brisbane-event-vpr")
    return out


def ddd17_traverses(root: str | os.PathLike[str], cache_dir: str | os.PathLike[str], *,
                    sets: Sequence[str] = ("set1", "set2"), overwrite: bool = False,
                    progress: Callable[[str], None] | None = None) -> dict[str, tuple[Traverse, Traverse]]:
    """DDD17 database/query pairs from a local copy of the dataset.

    Parameters
    ----------
    root
        Folder holding ``rec<unix time>.hdf5`` files (found by name, in sub-folders too).
    cache_dir
        Folder for the converted ``<rec>.h5`` recordings.
    sets
        Keys of :data:`DDD17_SETS`.

    Returns
    -------
    dict
        Set name -> (database, query) traverses.
    """
    root, cache = Path(root), Path(cache_dir)
    cache.mkdir(parents=True, exist_ok=True)
    out = {}
    for key in sets:
        if key not in DDD17_SETS:
            raise TraverseError(f"unknown DDD17 set {key!r}; available: {', '.join(DDD17_SETS)}")
        pair = []
        for rec in DDD17_SETS[key]:
            src = _find(root, f"{rec}.hdf5", "DDD17 recording")
            dst = cache / f"{rec}.h5"
            if progress is not None:
                progress(rec)
            _convert_cached(src, dst, overwrite=overwrite, progress=None, format="ddd17")
            pair.append(Traverse(rec, dst, "", "ddd17"))
        out[key] = (pair[0], pair[1])
    return out
