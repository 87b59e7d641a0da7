"""Frame sources (video, image folder, arrays), 8-bit conversion and upsampling."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from evvpr.errors import EventFormatError, EventOrderError, SensorSizeError
from evvpr.events import SensorSize
from sim import (
    ArrayFrames,
    ImageFolderFrames,
    RadianceFrames,
    VideoFrames,
    open_frames,
    preset,
    read_timestamps,
    to_radiance,
    to_uint8,
)
from sim.frames import Upsampler, decode_table, interpolate_flow, interpolate_log
from sim.pixel import lin_log


# ----------------------------------------------------------------- conversion
def test_srgb_decoding_matches_the_standard():
    # IEC 61966-2-1: linear = v / 12.92 up to 0.04045, ((v + 0.055) / 1.055) ** 2.4 above
    table = decode_table(transfer="srgb", white_level=1.0)
    assert table[0] == 0 and table[255] == 1
    assert table[10] == pytest.approx(10 / 255 / 12.92, rel=1e-6)
    assert table[128] == pytest.approx(0.2158605, rel=1e-5)  # the usual mid-grey value
    assert np.all(np.diff(table) > 0)


@pytest.mark.parametrize("transfer", ["srgb", "linear", 2.2])
def test_to_uint8_inverts_to_radiance(transfer):
    values = np.arange(256, dtype=np.uint8).reshape(16, 16)
    assert np.array_equal(to_uint8(to_radiance(values, transfer=transfer), transfer=transfer), values)


def test_colour_frames_are_reduced_to_luminance():
    red = np.zeros((2, 3, 3), np.uint8)
    red[..., 0] = 255
    np.testing.assert_allclose(to_radiance(red), 0.2126 * 255, rtol=1e-6)
    np.testing.assert_allclose(to_radiance(red[..., ::-1], order="bgr"), 0.2126 * 255, rtol=1e-6)
    grey = np.full((2, 3, 3), 77, np.uint8)
    np.testing.assert_allclose(to_radiance(grey), to_radiance(grey[..., 0]), rtol=1e-6)
    assert to_uint8(np.array([[1e9, -3.0]])).tolist() == [[255, 0]]  # clips at white and black


# ---------------------------------------------------------------- timestamps
def test_read_timestamps_units_comments_and_columns(tmp_path):
    path = tmp_path / "t.txt"
    path.write_text("# time frame\n0.0 a.png\n\n0.0015 b.png\n0.25, c.png\n")
    assert read_timestamps(path).tolist() == [0, 1500, 250_000]
    path.write_text("1\n2\n3")
    assert read_timestamps(path, unit="ms").tolist() == [1000, 2000, 3000]


def test_read_timestamps_errors(tmp_path):
    path = tmp_path / "t.txt"
    path.write_text("0.1\n0.2\nabc\n")
    with pytest.raises(EventFormatError, match="line 3") as info:
        read_timestamps(path)
    assert info.value.offset == 8
    path.write_text("0.1\n0.3\n0.2\n")
    with pytest.raises(EventOrderError) as info:
        read_timestamps(path)
    assert info.value.index == 2


# -------------------------------------------------------------------- videos
def test_real_video_frames_and_container_times(real_file):
    source = VideoFrames(real_file("drive_346x260.mp4"))
    assert source.size == SensorSize(260, 346) and source.n_frames == 9
    items = list(source)
    assert [t for t, _ in items] == [40_000 * k for k in range(9)]
    cap = cv2.VideoCapture(str(real_file("drive_346x260.mp4")))
    first = cap.read()[1]
    np.testing.assert_array_equal(items[0][1], to_radiance(first, order="bgr"))
    assert items[0][1].dtype == np.float32 and items[0][1].shape == (260, 346)


def test_fps_override_and_timestamp_file(real_file):
    source = VideoFrames(real_file("drive_346x260.mp4"), fps=1000.0)
    assert [t for t, _ in source][:3] == [0, 1000, 2000]
    street = VideoFrames(real_file("street_240x180.avi"), timestamps=real_file("street_240x180_timestamps.txt"))
    expected = np.rint(np.loadtxt(real_file("street_240x180_timestamps.txt")) * 1e6).astype(np.int64)
    assert np.array_equal([t for t, _ in street], expected)


def test_timestamps_must_match_the_frame_count(real_file):
    source = VideoFrames(real_file("drive_346x260.mp4"), timestamps=np.arange(5) * 1000)
    with pytest.raises(EventFormatError, match="more frames than"):
        list(source)


def test_written_video_round_trip(tmp_path):
    path = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 50.0, (40, 30))
    for k in range(7):
        writer.write(np.full((30, 40, 3), 20 * k + 10, np.uint8))
    writer.release()
    source = open_frames(path)
    items = list(source)
    assert len(items) == 7 and source.size == SensorSize(30, 40)
    assert [t for t, _ in items] == [20_000 * k for k in range(7)]
    assert abs(float(to_uint8(items[3][1]).mean()) - 70) < 2  # MJPG is lossy


def test_missing_and_unreadable_video(tmp_path):
    with pytest.raises(FileNotFoundError):
        VideoFrames(tmp_path / "nope.mp4")
    (tmp_path / "text.avi").write_text("not a video")
    with pytest.raises(EventFormatError, match="text.avi"):
        VideoFrames(tmp_path / "text.avi")


# -------------------------------------------------------------- image folders
def test_image_folder_in_natural_order_with_timestamps(tmp_path):
    for k in (1, 2, 10):
        cv2.imwrite(str(tmp_path / f"frame_{k}.png"), np.full((6, 8), 10 * k, np.uint8))
    (tmp_path / "timestamps.txt").write_text("0.0\n0.004\n0.0105\n")
    source = open_frames(tmp_path)
    assert isinstance(source, ImageFolderFrames)
    items = list(source)
    assert [t for t, _ in items] == [0, 4000, 10_500]
    assert [int(to_uint8(r)[0, 0]) for _, r in items] == [10, 20, 100]


def test_image_folder_16_bit_and_float(tmp_path):
    cv2.imwrite(str(tmp_path / "a.png"), np.full((4, 5), 65535, np.uint16))
    cv2.imwrite(str(tmp_path / "b.tiff"), np.full((4, 5), 2.5, np.float32))
    items = list(ImageFolderFrames(tmp_path, fps=10.0))
    np.testing.assert_allclose(items[0][1], 255.0)
    np.testing.assert_allclose(items[1][1], 2.5 * 255.0)  # float images: linear, 1.0 is white


def test_image_folder_errors(tmp_path):
    with pytest.raises(EventFormatError, match="no images"):
        ImageFolderFrames(tmp_path, fps=10.0)
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((4, 5), np.uint8))
    cv2.imwrite(str(tmp_path / "b.png"), np.zeros((5, 4), np.uint8))
    with pytest.raises(ValueError, match="fps"):
        ImageFolderFrames(tmp_path)
    with pytest.raises(SensorSizeError, match="b.png"):
        list(ImageFolderFrames(tmp_path, fps=10.0))
    (tmp_path / "b.png").write_bytes(b"broken")
    with pytest.raises(EventFormatError, match="b.png"):
        list(ImageFolderFrames(tmp_path, fps=10.0))


# --------------------------------------------------------------------- arrays
def test_array_sources(tmp_path):
    frames = np.random.default_rng(0).integers(0, 256, (4, 6, 8, 3), dtype=np.uint8)
    items = list(ArrayFrames(frames, fps=100.0))
    assert [t for t, _ in items] == [0, 10_000, 20_000, 30_000]
    np.testing.assert_array_equal(items[2][1], to_radiance(frames[2]))
    with pytest.raises(EventOrderError):
        ArrayFrames(frames, t_us=[0, 5, 5, 9])
    with pytest.raises(EventFormatError):
        ArrayFrames(frames, t_us=[0, 5, 9])
    radiance = np.random.default_rng(1).uniform(0, 1e4, (3, 6, 8))
    np.savez(tmp_path / "hdr.npz", frames=radiance, t_us=np.array([0, 7, 19]))
    source = open_frames(tmp_path / "hdr.npz")
    assert isinstance(source, RadianceFrames) and source.t_us.tolist() == [0, 7, 19]
    np.testing.assert_allclose(next(iter(source))[1], radiance[0].astype(np.float32))
    np.save(tmp_path / "u8.npy", frames)
    assert isinstance(open_frames(tmp_path / "u8.npy", fps=30.0), ArrayFrames)
    (tmp_path / "bad.npy").write_bytes(b"\x93NUMPY garbage")
    with pytest.raises(EventFormatError):
        open_frames(tmp_path / "bad.npy", fps=30.0)


# ----------------------------------------------------------------- upsampling
def test_log_interpolation_is_linear_in_brightness():
    config = preset("ideal")
    r0 = np.array([[5.0, 100.0, 1000.0]], np.float32)
    r1 = np.array([[15.0, 400.0, 10.0]], np.float32)
    subs = interpolate_log(r0, r1, 4, config)
    L0, L1 = lin_log(r0, config), lin_log(r1, config)
    for k, frame in enumerate(subs, 1):
        np.testing.assert_allclose(lin_log(frame, config), L0 + k / 4 * (L1 - L0), atol=1e-5)


def test_adaptive_upsampling_is_a_no_op_without_the_filter():
    r0 = np.full((3, 3), 10.0, np.float32)
    r1 = np.full((3, 3), 1000.0, np.float32)
    assert Upsampler("adaptive", preset("ideal"), 0.2)(0, r0, 1000, r1) == []
    subs = Upsampler("adaptive", preset("noisy"), 0.05, max_factor=1000)(0, r0, 1000, r1)
    n = math.ceil((math.log(1000) - math.log(20) + (20 - 10) * math.log(20) / 20) / (0.5 * 0.05))
    assert len(subs) == n - 1
    with pytest.raises(ValueError, match="upsample"):
        Upsampler("slomo", preset("ideal"), 0.2)


def test_flow_interpolation_follows_motion():
    # a smooth texture moving 6 px right: the flow-interpolated middle frame matches
    # the texture moved 3 px, far better than the cross-fade in brightness
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.uniform(0, 1, (64, 96)).astype(np.float32), (0, 0), 3)
    texture = (texture - texture.min()) / (texture.max() - texture.min())

    def image(shift):
        return (20 * np.exp(3 * np.roll(texture, shift, axis=1))).astype(np.float32)

    r0, r1, mid = image(0), image(6), image(3)
    config = preset("ideal")
    flowed = interpolate_flow(r0, r1, 2, config)[0]
    faded = interpolate_log(r0, r1, 2, config)[0]
    inner = (slice(12, 52), slice(12, 84))
    err_flow = np.abs(lin_log(flowed, config) - lin_log(mid, config))[inner].mean()
    err_fade = np.abs(lin_log(faded, config) - lin_log(mid, config))[inner].mean()
    assert err_flow < 0.1 * err_fade
    subs = Upsampler("flow", config, 0.2)(0, r0, 40_000, r1)
    assert len(subs) >= 5  # at most one pixel of motion per sub-frame
