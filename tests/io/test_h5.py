"""The native HDF5 store (evvpr/io/h5.py): round trips, the ms_to_idx index, window
look-ups against Events.window, streaming, bounded memory, atomic writes, bad input."""

from __future__ import annotations

import os
import tracemalloc

import h5py
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from evvpr.errors import DestinationExistsError, EventFormatError, EventOrderError, SensorSizeError
from evvpr.events import Events, SensorSize, concatenate
from evvpr.io.formats import open_source
from evvpr.io.h5 import LAYOUT_VERSION, H5Options, H5Reader, H5Writer, write
from evvpr.io.source import Chunk, Frames, Gps, Imu, Recording, Triggers, gather
from tests.conftest import make_events

SIZE = SensorSize(260, 346)


def bursty_events(n=30_000, seed=0, t0_us=1_600_000_000_000_000):
    """Events with ties, bursts within one millisecond and gaps of many milliseconds."""
    rng = np.random.default_rng(seed)
    steps = rng.choice([0, 0, 1, 3, 40, 999, 1000, 1001, 7_500], size=n, p=[.3, .1, .2, .15, .1, .05, .04, .03, .03])
    t = t0_us + np.cumsum(steps)
    return Events.from_arrays(t, rng.integers(0, SIZE.width, n), rng.integers(0, SIZE.height, n),
                              rng.integers(0, 2, n), SIZE)


def side_streams(ev, rng):
    t0, t1 = int(ev.t_us[0]), int(ev.t_us[-1])
    frames = Frames(np.linspace(t0, t1, 5).astype(np.int64), rng.integers(0, 256, (5, *SIZE.shape), dtype=np.uint8))
    imu_t = np.linspace(t0, t1, 50).astype(np.int64)
    imu = Imu(imu_t, rng.normal(0, 9.8, (50, 3)).astype(np.float32), rng.normal(0, 1, (50, 3)).astype(np.float32))
    triggers = Triggers(np.array([t0 + 10, t0 + 20, t1], dtype=np.int64), np.array([1, 2, 1], dtype=np.int8))
    gps_t = np.linspace(t0, t1, 4).astype(np.int64)
    lat = np.array([-27.47, -27.471, -27.472, -27.473])
    gps = Gps(gps_t, lat, np.full(4, 153.02), np.arange(4) * 10.0 + 502_000, np.arange(4) * 5.0 + 6_961_000, "56J")
    return frames, imu, triggers, gps


def assert_events_equal(a, b):
    for name in ("t_us", "x", "y", "p"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.size == b.size


def files_in(folder):
    return sorted(p.name for p in folder.iterdir())


# ---------------------------------------------------------------- round trip
def test_round_trip_events_and_every_side_stream(tmp_path):
    ev = bursty_events()
    frames, imu, triggers, gps = side_streams(ev, np.random.default_rng(1))
    rec = Recording(ev, frames, imu, triggers, gps, sensor="DAVIS346", source_file="drive.aedat4")
    path = write(tmp_path / "rec.h5", rec)
    assert files_in(tmp_path) == ["rec.h5"]
    with H5Reader(path) as reader:
        info = reader.info()
        back = reader.recording()
    assert info.size == SIZE and info.n_events == len(ev)
    assert (info.t_first_us, info.t_last_us) == (ev.t_us[0], ev.t_us[-1])
    assert info.counts == {"frames": 5, "imu": 50, "triggers": 3, "gps": 4}
    assert info.attrs["layout_version"] == LAYOUT_VERSION and info.attrs["sensor"] == "DAVIS346"
    assert back.sensor == "DAVIS346" and back.source_file == "drive.aedat4"
    assert_events_equal(back.events, ev)
    for stream in ("frames", "imu", "triggers", "gps"):
        sent, got = getattr(rec, stream), getattr(back, stream)
        for field in vars(sent):
            a, b = getattr(sent, field), getattr(got, field)
            if isinstance(a, np.ndarray):
                np.testing.assert_array_equal(b, a, err_msg=f"{stream}.{field}")
                assert b.dtype == a.dtype
            else:
                assert a == b
    again = gather(open_source(path))  # through the registry and the streaming Source
    assert_events_equal(again.events, ev)
    np.testing.assert_array_equal(again.frames.data, frames.data)


@pytest.mark.parametrize("compression", ["lzf", "gzip", "blosc", None])
@pytest.mark.parametrize("time_dtype", ["int64", "uint32"])
def test_compression_options_round_trip(tmp_path, compression, time_dtype):
    ev = bursty_events(5000, seed=2)
    options = H5Options(compression=compression, chunk_events=1024, time_dtype=time_dtype, flush_events=4096)
    path = write(tmp_path / "c.h5", Recording(ev), options=options)
    with h5py.File(path, "r") as f:
        assert f["events/t"].dtype == np.dtype(time_dtype)
        assert (f["events/x"].compression if compression in ("lzf", "gzip") else None) == (
            compression if compression in ("lzf", "gzip") else None)
        if compression == "blosc":
            assert "32001" in f["events/x"]._filters
        if compression is None:
            assert not f["events/x"]._filters
    with H5Reader(path) as reader:
        assert_events_equal(reader.read(), ev)


# ------------------------------------------------------------------ ms_to_idx
@pytest.mark.parametrize("t_offset_us", [None, 1_600_000_000_000_000 - 4321])
def test_ms_to_idx_against_searchsorted_for_every_ms(tmp_path, t_offset_us):
    ev = bursty_events(20_000, seed=3)
    options = H5Options(chunk_events=512, flush_events=2048)
    with H5Writer(tmp_path / "m.h5", SIZE, t_offset_us=t_offset_us, options=options) as w:
        for start in range(0, len(ev), 3001):
            w.append(ev[start : start + 3001])
    with h5py.File(tmp_path / "m.h5", "r") as f:
        ms_to_idx = f["ms_to_idx"][()]
        t_offset = int(f["t_offset"][()])
        t_rel = f["events/t"][()]
    assert t_offset == (ev.t_us[0] if t_offset_us is None else t_offset_us)
    np.testing.assert_array_equal(t_rel.astype(np.int64) + t_offset, ev.t_us)
    last_ms = int(t_rel[-1]) // 1000
    assert len(ms_to_idx) == last_ms + 2  # every ms up to the last event's, then one past it
    expected = np.searchsorted(t_rel, np.arange(len(ms_to_idx), dtype=np.int64) * 1000, side="left")
    np.testing.assert_array_equal(ms_to_idx, expected)
    assert ms_to_idx[-1] == len(ev)


# ---------------------------------------------------------- window look-ups
@pytest.fixture(scope="module")
def window_file(tmp_path_factory):
    ev = bursty_events(20_000, seed=4)
    path = tmp_path_factory.mktemp("windows") / "w.h5"
    write(path, Recording(ev), options=H5Options(chunk_events=256, flush_events=1024, time_dtype="uint32"))
    return path, ev


def _window_strategy():
    span = st.integers(-20_000, 40_000_000)  # microseconds from the first event, beyond both ends
    on_ms = st.integers(-20, 40_000).map(lambda m: m * 1000)
    start = st.one_of(span, on_ms)
    length = st.one_of(st.just(0), st.integers(0, 3000), st.integers(0, 40_000_000), st.sampled_from([1, 999, 1000]))
    return st.tuples(start, length)


@settings(max_examples=300, deadline=None)
@given(window=_window_strategy())
def test_find_window_equals_events_window(window_file, window):
    path, ev = window_file
    start, length = window
    t0 = int(ev.t_us[0]) + start
    t1 = t0 + length
    expected = np.searchsorted(ev.t_us, [t0, t1], side="left")
    with H5Reader(path) as reader:
        assert reader.find_window(t0, t1) == tuple(int(i) for i in expected)
        assert_events_equal(reader.window(t0, t1), ev.window(t0, t1))


def test_windows_at_edges(window_file):
    path, ev = window_file
    first, last = int(ev.t_us[0]), int(ev.t_us[-1])
    with H5Reader(path) as reader:
        assert reader.find_window(first - 10**9, first) == (0, 0)  # before the recording
        assert reader.find_window(last + 1, last + 10**9) == (len(ev), len(ev))  # after it
        assert reader.find_window(first, last + 1) == (0, len(ev))  # all of it
        assert reader.find_window(last, last) == (len(ev) - np.sum(ev.t_us == last),) * 2  # empty, at the end
        with pytest.raises(ValueError, match="before its start"):
            reader.find_window(first + 10, first)


def test_window_without_ms_to_idx_bisects(tmp_path):
    ev = bursty_events(5000, seed=5)
    path = write(tmp_path / "noindex.h5", Recording(ev), options=H5Options(chunk_events=128, flush_events=512))
    with h5py.File(path, "a") as f:
        del f["ms_to_idx"]
    rng = np.random.default_rng(6)
    with H5Reader(path) as reader:
        for t0 in rng.integers(ev.t_us[0] - 1000, ev.t_us[-1] + 1000, 200):
            t1 = int(t0) + int(rng.integers(0, 50_000))
            assert reader.find_window(int(t0), t1) == tuple(int(i) for i in np.searchsorted(ev.t_us, [t0, t1]))


# --------------------------------------------------------------- iteration
def test_iter_events_covers_every_event_once(window_file):
    path, ev = window_file
    with H5Reader(path) as reader:
        pieces = list(reader.iter_events(n_events=777))
        assert [len(p) for p in pieces[:-1]] == [777] * (len(pieces) - 1)
        assert_events_equal(concatenate(pieces), ev)
        duration = 2500
        windows = list(reader.iter_events(duration_us=duration))
    assert_events_equal(concatenate(windows), ev)
    t0 = int(ev.t_us[0])
    for k, piece in enumerate(windows):
        if len(piece):
            assert piece.t_us[0] >= t0 + k * duration and piece.t_us[-1] < t0 + (k + 1) * duration
    assert len(windows) == (int(ev.t_us[-1]) - t0) // duration + 1
    with H5Reader(path) as reader, pytest.raises(ValueError, match="exactly one"):
        next(reader.iter_events())


# ---------------------------------------------------------------- streaming
def test_many_small_appends_equal_one_big_append(tmp_path):
    ev = bursty_events(40_000, seed=7)
    options = H5Options(chunk_events=1000, flush_events=5000)
    write(tmp_path / "big.h5", Recording(ev), options=options)
    rng = np.random.default_rng(8)
    cuts = np.sort(rng.choice(np.arange(1, len(ev)), 300, replace=False))
    with H5Writer(tmp_path / "small.h5", SIZE, options=options) as w:
        for part in np.split(np.arange(len(ev)), cuts):
            w.append(ev[int(part[0]) : int(part[-1]) + 1])
            w.append(Events.empty(SIZE))
    with h5py.File(tmp_path / "big.h5", "r") as a, h5py.File(tmp_path / "small.h5", "r") as b:
        for name in ("events/t", "events/x", "events/y", "events/p", "ms_to_idx", "t_offset"):
            np.testing.assert_array_equal(a[name][()], b[name][()], err_msg=name)


def test_writer_memory_stays_bounded(tmp_path):
    n_total, piece = 20_000_000, 400_000
    rng = np.random.default_rng(9)
    path = tmp_path / "stream.h5"
    tracemalloc.start()
    try:
        with H5Writer(path, SIZE) as w:
            t_last = 0
            for _ in range(n_total // piece):
                t = t_last + np.cumsum(rng.integers(0, 3, piece))
                x = rng.integers(0, SIZE.width, piece, dtype=np.uint16)
                y = rng.integers(0, SIZE.height, piece, dtype=np.uint16)
                p = (rng.integers(0, 2, piece, dtype=np.int8) * 2 - 1).astype(np.int8)
                w.append(Events(t, x, y, p, SIZE))
                t_last = int(t[-1])
                del t, x, y, p
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    data_bytes = n_total * (8 + 2 + 2 + 1)
    assert peak < data_bytes / 4, f"peak {peak / 2**20:.0f} MiB for {data_bytes / 2**20:.0f} MiB of events"
    with H5Reader(path) as reader:
        assert reader.n_events == n_total
        assert reader.info().t_last_us == t_last


# --------------------------------------------------------------- atomicity
def test_exception_inside_writer_leaves_nothing(tmp_path):
    ev = bursty_events(3000, seed=10)
    with pytest.raises(RuntimeError, match="interrupted"):
        with H5Writer(tmp_path / "out.h5", SIZE, options=H5Options(chunk_events=100, flush_events=500)) as w:
            w.append(ev)  # flushed to the temporary file
            raise RuntimeError("interrupted")
    assert files_in(tmp_path) == []


def test_existing_destination_refused_and_untouched_by_failed_overwrite(tmp_path):
    ev = bursty_events(3000, seed=11)
    path = write(tmp_path / "out.h5", Recording(ev))
    original = path.read_bytes()
    with pytest.raises(DestinationExistsError) as info:
        H5Writer(path, SIZE)
    assert info.value.path == str(path)
    with pytest.raises(DestinationExistsError):
        write(path, Recording(ev))
    with pytest.raises(RuntimeError):
        with H5Writer(path, SIZE, overwrite=True) as w:
            w.append(ev[:100])
            raise RuntimeError("interrupted")
    assert path.read_bytes() == original and files_in(tmp_path) == ["out.h5"]
    bad = Events(ev.t_us[::-1].copy(), ev.x, ev.y, ev.p, SIZE)
    with pytest.raises(EventOrderError):
        write(path, Recording(bad), overwrite=True)
    assert path.read_bytes() == original and files_in(tmp_path) == ["out.h5"]
    write(path, Recording(ev[:10]), overwrite=True)
    with H5Reader(path) as reader:
        assert reader.n_events == 10
    assert files_in(tmp_path) == ["out.h5"]


def test_failed_writer_construction_leaves_no_temporary_file(tmp_path):
    with pytest.raises(TypeError):
        H5Writer(tmp_path / "out.h5", SIZE, attrs={"bad": object()})
    assert files_in(tmp_path) == []


# ---------------------------------------------------------------- bad input
def test_unsorted_across_appends_names_global_index(tmp_path):
    ev = bursty_events(3000, seed=12)
    with pytest.raises(EventOrderError) as info:
        with H5Writer(tmp_path / "u.h5", SIZE) as w:
            w.append(ev[:1000])
            w.append(ev[1000:2000])
            w.append(ev[500:600])  # goes back in time
    assert info.value.index == 2000 and info.value.path == str(tmp_path / "u.h5")
    within = Events(ev.t_us.copy(), ev.x, ev.y, ev.p, SIZE)
    within.t_us[1700] = within.t_us[1699] - 1
    with pytest.raises(EventOrderError) as info:
        with H5Writer(tmp_path / "u.h5", SIZE) as w:
            w.append(within[:1500])
            w.append(within[1500:])
    assert info.value.index == 1700
    assert files_in(tmp_path) == []


def test_coordinates_outside_the_sensor(tmp_path):
    ev = make_events(1000, SensorSize(300, 400), seed=13)
    wrong = Events(ev.t_us, ev.x, ev.y, ev.p, SIZE)  # claims a smaller sensor
    outside = (ev.x >= SIZE.width) | (ev.y >= SIZE.height)
    with pytest.raises(SensorSizeError) as info:
        with H5Writer(tmp_path / "o.h5", SIZE) as w:
            w.append(wrong)
    assert info.value.index == int(np.flatnonzero(outside)[0])
    with pytest.raises(SensorSizeError, match="appended to a"):
        with H5Writer(tmp_path / "o.h5", SIZE) as w:
            w.append(ev)
    assert files_in(tmp_path) == []


def test_side_stream_order_and_truncated_and_foreign_files(tmp_path):
    ev = bursty_events(2000, seed=14)
    frames, imu, _, _ = side_streams(ev, np.random.default_rng(15))
    with pytest.raises(EventOrderError, match="imu"):
        with H5Writer(tmp_path / "s.h5", SIZE) as w:
            w.append(Chunk(events=ev, imu=imu[25:]))
            w.append(Chunk(imu=imu[:25]))
    path = write(tmp_path / "good.h5", Recording(ev, frames))
    data = path.read_bytes()
    for cut in (len(data) // 2, len(data) - 100):
        (tmp_path / "cut.h5").write_bytes(data[:cut])
        with pytest.raises(EventFormatError) as info:
            H5Reader(tmp_path / "cut.h5")
        assert info.value.path == str(tmp_path / "cut.h5")
    (tmp_path / "text.h5").write_text("not hdf5")
    with pytest.raises(EventFormatError, match="HDF5"):
        H5Reader(tmp_path / "text.h5")
    with h5py.File(tmp_path / "other.h5", "w") as f:
        f.create_dataset("data", data=np.arange(3))
    with pytest.raises(EventFormatError, match="/events"):
        H5Reader(tmp_path / "other.h5")
    with h5py.File(tmp_path / "nosize.h5", "w") as f:
        for k in "txyp":
            f.create_dataset(f"events/{k}", data=np.zeros(3, np.uint16))
    with pytest.raises(SensorSizeError, match="--size"):
        H5Reader(tmp_path / "nosize.h5")
    assert os.path.getsize(tmp_path / "good.h5") == len(data)
