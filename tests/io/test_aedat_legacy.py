"""AEDAT 2.0 and 3.1 readers.

Fixture files are written here by a small encoder that follows the published layouts
(jAER's DVS128 and DAVIS extractors and hardware interface, libcaer's event headers),
not the decoder's code. tonic (1.7) reads the same files as the independent decoder;
its ``read_dvs_128`` and ``read_dvs_ibm`` unpack two values from
``read_aedat_header_from_file``, which returns three, so the tests hand them a
two-value header reader (tonic's own, truncated) to run tonic's decoding unchanged.
"""

from __future__ import annotations

import functools
import importlib.util
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from evvpr.errors import EventFormatError, EventOrderError, SensorSizeError
from evvpr.events import SensorSize
from evvpr.io import detect_format, gather, open_source
from evvpr.io.aedat_legacy import Aedat2Reader, Aedat31Reader, open_aedat2, open_aedat31, open_aedat_legacy
from evvpr.io.h5 import H5Reader, write

# =================================================================== encoders
JAER_CHIPS = {
    "dvs128": "ch.unizh.ini.jaer.chip.retina.DVS128",
    "davis240": "eu.seebetter.ini.chips.davis.DAVIS240C",
    "davis346": "eu.seebetter.ini.chips.davis.Davis346B",
}


def aedat2_file(path: Path, address: np.ndarray, t: np.ndarray, chip: str | None = "davis346") -> Path:
    """jAER-style AEDAT 2.0: header lines, then big-endian (uint32 address, uint32 time)."""
    lines = [
        "#!AER-DAT2.0",
        "# This is a raw AE data file - do not edit",
        "# Data format is int32 address, int32 timestamp (8 bytes total), repeated for each event",
        "# Timestamps tick is 1 us",
        "# created Thu Dec 03 14:47:00 CET 2015",
    ]
    if chip is not None:
        lines += ["# HardwareInterface: DAVIS FX3 0002-INI", f"# AEChip: {JAER_CHIPS[chip]}"]
    lines.append("#End Of ASCII Header")
    records = np.empty(len(address), [("a", ">u4"), ("t", ">u4")])
    records["a"] = np.asarray(address, np.uint64).astype(np.uint32)
    records["t"] = (np.asarray(t, np.int64) & 0xFFFFFFFF).astype(np.uint32)
    path.write_bytes(("\r\n".join(lines) + "\r\n").encode() + records.tobytes())
    return path


def dvs128_address(x, y, on):
    """jAER DVS128: raw x at bits 7-1 (mirrored), raw y at bits 14-8 (origin bottom-left), bit 0 = 0 for ON."""
    x, y, on = (np.asarray(v, np.uint32) for v in (x, y, on))
    return ((127 - y) << 8) | ((127 - x) << 1) | (1 - on)


def davis_address(x, y, on, size):
    """jAER DAVIS DVS word: raw y bits 30-22, raw x bits 21-12 (both mirrored), polarity bit 11."""
    h, w = size
    x, y, on = (np.asarray(v, np.uint32) for v in (x, y, on))
    return ((h - 1 - y) << 22) | ((w - 1 - x) << 12) | (on << 11)


def davis_aps(raw_x, raw_y, read, adc):
    """jAER DAVIS APS sample: bit 31, y bits 30-22, x 21-12, read type 11-10, ADC 9-0."""
    return (np.uint32(1 << 31) | (np.uint32(raw_y) << 22) | (np.uint32(raw_x) << 12)
            | (np.uint32(read) << 10) | np.uint32(adc))


def davis_imu(values):
    """Seven jAER IMU words: 0x80000C00 | code << 28 | int16 value << 12."""
    return [0x80000C00 | (code << 28) | ((int(v) & 0xFFFF) << 12) for code, v in enumerate(values)]


HEADER31 = (
    b"#!AER-DAT3.1\r\n#Format: RAW\r\n#Source 1: DVS128\r\n"
    b"#Start-Time: 2017-03-30 13:25:45 (TZ+0200)\r\n#!END-HEADER\r\n"
)


def packet(event_type: int, body: bytes, n: int, size: int, *, ts_offset: int = 4, overflow: int = 0,
           source: int = 1, capacity: int | None = None, number: int | None = None, valid: int | None = None) -> bytes:
    """libcaer packet: 28-byte little-endian header (8 fields), then capacity * size bytes."""
    capacity = n if capacity is None else capacity
    number = n if number is None else number
    valid = number if valid is None else valid
    head = struct.pack("<hhiiiiii", event_type, source, size, ts_offset, overflow, capacity, number, valid)
    return head + body


def polarity_body(x, y, on, ts31, valid=None) -> bytes:
    """libcaer polarity event: data (valid bit 0, polarity 1, y 16-2, x 31-17), int32 timestamp."""
    x, y, on = (np.asarray(v, np.uint32) for v in (x, y, on))
    v = np.ones(len(x), np.uint32) if valid is None else np.asarray(valid, np.uint32)
    words = np.empty((len(x), 2), "<u4")
    words[:, 0] = (x << 17) | (y << 2) | (on << 1) | v
    words[:, 1] = np.asarray(ts31, np.uint32)
    return words.tobytes()


def polarity_packets(x, y, on, t, *, per_packet: int = 1000, source: int = 1) -> bytes:
    """Polarity packets of at most ``per_packet`` events, a new packet at each overflow change."""
    t = np.asarray(t, np.int64)
    out, start = [], 0
    while start < len(t):
        stop = min(start + per_packet, len(t))
        overflow = int(t[start] >> 31)
        stop = start + int(np.count_nonzero((t[start:stop] >> 31) == overflow))
        body = polarity_body(x[start:stop], y[start:stop], on[start:stop], t[start:stop] & 0x7FFFFFFF)
        out.append(packet(1, body, stop - start, 8, overflow=overflow, source=source))
        start = stop
    return b"".join(out)


def frame_body(image16: np.ndarray, soe: int, eoe: int, position=(0, 0)) -> bytes:
    """libcaer frame event: info (valid, 1 channel), 4 timestamps, lengthX/Y, positionX/Y, uint16 pixels."""
    ly, lx = image16.shape
    info = 1 | (1 << 1)
    head = struct.pack("<Iiiiiiiii", info, soe - 10, eoe + 10, soe, eoe, lx, ly, position[0], position[1])
    return head + image16.astype("<u2").tobytes()


def imu6_body(t, accel_g, gyro_dps, temp_c=25.0) -> bytes:
    rows = [struct.pack("<Ii7f", 1, int(ti), *a, *g, temp_c) for ti, a, g in zip(t, accel_g, gyro_dps, strict=True)]
    return b"".join(rows)


def special_body(t, kinds, valid=None) -> bytes:
    v = [1] * len(t) if valid is None else valid
    return b"".join(struct.pack("<Ii", vi | (k << 1), ti) for ti, k, vi in zip(t, kinds, v, strict=True))


def random_xyp(rng, n, size):
    h, w = size
    return rng.integers(0, w, n), rng.integers(0, h, n), rng.integers(0, 2, n)


@functools.cache
def _tonic_io():
    spec = importlib.util.find_spec("tonic")
    if spec is None or spec.origin is None:
        pytest.skip("tonic is not installed")
    file_spec = importlib.util.spec_from_file_location("tonic_io_standalone", Path(spec.origin).parent / "io.py")
    module = importlib.util.module_from_spec(file_spec)
    file_spec.loader.exec_module(module)
    return module


def tonic_io(monkeypatch=None):
    """tonic's own ``io.py``, loaded from its file: it needs only numpy, and leaving out
    tonic's package import (which imports torch) keeps these tests fast. With
    ``monkeypatch``, its header reader returns the two values its DVS128/IBM readers unpack."""
    module = _tonic_io()
    if monkeypatch is not None:
        original = module.read_aedat_header_from_file
        monkeypatch.setattr(module, "read_aedat_header_from_file", lambda name: original(name)[:2])
    return module



# ================================================================== AEDAT 2.0
def test_dvs128_decodes_exact_events_and_sync_triggers(tmp_path):
    rng = np.random.default_rng(1)
    n = 5000
    x, y, on = random_xyp(rng, n, (128, 128))
    t = np.sort(rng.integers(0, 2_000_000, n))
    address = dvs128_address(x, y, on)
    address[[10, 20]] = 0x8000  # external input (sync) events, jAER's SYNC_EVENT_BITMASK
    path = aedat2_file(tmp_path / "dvs128.aedat", address, t, chip="dvs128")

    assert detect_format(path).name == "aedat2"
    rec = gather(open_source(path))
    keep = np.ones(n, bool)
    keep[[10, 20]] = False
    assert rec.size == SensorSize(128, 128) and rec.sensor == "DVS128"
    np.testing.assert_array_equal(rec.events.t_us, t[keep])
    np.testing.assert_array_equal(rec.events.x, x[keep])
    np.testing.assert_array_equal(rec.events.y, y[keep])
    np.testing.assert_array_equal(rec.events.p, np.where(on[keep] == 1, 1, -1))
    np.testing.assert_array_equal(rec.triggers.t_us, t[[10, 20]])


def test_dvs128_agrees_with_tonic(tmp_path, monkeypatch):
    rng = np.random.default_rng(2)
    n = 3000
    x, y, on = random_xyp(rng, n, (128, 128))
    t = np.sort(rng.integers(0, 10**6, n))
    path = aedat2_file(tmp_path / "dvs128.aedat", dvs128_address(x, y, on), t, chip="dvs128")
    shape, ref = tonic_io(monkeypatch).read_dvs_128(str(path))
    ev = gather(open_aedat2(path)).events
    assert len(ref) == len(ev) == n
    np.testing.assert_array_equal(ref["t"], ev.t_us)
    # tonic keeps the raw fields: its x is jAER's y (origin bottom-left), its y the
    # raw (mirrored) x, its p the raw bit (0 = ON in jAER's DVS128 extractor).
    np.testing.assert_array_equal(ref["x"], 127 - ev.y.astype(int))
    np.testing.assert_array_equal(ref["y"], 127 - ev.x.astype(int))
    np.testing.assert_array_equal(ref["p"], ev.p < 0)


def test_davis346_agrees_with_tonic_read_davis_346(tmp_path):
    rng = np.random.default_rng(3)
    n = 20_000
    x, y, on = random_xyp(rng, n, (260, 346))
    t = np.sort(rng.integers(0, 5_000_000, n))
    x[0], y[0], on[0] = 0, 0, 1  # the first byte is not '#', which tonic would read as a header line
    address = davis_address(x, y, on, (260, 346))
    path = aedat2_file(tmp_path / "davis346.aedat", address, t, chip="davis346")
    _, _, ref = tonic_io().read_davis_346(str(path))
    ev = gather(open_source(path)).events
    assert ev.size == SensorSize(260, 346) and len(ref) == len(ev) == n
    np.testing.assert_array_equal(ref["x"], ev.x)  # same convention: both flip x and y of jAER raw addresses
    np.testing.assert_array_equal(ref["y"], ev.y)
    np.testing.assert_array_equal(ref["p"], ev.p > 0)
    np.testing.assert_array_equal(ref["t"], ev.t_us)
    np.testing.assert_array_equal(ev.x, np.asarray(x, np.uint16))
    np.testing.assert_array_equal(ev.y, np.asarray(y, np.uint16))


def davis240_mixed(rng, n_dvs=3000):
    """DVS events, one APS frame (reset then signal reads), two IMU samples, one trigger."""
    h, w = 180, 240
    x, y, on = random_xyp(rng, n_dvs, (h, w))
    t_dvs = np.sort(rng.integers(0, 200_000, n_dvs))
    words = [davis_address(x, y, on, (h, w))]
    times = [t_dvs]
    # APS readout: raw x from W-1 down to 0, raw y from H-1 down to 0 (jAER's first
    # frame address is (W-1, H-1), the last (0, 0)); resets at 100 ms, signals at 120 ms.
    raw_x, raw_y = np.meshgrid(np.arange(w - 1, -1, -1), np.arange(h - 1, -1, -1), indexing="ij")
    raw_x, raw_y = raw_x.ravel(), raw_y.ravel()
    reset = rng.integers(600, 1024, raw_x.size)
    signal = reset - rng.integers(0, 600, raw_x.size)
    words += [davis_aps(raw_x, raw_y, 0, reset), davis_aps(raw_x, raw_y, 1, signal)]
    times += [np.full(raw_x.size, 100_000), np.full(raw_x.size, 120_000)]
    imu_values = [[8192, -4096, 0, 340, 655, -131, 65], [-8192, 16384, 4096, 0, -655, 0, 13100]]
    for k, values in enumerate(imu_values):
        words.append(np.array(davis_imu(values), np.uint32))
        times.append(np.full(7, 150_000 + k))
    words.append(np.array([0x400], np.uint32))  # external input event (bit 10, DVS word)
    times.append(np.array([160_000]))
    address, t = np.concatenate(words), np.concatenate(times)
    order = np.argsort(t, kind="stable")
    image = np.zeros((h, w), np.int64)
    image[h - 1 - raw_y, raw_x] = (reset - signal) >> 2  # jAER raw y = 0 is the bottom row
    return address[order], t[order], (x, y, on, t_dvs), image, np.array(imu_values)


def test_davis240_aps_frame_imu_and_trigger(tmp_path):
    address, t, (x, y, on, t_dvs), image, imu_values = davis240_mixed(np.random.default_rng(4))
    path = aedat2_file(tmp_path / "davis240.aedat", address, t, chip="davis240")
    reader = Aedat2Reader(path)
    assert reader.camera.name == "DAVIS240" and reader.size == SensorSize(180, 240)
    rec = gather(reader.source())
    order = np.argsort(t_dvs, kind="stable")
    np.testing.assert_array_equal(rec.events.t_us, t_dvs[order])
    np.testing.assert_array_equal(rec.events.x, x[order])
    np.testing.assert_array_equal(rec.events.y, y[order])
    assert rec.frames.data.shape == (1, 180, 240)
    np.testing.assert_array_equal(rec.frames.data[0], image)
    assert rec.frames.t_us.tolist() == [110_000]  # middle of reset (100 ms) and signal (120 ms) reads
    assert rec.imu.t_us.tolist() == [150_000, 150_001]
    g = 9.80665
    np.testing.assert_allclose(rec.imu.accel_mps2, imu_values[:, :3] / 8192 * g, rtol=1e-6)
    np.testing.assert_allclose(rec.imu.gyro_rads, np.deg2rad(imu_values[:, 4:] / 65.5), rtol=1e-6)
    assert rec.triggers.t_us.tolist() == [160_000]
    assert reader.counts["events"]["aps_samples"] == 2 * 180 * 240


def test_timestamp_wrap_is_unwrapped(tmp_path):
    t = np.array([2**32 - 20, 2**32 - 5, 2**32 + 3, 2**32 + 40, 2**33 - 100, 2**33 + 7])
    on = np.array([1, 0, 1, 1, 0, 1])
    path = aedat2_file(tmp_path / "wrap.aedat", davis_address([1, 2, 3, 4, 5, 6], [0] * 6, on, (260, 346)), t)
    ev = gather(open_aedat2(path, block_events=2)).events
    np.testing.assert_array_equal(ev.t_us, t)


def test_camera_from_argument_or_size_when_header_has_none(tmp_path):
    rng = np.random.default_rng(5)
    x, y, on = random_xyp(rng, 100, (128, 128))
    t = np.arange(100)
    path = aedat2_file(tmp_path / "nochip.aedat", dvs128_address(x, y, on), t, chip=None)
    with pytest.raises(SensorSizeError, match="camera") as info:
        open_aedat2(path)
    assert info.value.path == str(path)
    by_camera = gather(open_aedat_legacy(path, camera="dvs128")).events
    by_size = gather(open_source(path, size=SensorSize(128, 128))).events
    np.testing.assert_array_equal(by_camera.x, x)
    np.testing.assert_array_equal(by_size.y, y)
    with pytest.raises(SensorSizeError, match="unknown camera"):
        open_aedat2(path, camera="atis")


def test_wrong_camera_gives_coordinates_outside_the_sensor(tmp_path):
    path = aedat2_file(tmp_path / "big.aedat", davis_address([300], [10], [1], (260, 346)), [5], chip="davis240")
    with pytest.raises(SensorSizeError, match="outside the sensor 180x240") as info:
        gather(open_aedat2(path))
    assert info.value.offset == Aedat2Reader(path).header.data_offset


# ================================================================== AEDAT 3.1
def aedat31_file(path: Path, packets: bytes, header: bytes = HEADER31) -> Path:
    path.write_bytes(header + packets)
    return path


def overflowing_stream(rng, n=12_000, size=(128, 128)):
    x, y, on = random_xyp(rng, n, size)
    t = np.sort(rng.integers(2**31 - 3_000_000, 2**31 + 3_000_000, n))  # crosses one overflow
    return x, y, on, t


def test_aedat31_polarity_with_overflow_is_exact(tmp_path):
    x, y, on, t = overflowing_stream(np.random.default_rng(6))
    path = aedat31_file(tmp_path / "dvs.aedat", polarity_packets(x, y, on, t, per_packet=777))
    assert detect_format(path).name == "aedat31"
    rec = gather(open_source(path))
    assert rec.size == SensorSize(128, 128) and rec.sensor == "DVS128"
    assert (rec.events.t_us >= 2**31).any() and (rec.events.t_us < 2**31).any()
    np.testing.assert_array_equal(rec.events.t_us, t)
    np.testing.assert_array_equal(rec.events.x, x)
    np.testing.assert_array_equal(rec.events.y, y)
    np.testing.assert_array_equal(rec.events.p, 2 * on - 1)


def test_aedat31_agrees_with_tonic(tmp_path, monkeypatch):
    x, y, on, t = overflowing_stream(np.random.default_rng(7))
    path = aedat31_file(tmp_path / "dvs.aedat", polarity_packets(x, y, on, t, per_packet=1000))
    shape, ref = tonic_io(monkeypatch).read_dvs_ibm(str(path))
    ev = gather(open_aedat31(path)).events
    assert len(ref) == len(ev)
    np.testing.assert_array_equal(ref["x"], ev.x)
    np.testing.assert_array_equal(ref["y"], ev.y)
    np.testing.assert_array_equal(ref["p"], ev.p > 0)
    # tonic reads the 31-bit packet timestamps and ignores eventTSOverflow.
    np.testing.assert_array_equal(ref["t"], ev.t_us & 0x7FFFFFFF)
    assert (ev.t_us - ref["t"] == 2**31).sum() > 0


def test_aedat31_frames_imu_triggers_invalid_and_skipped_types(tmp_path):
    rng = np.random.default_rng(8)
    h, w = 128, 128
    x, y, on = random_xyp(rng, 50, (h, w))
    t = np.arange(1000, 1050)
    valid = np.ones(50, int)
    valid[[3, 7]] = 0
    image16 = rng.integers(0, 65536, (h, w))
    roi16 = rng.integers(0, 65536, (20, 30))
    packets = b"".join([
        packet(0, special_body([900, 905, 910], [1, 2, 12]), 3, 8),  # reset (not a trigger), 2 triggers
        packet(1, polarity_body(x, y, on, t, valid), 50, 8),
        packet(5, b"\x00" * 16 * 4, 4, 16),  # sample events: skipped, counted
        packet(2, frame_body(image16, 2000, 3000) + frame_body(roi16, 4000, 4100, (5, 9))
               + b"\x00" * (2 * (h * w - 600)), 2, 36 + 2 * h * w, ts_offset=12),
        packet(3, imu6_body([5000, 5001], [[0, 0, 1], [0.5, -1, 0]], [[90, 0, 0], [0, -180, 45]]), 2, 36, ts_offset=4),
        packet(1, polarity_body([1], [2], [1], [6000]), 1, 8, source=2),  # second source: skipped
    ])
    path = aedat31_file(tmp_path / "mixed.aedat", packets)
    reader = Aedat31Reader(path)
    rec = gather(reader.source())
    keep = valid == 1
    np.testing.assert_array_equal(rec.events.t_us, t[keep])
    np.testing.assert_array_equal(rec.events.x, x[keep])
    assert reader.counts["invalid"] == 2
    assert reader.counts["skipped"] == {"sample": 4, "polarity of source 2": 1}
    assert rec.triggers.t_us.tolist() == [905, 910] and rec.triggers.source.tolist() == [2, 12]
    assert rec.frames.t_us.tolist() == [2500, 4050]
    np.testing.assert_array_equal(rec.frames.data[0], image16 >> 8)
    roi = np.zeros((h, w), np.int64)
    roi[9:29, 5:35] = roi16 >> 8
    np.testing.assert_array_equal(rec.frames.data[1], roi)
    assert rec.imu.t_us.tolist() == [5000, 5001]
    np.testing.assert_allclose(rec.imu.accel_mps2, np.array([[0, 0, 1], [0.5, -1, 0]]) * 9.80665, rtol=1e-6)
    np.testing.assert_allclose(rec.imu.gyro_rads, np.deg2rad([[90, 0, 0], [0, -180, 45]]), rtol=1e-6)


def test_size_from_argument_when_source_is_unknown(tmp_path):
    header = HEADER31.replace(b"DVS128", b"DAVISFX3")
    one = polarity_packets(np.array([300]), np.array([200]), np.array([1]), np.array([7]))
    path = aedat31_file(tmp_path / "davis.aedat", one, header)
    with pytest.raises(SensorSizeError, match="DAVISFX3"):
        open_aedat31(path)
    ev = gather(open_source(path, size=SensorSize(260, 346))).events
    assert ev.x.tolist() == [300] and ev.y.tolist() == [200]


# ================================================================= streaming
@pytest.mark.parametrize("kind", ["aedat2", "aedat31"])
def test_tiny_blocks_equal_one_block(tmp_path, kind):
    rng = np.random.default_rng(9)
    if kind == "aedat2":
        address, t, *_ = davis240_mixed(rng, n_dvs=500)
        path = aedat2_file(tmp_path / "a.aedat", address, t, chip="davis240")
        tiny, whole = Aedat2Reader(path, block_events=257), Aedat2Reader(path, block_events=1 << 30)
    else:
        x, y, on, t = overflowing_stream(rng, n=3000)
        path = aedat31_file(tmp_path / "b.aedat", polarity_packets(x, y, on, t, per_packet=100))
        tiny, whole = Aedat31Reader(path, block_bytes=13), Aedat31Reader(path, block_bytes=1 << 30)
    n_chunks = sum(1 for _ in tiny.chunks())
    assert n_chunks > 10
    a, b = gather(tiny.source()), gather(whole.source())
    for name in ("t_us", "x", "y", "p"):
        np.testing.assert_array_equal(getattr(a.events, name), getattr(b.events, name))
    for stream in ("frames", "imu", "triggers"):
        sa, sb = getattr(a, stream), getattr(b, stream)
        assert (sa is None) == (sb is None)
        if sa is not None:
            np.testing.assert_array_equal(sa.t_us, sb.t_us)
    if kind == "aedat2":
        np.testing.assert_array_equal(a.frames.data, b.frames.data)
        np.testing.assert_array_equal(a.imu.accel_mps2, b.imu.accel_mps2)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(n=st.integers(0, 400), per_packet=st.integers(1, 120), block=st.integers(1, 5000), seed=st.integers(0, 99))
def test_any_packet_split_and_block_size_decode_the_same_events(tmp_path, n, per_packet, block, seed):
    rng = np.random.default_rng(seed)
    x, y, on, t = overflowing_stream(rng, n=n)
    path = aedat31_file(tmp_path / "h.aedat", polarity_packets(x, y, on, t, per_packet=per_packet))
    ev = gather(Aedat31Reader(path, block_bytes=block).source()).events
    np.testing.assert_array_equal(ev.t_us, t)
    np.testing.assert_array_equal(ev.x, x)
    np.testing.assert_array_equal(ev.p, 2 * on - 1)


@pytest.mark.parametrize("block_events", [1, 2, 3, 5, 1000])
def test_imu_samples_split_across_blocks(tmp_path, block_events):
    samples = [[100, -200, 300, 17, 6550, -655, 1], [1, 2, 3, 4, 5, 6, 7], [-1, -2, -3, 0, -32768, 32767, 0]]
    words, times = [], []
    for k, values in enumerate(samples):
        words += [int(davis_address(k, k, 1, (260, 346)))] + davis_imu(values)
        times += [10 * k] + [10 * k + 1] * 7
    words += davis_imu([9, 9, 9, 9, 9, 9, 9])[:3]  # an IMU sample cut off by the end of the file
    times += [99] * 3
    path = aedat2_file(tmp_path / "imu.aedat", np.array(words), np.array(times))
    reader = Aedat2Reader(path, block_events=block_events)
    rec = gather(reader.source())
    values = np.array(samples, float)
    assert rec.imu.t_us.tolist() == [1, 11, 21] and len(rec.events) == 3
    np.testing.assert_allclose(rec.imu.accel_mps2, values[:, :3] / 8192 * 9.80665, rtol=1e-6)
    np.testing.assert_allclose(rec.imu.gyro_rads, np.deg2rad(values[:, 4:] / 65.5), rtol=1e-6)
    assert reader.counts["skipped"] == {"imu_words": 3}


# ================================================================= bad input
def test_wrong_magic_and_other_versions(tmp_path):
    bad = tmp_path / "bad.aedat"
    bad.write_bytes(b"#!AER-DAT-oops\r\n" + b"\x00" * 16)
    with pytest.raises(EventFormatError, match="version line") as info:
        open_aedat_legacy(bad)
    assert info.value.path == str(bad) and info.value.offset == 0
    v4 = tmp_path / "v4.aedat4"
    v4.write_bytes(b"#!AER-DAT4.0\r\n" + b"\x00" * 16)
    with pytest.raises(EventFormatError, match="version 4.0"):
        open_aedat_legacy(v4)
    v2 = aedat2_file(tmp_path / "v2.aedat", [0], [0])
    with pytest.raises(EventFormatError, match="expected AEDAT 3.1, found version 2.0"):
        open_aedat31(v2)


def test_empty_file(tmp_path):
    empty = tmp_path / "empty.aedat"
    empty.write_bytes(b"")
    with pytest.raises(EventFormatError, match="empty") as info:
        open_aedat_legacy(empty)
    assert info.value.path == str(empty)
    with pytest.raises(EventFormatError, match="empty"):
        open_source(empty)


def test_header_only_files_have_no_events(tmp_path):
    assert len(gather(open_aedat31(aedat31_file(tmp_path / "h.aedat", b""))).events) == 0
    assert len(gather(open_aedat2(aedat2_file(tmp_path / "h2.aedat", [], []))).events) == 0


def test_header_without_end(tmp_path):
    path = tmp_path / "noend.aedat"
    path.write_bytes(b"#!AER-DAT3.1\r\n#Format: RAW\r\n#Source 1: DVS128\r\n")
    with pytest.raises(EventFormatError, match="END-HEADER"):
        open_aedat31(path)


def test_truncated_aedat31_packet_names_its_offset(tmp_path):
    x, y, on = random_xyp(np.random.default_rng(10), 300, (128, 128))
    data = polarity_packets(x, y, on, np.arange(300), per_packet=100)
    packet_bytes = 28 + 8 * 100
    assert len(data) == 3 * packet_bytes
    path = aedat31_file(tmp_path / "cut.aedat", data[: 2 * packet_bytes + 28 + 8 * 40 + 3])
    with pytest.raises(EventFormatError, match="truncated packet.*828 bytes.*the file has 351") as info:
        gather(open_aedat31(path, block_bytes=500))
    assert info.value.path == str(path)
    assert info.value.offset == len(HEADER31) + 2 * packet_bytes
    lenient = Aedat31Reader(path, strict=False)
    assert len(gather(lenient.source()).events) == 200 and lenient.counts["truncated_bytes"] == 351
    huge = aedat31_file(tmp_path / "huge.aedat", data[:packet_bytes] + packet(1, data[28:828], 300_000_000, 8))
    with pytest.raises(EventFormatError, match="announces 2400000028 bytes") as info:  # found without reading them
        gather(open_aedat31(huge))
    assert info.value.offset == len(HEADER31) + packet_bytes
    short = aedat31_file(tmp_path / "short.aedat", data[:packet_bytes + 10])
    with pytest.raises(EventFormatError, match="10 bytes into a packet header") as info:
        gather(open_aedat31(short))
    assert info.value.offset == len(HEADER31) + packet_bytes


def test_truncated_aedat2_record(tmp_path):
    path = aedat2_file(tmp_path / "cut.aedat", davis_address([1, 2], [3, 4], [1, 0], (260, 346)), [1, 2])
    path.write_bytes(path.read_bytes()[:-3])
    with pytest.raises(EventFormatError, match="truncated record") as info:
        open_aedat2(path)
    header = Aedat2Reader(path, strict=False).header
    assert info.value.offset == header.data_offset + 8
    assert len(gather(open_aedat2(path, strict=False)).events) == 1


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"number": 12, "capacity": 10}, "eventNumber 12 exceeds eventCapacity 10"),
        ({"size": 12}, "polarity event has 8 bytes, eventSize says 12"),
        ({"valid": 11}, "eventValid 11 exceeds eventNumber 10"),
        ({"ts_offset": 9}, "eventTSOffset 9"),
        ({"size": 0}, "eventSize 0"),
    ],
)
def test_corrupted_packet_header(tmp_path, fields, message):
    x, y, on, t = overflowing_stream(np.random.default_rng(11), n=20)
    good = polarity_packets(x, y, on, t, per_packet=10)[: 28 + 80]
    body = polarity_body(x[10:], y[10:], on[10:], t[10:] & 0x7FFFFFFF)
    kw = {"capacity": fields.get("capacity"), "number": fields.get("number"), "valid": fields.get("valid"),
          "ts_offset": fields.get("ts_offset", 4)}
    bad = packet(1, body, 10, fields.get("size", 8), overflow=int(t[10] >> 31), **kw)
    path = aedat31_file(tmp_path / "corrupt.aedat", good + bad)
    with pytest.raises(EventFormatError, match=message) as info:
        gather(open_aedat31(path))
    assert info.value.offset == len(HEADER31) + 28 + 80 and "corrupted packet header" in str(info.value)


def test_unsorted_timestamps_raise_event_order_error(tmp_path):
    t = np.array([10, 20, 30, 25, 40])
    path31 = aedat31_file(tmp_path / "u.aedat", polarity_packets(np.arange(5), np.arange(5), np.ones(5, int), t,
                                                                 per_packet=2))
    with pytest.raises(EventOrderError) as info:
        gather(open_aedat31(path31, block_bytes=40))
    assert info.value.index == 3 and info.value.path == str(path31)
    path2 = aedat2_file(tmp_path / "u2.aedat", davis_address(np.arange(5), np.arange(5), np.ones(5), (260, 346)), t)
    with pytest.raises(EventOrderError) as info:
        gather(open_aedat2(path2, block_events=2))
    assert info.value.index == 3


# ================================================================= round trip
def test_round_trip_through_native_h5(tmp_path):
    address, t, *_ = davis240_mixed(np.random.default_rng(12), n_dvs=2000)
    src = aedat2_file(tmp_path / "d.aedat", address, t, chip="davis240")
    expected = gather(open_aedat2(src))
    out = write(tmp_path / "d.h5", open_aedat2(src, block_events=4096))
    with H5Reader(out) as reader:
        back = reader.recording()
        assert reader.info().attrs["sensor"] == "DAVIS240"
    assert back.size == SensorSize(180, 240)
    for name in ("t_us", "x", "y", "p"):
        np.testing.assert_array_equal(getattr(back.events, name), getattr(expected.events, name))
    np.testing.assert_array_equal(back.frames.data, expected.frames.data)
    np.testing.assert_array_equal(back.imu.gyro_rads, expected.imu.gyro_rads)
    np.testing.assert_array_equal(back.triggers.t_us, expected.triggers.t_us)

    x, y, on, t31 = overflowing_stream(np.random.default_rng(13), n=5000)
    src31 = aedat31_file(tmp_path / "e.aedat", polarity_packets(x, y, on, t31))
    with H5Reader(write(tmp_path / "e.h5", open_source(src31))) as reader:
        ev = reader.read()
    np.testing.assert_array_equal(ev.t_us, t31)
    np.testing.assert_array_equal(ev.y, y)
