"""NMEA logs written here (checksums computed here), read by evvpr, checked against
``utm`` directly, Python's datetime, and the transverse-Mercator meridian arc."""

from __future__ import annotations

import datetime as dt
import math
import warnings
from functools import reduce

import numpy as np
import pytest
import utm

from evvpr.errors import EventFormatError, EventOrderError
from evvpr.events import Events, SensorSize
from evvpr.io.formats import detect_format, open_source
from evvpr.io.gps import attach_gps, parse_zone, read_nmea, scan_nmea
from evvpr.io.h5 import H5Reader, write
from evvpr.io.source import Chunk, Source, gather


def sentence(body: str) -> str:
    """``$body*HH`` with the XOR checksum of the characters between '$' and '*'."""
    return f"${body}*{reduce(lambda a, c: a ^ ord(c), body, 0):02X}"


def dm(value: float, hemispheres: str, degree_digits: int) -> tuple[str, str]:
    """Degrees -> NMEA ``(d)ddmm.mmmmmm`` and its hemisphere letter."""
    v = abs(value)
    degrees = int(v)
    minutes = (v - degrees) * 60
    return f"{degrees:0{degree_digits}d}{minutes:09.6f}", hemispheres[int(value < 0)]


def gga(time: dt.time, lat: float, lon: float, quality: int = 1, talker: str = "GP") -> str:
    la, ns = dm(lat, "NS", 2)
    lo, ew = dm(lon, "EW", 3)
    return sentence(f"{talker}GGA,{time:%H%M%S}.{time.microsecond // 10000:02d},{la},{ns},{lo},{ew},"
                    f"{quality},08,0.9,25.0,M,37.0,M,,")


def rmc(when: dt.datetime, lat: float, lon: float, status: str = "A", talker: str = "GP") -> str:
    la, ns = dm(lat, "NS", 2)
    lo, ew = dm(lon, "EW", 3)
    return sentence(f"{talker}RMC,{when:%H%M%S}.{when.microsecond // 10000:02d},{status},{la},{ns},{lo},{ew},"
                    f"12.5,90.0,{when:%d%m%y},,,A")


def route(n=8, start=dt.datetime(2020, 5, 4, 23, 59, 57, 500000, tzinfo=dt.timezone.utc)):
    """A drive through Brisbane crossing midnight UTC, one fix per second."""
    times = [start + dt.timedelta(seconds=i) for i in range(n)]
    lat = -27.4698 - 0.0003 * np.arange(n)
    lon = 153.0251 + 0.0004 * np.arange(n)
    return times, lat, lon


def write_log(path, lines):
    path.write_text("\r\n".join(lines) + "\r\n")
    return path


def test_gga_rmc_log_round_trip(tmp_path):
    times, lat, lon = route()
    lines = []
    for t, a, o in zip(times, lat, lon):
        lines += [gga(t.timetz(), a, o), rmc(t, a, o), sentence("GPGSA,A,3,04,05,,09,12,,,24,,,,,2.5,1.3,2.1")]
    path = write_log(tmp_path / "drive.nmea", lines)
    gps = read_nmea(path)
    expected_t = [int(round(t.timestamp() * 1e6)) for t in times]  # Unix microseconds of the UTC time
    np.testing.assert_array_equal(gps.t_us, expected_t)
    np.testing.assert_allclose(gps.lat_deg, lat, atol=1e-8)
    np.testing.assert_allclose(gps.lon_deg, lon, atol=1e-8)
    e, n, number, letter = utm.from_latlon(gps.lat_deg, gps.lon_deg)
    assert gps.utm_zone == f"{number}{letter}" == "56J"
    np.testing.assert_allclose(gps.easting_m, e, atol=1e-6)
    np.testing.assert_allclose(gps.northing_m, n, atol=1e-6)
    shifted = read_nmea(path, t_offset_us=-1_000_000)
    np.testing.assert_array_equal(shifted.t_us, gps.t_us - 1_000_000)


def meridian_arc_m(lat_deg: float) -> float:
    """WGS84 meridian arc from the equator (Snyder, Map Projections, eq. 3-21)."""
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)
    phi = math.radians(lat_deg)
    return a * (
        (1 - e2 / 4 - 3 * e2**2 / 64 - 5 * e2**3 / 256) * phi
        - (3 * e2 / 8 + 3 * e2**2 / 32 + 45 * e2**3 / 1024) * math.sin(2 * phi)
        + (15 * e2**2 / 256 + 45 * e2**3 / 1024) * math.sin(4 * phi)
        - (35 * e2**3 / 3072) * math.sin(6 * phi)
    )


def test_hand_checked_fixes_on_the_central_meridian(tmp_path):
    # Zone 56's central meridian is 153 E: there easting = 500 000 m exactly and
    # northing = 10 000 000 - 0.9996 * arc(|lat|) in the southern hemisphere.
    when = dt.datetime(2021, 1, 2, 3, 4, 5, tzinfo=dt.timezone.utc)
    path = write_log(tmp_path / "cm.nmea", [rmc(when, -27.5, 153.0), rmc(when + dt.timedelta(seconds=1), -10.0, 153.0)])
    gps = read_nmea(path)
    np.testing.assert_allclose(gps.easting_m, [500_000.0, 500_000.0], atol=1e-6)
    np.testing.assert_allclose(
        gps.northing_m, [10_000_000 - 0.9996 * meridian_arc_m(27.5), 10_000_000 - 0.9996 * meridian_arc_m(10.0)],
        atol=0.01,
    )
    assert gps.t_us[0] == 1_609_556_645_000_000  # 2021-01-02T03:04:05Z, worked out by hand


def test_one_zone_across_a_border(tmp_path):
    when = dt.datetime(2020, 1, 1, 0, 0, 0, tzinfo=dt.timezone.utc)
    lons = [149.98, 149.99, 150.01, 150.02]  # 150 E is the 55/56 border
    path = write_log(tmp_path / "border.nmea",
                     [rmc(when + dt.timedelta(seconds=i), -27.0, lo) for i, lo in enumerate(lons)])
    gps = read_nmea(path)
    e, n, _, _ = utm.from_latlon(np.full(4, -27.0), np.array(lons), force_zone_number=55, force_zone_letter="J")
    assert gps.utm_zone == "55J"
    np.testing.assert_allclose(gps.easting_m, e, atol=1e-3)
    assert np.all(np.diff(gps.easting_m) > 0)  # continuous eastwards, no jump at the border
    forced = read_nmea(path, zone="56J")
    e56, _, _, _ = utm.from_latlon(np.full(4, -27.0), np.array(lons), force_zone_number=56, force_zone_letter="J")
    assert forced.utm_zone == "56J"
    np.testing.assert_allclose(forced.easting_m, e56, atol=1e-3)
    assert parse_zone("56j") == (56, "J")
    with pytest.raises(ValueError, match="UTM zone"):
        read_nmea(path, zone="99Z")


def test_gga_only_log_is_time_of_day_and_crosses_midnight(tmp_path):
    times, lat, lon = route(4)
    path = write_log(tmp_path / "gga.nmea", [gga(t.timetz(), a, o, talker="GN") for t, a, o in zip(times, lat, lon)])
    gps = read_nmea(path, t_offset_us=5)
    midnight = dt.datetime(2020, 5, 4, tzinfo=dt.timezone.utc)
    expected = [int((t - midnight) / dt.timedelta(microseconds=1)) + 5 for t in times]
    np.testing.assert_array_equal(gps.t_us, expected)
    assert gps.t_us[-1] > 86_400_000_000  # the last fix is on the next day


def test_bad_checksums_are_skipped_and_counted(tmp_path):
    times, lat, lon = route(5)
    lines = [rmc(t, a, o) for t, a, o in zip(times, lat, lon)]
    lines[2] = lines[2][:-2] + ("00" if lines[2][-2:] != "00" else "11")
    lines.insert(4, "garbage from the serial port")
    lines.append(gga(times[-1].timetz(), 0.0, 0.0, quality=0))  # no fix: ignored, not bad
    path = write_log(tmp_path / "noisy.nmea", lines)
    gps, stats = scan_nmea(path)
    assert len(gps) == 4 and stats.n_fixes == 4
    assert (stats.n_checksum_errors, stats.n_unparsed, stats.first_bad_line) == (1, 1, 3)
    np.testing.assert_array_equal(gps.t_us, [int(round(t.timestamp() * 1e6)) for i, t in enumerate(times) if i != 2])
    with pytest.warns(UserWarning, match="1 lines with a wrong checksum"):
        read_nmea(path)


def test_no_valid_fix_empty_and_unsorted(tmp_path):
    times, lat, lon = route(3)
    void = write_log(tmp_path / "void.nmea", ["hello", rmc(times[0], lat[0], lon[0], status="V"),
                                              rmc(times[1], lat[1], lon[1])[:-1] + "0"])
    with pytest.raises(EventFormatError, match="no valid GGA or RMC fix in 3 lines.*line 1") as info:
        read_nmea(void)
    assert info.value.path == str(void)
    empty = tmp_path / "empty.nmea"
    empty.write_text("")
    with pytest.raises(EventFormatError, match="in 0 lines"):
        read_nmea(empty)
    back = write_log(tmp_path / "back.nmea", [rmc(times[2], lat[2], lon[2]), rmc(times[1], lat[1], lon[1])])
    with pytest.raises(EventOrderError, match="line 2"):
        read_nmea(back)


def test_format_registry_and_attach(tmp_path):
    times, lat, lon = route(6)
    path = write_log(tmp_path / "log.nmea", [rmc(t, a, o) for t, a, o in zip(times, lat, lon)])
    assert detect_format(path).name == "nmea"
    with pytest.raises(EventFormatError, match="--gps FILE.nmea"):
        open_source(path)
    size = SensorSize(260, 346)
    alone = gather(open_source(path, size=size))
    assert len(alone.events) == 0 and len(alone.gps) == 6

    gps = read_nmea(path)
    t0 = int(gps.t_us[0])
    events = Events.from_arrays(t0 + np.arange(100) * 50_000, np.arange(100) % 346, np.arange(100) % 260,
                                np.arange(100) % 2, size)
    source = Source(tmp_path / "rec.bin", size, "test", lambda: iter([Chunk(events=events)]), "test")
    out = write(tmp_path / "with_gps.h5", attach_gps(source, gps))
    with H5Reader(out) as reader:
        stored = reader.gps()
        assert reader.n_events == 100
    np.testing.assert_array_equal(stored.t_us, gps.t_us)
    np.testing.assert_array_equal(stored.easting_m, gps.easting_m)
    assert stored.utm_zone == "56J"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_nmea(path)  # a clean log does not warn
