"""ROS1 bags: bags written here with rosbags' own Writer and serializer, read back by evvpr."""

from __future__ import annotations

import numpy as np
import pytest

from evvpr.errors import EventFormatError, EventOrderError, SensorSizeError
from evvpr.events import SensorSize
from evvpr.io.formats import detect_format, open_source
from evvpr.io.rosbag import (
    EVENT_ARRAY_TYPE,
    IMAGE_TYPE,
    IMU_TYPE,
    decode_event_array,
    dvs_typestore,
    open_rosbag,
)
from evvpr.io.source import gather

SIZE = SensorSize(260, 346)
T0_SEC = 1_587_000_000  # a 2020 wall-clock time, as in a live recording


@pytest.fixture(scope="module")
def store():
    return dvs_typestore()


def make_event_arrays(rng, n_messages=12, per_message=400, size=SIZE, t0_ns=T0_SEC * 10**9):
    """Per message: sorted (sec, nsec) event times (sub-microsecond parts included), x, y, polarity."""
    out = []
    t_ns = t0_ns
    for _ in range(n_messages):
        steps = rng.integers(0, 3000, per_message)  # ns, with ties
        times = t_ns + np.cumsum(steps)
        t_ns = int(times[-1])
        out.append(
            (
                times // 10**9,
                times % 10**9,
                rng.integers(0, size.width, per_message),
                rng.integers(0, size.height, per_message),
                rng.integers(0, 2, per_message).astype(bool),
            )
        )
    return out


def event_array(store, sec, nsec, x, y, pol, *, height=SIZE.height, width=SIZE.width, seq=0, frame_id="dvs"):
    T = store.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    Event, EventArray = T["dvs_msgs/msg/Event"], T[EVENT_ARRAY_TYPE]
    events = [
        Event(x=int(a), y=int(b), ts=Time(sec=int(s), nanosec=int(n)), polarity=bool(q))
        for s, n, a, b, q in zip(sec, nsec, x, y, pol)
    ]
    stamp = Time(sec=int(sec[0]) if len(sec) else T0_SEC, nanosec=int(nsec[0]) if len(nsec) else 0)
    return EventArray(
        header=Header(seq=seq, stamp=stamp, frame_id=frame_id), height=height, width=width, events=events
    )


def image_msg(store, t_ns, pixels, encoding):
    T = store.types
    h, w = pixels.shape[:2]
    channels = 1 if pixels.ndim == 2 else pixels.shape[2]
    return T[IMAGE_TYPE](
        header=T["std_msgs/msg/Header"](
            seq=0, stamp=T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9), frame_id="dvs"
        ),
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=0,
        step=w * channels,
        data=np.ascontiguousarray(pixels).reshape(-1).astype(np.uint8),
    )


def imu_msg(store, t_ns, accel, gyro):
    T = store.types
    V3, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
    return T[IMU_TYPE](
        header=T["std_msgs/msg/Header"](
            seq=0, stamp=T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9, nanosec=t_ns % 10**9), frame_id="imu"
        ),
        orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0),
        orientation_covariance=np.zeros(9),
        angular_velocity=V3(x=float(gyro[0]), y=float(gyro[1]), z=float(gyro[2])),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=V3(x=float(accel[0]), y=float(accel[1]), z=float(accel[2])),
        linear_acceleration_covariance=np.zeros(9),
    )


def write_bag(path, store, entries, compression=None):
    """``entries``: (topic, msgtype, receive time ns, message or raw bytes), written in order."""
    from rosbags.rosbag1 import Writer

    writer = Writer(path)
    if compression:
        writer.set_compression(getattr(Writer.CompressionFormat, compression))
    with writer:
        connections = {}
        for topic, msgtype, t_ns, msg in entries:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=store)
            raw = msg if isinstance(msg, (bytes, memoryview)) else store.serialize_ros1(msg, msgtype)
            writer.write(connections[topic], t_ns, raw)
    return path


def brisbane_like_bag(path, store, rng, *, encoding="mono8", compression=None):
    """/dvs/events, /dvs/image_raw and /dvs/imu interleaved by receive time, as rpg_dvs_ros records."""
    arrays = make_event_arrays(rng)
    entries, frames, imus = [], [], []
    for i, (sec, nsec, x, y, pol) in enumerate(arrays):
        t_end = int(sec[-1]) * 10**9 + int(nsec[-1])
        entries.append(("/dvs/events", EVENT_ARRAY_TYPE, t_end, event_array(store, sec, nsec, x, y, pol, seq=i)))
        if i % 3 == 0:
            shape = (SIZE.height, SIZE.width) if encoding.startswith("mono") else (SIZE.height, SIZE.width, 3)
            pixels = rng.integers(0, 256, shape, dtype=np.uint8)
            t_img = t_end - 1234
            frames.append((t_img, pixels))
            entries.append(("/dvs/image_raw", IMAGE_TYPE, t_end + 1, image_msg(store, t_img, pixels, encoding)))
        accel, gyro = rng.normal(0, 9.8, 3), rng.normal(0, 1, 3)
        imus.append((t_end + 777, accel, gyro))
        entries.append(("/dvs/imu", IMU_TYPE, t_end + 2, imu_msg(store, t_end + 777, accel, gyro)))
    write_bag(path, store, entries, compression)
    return arrays, frames, imus


def expected_columns(arrays):
    sec = np.concatenate([a[0] for a in arrays]).astype(np.int64)
    nsec = np.concatenate([a[1] for a in arrays]).astype(np.int64)
    t_us = sec * 1_000_000 + nsec // 1000  # floor to the microsecond
    return (
        t_us,
        np.concatenate([a[2] for a in arrays]),
        np.concatenate([a[3] for a in arrays]),
        np.where(np.concatenate([a[4] for a in arrays]), 1, -1),
    )


# ----------------------------------------------------------------- decoding
def test_decode_event_array_equals_rosbags_deserializer(store):
    rng = np.random.default_rng(1)
    sec, nsec, x, y, pol = make_event_arrays(rng, n_messages=1, per_message=257)[0]
    msg = event_array(store, sec, nsec, x, y, pol, frame_id="a frame id of odd length")
    raw = bytes(store.serialize_ros1(msg, EVENT_ARRAY_TYPE))
    records, height, width = decode_event_array(raw)
    reference = store.deserialize_ros1(raw, EVENT_ARRAY_TYPE)
    assert (height, width) == (reference.height, reference.width) == (SIZE.height, SIZE.width)
    assert len(records) == len(reference.events) == 257
    assert records.dtype.itemsize == 13
    np.testing.assert_array_equal(records["x"], [e.x for e in reference.events])
    np.testing.assert_array_equal(records["y"], [e.y for e in reference.events])
    np.testing.assert_array_equal(records["sec"], [e.ts.sec for e in reference.events])
    np.testing.assert_array_equal(records["nsec"], [e.ts.nanosec for e in reference.events])
    np.testing.assert_array_equal(records["polarity"].astype(bool), [e.polarity for e in reference.events])


def test_decode_event_array_rejects_wrong_lengths(store):
    sec, nsec, x, y, pol = make_event_arrays(np.random.default_rng(2), n_messages=1, per_message=3)[0]
    raw = bytes(store.serialize_ros1(event_array(store, sec, nsec, x, y, pol), EVENT_ARRAY_TYPE))
    with pytest.raises(ValueError, match="3 events"):
        decode_event_array(raw[:-1])
    with pytest.raises(ValueError, match="shorter"):
        decode_event_array(raw[:10])


# --------------------------------------------------------------- round trip
@pytest.mark.parametrize("compression", [None, "LZ4", "BZ2"])
def test_round_trip_events_frames_imu(tmp_path, store, compression):
    rng = np.random.default_rng(3)
    path = tmp_path / "brisbane.bag"
    arrays, frames, imus = brisbane_like_bag(path, store, rng, compression=compression)
    assert detect_format(path).name == "rosbag"
    source = open_source(path)
    assert source.format == "rosbag" and source.size == SIZE
    rec = gather(source)
    t_us, x, y, p = expected_columns(arrays)
    np.testing.assert_array_equal(rec.events.t_us, t_us)
    np.testing.assert_array_equal(rec.events.x, x)
    np.testing.assert_array_equal(rec.events.y, y)
    np.testing.assert_array_equal(rec.events.p, p)
    assert rec.events.count_by_polarity() == (int(np.sum(p < 0)), int(np.sum(p > 0)))
    np.testing.assert_array_equal(rec.frames.t_us, [t // 1000 for t, _ in frames])
    np.testing.assert_array_equal(rec.frames.data, np.stack([f for _, f in frames]))
    np.testing.assert_array_equal(rec.imu.t_us, [t // 1000 for t, _, _ in imus])
    np.testing.assert_array_equal(rec.imu.accel_mps2, np.array([a for _, a, _ in imus], dtype=np.float32))
    np.testing.assert_array_equal(rec.imu.gyro_rads, np.array([g for _, _, g in imus], dtype=np.float32))


def test_small_chunks_stream_the_same_events(tmp_path, store):
    path = tmp_path / "b.bag"
    arrays, frames, imus = brisbane_like_bag(path, store, np.random.default_rng(4))
    source = open_rosbag(path, chunk_events=1000)
    chunks = list(source.chunks())
    assert len(chunks) >= 4
    assert all(len(c.events) < 1000 + 400 for c in chunks)
    rec = gather(source)
    np.testing.assert_array_equal(rec.events.t_us, expected_columns(arrays)[0])
    assert len(rec.frames) == len(frames) and len(rec.imu) == len(imus)


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8"])
def test_colour_frames_are_rgb(tmp_path, store, encoding):
    path = tmp_path / "c.bag"
    _, frames, _ = brisbane_like_bag(path, store, np.random.default_rng(5), encoding=encoding)
    rec = gather(open_rosbag(path))
    sent = np.stack([f for _, f in frames])
    np.testing.assert_array_equal(rec.frames.data, sent if encoding == "rgb8" else sent[..., ::-1])


def test_microsecond_floor_and_size_override(tmp_path, store):
    sec, nsec = np.array([T0_SEC, T0_SEC, T0_SEC + 1]), np.array([999, 1999, 999_999_999])
    x, y, pol = np.array([0, 1, 2]), np.array([3, 4, 5]), np.array([True, False, True])
    path = write_bag(tmp_path / "t.bag", store,
                     [("/dvs/events", EVENT_ARRAY_TYPE, T0_SEC * 10**9, event_array(store, sec, nsec, x, y, pol))])
    rec = gather(open_rosbag(path, size=SensorSize(10, 20)))
    assert rec.size == SensorSize(10, 20)
    np.testing.assert_array_equal(rec.events.t_us, [T0_SEC * 10**6, T0_SEC * 10**6 + 1, (T0_SEC + 1) * 10**6 + 999_999])
    assert rec.frames is None and rec.imu is None


def test_topic_selection(tmp_path, store):
    rng = np.random.default_rng(6)
    (left,), (right,) = make_event_arrays(rng, 1, 5), make_event_arrays(rng, 1, 7)
    img = image_msg(store, T0_SEC * 10**9, np.zeros((SIZE.height, SIZE.width), np.uint8), "mono8")
    path = write_bag(tmp_path / "stereo.bag", store, [
        ("/left/events", EVENT_ARRAY_TYPE, 1, event_array(store, *left)),
        ("/right/events", EVENT_ARRAY_TYPE, 2, event_array(store, *right)),
        ("/left/image_raw", IMAGE_TYPE, 3, img),
        ("/right/image_raw", IMAGE_TYPE, 4, img),
    ])
    with pytest.raises(EventFormatError, match="events_topic"):
        open_rosbag(path)
    rec = gather(open_rosbag(path, events_topic="/right/events"))
    assert len(rec.events) == 7 and len(rec.frames) == 1  # the image of the same namespace
    assert gather(open_rosbag(path, events_topic="/left/events", image_topic="")).frames is None
    with pytest.raises(EventFormatError, match="no topic '/nope'"):
        open_rosbag(path, events_topic="/nope")
    with pytest.raises(EventFormatError, match="carries sensor_msgs/msg/Image"):
        open_rosbag(path, events_topic="/left/image_raw")


# ---------------------------------------------------------------- bad input
def test_truncated_bag(tmp_path, store):
    path = tmp_path / "full.bag"
    brisbane_like_bag(path, store, np.random.default_rng(7))
    data = path.read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(EventFormatError, match="truncated") as info:
        open_rosbag(cut)
    assert info.value.path == str(cut) and info.value.offset == len(data) // 2


def test_unindexed_bag(tmp_path, store):
    path = tmp_path / "full.bag"
    brisbane_like_bag(path, store, np.random.default_rng(8))
    data = bytearray(path.read_bytes())
    at = data.index(b"index_pos=") + len(b"index_pos=")
    data[at : at + 8] = bytes(8)  # what an interrupted `rosbag record` leaves
    path.write_bytes(bytes(data))
    with pytest.raises(EventFormatError, match="not indexed"):
        open_rosbag(path)


@pytest.mark.parametrize("content", [b"", b"#ROSBAG V1.2\n" + bytes(100), b"\x89HDF\r\n\x1a\n" + bytes(100)])
def test_wrong_header_or_empty(tmp_path, content):
    path = tmp_path / "bad.bag"
    path.write_bytes(content)
    with pytest.raises(EventFormatError, match="ROS1 bag magic") as info:
        open_rosbag(path)
    assert info.value.offset == 0 and info.value.path == str(path)
    if not content:
        with pytest.raises(EventFormatError, match="empty"):
            open_source(path)


def test_unsorted_timestamps_across_messages(tmp_path, store):
    rng = np.random.default_rng(9)
    first, second = make_event_arrays(rng, 2, 10)
    # the second message starts before the first one ends
    second = (first[0].copy(), first[1].copy(), *second[2:])
    path = write_bag(tmp_path / "u.bag", store, [
        ("/dvs/events", EVENT_ARRAY_TYPE, 1, event_array(store, *first)),
        ("/dvs/events", EVENT_ARRAY_TYPE, 2, event_array(store, *second)),
    ])
    with pytest.raises(EventOrderError) as info:
        gather(open_rosbag(path))
    # the first decrease is at the first event of the second message (index 10), when the
    # second message's first time is below the first message's last
    assert ros_us(second)[0] < ros_us(first)[-1]
    assert info.value.index == 10 and info.value.path == str(path)
    with pytest.raises(EventOrderError) as info:  # also when the messages land in different chunks
        gather(open_rosbag(path, chunk_events=5))
    assert info.value.index == 10


def ros_us(arrays):
    return arrays[0].astype(np.int64) * 1_000_000 + arrays[1].astype(np.int64) // 1000


def test_missing_size_and_outside_sensor(tmp_path, store):
    (arr,) = make_event_arrays(np.random.default_rng(10), 1, 20)
    path = write_bag(tmp_path / "nosize.bag", store,
                     [("/dvs/events", EVENT_ARRAY_TYPE, 1, event_array(store, *arr, height=0, width=0))])
    with pytest.raises(SensorSizeError, match="--size"):
        open_rosbag(path)
    small = SensorSize(10, 10)
    with pytest.raises(SensorSizeError) as info:
        gather(open_rosbag(path, size=small))
    outside = (arr[2] >= small.width) | (arr[3] >= small.height)
    assert info.value.index == int(np.flatnonzero(outside)[0])


def test_corrupted_event_message(tmp_path, store):
    (arr,) = make_event_arrays(np.random.default_rng(11), 1, 20)
    raw = bytearray(store.serialize_ros1(event_array(store, *arr), EVENT_ARRAY_TYPE))
    path = write_bag(tmp_path / "corrupt.bag", store, [
        ("/dvs/events", EVENT_ARRAY_TYPE, 1, bytes(store.serialize_ros1(event_array(store, *arr), EVENT_ARRAY_TYPE))),
        ("/dvs/events", EVENT_ARRAY_TYPE, 2, bytes(raw[:-13 * 5])),  # five events short
    ])
    with pytest.raises(EventFormatError, match="message 1: EventArray says 20 events") as info:
        gather(open_rosbag(path))
    assert info.value.path == str(path)


def test_no_event_topic(tmp_path, store):
    img = image_msg(store, 0, np.zeros((4, 5), np.uint8), "mono8")
    path = write_bag(tmp_path / "img.bag", store, [("/cam/image_raw", IMAGE_TYPE, 1, img)])
    with pytest.raises(EventFormatError, match="no dvs_msgs/msg/EventArray topic"):
        open_rosbag(path)


def test_real_recording_in_a_bag(real_file, tmp_path, store):
    """The real DVXplorer events (decoded by faery) packed into 10 ms EventArray messages by
    rosbags, as the rpg_dvs_ros driver would publish them, then read back by evvpr."""
    faery = pytest.importorskip("faery")
    events = faery.events_stream_from_file(real_file("dvxplorer_320x240.aedat4")).to_array()
    t_us = events["t"].astype(np.int64)
    bounds = np.searchsorted(t_us, np.arange(t_us[0], t_us[-1] + 10_000, 10_000))
    entries = []
    for i0, i1 in zip(bounds[:-1], bounds[1:]):
        if i1 > i0:
            part = slice(int(i0), int(i1))
            msg = event_array(store, t_us[part] // 10**6, (t_us[part] % 10**6) * 1000, events["x"][part],
                              events["y"][part], events["on"][part], height=240, width=320)
            entries.append(("/dvs/events", EVENT_ARRAY_TYPE, int(t_us[int(i1) - 1]) * 1000, msg))
    path = write_bag(tmp_path / "real.bag", store, entries)
    rec = gather(open_source(path))
    assert rec.size == SensorSize(240, 320)
    np.testing.assert_array_equal(rec.events.t_us, t_us)
    np.testing.assert_array_equal(rec.events.x, events["x"])
    np.testing.assert_array_equal(rec.events.y, events["y"])
    np.testing.assert_array_equal(rec.events.p, np.where(events["on"], 1, -1))
