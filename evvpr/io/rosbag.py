"""ROS1 bags of event cameras: ``dvs_msgs/EventArray`` with ``sensor_msgs/Image`` and
``sensor_msgs/Imu`` (the rpg_dvs_ros driver; the Brisbane-Event-VPR release).

The bag container (records, chunks, index) is read by ``rosbags``. Images and IMU
samples are deserialized by ``rosbags`` too; ``EventArray`` messages, which hold
most of the data, are decoded here with one ``numpy.frombuffer`` per message from
their ROS1 serialization::

    uint32 seq, uint32 stamp.sec, uint32 stamp.nsec, uint32 n, n bytes frame_id  (Header)
    uint32 height, uint32 width, uint32 count
    count x [uint16 x, uint16 y, uint32 ts.sec, uint32 ts.nsec, uint8 polarity]   (13 bytes each)

Conventions of the decoded streams
----------------------------------
- Times: a ROS time ``(sec, nsec)`` becomes ``sec * 1_000_000 + nsec // 1000``
  microseconds, int64: floored to the microsecond, on the bag's clock (ROS wall
  time, i.e. microseconds since the Unix epoch for a live recording). Events use
  each event's own ``ts``; frames and IMU samples their ``header.stamp``.
- Polarity: ``true`` (any non-zero byte) is ON (+1), ``false`` is OFF (-1).
- Frames: ``mono8`` -> (H, W); ``rgb8``/``bgr8``/``rgba8``/``bgra8`` -> RGB (H, W, 3);
  ``mono16``/``16UC1`` -> 8 bits (``>> 8``). Other encodings raise.
- IMU: ``linear_acceleration`` (m/s^2) and ``angular_velocity`` (rad/s) as ROS
  gives them; the orientation and covariances are not kept.
- Topics are found by message type. With several ``EventArray`` topics (a stereo
  rig) ``events_topic=`` must say which; image and IMU topics are then taken from
  the events topic's namespace (``/dvs/events`` -> ``/dvs/image_raw``, ``/dvs/imu``),
  preferring a name ending in ``image_raw``. Pass ``""`` to skip a side stream.
- The sensor size is the first ``EventArray``'s ``height`` x ``width`` unless
  ``size=`` is given.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from evvpr.errors import EventFormatError, EventOrderError, SensorSizeError
from evvpr.events import Events, SensorSize
from evvpr.io.formats import FORMATS, FormatSpec
from evvpr.io.source import Chunk, Frames, Imu, Source

__all__ = [
    "MAGIC",
    "EVENT_MSG",
    "EVENT_ARRAY_MSG",
    "EVENT_ARRAY_TYPE",
    "IMAGE_TYPE",
    "IMU_TYPE",
    "EVENT_DTYPE",
    "dvs_typestore",
    "decode_event_array",
    "ros_time_to_us",
    "open_rosbag",
]

#: First line of every ROS1 bag (format 2.0).
MAGIC = b"#ROSBAG V2.0\n"
#: ``dvs_msgs/Event`` message definition (rpg_dvs_ros).
EVENT_MSG = "uint16 x\nuint16 y\ntime ts\nbool polarity\n"
#: ``dvs_msgs/EventArray`` message definition (rpg_dvs_ros).
EVENT_ARRAY_MSG = "Header header\nuint32 height\nuint32 width\nEvent[] events\n"
#: Message type names as ``rosbags`` spells them.
EVENT_ARRAY_TYPE = "dvs_msgs/msg/EventArray"
IMAGE_TYPE = "sensor_msgs/msg/Image"
IMU_TYPE = "sensor_msgs/msg/Imu"
#: One serialized ``dvs_msgs/Event`` (packed, little-endian, 13 bytes).
EVENT_DTYPE = np.dtype([("x", "<u2"), ("y", "<u2"), ("sec", "<u4"), ("nsec", "<u4"), ("polarity", "u1")])
_EVENT_ARRAY_MD5 = "5e8beee5a6c107e504c2e78903c224b8"
_U32 = struct.Struct("<I")


def dvs_typestore() -> Any:
    """A ``rosbags`` ROS1 Noetic typestore with ``dvs_msgs/Event`` and ``dvs_msgs/EventArray``
    registered from their ``.msg`` definitions (for writing bags, or deserializing)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    types = {}
    types.update(get_types_from_msg(EVENT_MSG, "dvs_msgs/msg/Event"))
    types.update(get_types_from_msg(EVENT_ARRAY_MSG, EVENT_ARRAY_TYPE))
    store.register(types)
    return store


def ros_time_to_us(sec: np.ndarray | int, nsec: np.ndarray | int) -> np.ndarray:
    """ROS time ``(sec, nsec)`` -> int64 microseconds, floored (``sec * 10**6 + nsec // 1000``)."""
    return np.asarray(sec, dtype=np.int64) * 1_000_000 + np.asarray(nsec, dtype=np.int64) // 1000


def decode_event_array(raw: bytes | memoryview) -> tuple[np.ndarray, int, int]:
    """Decode one ROS1-serialized ``dvs_msgs/EventArray``.

    Parameters
    ----------
    raw
        The message bytes as stored in the bag.

    Returns
    -------
    events
        Structured view of ``raw`` with fields ``x, y`` (uint16), ``sec, nsec`` (uint32)
        and ``polarity`` (uint8), shape (count,). No copy.
    height, width
        The message's sensor size fields.

    Raises
    ------
    ValueError
        When the lengths inside the message do not add up to its size (the
        message says what was expected and found; callers add the file and message).
    """
    view = memoryview(raw)
    n = len(view)
    if n < 16:
        raise ValueError(f"EventArray message of {n} bytes is shorter than its 16-byte header")
    (frame_len,) = _U32.unpack_from(view, 12)
    pos = 16 + frame_len
    if pos + 12 > n:
        raise ValueError(f"EventArray frame_id of {frame_len} bytes runs past the message end ({n} bytes)")
    height, width, count = struct.unpack_from("<III", view, pos)
    pos += 12
    expected = pos + count * EVENT_DTYPE.itemsize
    if expected != n:
        raise ValueError(
            f"EventArray says {count} events ({expected} bytes in all) but the message has {n} bytes"
        )
    return np.frombuffer(view, dtype=EVENT_DTYPE, count=count, offset=pos), int(height), int(width)


# ------------------------------------------------------------------ container
def _index_pos(path: Path) -> int | None:
    """``index_pos`` from the bag header record, or None if the header cannot be read."""
    try:
        with open(path, "rb") as f:
            f.seek(len(MAGIC))
            (header_len,) = _U32.unpack(f.read(4))
            header = f.read(min(header_len, 4096))
    except (OSError, struct.error):
        return None
    pos = 0
    while pos + 4 <= len(header):
        (field_len,) = _U32.unpack_from(header, pos)
        entry = header[pos + 4 : pos + 4 + field_len]
        name, _, value = entry.partition(b"=")
        if name == b"index_pos" and len(value) == 8:
            return int.from_bytes(value, "little")
        pos += 4 + field_len
    return None


def _container_error(path: Path, exc: Exception) -> EventFormatError:
    size = path.stat().st_size
    index_pos = _index_pos(path)
    if index_pos == 0:
        return EventFormatError(
            "the bag is not indexed (an interrupted recording?); run `rosbag reindex` on it first",
            path=path,
        )
    if index_pos is not None and index_pos >= size:
        return EventFormatError(
            f"truncated: the bag index should start at byte {index_pos} but the file has {size} bytes",
            path=path,
            offset=size,
        )
    return EventFormatError(f"unreadable ROS1 bag ({exc})", path=path)


@contextmanager
def _reader(path: Path) -> Iterator[Any]:
    from rosbags.rosbag1 import Reader, ReaderError

    with open(path, "rb") as f:
        head = f.read(len(MAGIC))
    if head != MAGIC:
        hint = " (ROS2 bags are folders or .mcap/.db3 files, not read here)" if head.startswith(b"#ROSBAG") else ""
        raise EventFormatError(f"expected the ROS1 bag magic {MAGIC!r}, found {head!r}{hint}", path=path, offset=0)
    reader = Reader(path)
    try:
        reader.open()
    except (ReaderError, struct.error, KeyError, EOFError) as exc:
        raise _container_error(path, exc) from None
    try:
        yield reader
    finally:
        reader.close()


def _messages(reader: Any, path: Path, connections: list) -> Iterator[tuple[Any, bytes]]:
    from rosbags.rosbag1 import ReaderError

    try:
        for connection, _, raw in reader.messages(connections=connections):
            yield connection, raw
    except (ReaderError, struct.error, KeyError, EOFError) as exc:
        raise _container_error(path, exc) from None


# --------------------------------------------------------------------- topics
def _pick_topic(
    path: Path, kind: str, msgtype: str, topics: dict[str, str], given: str | None, namespace: str | None
) -> str | None:
    if given == "":
        return None
    listing = ", ".join(f"{t} ({m})" for t, m in sorted(topics.items())) or "none"
    if given is not None:
        if given not in topics:
            raise EventFormatError(f"no topic {given!r} in the bag; it has: {listing}", path=path)
        if topics[given] != msgtype:
            raise EventFormatError(f"topic {given!r} carries {topics[given]}, expected {msgtype}", path=path)
        return given
    candidates = sorted(t for t, m in topics.items() if m == msgtype)
    if len(candidates) > 1 and namespace is not None:
        near = [t for t in candidates if t.rsplit("/", 1)[0] == namespace]
        candidates = near or candidates
    if len(candidates) > 1 and kind == "image":
        raw = [t for t in candidates if t.endswith("image_raw")]
        candidates = raw or candidates
    if len(candidates) > 1:
        raise EventFormatError(
            f"several {msgtype} topics ({', '.join(candidates)}); choose one with {kind}_topic=", path=path
        )
    if not candidates and kind == "events":
        raise EventFormatError(f"no {msgtype} topic in the bag; it has: {listing}", path=path)
    return candidates[0] if candidates else None


# --------------------------------------------------------------- side streams
def _image(msg: Any, path: Path, index: int) -> np.ndarray:
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    encoding = msg.encoding.lower()
    channels = {"mono8": 1, "8uc1": 1, "rgb8": 3, "bgr8": 3, "8uc3": 3, "rgba8": 4, "bgra8": 4,
                "mono16": 2, "16uc1": 2}.get(encoding)
    if channels is None:
        raise EventFormatError(
            f"image {index}: unsupported encoding {msg.encoding!r} (expected mono8, mono16, rgb8, bgr8, "
            "rgba8 or bgra8); pass image_topic='' to skip images",
            path=path,
        )
    if step < w * channels or data.size < h * step:
        raise EventFormatError(
            f"image {index}: {data.size} bytes for {h}x{w} {msg.encoding} with step {step}", path=path
        )
    rows = data[: h * step].reshape(h, step)[:, : w * channels]
    if channels == 2:
        dtype = ">u2" if msg.is_bigendian else "<u2"
        return (np.ascontiguousarray(rows).view(dtype).reshape(h, w) >> 8).astype(np.uint8)
    if channels == 1:
        return rows.reshape(h, w).copy()
    image = rows.reshape(h, w, channels)[:, :, :3]
    if encoding.startswith("bgr"):
        image = image[:, :, ::-1]
    return np.ascontiguousarray(image)


def _stamp_us(msg: Any) -> int:
    stamp = msg.header.stamp
    return int(stamp.sec) * 1_000_000 + int(stamp.nanosec) // 1000


class _SideBuffer:
    """Collects one side stream between chunks and checks its order."""

    def __init__(self, name: str, path: Path) -> None:
        self.name, self.path = name, path
        self.t: list[int] = []
        self.values: list[Any] = []
        self.count = 0
        self.last: int | None = None

    def add(self, t_us: int, *values: Any) -> None:
        if self.last is not None and t_us < self.last:
            raise EventOrderError(
                f"{self.name} {self.count} at {t_us} us precedes the previous one at {self.last} us", path=self.path
            )
        self.last = t_us
        self.count += 1
        self.t.append(t_us)
        self.values.append(values)

    def take(self) -> tuple[np.ndarray, list] | None:
        if not self.t:
            return None
        t, values = np.array(self.t, dtype=np.int64), self.values
        self.t, self.values = [], []
        return t, values


# --------------------------------------------------------------------- opening
def open_rosbag(
    path: str | os.PathLike[str],
    *,
    size: SensorSize | None = None,
    events_topic: str | None = None,
    image_topic: str | None = None,
    imu_topic: str | None = None,
    chunk_events: int = 1 << 20,
) -> Source:
    """Open a ROS1 bag of ``dvs_msgs/EventArray`` messages as a streaming :class:`Source`.

    Parameters
    ----------
    path
        The ``.bag`` file (ROS1 bag format 2.0, indexed).
    size
        Sensor size; by default the first ``EventArray``'s ``height`` x ``width``.
    events_topic, image_topic, imu_topic
        Topics to read; found by message type when None (see the module notes);
        ``""`` skips images or IMU.
    chunk_events
        Events gathered (whole messages) before a chunk is yielded.

    Returns
    -------
    Source
        Chunks of events with the frames and IMU samples of the same messages.

    Raises
    ------
    EventFormatError
        Not a ROS1 bag, truncated or not indexed, no ``EventArray`` topic, an
        ``EventArray`` of another definition, or a message whose length is wrong.
    SensorSizeError
        No size in the bag (no events, or a zero ``height``/``width``) and none given.
    """
    path = Path(path)
    if chunk_events < 1:
        raise ValueError(f"chunk_events must be positive, found {chunk_events}")
    with _reader(path) as reader:
        topics: dict[str, str] = {}
        for connection in reader.connections:
            topics.setdefault(connection.topic, connection.msgtype)
        ev_topic = _pick_topic(path, "events", EVENT_ARRAY_TYPE, topics, events_topic, None)
        namespace = ev_topic.rsplit("/", 1)[0]
        img_topic = _pick_topic(path, "image", IMAGE_TYPE, topics, image_topic, namespace)
        imu_name = _pick_topic(path, "imu", IMU_TYPE, topics, imu_topic, namespace)
        ev_connections = [c for c in reader.connections if c.topic == ev_topic]
        for connection in ev_connections:
            if connection.digest and connection.digest != _EVENT_ARRAY_MD5:
                raise EventFormatError(
                    f"topic {ev_topic} has an EventArray definition of md5 {connection.digest}, expected "
                    f"{_EVENT_ARRAY_MD5} (rpg_dvs_ros dvs_msgs/EventArray)",
                    path=path,
                )
        if size is None:
            for _, raw in _messages(reader, path, ev_connections):
                try:
                    _, height, width = decode_event_array(raw)
                except ValueError as exc:
                    raise EventFormatError(f"{ev_topic} message 0: {exc}", path=path) from None
                if height and width:
                    size = SensorSize(height, width)
                break
            if size is None:
                raise SensorSizeError(
                    f"the bag gives no sensor size ({ev_topic} has no message with height and width); "
                    "pass --size HxW",
                    path=path,
                )
    wanted = {t for t in (ev_topic, img_topic, imu_name) if t}
    sensor = f"ROS1 bag ({ev_topic})"

    def chunks() -> Iterator[Chunk]:
        from rosbags.serde import SerdeError

        store = dvs_typestore()
        frames = _SideBuffer("frame", path)
        imu = _SideBuffer("IMU sample", path)
        pending: list[np.ndarray] = []
        n_pending = 0
        n_done = 0
        last_t: int | None = None
        n_messages = 0

        def flush() -> Chunk:
            nonlocal pending, n_pending, n_done, last_t
            records = np.concatenate(pending) if len(pending) != 1 else pending[0]
            pending, n_pending = [], 0
            t = ros_time_to_us(records["sec"], records["nsec"])
            p = np.where(records["polarity"] != 0, np.int8(1), np.int8(-1))
            events = Events(t, records["x"].copy(), records["y"].copy(), p, size)
            if len(events):
                if last_t is not None and t[0] < last_t:
                    raise EventOrderError(
                        f"timestamps must not decrease: event {n_done - 1} at {last_t} us, "
                        f"event {n_done} at {t[0]} us",
                        path=path,
                        index=n_done,
                    )
                events.validate(first_index=n_done, path=os.fspath(path))
                last_t = int(t[-1])
            n_done += len(events)
            return Chunk(events=events, frames=side_frames(), imu=side_imu())

        def side_frames() -> Frames | None:
            taken = frames.take()
            return None if taken is None else Frames(taken[0], np.stack([v[0] for v in taken[1]]))

        def side_imu() -> Imu | None:
            taken = imu.take()
            if taken is None:
                return None
            accel = np.array([v[0] for v in taken[1]], dtype=np.float32).reshape(-1, 3)
            gyro = np.array([v[1] for v in taken[1]], dtype=np.float32).reshape(-1, 3)
            return Imu(taken[0], accel, gyro)

        with _reader(path) as reader:
            connections = [c for c in reader.connections if c.topic in wanted]
            for connection, raw in _messages(reader, path, connections):
                topic = connection.topic
                if topic == ev_topic:
                    try:
                        records, _, _ = decode_event_array(raw)
                    except ValueError as exc:
                        raise EventFormatError(f"{topic} message {n_messages}: {exc}", path=path) from None
                    n_messages += 1
                    if len(records):
                        pending.append(records)
                        n_pending += len(records)
                    if n_pending >= chunk_events:
                        yield flush()
                    continue
                try:
                    msg = store.deserialize_ros1(raw, connection.msgtype)
                except (SerdeError, struct.error, ValueError, IndexError) as exc:
                    raise EventFormatError(f"{topic}: undecodable {connection.msgtype} ({exc})", path=path) from None
                if topic == img_topic:
                    frames.add(_stamp_us(msg), _image(msg, path, frames.count))
                else:
                    a, g = msg.linear_acceleration, msg.angular_velocity
                    imu.add(_stamp_us(msg), (a.x, a.y, a.z), (g.x, g.y, g.z))
            if n_pending or frames.t or imu.t:
                if not pending:
                    pending.append(np.empty(0, EVENT_DTYPE))
                yield flush()

    return Source(path, size, sensor, chunks, "rosbag")


def _sniff(path: Path, head: bytes) -> bool:
    return head.startswith(MAGIC)


FORMATS.register(
    FormatSpec(
        "rosbag",
        "ROS1 bag with dvs_msgs/EventArray (+ sensor_msgs/Image, sensor_msgs/Imu)",
        (".bag",),
        open_rosbag,
        _sniff,
    )
)
