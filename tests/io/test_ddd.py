"""DDD17 / DDD20 HDF5 recordings.

The fixture is written here with h5py the way the DDD recorder (ddd20-utils
``record.py`` / ``datasets.py``) stores it: ``dvs/data`` rows of three variable-length
uint8 arrays (host time as ASCII digits, 28-byte packet header, packet events),
``dvs/timestamp`` host times, OpenXC signals as ``<name>/data`` rows ``[host us, value]``,
and pre-allocated empty rows at the end of each dataset.
"""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from evvpr.errors import EventFormatError, EventOrderError
from evvpr.events import SensorSize
from evvpr.io import FORMATS, detect_format, gather, open_source
from evvpr.io.aedat_legacy import Aedat31Reader
from evvpr.io.ddd import DDD_SIZE, DddReader, open_ddd, read_vehicle_signals
from evvpr.io.h5 import H5Reader, write

from .test_aedat_legacy import (
    HEADER31,
    frame_body,
    imu6_body,
    packet,
    polarity_body,
    random_xyp,
    special_body,
    tonic_io,
)

H, W = 260, 346
HOST_OFFSET = 1_487_350_455_000_000  # host clock (us since 1970) minus camera clock
ZURICH = (47.3779, 8.5403)


def ddd_file(path, packets, signals=None, *, tail=7, layout="host_header_body"):
    """``packets``: list of (host us, packet bytes); ``signals``: name -> (host us, values)."""
    vlen = h5py.vlen_dtype(np.uint8)
    n = len(packets) + tail
    with h5py.File(path, "w") as f:
        if layout == "host_header_body":
            rows = np.empty((n, 3), dtype=object)
            for i in range(n):
                rows[i] = [np.zeros(0, np.uint8)] * 3
            for i, (host, pkt) in enumerate(packets):
                rows[i] = [np.frombuffer(str(host).encode(), np.uint8), np.frombuffer(pkt[:28], np.uint8),
                           np.frombuffer(pkt[28:], np.uint8)]
            f.create_dataset("dvs/data", (n, 3), dtype=vlen, maxshape=(None, 3), chunks=(128, 3))[:] = rows
        else:  # one array per row, header and events together
            rows = np.empty(n, dtype=object)
            for i in range(n):
                rows[i] = np.frombuffer(packets[i][1], np.uint8) if i < len(packets) else np.zeros(0, np.uint8)
            f.create_dataset("dvs/data", (n,), dtype=vlen)[:] = rows
        hosts = np.zeros(n, np.int64)
        hosts[: len(packets)] = [h for h, _ in packets]
        f.create_dataset("dvs/timestamp", data=hosts)
        for name, (t, v) in (signals or {}).items():
            data = np.zeros((len(t) + tail, 2))
            data[: len(t), 0], data[: len(t), 1] = t, v
            f.create_dataset(f"{name}/data", data=data)
            f.create_dataset(f"{name}/timestamp", data=data[:, 0].astype(np.int64))
    return path


def drive(rng, n=20_000):
    """Polarity packets crossing a timestamp overflow, a frame, IMU and special packets."""
    x, y, on = random_xyp(rng, n, (H, W))
    t = np.sort(rng.integers(2**31 - 2_000_000, 2**31 + 2_000_000, n))
    packets, start = [], 0
    while start < n:
        stop = min(start + int(rng.integers(1, 900)), n)
        overflow = int(t[start] >> 31)
        stop = start + int(np.count_nonzero((t[start:stop] >> 31) == overflow))
        body = polarity_body(x[start:stop], y[start:stop], on[start:stop], t[start:stop] & 0x7FFFFFFF)
        host = int(t[stop - 1]) + HOST_OFFSET + 1500  # arrives after its last event
        packets.append((host, packet(1, body, stop - start, 8, overflow=overflow)))
        start = stop
    t_first = int(t[0])
    # frame, IMU and a trigger inside the first overflow period, after the first packet
    image16 = rng.integers(0, 65536, (H, W))
    t_mid = t_first + 1000
    packets.insert(1, (packets[0][0] + 1, packet(2, frame_body(image16, t_mid - 200, t_mid + 200), 1,
                                                36 + 2 * H * W, ts_offset=12)))
    imu = imu6_body([t_first + 5], [[0.0, 1.0, 0.0]], [[10.0, 0, 0]])
    packets.insert(2, (packets[0][0] + 2, packet(3, imu, 1, 36)))
    packets.insert(3, (packets[0][0] + 3, packet(0, special_body([t_first + 7], [2]), 1, 8)))
    packets.insert(4, (packets[0][0] + 4, packet(7, b"\x00" * 24, 2, 12)))  # config events: skipped
    return packets, (x, y, on, t), image16, t_mid


def vehicle(t_first):
    host = HOST_OFFSET + t_first + np.arange(0, 3_000_000, 100_000)
    lat = ZURICH[0] + 0.001 * np.arange(len(host))
    lon = np.full(len(host), ZURICH[1])
    lon[0] = 0.0
    lat[0] = 0.0  # no fix yet
    return {
        "steering_wheel_angle": (host, np.linspace(-30, 30, len(host))),
        "vehicle_speed": (host + 10, np.full(len(host), 50.0)),
        "latitude": (host, lat),
        "longitude": (host + 20_000, lon),
    }


@pytest.fixture
def recording(tmp_path):
    packets, stream, image16, t_mid = drive(np.random.default_rng(0))
    signals = vehicle(int(stream[3][0]))
    path = ddd_file(tmp_path / "rec1487350455.hdf5", packets, signals)
    return path, packets, stream, image16, t_mid, signals


def test_decodes_the_synthetic_drive(recording):
    path, _, (x, y, on, t), image16, t_mid, _ = recording
    assert detect_format(path).name == "ddd17"
    with open(path, "rb") as f:
        assert not FORMATS.get("h5").sniff(path, f.read(4096))  # the native format leaves it alone
    reader = DddReader(path)
    assert reader.size == DDD_SIZE == SensorSize(260, 346)
    rec = gather(open_source(path))
    np.testing.assert_array_equal(rec.events.t_us, t)
    np.testing.assert_array_equal(rec.events.x, x)
    np.testing.assert_array_equal(rec.events.y, y)
    np.testing.assert_array_equal(rec.events.p, 2 * on - 1)
    np.testing.assert_array_equal(rec.frames.data[0], image16 >> 8)
    assert rec.frames.t_us.tolist() == [t_mid]
    np.testing.assert_allclose(rec.imu.accel_mps2, [[0, 9.80665, 0]], rtol=1e-6)
    assert rec.triggers.t_us.tolist() == [int(t[0]) + 7]
    assert reader.counts["skipped"] == {}
    list(reader.chunks())
    assert reader.counts["skipped"] == {"config": 2}


def test_agrees_with_tonic_and_with_the_aedat31_reader(recording, tmp_path, monkeypatch):
    path, packets, *_ = recording
    ddd = gather(open_ddd(path))
    polarity = b"".join(p for _, p in packets if p[0] == 1)
    aedat = tmp_path / "same.aedat"
    aedat.write_bytes(HEADER31 + polarity)
    _, ref = tonic_io(monkeypatch).read_dvs_ibm(str(aedat))
    assert len(ref) == len(ddd.events)
    np.testing.assert_array_equal(ref["x"], ddd.events.x)
    np.testing.assert_array_equal(ref["y"], ddd.events.y)
    np.testing.assert_array_equal(ref["p"], ddd.events.p > 0)
    np.testing.assert_array_equal(ref["t"], ddd.events.t_us & 0x7FFFFFFF)  # tonic ignores eventTSOverflow

    aedat.write_bytes(HEADER31 + b"".join(p for _, p in packets))
    same = gather(Aedat31Reader(aedat, size=DDD_SIZE).source())
    np.testing.assert_array_equal(same.events.t_us, ddd.events.t_us)
    np.testing.assert_array_equal(same.frames.data, ddd.frames.data)


def test_vehicle_signals_and_gps_on_the_camera_clock(recording):
    path, _, (_, _, _, t), _, _, signals = recording
    reader = DddReader(path)
    assert reader.host_offset_us == packets_offset(recording)
    assert reader.signal_names() == ["latitude", "longitude", "steering_wheel_angle", "vehicle_speed"]
    s = read_vehicle_signals(path, ["steering_wheel_angle"])["steering_wheel_angle"]
    host, value = signals["steering_wheel_angle"]
    np.testing.assert_array_equal(s.t_us, host - reader.host_offset_us)  # the 7 empty tail rows are dropped
    np.testing.assert_array_equal(s.value, value)
    assert s.t_us[0] == t[0] + HOST_OFFSET - reader.host_offset_us

    gps = reader.gps()
    lat_host, lat = signals["latitude"]
    assert len(gps) == len(lat) - 1  # the (0, 0) fix is dropped
    np.testing.assert_array_equal(gps.t_us, lat_host[1:] - reader.host_offset_us)
    np.testing.assert_array_equal(gps.lat_deg, lat[1:])
    np.testing.assert_array_equal(gps.lon_deg, signals["longitude"][1][1:])
    # Analytic checks: Zurich (8.54 E, 47.4 N) is UTM zone 32 (6-degree bands from
    # 180 W), band T (8-degree bands from 80 S); 0.001 degree of latitude there is a
    # meridian arc of about 111.2 m (times the UTM scale 0.9996); the point lies
    # 0.46 degree of longitude west of the zone's central meridian (9 E), about
    # 0.46 * 111.3 km * cos(47.4) = 34.6 km west of the false easting 500 km.
    assert gps.utm_zone == "32T"
    step = np.hypot(np.diff(gps.easting_m), np.diff(gps.northing_m))
    np.testing.assert_allclose(step, 111.2 * 0.9996, rtol=2e-3)
    west = (9 - ZURICH[1]) * 111_320 * np.cos(np.deg2rad(ZURICH[0] + 0.001)) * 0.9996
    np.testing.assert_allclose(gps.easting_m[0], 500_000 - west, atol=300)


def packets_offset(recording):
    path, packets, (_, _, _, t), *_ = recording
    first_polarity = next(i for i, (_, p) in enumerate(packets) if p[0] == 1)
    return packets[first_polarity][0] - int(t[0])


def test_tiny_blocks_equal_one_block(recording):
    path = recording[0]
    tiny, whole = DddReader(path, rows_per_block=1), DddReader(path, rows_per_block=1 << 20)
    assert sum(1 for _ in tiny.chunks()) > 20
    a, b = gather(tiny.source()), gather(whole.source())
    for name in ("t_us", "x", "y", "p"):
        np.testing.assert_array_equal(getattr(a.events, name), getattr(b.events, name))
    np.testing.assert_array_equal(a.frames.data, b.frames.data)
    np.testing.assert_array_equal(a.gps.northing_m, b.gps.northing_m)


def test_rows_holding_whole_packets(tmp_path):
    rng = np.random.default_rng(1)
    packets, (x, _, _, t), *_ = drive(rng, n=3000)
    path = ddd_file(tmp_path / "flat.hdf5", packets, layout="packet")
    ev = gather(open_ddd(path)).events
    np.testing.assert_array_equal(ev.t_us, t)
    np.testing.assert_array_equal(ev.x, x)


def test_round_trip_through_native_h5(recording, tmp_path):
    path, _, (_, y, _, t), image16, _, _ = recording
    out = write(tmp_path / "ddd.h5", open_ddd(path, rows_per_block=16))
    with H5Reader(out) as reader:
        back = reader.recording()
    np.testing.assert_array_equal(back.events.t_us, t)
    np.testing.assert_array_equal(back.events.y, y)
    np.testing.assert_array_equal(back.frames.data[0], image16 >> 8)
    expected = DddReader(path).gps()
    assert back.gps.utm_zone == "32T"
    np.testing.assert_array_equal(back.gps.easting_m, expected.easting_m)


# ================================================================= bad input
def test_truncated_packet_in_a_row(tmp_path):
    packets, *_ = drive(np.random.default_rng(2), n=2000)
    host, pkt = packets[6]
    packets[6] = (host, pkt[:-5])
    path = ddd_file(tmp_path / "cut.hdf5", packets)
    with pytest.raises(EventFormatError, match="row 6: truncated packet") as info:
        gather(open_ddd(path))
    assert info.value.index == 6 and info.value.path == str(path)


def test_corrupted_packet_header_in_a_row(tmp_path):
    packets, *_ = drive(np.random.default_rng(3), n=2000)
    host, pkt = packets[8]
    head = bytearray(pkt[:28])
    head[24:28] = (10**6).to_bytes(4, "little")  # eventValid beyond eventNumber
    packets[8] = (host, bytes(head) + pkt[28:])
    path = ddd_file(tmp_path / "corrupt.hdf5", packets)
    with pytest.raises(EventFormatError, match="corrupted dvs/data row 8 packet header.*eventValid") as info:
        gather(open_ddd(path))
    assert info.value.index == 8


def test_unsorted_timestamps(tmp_path):
    body = polarity_body([1, 2, 3], [1, 2, 3], [1, 0, 1], [100, 300, 200])
    path = ddd_file(tmp_path / "unsorted.hdf5", [(HOST_OFFSET, packet(1, body, 3, 8))])
    with pytest.raises(EventOrderError) as info:
        gather(open_ddd(path))
    assert info.value.index == 2 and info.value.path == str(path)


def test_not_a_ddd_file(tmp_path):
    native = tmp_path / "events.h5"
    with h5py.File(native, "w") as f:
        f.create_dataset("events/t", data=np.arange(3))
    with pytest.raises(EventFormatError, match="dvs/data"):
        open_ddd(native)
    text = tmp_path / "rec.hdf5"
    text.write_bytes(b"not hdf5 at all")
    with pytest.raises(EventFormatError, match="HDF5") as info:
        open_ddd(text)
    assert info.value.path == str(text)
