"""v2e HDF5 output: files written here with h5py the way v2e's EventEmulator writes them."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from evvpr.errors import EventFormatError, EventOrderError, PolarityError, SensorSizeError
from evvpr.events import SensorSize
from evvpr.io.formats import detect_format, open_source
from evvpr.io.source import gather
from evvpr.io.v2e import open_v2e

H, W = 60, 80


def write_v2e(path, *, n_frames=6, per_frame=700, frames=True, seed=0):
    """Mimic v2e: frame_ts from float32 seconds, events [t, x, y, p] as float32 rows whose
    time is scaled by 1e6, OFF (-1) set to 0, cast to uint32 and appended per frame."""
    rng = np.random.default_rng(seed)
    frame_times = np.arange(n_frames, dtype=np.float32) / np.float32(30.0)
    with h5py.File(path, "w") as f:
        dset = f.create_dataset("events", shape=(0, 4), maxshape=(None, 4), dtype="uint32", compression="gzip")
        if frames:
            fr = f.create_dataset("frame", shape=(n_frames, H, W), dtype="uint8", compression="gzip")
            f.create_dataset("frame_ts", shape=(n_frames,), data=(frame_times * 1e6).astype(np.uint32),
                             dtype="uint32", compression="gzip")
            idx = f.create_dataset("frame_idx", shape=(n_frames,), dtype="uint64", compression="gzip")
        for k in range(n_frames):
            if frames:
                fr[k] = rng.integers(0, 256, (H, W), dtype=np.uint8)
            if k > 0:
                ts = np.sort(rng.uniform(frame_times[k - 1], frame_times[k], per_frame)).astype(np.float32)
                rows = np.ones((per_frame, 4), dtype=np.float32)
                rows[:, 0] = ts
                rows[:, 1] = rng.integers(0, W, per_frame)
                rows[:, 2] = rng.integers(0, H, per_frame)
                rows[:, 3] = rng.choice([-1, 1], per_frame)
                temp = np.array(rows, dtype=np.float32)
                temp[:, 0] = temp[:, 0] * 1e6
                temp[temp[:, 3] == -1, 3] = 0
                temp = temp.astype(np.uint32)
                dset.resize(dset.shape[0] + temp.shape[0], axis=0)
                dset[-temp.shape[0]:] = temp
            if frames:
                idx[k] = dset.shape[0]
    return path


def test_round_trip_with_frames(tmp_path):
    path = write_v2e(tmp_path / "events.h5")
    assert detect_format(path).name == "v2e"
    source = open_source(path)
    assert source.size == SensorSize(H, W) and source.format == "v2e"
    rec = gather(source)
    with h5py.File(path, "r") as f:
        raw = f["events"][()]
        frames, frame_ts = f["frame"][()], f["frame_ts"][()]
    np.testing.assert_array_equal(rec.events.t_us, raw[:, 0].astype(np.int64))
    np.testing.assert_array_equal(rec.events.x, raw[:, 1])
    np.testing.assert_array_equal(rec.events.y, raw[:, 2])
    np.testing.assert_array_equal(rec.events.p, np.where(raw[:, 3] == 1, 1, -1))
    assert rec.events.count_by_polarity() == (int(np.sum(raw[:, 3] == 0)), int(np.sum(raw[:, 3] == 1)))
    np.testing.assert_array_equal(rec.frames.data, frames)
    np.testing.assert_array_equal(rec.frames.t_us, frame_ts.astype(np.int64))


def test_chunks_carry_frames_up_to_their_events(tmp_path):
    path = write_v2e(tmp_path / "events.h5")
    chunks = list(open_v2e(path, chunk_events=500).chunks())
    assert len(chunks) == -(-5 * 700 // 500)
    n_frames = 0
    for chunk in chunks:
        if chunk.frames is not None:
            n_frames += len(chunk.frames)
            if chunk is not chunks[-1]:
                assert chunk.frames.t_us[-1] <= chunk.events.t_us[-1]
    assert n_frames == 6
    rec = gather(open_v2e(path, chunk_events=500))
    assert len(rec.events) == 3500


def test_without_frames_needs_size(tmp_path):
    path = write_v2e(tmp_path / "noframes.h5", frames=False)
    with pytest.raises(SensorSizeError, match="--size"):
        open_v2e(path)
    rec = gather(open_v2e(path, size=SensorSize(H, W)))
    assert len(rec.events) == 5 * 700 and rec.frames is None


def test_bad_input(tmp_path):
    path = write_v2e(tmp_path / "good.h5")
    with h5py.File(path, "a") as f:
        rows = f["events"][()]
    bad_p = rows.copy()
    bad_p[10, 3] = 2
    unsorted = rows.copy()
    unsorted[21, 0] = unsorted[20, 0] - 1
    outside = rows.copy()
    outside[30, 1] = W
    for name, data, error, index in (
        ("p.h5", bad_p, PolarityError, 10),
        ("u.h5", unsorted, EventOrderError, 21),
        ("o.h5", outside, SensorSizeError, 30),
    ):
        with h5py.File(tmp_path / name, "w") as f:
            f.create_dataset("events", data=data)
        with pytest.raises(error) as info:
            gather(open_v2e(tmp_path / name, size=SensorSize(H, W)))
        assert info.value.path == str(tmp_path / name)
        assert info.value.index == index
    with h5py.File(tmp_path / "three.h5", "w") as f:
        f.create_dataset("events", data=rows[:, :3])
    with pytest.raises(EventFormatError, match=r"shape \(N, 4\)"):
        open_v2e(tmp_path / "three.h5", size=SensorSize(H, W))
    data = path.read_bytes()
    (tmp_path / "cut.h5").write_bytes(data[: len(data) // 2])
    with pytest.raises(EventFormatError, match="HDF5"):
        open_v2e(tmp_path / "cut.h5")
    (tmp_path / "text.h5").write_text("t x y p\n")
    with pytest.raises(EventFormatError, match="HDF5"):
        open_v2e(tmp_path / "text.h5")
    (tmp_path / "empty.h5").write_bytes(b"")
    with pytest.raises(EventFormatError, match="empty"):
        open_source(tmp_path / "empty.h5")
