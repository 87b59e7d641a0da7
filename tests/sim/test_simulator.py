"""The streaming simulator: a numpy reference, real videos, HDF5 output and bad input."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from evvpr.errors import EventFormatError, EventOrderError, SensorSizeError
from evvpr.events import Events, SensorSize, concatenate
from evvpr.io.h5 import H5Reader
from evvpr.io.source import Gps
from sim import (
    EventSimulator,
    RadianceFrames,
    VideoFrames,
    Windows,
    preset,
    simulate,
    simulate_file,
    simulate_to_h5,
    simulate_windows,
)
from sim.frames import interpolate_log


# ------------------------------------------------------------- a reference
def reference_ideal(video: np.ndarray, t_us: np.ndarray, C: float = 0.2, level: float = 20.0) -> np.ndarray:
    """ESIM in plain numpy, written from the equations: sorted (t, y, x, p) rows.

    Brightness is computed as the simulator documents it (float32 lin-log); levels
    and times in float64.
    """
    slope = np.float32(math.log(level) / level)
    logs = np.log(np.maximum(video, np.float32(level)))
    L = np.where(video < np.float32(level), video * slope, logs).astype(np.float32).astype(np.float64)
    ref = L[0].copy()
    rows = []
    for i in range(1, len(video)):
        L0, L1, dt = L[i - 1], L[i], int(t_us[i] - t_us[i - 1])
        for sign in (1, -1):
            d0, d1 = sign * (L0 - ref), sign * (L1 - ref)
            n = np.floor((d1 + 1e-9) / C).astype(int)
            n[d1 < C - 1e-9] = 0
            for k in range(1, n.max(initial=0) + 1):
                y, x = np.nonzero(n >= k)
                s = (k * C - d0[y, x]) / (d1[y, x] - d0[y, x])
                t = t_us[i - 1] + np.clip(np.floor(s * dt + 0.5), 1, dt)
                rows.append(np.stack([t, y, x, np.full(len(y), sign)], axis=1))
            ref += sign * n * C
    rows = np.concatenate(rows).astype(np.int64) if rows else np.zeros((0, 4), np.int64)
    return rows[np.lexsort((rows[:, 3], rows[:, 2], rows[:, 1], rows[:, 0]))]


def as_rows(events: Events) -> np.ndarray:
    rows = np.stack([events.t_us, events.y.astype(np.int64), events.x.astype(np.int64), events.p.astype(np.int64)], 1)
    return rows[np.lexsort((rows[:, 3], rows[:, 2], rows[:, 1], rows[:, 0]))]


def random_video(n=12, size=None, seed=0) -> np.ndarray:
    size = size or SensorSize(30, 40)
    rng = np.random.default_rng(seed)
    base = rng.uniform(2, 250, size.shape)
    drift = rng.normal(0, 0.6, (n, *size.shape)).cumsum(axis=0)
    return (base * np.exp(drift)).astype(np.float32)


def test_matches_the_numpy_reference_exactly():
    video = random_video()
    t_us = np.cumsum(np.r_[0, np.random.default_rng(1).integers(200, 5000, len(video) - 1)])
    size = SensorSize(*video.shape[1:])
    out = concatenate(simulate(zip(t_us.tolist(), video), size, preset("ideal"), rng=np.random.default_rng(0)), size)
    expected = reference_ideal(video, t_us)
    assert len(expected) > 5000
    assert np.array_equal(as_rows(out), expected)


def test_events_are_sorted_by_time_and_inside_their_interval():
    video = random_video(seed=2)
    size = SensorSize(*video.shape[1:])
    sim = EventSimulator(size, preset("noisy"), rng=np.random.default_rng(0))
    for k, frame in enumerate(video):
        events = sim.step(1000 * k, frame)
        events.validate()
        if len(events):
            assert events.t_us[0] > 1000 * (k - 1) and events.t_us[-1] <= 1000 * k


def test_constant_video_gives_no_events():
    size = SensorSize(26, 34)
    frame = np.random.default_rng(0).uniform(0, 300, size.shape).astype(np.float32)
    for name in ("ideal", "clean"):
        chunks = list(simulate(((1000 * k, frame) for k in range(50)), size, preset(name),
                               rng=np.random.default_rng(0)))
        assert len(chunks) == 49 and sum(len(c) for c in chunks) == 0


def test_large_change_grows_the_buffers():
    # every pixel of 260x346 jumps 4.7 log units: 23 events each, far beyond the initial buffer
    size = SensorSize(260, 346)
    sim = EventSimulator(size, preset("ideal"), rng=np.random.default_rng(0))
    sim.step(0, np.full(size.shape, 25.0, np.float32))
    events = sim.step(40_000, np.full(size.shape, 25.0 * math.exp(4.7), np.float32))
    assert len(events) == 23 * size.height * size.width
    events.validate()


def test_log_space_upsampling_changes_nothing_for_an_ideal_pixel():
    # ESIM already interpolates brightness linearly: explicit sub-frames give the same events
    video = random_video(n=6, seed=3)
    size = SensorSize(*video.shape[1:])
    config = preset("ideal")
    direct = concatenate(simulate(((4000 * k, f) for k, f in enumerate(video)), size, config,
                                  rng=np.random.default_rng(0), upsample=None), size)
    frames = [(0, video[0])]
    for k in range(1, len(video)):
        subs = interpolate_log(video[k - 1], video[k], 8, config)
        frames += [(4000 * (k - 1) + 500 * j, f) for j, f in enumerate(subs, 1)] + [(4000 * k, video[k])]
    fine = concatenate(simulate(frames, size, config, rng=np.random.default_rng(0), upsample=None), size)
    assert abs(len(fine) - len(direct)) <= 0.002 * len(direct)
    assert np.array_equal(np.bincount(fine.y * size.width + fine.x, minlength=size.height * size.width) > 0,
                          np.bincount(direct.y * size.width + direct.x, minlength=size.height * size.width) > 0)


def test_adaptive_upsampling_with_the_lowpass_filter_bounds_the_step():
    video = random_video(n=4, seed=4)
    size = SensorSize(*video.shape[1:])
    config = preset("ideal").replace(cutoff_hz=100.0)
    from sim.frames import Upsampler

    up = Upsampler("adaptive", config, 0.2, fraction=0.25)
    subs = up(0, video[0], 40_000, video[1])
    from sim.pixel import lin_log

    chain = [video[0]] + [f for _, f in subs] + [video[1]]
    steps = [np.abs(lin_log(b, config) - lin_log(a, config)).max() for a, b in zip(chain, chain[1:])]
    assert len(subs) >= 2 and max(steps) <= 0.25 * 0.2 + 1e-5
    assert all(0 < t < 40_000 for t, _ in subs) and np.all(np.diff([t for t, _ in subs]) > 0)
    events = concatenate(simulate(((40_000 * k, f) for k, f in enumerate(video)), size, config,
                                  rng=np.random.default_rng(0)), size)
    assert len(events) > 0


# ------------------------------------------------------------------ real videos
def gradient_correlation(events: Events, frame: np.ndarray) -> float:
    counts = np.zeros(events.size.shape)
    np.add.at(counts, (events.y, events.x), 1)
    log = np.log(frame.astype(np.float64) + 1)
    gx, gy = cv2.Sobel(log, cv2.CV_64F, 1, 0), cv2.Sobel(log, cv2.CV_64F, 0, 1)
    return float(np.corrcoef(counts.ravel(), np.hypot(gx, gy).ravel())[0, 1])


@pytest.mark.parametrize("name", ["ideal", "davis346"])
def test_real_drive_video(real_file, name):
    source = VideoFrames(real_file("drive_346x260.mp4"))
    items = list(source)
    chunks = list(simulate(items, source.size, preset(name), rng=np.random.default_rng(0)))
    events = concatenate(chunks, source.size)
    events.validate()
    duration_s = (items[-1][0] - items[0][0]) / 1e6
    rate = len(events) / duration_s
    per_pixel_frame = len(events) / (source.size.height * source.size.width * (len(items) - 1))
    print(f"drive {name}: {len(events):,} events, {rate / 1e6:.2f} M events/s, {per_pixel_frame:.2f} per pixel-frame")
    assert 0.05 < per_pixel_frame < 20  # a driving scene: edges move, not every pixel fires
    n_off, n_on = events.count_by_polarity()
    assert n_on > 0.1 * len(events) and n_off > 0.1 * len(events)
    assert gradient_correlation(events, items[0][1]) > 0.3


def test_real_street_video_with_timestamps(real_file):
    source = VideoFrames(real_file("street_240x180.avi"), timestamps=real_file("street_240x180_timestamps.txt"))
    items = list(source)
    assert len(items) == 161 and items[-1][0] == 298_507
    events = concatenate(simulate(items, source.size, preset("clean"), rng=np.random.default_rng(0)), source.size)
    rate = len(events) / ((items[-1][0] - items[0][0]) / 1e6)
    print(f"street clean: {len(events):,} events, {rate / 1e6:.2f} M events/s")
    assert 10_000 < len(events) < 5_000_000
    assert gradient_correlation(events, items[80][1]) > 0.3


def test_simulate_file_writes_events_and_frames(real_file, tmp_path):
    dst = tmp_path / "drive.h5"
    summary = simulate_file(real_file("drive_346x260.mp4"), dst, preset="ideal", threshold=0.25)
    assert summary.frames == 9 and summary.events > 0 and summary.duration_s == pytest.approx(0.32)
    assert any("events" in line for line in summary.lines())
    source = VideoFrames(real_file("drive_346x260.mp4"))
    config = preset("ideal").replace(threshold_on=0.25, threshold_off=0.25)
    direct = concatenate(simulate(source, source.size, config, rng=np.random.default_rng(0)), source.size)
    with H5Reader(dst) as reader:
        back = reader.read()
        frames = reader.frames()
        assert reader.info().attrs["sim_threshold_on"] == 0.25
    assert len(back) == summary.events == len(direct)
    for column in ("t_us", "x", "y", "p"):
        assert np.array_equal(getattr(back, column), getattr(direct, column))
    assert frames.data.shape == (9, 260, 346) and frames.t_us[-1] == 320_000
    cap = cv2.VideoCapture(str(real_file("drive_346x260.mp4")))
    decoded = [cap.read()[1] for _ in range(9)]
    assert np.array_equal(frames.data[3], decoded[3][..., 1])  # a grey video: the stored APS are its frames


def test_simulate_to_h5_with_gps_and_aps(tmp_path):
    video = random_video(n=5, seed=6)
    aps = np.full(video.shape, 7, np.uint8)
    source = RadianceFrames(video, fps=1000.0, aps=aps)
    gps = Gps(np.array([0, 2000], np.int64), np.array([-27.47, -27.48]), np.array([153.02, 153.03]),
              np.array([502000.0, 503000.0]), np.array([6961000.0, 6960000.0]), "56J")
    seen = []
    summary = simulate_to_h5(source, tmp_path / "x.h5", config=preset("noisy"), rng=np.random.default_rng(0),
                             gps=gps, progress=lambda s: seen.append(s.frames))
    assert seen == [1, 2, 3, 4, 5]
    with H5Reader(tmp_path / "x.h5") as reader:
        assert np.all(reader.frames().data == 7) and len(reader.gps()) == 2
        assert reader.n_events == summary.events


def test_windows_simulate_only_around_samples():
    video = random_video(n=60, seed=7)
    size = SensorSize(*video.shape[1:])
    frames = [(10_000 * k, f) for k, f in enumerate(video)]
    windows = Windows([150_000, 400_000, 420_000], window_us=30_000, warmup_us=40_000)
    out = list(simulate_windows(frames, size, preset("ideal"), windows, rng=np.random.default_rng(0)))
    assert [t for t, _ in out] == [150_000, 400_000, 420_000]
    full = concatenate(simulate(frames, size, preset("ideal"), rng=np.random.default_rng(0)), size)
    for t, events in out:
        assert len(events) and events.t_us.min() >= t - 30_000 and events.t_us.max() < t
        whole = full.window(t - 30_000, t)
        assert abs(len(events) - len(whole)) < 0.15 * len(whole)  # only the reference levels differ


# ------------------------------------------------------------------ bad input
def no_output(folder, name="out.h5"):
    return not (folder / name).exists() and not list(folder.glob("*.part"))


def test_unreadable_video(tmp_path):
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    with pytest.raises(EventFormatError, match="bad.mp4"):
        simulate_file(bad, tmp_path / "out.h5", preset="ideal")
    assert no_output(tmp_path)


def test_empty_and_single_frame_videos(tmp_path):
    for n in (0, 1):
        path = tmp_path / f"v{n}.avi"
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (64, 48))
        for _ in range(n):
            writer.write(np.full((48, 64, 3), 128, np.uint8))
        writer.release()
        with pytest.raises(EventFormatError):
            simulate_file(path, tmp_path / "out.h5", preset="ideal")
        assert no_output(tmp_path)


def test_single_frame_iterable():
    frame = np.ones((4, 4), np.float32)
    with pytest.raises(EventFormatError, match="at least two frames"):
        list(simulate([(0, frame)], SensorSize(4, 4), preset("ideal"), rng=np.random.default_rng(0)))


def test_non_increasing_timestamps(real_file, tmp_path):
    stamps = tmp_path / "t.txt"
    lines = real_file("street_240x180_timestamps.txt").read_text().split()
    lines[40] = lines[39]
    stamps.write_text("\n".join(lines))
    with pytest.raises(EventOrderError) as info:
        simulate_file(real_file("street_240x180.avi"), tmp_path / "out.h5", preset="ideal", timestamps=stamps)
    assert info.value.index == 40
    assert no_output(tmp_path)
    frame = np.ones((4, 4), np.float32)
    with pytest.raises(EventOrderError):
        simulate_to_h5([(0, frame), (5, frame), (5, frame)], tmp_path / "out.h5", config=preset("ideal"),
                       rng=np.random.default_rng(0), size=SensorSize(4, 4))
    assert no_output(tmp_path)


@pytest.mark.parametrize("bad", [np.nan, -1.0, np.inf])
def test_nan_or_negative_radiance(tmp_path, bad):
    video = random_video(n=6, seed=8)
    video[3, 5, 7] = bad
    with pytest.raises(EventFormatError, match="x=7, y=5") as info:
        simulate_to_h5(RadianceFrames(video, fps=100.0), tmp_path / "out.h5", config=preset("noisy"),
                       rng=np.random.default_rng(0))
    assert info.value.index == 3
    assert no_output(tmp_path)


def test_mismatched_frame_sizes(tmp_path):
    frames = [(0, np.ones((10, 12), np.float32)), (1000, np.ones((10, 12), np.float32)),
              (2000, np.ones((12, 10), np.float32))]
    with pytest.raises(SensorSizeError):
        simulate_to_h5(frames, tmp_path / "out.h5", config=preset("ideal"), rng=np.random.default_rng(0),
                       size=SensorSize(10, 12))
    assert no_output(tmp_path)


def test_state_is_unchanged_after_a_rejected_frame():
    size = SensorSize(5, 6)
    sim = EventSimulator(size, preset("ideal"), rng=np.random.default_rng(0))
    sim.step(0, np.full(size.shape, 50.0, np.float32))
    bad = np.full(size.shape, np.nan, np.float32)
    with pytest.raises(EventFormatError):
        sim.step(1000, bad)
    events = sim.step(1000, np.full(size.shape, 50.0 * math.exp(0.5), np.float32))
    assert len(events) == 2 * size.height * size.width


def test_windows_to_h5_write_overlaps_once(tmp_path):
    video = random_video(n=40, seed=9)
    source = RadianceFrames(video, fps=100.0)
    windows = Windows([200_000, 215_000, 300_000], window_us=30_000, warmup_us=20_000)
    summary = simulate_to_h5(source, tmp_path / "w.h5", config=preset("ideal"), rng=np.random.default_rng(0),
                             windows=windows)
    with H5Reader(tmp_path / "w.h5") as reader:
        events = reader.read().validate()
        frames = reader.frames()
    assert len(events) == summary.events > 0
    inside = ((events.t_us >= 170_000) & (events.t_us < 215_000)) | ((events.t_us >= 270_000) & (events.t_us < 300_000))
    assert inside.all()
    assert frames.t_us.tolist() == [200_000, 300_000]  # sample times that are frame times


def test_flow_upsampling_on_the_real_video(real_file, tmp_path):
    summary = simulate_file(real_file("drive_346x260.mp4"), tmp_path / "f.h5", preset="clean", upsample="flow")
    assert summary.frames == 9 and summary.steps > 2 * summary.frames  # motion of several pixels per frame
    with H5Reader(tmp_path / "f.h5") as reader:
        events = reader.read().validate()
        frames = reader.frames()
    assert len(events) == summary.events > 0 and len(frames) == 9
    assert gradient_correlation(events, next(iter(VideoFrames(real_file("drive_346x260.mp4"))))[1]) > 0.3
