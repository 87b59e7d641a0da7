"""DSEC events.h5 both ways: a file written the way DSEC's tools write it is read by
evvpr's H5Reader, and a file written by evvpr's H5Writer is read by a re-implementation
of DSEC's EventSlicer (ms_to_idx look-up + t_offset)."""

from __future__ import annotations

import math

import h5py
import hdf5plugin  # noqa: F401  (the Blosc filter)
import numpy as np
import pytest

from evvpr.errors import SensorSizeError
from evvpr.events import Events, SensorSize
from evvpr.io.formats import detect_format, open_source
from evvpr.io.h5 import H5Options, H5Reader, write
from evvpr.io.source import Recording, gather

DSEC_SIZE = SensorSize(480, 640)

# DSEC's writers store every dataset with the Blosc filter (HDF5 filter id 32001):
# cd_values (0, 0, 0, 0, level 1, bit shuffle 2, compressor 5 = zstd), chunks=True.
BLOSC_ZSTD = dict(compression=32001, compression_opts=(0, 0, 0, 0, 1, 2, 5), chunks=True)


def dsec_events(n=50_000, seed=0, t_offset=1_585_000_000_000_000 + 123_456):
    rng = np.random.default_rng(seed)
    t_rel = np.cumsum(rng.choice([0, 1, 2, 5, 50, 1000, 3000], n, p=[.3, .2, .2, .15, .1, .03, .02]))
    t_rel[0] = 0
    return t_offset, t_rel.astype(np.uint32), rng.integers(0, 640, n), rng.integers(0, 480, n), rng.integers(0, 2, n)


def write_dsec_file(path, t_offset, t_rel, x, y, p, pieces=7):
    """As DSEC's tools do: resizable Blosc datasets appended piecewise, t as uint32
    microseconds since /t_offset (int64), then /ms_to_idx (uint64) at the root."""
    with h5py.File(path, "w") as f:
        for name, dtype in (("x", "u2"), ("y", "u2"), ("p", "u1"), ("t", "u4")):
            f.create_dataset(f"events/{name}", shape=(2**16,), dtype=dtype, maxshape=(None,), **BLOSC_ZSTD)
        f.create_dataset("t_offset", data=t_offset, dtype="i8")
        n = 0
        for part in np.array_split(np.arange(len(t_rel)), pieces):
            m = n + len(part)
            for name, values in (("x", x), ("y", y), ("p", p), ("t", t_rel)):
                f[f"events/{name}"].resize(m, axis=0)
                f[f"events/{name}"][n:m] = values[part]
            n = m
        # ms_to_idx[ms] = index of the first event with t >= ms * 1000, for ms = 0 .. last event's ms
        last_ms = int(t_rel[-1]) // 1000
        counts = np.bincount(t_rel // 1000, minlength=last_ms + 1)
        ms_to_idx = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.uint64)
        f.create_dataset("ms_to_idx", data=ms_to_idx, dtype="u8", **BLOSC_ZSTD)
    return path


@pytest.fixture(scope="module")
def dsec_file(tmp_path_factory):
    cols = dsec_events()
    return write_dsec_file(tmp_path_factory.mktemp("dsec") / "events.h5", *cols), cols


def test_evvpr_reads_a_dsec_file(dsec_file):
    path, (t_offset, t_rel, x, y, p) = dsec_file
    with h5py.File(path, "r") as f:
        assert f["events/t"]._filters and "32001" in f["events/t"]._filters  # really Blosc
    with pytest.raises(SensorSizeError, match="480x640"):
        H5Reader(path)  # DSEC files carry no height/width
    with H5Reader(path, size=DSEC_SIZE) as reader:
        assert reader.t_offset_us == t_offset
        info = reader.info()
        assert info.n_events == len(t_rel)
        assert (info.t_first_us, info.t_last_us) == (t_offset + int(t_rel[0]), t_offset + int(t_rel[-1]))
        events = reader.read()
        np.testing.assert_array_equal(events.t_us, t_rel.astype(np.int64) + t_offset)
        np.testing.assert_array_equal(events.x, x)
        np.testing.assert_array_equal(events.y, y)
        np.testing.assert_array_equal(events.p, np.where(p == 1, 1, -1))
        t_abs = t_rel.astype(np.int64) + t_offset
        rng = np.random.default_rng(1)
        starts = np.concatenate([rng.integers(t_abs[0] - 5000, t_abs[-1] + 5000, 300),
                                 t_offset + 1000 * rng.integers(0, int(t_rel[-1]) // 1000 + 3, 100)])
        for t0 in starts:
            t1 = int(t0) + int(rng.choice([0, 1, 999, 1000, 1001, int(rng.integers(0, 200_000))]))
            i0, i1 = np.searchsorted(t_abs, [t0, t1], side="left")
            assert reader.find_window(int(t0), t1) == (i0, i1)
            window = reader.window(int(t0), t1)
            np.testing.assert_array_equal(window.t_us, t_abs[i0:i1])
            np.testing.assert_array_equal(window.x, x[i0:i1])
    assert detect_format(path).name == "h5"
    rec = gather(open_source(path, size=DSEC_SIZE))
    assert len(rec.events) == len(t_rel) and rec.size == DSEC_SIZE


class DsecSlicer:
    """DSEC's EventSlicer logic, written again here: ms_to_idx and t_offset read at the
    file root, a conservative millisecond window, then an exact cut by microseconds."""

    def __init__(self, f: h5py.File) -> None:
        self.events = {k: f[f"events/{k}"] for k in "pxyt"}
        self.ms_to_idx = np.asarray(f["ms_to_idx"], dtype=np.int64)
        self.t_offset = int(f["t_offset"][()]) if "t_offset" in f else 0

    def get_events(self, t_start_us: int, t_end_us: int):
        assert t_start_us < t_end_us
        t_start_us -= self.t_offset
        t_end_us -= self.t_offset
        ms0, ms1 = math.floor(t_start_us / 1000), math.ceil(t_end_us / 1000)
        if ms0 < 0 or ms1 >= self.ms_to_idx.size:
            return None  # DSEC cannot guarantee the window
        i0, i1 = self.ms_to_idx[ms0], self.ms_to_idx[ms1]
        t = np.asarray(self.events["t"][i0:i1])
        a = int(np.argmax(t >= t_start_us)) if np.any(t >= t_start_us) else t.size
        b = int(np.argmax(t >= t_end_us)) if np.any(t >= t_end_us) else t.size
        out = {"t": t[a:b].astype(np.int64) + self.t_offset}
        for k in "pxy":
            out[k] = np.asarray(self.events[k][i0 + a : i0 + b])
        return out


@pytest.mark.parametrize("time_dtype", ["uint32", "int64"])
def test_dsec_slicer_reads_an_evvpr_file(tmp_path, time_dtype):
    t_offset, t_rel, x, y, p = dsec_events(30_000, seed=2)
    ev = Events.from_arrays(t_rel.astype(np.int64) + t_offset + 777, x, y, p, DSEC_SIZE)
    path = write(tmp_path / "evvpr.h5", Recording(ev),
                 options=H5Options(chunk_events=1024, flush_events=4096, time_dtype=time_dtype))
    rng = np.random.default_rng(3)
    with h5py.File(path, "r") as f:
        slicer = DsecSlicer(f)
        assert slicer.t_offset == ev.t_us[0]
        first, last = int(ev.t_us[0]), int(ev.t_us[-1])
        checked = 0
        for _ in range(300):
            t0 = int(rng.integers(first, last))
            t1 = t0 + int(rng.choice([1, 999, 1000, int(rng.integers(1, 100_000))]))
            got = slicer.get_events(t0, t1)
            if got is None:
                continue
            expected = ev.window(t0, t1)
            np.testing.assert_array_equal(got["t"], expected.t_us)
            np.testing.assert_array_equal(got["x"], expected.x)
            np.testing.assert_array_equal(got["y"], expected.y)
            np.testing.assert_array_equal(np.where(got["p"] == 1, 1, -1), expected.p)
            checked += 1
        assert checked > 250
        whole = slicer.get_events(first, last + 1)
        assert whole is not None and len(whole["t"]) == len(ev)
