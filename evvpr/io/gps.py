"""NMEA 0183 GPS logs (Brisbane-Event-VPR ``.nmea`` files) -> :class:`Gps` with UTM.

Sentences are parsed by ``pynmea2``; positions are projected by ``utm``.

- Fixes come from ``GGA`` (quality > 0) and ``RMC`` (status ``A``) sentences of any
  talker (``GP``, ``GN``, ``GL`` ...). Consecutive sentences of the same UTC time are
  one fix (a receiver sends GGA and RMC for each epoch); its position is the first
  valid sentence's. Other sentence types are ignored.
- Clock: ``t_us`` is microseconds since the Unix epoch of the fix's UTC time, plus
  ``t_offset_us``. The date comes from the RMC sentences; a GGA-only log has no date,
  and its times are then microseconds since 00:00 UTC of the first fix's day. Midnight
  is crossed when a time of day falls by more than 12 h; a smaller fall raises
  :class:`EventOrderError`. ROS bags and AEDAT files stamp events with Unix time, so
  fixes and events share a clock up to the receiver's offset (``t_offset_us``).
- UTM: every fix is projected into one zone, the first fix's unless ``zone=`` is
  given (``"56J"`` for Brisbane), so a route crossing a zone border stays continuous.
- Bad lines: a line whose checksum fails, or that is not NMEA, is skipped and counted
  (:class:`NmeaStats`; :func:`read_nmea` warns); a log without any valid fix raises
  :class:`EventFormatError` naming the first bad line.

An NMEA log holds no events, so the ``nmea`` format opens only with a sensor size
(a Source of GPS alone); to put fixes beside a recording's events use
:func:`attach_gps` (what ``evvpr convert REC OUT.h5 --gps FILE.nmea`` does).
"""

from __future__ import annotations

import datetime as dt
import os
import re
import warnings
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from evvpr.errors import EventFormatError, EventOrderError
from evvpr.events import Events, SensorSize
from evvpr.io.formats import FORMATS, FormatSpec
from evvpr.io.source import Chunk, Gps, Source

__all__ = ["NmeaStats", "scan_nmea", "read_nmea", "parse_zone", "to_utm", "attach_gps", "open_nmea"]

_DAY_US = 86_400_000_000
_EPOCH = dt.date(1970, 1, 1)
_ZONE = re.compile(r"^\s*(\d{1,2})\s*([C-HJ-NP-X])\s*$", re.IGNORECASE)
_SENTENCE = re.compile(rb"^\s*\$[A-Z]{2}(GGA|RMC),", re.MULTILINE)


@dataclass(frozen=True)
class NmeaStats:
    """What :func:`scan_nmea` found.

    Parameters
    ----------
    n_lines
        Lines in the file.
    n_fixes
        Fixes returned.
    n_checksum_errors, n_unparsed
        Lines skipped for a wrong checksum, and for not being NMEA at all.
    first_bad_line
        1-based number of the first skipped line, or None.
    """

    n_lines: int
    n_fixes: int
    n_checksum_errors: int
    n_unparsed: int
    first_bad_line: int | None


def parse_zone(zone: str) -> tuple[int, str]:
    """``"56J"`` -> ``(56, "J")`` (zone number 1..60 and latitude band letter)."""
    match = _ZONE.match(zone)
    if match is None or not 1 <= int(match.group(1)) <= 60:
        raise ValueError(f"expected a UTM zone such as '56J' (number 1..60 and band letter), found {zone!r}")
    return int(match.group(1)), match.group(2).upper()


def to_utm(lat_deg: np.ndarray, lon_deg: np.ndarray, zone: str | None = None) -> tuple[np.ndarray, np.ndarray, str]:
    """Project WGS84 degrees to UTM metres, all in one zone.

    Parameters
    ----------
    lat_deg, lon_deg
        Latitudes and longitudes in degrees, shape (N,), N >= 1.
    zone
        ``"56J"``-style zone; by default the zone of the first point.

    Returns
    -------
    easting_m, northing_m, zone
    """
    import utm

    lat = np.asarray(lat_deg, dtype=np.float64)
    lon = np.asarray(lon_deg, dtype=np.float64)
    if zone is None:
        number = utm.latlon_to_zone_number(lat[0], lon[0])
        letter = utm.latitude_to_zone_letter(lat[0])
    else:
        number, letter = parse_zone(zone)
    easting, northing, _, _ = utm.from_latlon(lat, lon, force_zone_number=number, force_zone_letter=letter)
    return np.asarray(easting, np.float64), np.asarray(northing, np.float64), f"{number}{letter}"


def _time_of_day_us(stamp: dt.time) -> int:
    return ((stamp.hour * 60 + stamp.minute) * 60 + stamp.second) * 1_000_000 + stamp.microsecond


def scan_nmea(
    path: str | os.PathLike[str], *, t_offset_us: int = 0, zone: str | None = None
) -> tuple[Gps, NmeaStats]:
    """Read the fixes of an NMEA log; see :func:`read_nmea`. Also returns what was skipped."""
    import pynmea2

    path = Path(path)
    if zone is not None:
        parse_zone(zone)
    fixes: list[tuple[int, int, float, float, int]] = []  # day index, time of day, lat, lon, line
    base_day: int | None = None  # days since the epoch of day index 0
    day = 0
    last_tod: int | None = None
    n_lines = n_checksum = n_unparsed = 0
    first_bad: int | None = None
    with open(path, "rb") as f:
        for n_lines, raw in enumerate(f, start=1):
            line = raw.decode("ascii", errors="replace").strip()
            if not line:
                continue
            start = line.find("$")
            try:
                if start < 0:
                    raise pynmea2.ParseError("no '$'", line)
                msg = pynmea2.parse(line[start:])
            except pynmea2.ChecksumError:
                n_checksum += 1
                first_bad = first_bad or n_lines
                continue
            except (pynmea2.ParseError, ValueError, TypeError, AttributeError):
                n_unparsed += 1
                first_bad = first_bad or n_lines
                continue
            kind = getattr(msg, "sentence_type", "")
            if kind not in ("GGA", "RMC"):
                continue
            try:
                stamp = msg.timestamp
                if kind == "GGA":
                    valid = int(msg.gps_qual or 0) > 0
                else:
                    valid = msg.status == "A"
                valid = valid and bool(msg.lat) and bool(msg.lon) and isinstance(stamp, dt.time)
                if not valid:
                    continue
                lat, lon = float(msg.latitude), float(msg.longitude)
                date = msg.datestamp if kind == "RMC" else None
            except (ValueError, TypeError, AttributeError):
                n_unparsed += 1
                first_bad = first_bad or n_lines
                continue
            tod = _time_of_day_us(stamp)
            if last_tod is not None and tod < last_tod:
                if last_tod - tod > _DAY_US // 2:
                    day += 1
                else:
                    raise EventOrderError(
                        f"line {n_lines}: fix at {stamp} UTC precedes the previous fix "
                        f"({dt.timedelta(microseconds=last_tod)} UTC)",
                        path=path,
                    )
            last_tod = tod
            if isinstance(date, dt.date) and base_day is None:
                base_day = (date - _EPOCH).days - day
            if fixes and fixes[-1][0] == day and fixes[-1][1] == tod:
                continue  # the same epoch from another sentence
            fixes.append((day, tod, lat, lon, n_lines))
    stats = NmeaStats(n_lines, len(fixes), n_checksum, n_unparsed, first_bad)
    if not fixes:
        where = f"; the first bad line is line {first_bad}" if first_bad else ""
        raise EventFormatError(
            f"no valid GGA or RMC fix in {n_lines} lines ({n_checksum} with a wrong checksum, {n_unparsed} not "
            f"NMEA{where}); expected an NMEA 0183 log",
            path=path,
        )
    days = np.array([f[0] for f in fixes], dtype=np.int64) + (base_day or 0)
    t_us = days * _DAY_US + np.array([f[1] for f in fixes], dtype=np.int64) + int(t_offset_us)
    lat = np.array([f[2] for f in fixes], dtype=np.float64)
    lon = np.array([f[3] for f in fixes], dtype=np.float64)
    try:
        easting, northing, zone_name = to_utm(lat, lon, zone)
    except ValueError as exc:  # utm.OutOfRangeError: beyond 80S..84N
        raise EventFormatError(f"cannot project the fixes to UTM ({exc})", path=path) from None
    return Gps(t_us, lat, lon, easting, northing, zone_name), stats


def read_nmea(path: str | os.PathLike[str], *, t_offset_us: int = 0, zone: str | None = None) -> Gps:
    """Read the GPS fixes of an NMEA 0183 log.

    Parameters
    ----------
    path
        The log (one sentence per line).
    t_offset_us
        Added to every time (microseconds), to move fixes onto a recording's clock.
    zone
        UTM zone for all fixes (e.g. ``"56J"``); by default the first fix's.

    Returns
    -------
    Gps
        ``t_us`` = microseconds since the Unix epoch of each fix's UTC time (see the
        module notes for GGA-only logs) + ``t_offset_us``; degrees; UTM metres.

    Raises
    ------
    EventFormatError
        No valid fix in the file.
    EventOrderError
        A fix earlier than the one before it (other than at midnight).

    Warns
    -----
    UserWarning
        When lines were skipped for a wrong checksum or for not being NMEA.
    """
    gps, stats = scan_nmea(path, t_offset_us=t_offset_us, zone=zone)
    if stats.n_checksum_errors or stats.n_unparsed:
        warnings.warn(
            f"{os.fspath(path)}: skipped {stats.n_checksum_errors} lines with a wrong checksum and "
            f"{stats.n_unparsed} lines that are not NMEA (first at line {stats.first_bad_line})",
            stacklevel=2,
        )
    return gps


def attach_gps(source: Source, gps: Gps) -> Source:
    """``source`` with ``gps`` as its GPS stream (any GPS the source has is dropped).

    The fixes come first, then the source's chunks, unchanged otherwise; the GPS
    times must already be on the recording's clock (see ``t_offset_us``).
    """

    def chunks() -> Iterator[Chunk]:
        yield Chunk(gps=gps)
        for chunk in source.chunks():
            yield replace(chunk, gps=None) if chunk.gps is not None else chunk

    return Source(source.path, source.size, source.sensor, chunks, source.format)


def open_nmea(path: str | os.PathLike[str], *, size: SensorSize | None = None) -> Source:
    """An NMEA log as a :class:`Source` of GPS fixes and no events.

    A sensor size is required (the log has none); without one this raises
    :class:`EventFormatError` explaining how NMEA logs are used.
    """
    path = Path(path)
    if size is None:
        raise EventFormatError(
            "an NMEA log holds GPS fixes, no events; read it with evvpr.io.gps.read_nmea, add it to a "
            "recording with `evvpr convert REC OUT.h5 --gps FILE.nmea`, or give --size HxW to store the "
            "fixes alone",
            path=path,
        )
    scan_nmea(path)  # fail now on a file without fixes

    def chunks() -> Iterator[Chunk]:
        yield Chunk(events=Events.empty(size), gps=read_nmea(path))

    return Source(path, size, "NMEA GPS log", chunks, "nmea")


def _sniff(path: Path, head: bytes) -> bool:
    return _SENTENCE.search(head) is not None and not any(b == 0 for b in head)


FORMATS.register(FormatSpec("nmea", "NMEA 0183 GPS log (GGA/RMC), no events", (".nmea", ".gps"), open_nmea, _sniff))
