"""Frame sources for the simulator and frame upsampling.

A frame source is any iterable of ``(t_us, radiance)`` pairs (optionally
``(t_us, radiance, aps)`` with an 8-bit frame to store), with int ``t_us``
strictly increasing and ``radiance`` float32 (H, W), linear, ``>= 0``, on the scale
of :mod:`sim.pixel` (8-bit white = ``white_level``, 255 by default). The classes
here also carry ``size`` (:class:`~evvpr.events.SensorSize`), ``path`` (or None)
and ``n_frames`` (or None when unknown).

8-bit frames to linear luminance
--------------------------------
Each channel value ``v`` is decoded with the transfer function, then colour frames
are reduced to luminance with the Rec. 709 weights (0.2126 R + 0.7152 G + 0.0722 B),
and scaled so that white is ``white_level``::

    "srgb"   (default)  x = v/255 / 12.92             for v/255 <= 0.04045
                        x = ((v/255 + 0.055) / 1.055) ** 2.4   otherwise
    "linear"            x = v/255   (values already proportional to light, as v2e and ESIM assume)
    gamma g (float)     x = (v/255) ** g
    radiance = white_level * x

:func:`to_uint8` is the inverse (an ordinary camera at unit exposure, clipping at
white); it is used for the APS frames stored with simulated events and gives back
the original 8-bit grey values.

Upsampling
----------
ESIM interpolates brightness linearly in time between two frames, so for a pixel
without the low-pass filter, sub-frames interpolated in brightness space change
nothing. ``"adaptive"`` therefore adds sub-frames only when the model has a
photoreceptor filter: ``n = ceil(max |L1 - L0| / (fraction * C))`` steps so that
no pixel's brightness changes by more than ``fraction`` of the (smaller nominal)
threshold ``C`` between simulated frames, each ``L = (1 - a) L0 + a L1`` mapped back to radiance.
``"flow"`` warps both frames along dense optical flow (OpenCV Farneback) to the
intermediate times, which adds real motion information (a moving edge sweeps
across pixels instead of cross-fading); its step count also keeps motion under
one pixel per sub-frame.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from evvpr.errors import EventFormatError, EventOrderError, SensorSizeError
from evvpr.events import SensorSize
from sim.pixel import PixelConfig, inverse_lin_log, lin_log

__all__ = [
    "FrameSource", "VideoFrames", "ImageFolderFrames", "ArrayFrames", "RadianceFrames", "open_frames",
    "read_timestamps", "to_radiance", "to_uint8", "decode_table", "Upsampler", "UPSAMPLE_MODES",
    "adaptive_factor", "interpolate_log", "interpolate_flow",
]

LUMA = (0.2126, 0.7152, 0.0722)  # Rec. 709, R G B
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp", ".exr")
UPSAMPLE_MODES = ("none", "adaptive", "flow")


@runtime_checkable
class FrameSource(Protocol):
    """What the simulator reads: a sensor size and ``(t_us, radiance[, aps])`` items."""

    size: SensorSize

    def __iter__(self) -> Iterator[tuple]: ...


# ------------------------------------------------------------- conversion
def _decode(x: np.ndarray, transfer: str | float) -> np.ndarray:
    if transfer == "srgb":
        return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)
    if transfer == "linear":
        return x
    if isinstance(transfer, (int, float)) and not isinstance(transfer, bool) and transfer > 0:
        return x ** float(transfer)
    raise ValueError(f"transfer must be 'srgb', 'linear' or a gamma > 0, found {transfer!r}")


def _encode(x: np.ndarray, transfer: str | float) -> np.ndarray:
    if transfer == "srgb":
        return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0.0031308), 1 / 2.4) - 0.055)
    if transfer == "linear":
        return x
    return x ** (1.0 / float(transfer))


def decode_table(bits: int = 8, *, transfer: str | float = "srgb", white_level: float = 255.0) -> np.ndarray:
    """Radiance of each code value ``0 .. 2**bits - 1``, float32 (see the module notes)."""
    top = (1 << bits) - 1
    return (white_level * _decode(np.arange(top + 1, dtype=np.float64) / top, transfer)).astype(np.float32)


def to_radiance(
    frame: np.ndarray, *, transfer: str | float = "srgb", white_level: float = 255.0, order: str = "rgb"
) -> np.ndarray:
    """Linear luminance of an 8- or 16-bit frame, float32 (H, W).

    Parameters
    ----------
    frame
        uint8 or uint16, (H, W) grey or (H, W, 3) colour.
    transfer, white_level
        See the module notes.
    order
        Channel order of colour frames, ``"rgb"`` or ``"bgr"`` (OpenCV's).
    """
    frame = np.asarray(frame)
    if frame.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"to_radiance expects uint8 or uint16 frames, found {frame.dtype}")
    table = decode_table(8 if frame.dtype == np.uint8 else 16, transfer=transfer, white_level=white_level)
    if frame.ndim == 2:
        return table[frame]
    if frame.ndim == 3 and frame.shape[2] in (3, 4):
        if order not in ("rgb", "bgr"):
            raise ValueError(f"order must be 'rgb' or 'bgr', found {order!r}")
        r, g, b = (0, 1, 2) if order == "rgb" else (2, 1, 0)
        w = np.float32(LUMA[0]), np.float32(LUMA[1]), np.float32(LUMA[2])
        return w[0] * table[frame[..., r]] + w[1] * table[frame[..., g]] + w[2] * table[frame[..., b]]
    raise SensorSizeError(f"expected a frame of shape (H, W) or (H, W, 3), found {frame.shape}")


def to_uint8(radiance: np.ndarray, *, transfer: str | float = "srgb", white_level: float = 255.0) -> np.ndarray:
    """8-bit frame of a radiance image: encode, clip at white, round; uint8 (H, W)."""
    x = np.clip(np.asarray(radiance, dtype=np.float64) / white_level, 0.0, 1.0)
    return np.rint(255.0 * _encode(x, transfer)).astype(np.uint8)


# -------------------------------------------------------------- timestamps
def _checked_times(t_us: np.ndarray, *, path=None, what: str = "frame timestamps") -> np.ndarray:
    t = np.asarray(t_us)
    if t.ndim != 1:
        raise EventFormatError(f"{what} must be one number per frame, found shape {t.shape}", path=path)
    if t.size and not np.issubdtype(t.dtype, np.integer):
        raise TypeError(f"{what} must be integer microseconds, found {t.dtype}")
    t = t.astype(np.int64)
    if t.size > 1:
        dt = np.diff(t)
        if dt.min() <= 0:
            i = int(np.flatnonzero(dt <= 0)[0]) + 1
            raise EventOrderError(
                f"{what} must increase: frame {i - 1} at {t[i - 1]} us, frame {i} at {t[i]} us", path=path, index=i, unit="frame"
            )
    return t


def read_timestamps(path: str | os.PathLike[str], *, unit: str = "s") -> np.ndarray:
    """Frame timestamps from a text file, one per line, as int64 microseconds.

    ``unit`` is ``"s"`` (ESIM / rpg_vid2e's ``timestamps.txt``), ``"ms"`` or ``"us"``.
    Blank lines and lines starting with ``#`` are skipped; a line may hold further
    columns after the time (e.g. a file name), which are ignored.

    Raises
    ------
    EventFormatError
        On a line that does not start with a number (``offset`` is its byte offset).
    EventOrderError
        If the times do not strictly increase (``index`` is the frame).
    """
    scale = {"s": 1e6, "ms": 1e3, "us": 1.0}.get(unit)
    if scale is None:
        raise ValueError(f"unit must be 's', 'ms' or 'us', found {unit!r}")
    path = Path(path)
    data = path.read_bytes()
    values: list[float] = []
    offset = 0
    for raw in data.splitlines(keepends=True):
        line = raw.strip()
        if line and not line.startswith(b"#"):
            token = line.replace(b",", b" ").split()[0]
            try:
                value = float(token)
            except ValueError:
                raise EventFormatError(
                    f"expected a time in {unit} at the start of line {len(values) + 1}, found {token[:40]!r}",
                    path=path, offset=offset,
                ) from None
            if not math.isfinite(value):
                raise EventFormatError(f"time {value} is not finite", path=path, offset=offset)
            values.append(value)
        offset += len(raw)
    return _checked_times(np.rint(np.array(values, dtype=np.float64) * scale).astype(np.int64), path=path)


def _times(n: int, t_us, fps, *, path=None) -> np.ndarray:
    if t_us is not None:
        t = _checked_times(np.asarray(t_us), path=path)
        if len(t) != n:
            raise EventFormatError(f"{n} frames but {len(t)} timestamps", path=path)
        return t
    if fps is None or not fps > 0:
        raise ValueError(f"give frame timestamps (t_us) or a frame rate fps > 0, found fps={fps!r}")
    return np.rint(np.arange(n) * (1e6 / fps)).astype(np.int64)


# ----------------------------------------------------------------- sources
class VideoFrames:
    """Frames of a video file decoded with OpenCV.

    Parameters
    ----------
    path
        Any container and codec OpenCV's FFmpeg backend reads.
    fps
        Frame rate to use instead of the file's timestamps (``--fps-in``), e.g. for
        slow-motion footage.
    timestamps
        Per-frame times: int64 microseconds, or a text file for :func:`read_timestamps`
        (seconds per line). Wins over ``fps``.
    transfer, white_level
        8-bit conversion (module notes).

    Timestamps, in order of preference: ``timestamps``; ``fps``; the container's
    presentation times (``CAP_PROP_POS_MSEC``); the container's frame rate.

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist.
    EventFormatError
        If OpenCV cannot open or decode it, or timestamps and frames disagree in number.
    EventOrderError
        If the timestamps do not increase.
    """

    def __init__(self, path, *, fps: float | None = None, timestamps=None, transfer: str | float = "srgb",
                 white_level: float = 255.0) -> None:
        import cv2

        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"{self.path}: no such video file")
        self.transfer, self.white_level = transfer, white_level
        _decode(np.zeros(1), transfer)  # validate the transfer early
        cap = cv2.VideoCapture(str(self.path))
        try:
            if not cap.isOpened():
                raise EventFormatError("not a video OpenCV can open", path=self.path)
            width = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
            height = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
            if width <= 0 or height <= 0:
                raise EventFormatError(f"video reports no frame size ({width}x{height})", path=self.path)
            self.container_fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
            count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        finally:
            cap.release()
        self.size = SensorSize(height, width)
        self.n_frames = count if count > 0 else None
        self.fps = fps
        if fps is not None and not fps > 0:
            raise ValueError(f"fps must be > 0, found {fps}")
        if timestamps is None:
            self.timestamps = None
        elif isinstance(timestamps, (str, os.PathLike)):
            self.timestamps = read_timestamps(timestamps)
        else:
            self.timestamps = _checked_times(np.asarray(timestamps), path=self.path)
        if self.timestamps is not None:
            self.n_frames = len(self.timestamps)

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        import cv2

        cap = cv2.VideoCapture(str(self.path))
        if not cap.isOpened():
            raise EventFormatError("not a video OpenCV can open", path=self.path)
        try:
            i = 0
            use_container = self.timestamps is None and self.fps is None
            container_times: list[float] = []
            last_t = None
            while True:
                ok, frame = cap.read()
                if not ok:
                    break
                if frame.shape[:2] != self.size.shape:
                    raise SensorSizeError(
                        f"frame {i} has size {frame.shape[0]}x{frame.shape[1]}, expected {self.size}",
                        path=self.path, index=i, unit="frame",
                    )
                if self.timestamps is not None:
                    if i >= len(self.timestamps):
                        raise EventFormatError(
                            f"the video has more frames than the {len(self.timestamps)} timestamps", path=self.path
                        )
                    t = int(self.timestamps[i])
                elif self.fps is not None:
                    t = int(round(i * 1e6 / self.fps))
                else:
                    container_times.append(cap.get(cv2.CAP_PROP_POS_MSEC))
                    if use_container and i == 1 and container_times[1] <= container_times[0]:
                        use_container = False  # backend reports no presentation times
                    if use_container or i == 0:
                        t = int(round(container_times[i] * 1000.0))
                    else:
                        if self.container_fps <= 0:
                            raise EventFormatError("the video has no timestamps nor frame rate; pass fps",
                                                   path=self.path)
                        t = int(round(i * 1e6 / self.container_fps))
                if last_t is not None and t <= last_t:
                    raise EventOrderError(
                        f"frame timestamps must increase: frame {i - 1} at {last_t} us, frame {i} at {t} us",
                        path=self.path, index=i, unit="frame",
                    )
                last_t = t
                gray = frame if frame.ndim == 2 else frame[..., :3]
                yield t, to_radiance(gray, transfer=self.transfer, white_level=self.white_level, order="bgr")
                i += 1
            if self.timestamps is not None and i != len(self.timestamps):
                raise EventFormatError(f"{i} frames but {len(self.timestamps)} timestamps", path=self.path)
        finally:
            cap.release()

    def __repr__(self) -> str:
        return f"VideoFrames({str(self.path)!r}, size={self.size}, n_frames={self.n_frames})"


def _natural_key(path: Path):
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path.name)]


class ImageFolderFrames:
    """Images of a folder in natural name order (``frame_2`` before ``frame_10``).

    Parameters
    ----------
    folder
        Folder of images (png, jpg, bmp, tiff, pgm/ppm, webp, exr). 8- and 16-bit
        images are converted as in the module notes; float images are linear
        radiance with 1.0 at white.
    timestamps
        int64 microseconds per image, or a text file (:func:`read_timestamps`,
        seconds). Without it and without ``fps``, ``folder/timestamps.txt`` is used
        when present.
    fps
        Constant frame rate instead of timestamps.
    """

    def __init__(self, folder, *, timestamps=None, fps: float | None = None, transfer: str | float = "srgb",
                 white_level: float = 255.0) -> None:
        import cv2

        self.path = Path(folder)
        if not self.path.is_dir():
            raise FileNotFoundError(f"{self.path}: no such folder")
        self.transfer, self.white_level = transfer, white_level
        _decode(np.zeros(1), transfer)
        self.files = sorted((p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES), key=_natural_key)
        if timestamps is None and fps is None and (self.path / "timestamps.txt").is_file():
            timestamps = self.path / "timestamps.txt"
        if isinstance(timestamps, (str, os.PathLike)):
            timestamps = read_timestamps(timestamps)
        self.t_us = _times(len(self.files), timestamps, fps, path=self.path)
        self.n_frames = len(self.files)
        if self.files:
            self.size = SensorSize(*self._read(0, cv2).shape[:2])
        else:
            raise EventFormatError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in the folder", path=self.path)

    def _read(self, i: int, cv2) -> np.ndarray:
        image = cv2.imread(str(self.files[i]), cv2.IMREAD_UNCHANGED | cv2.IMREAD_ANYDEPTH)
        if image is None:
            raise EventFormatError("not an image OpenCV can read", path=self.files[i], index=i, unit="frame")
        return image

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        import cv2

        for i in range(len(self.files)):
            image = self._read(i, cv2)
            if image.shape[:2] != self.size.shape:
                raise SensorSizeError(
                    f"image {i} has size {image.shape[0]}x{image.shape[1]}, expected {self.size}",
                    path=self.files[i], index=i, unit="frame",
                )
            if image.ndim == 3:
                image = image[..., :3]
            if np.issubdtype(image.dtype, np.floating):
                if image.ndim == 3:
                    image = image[..., 2] * LUMA[0] + image[..., 1] * LUMA[1] + image[..., 0] * LUMA[2]
                radiance = (image * self.white_level).astype(np.float32)
            else:
                radiance = to_radiance(image, transfer=self.transfer, white_level=self.white_level, order="bgr")
            yield int(self.t_us[i]), radiance

    def __repr__(self) -> str:
        return f"ImageFolderFrames({str(self.path)!r}, size={self.size}, n_frames={self.n_frames})"


class ArrayFrames:
    """8-bit (or 16-bit) frames in memory, (N, H, W) grey or (N, H, W, 3) RGB.

    Parameters
    ----------
    frames
        The frames; not copied.
    t_us, fps
        Timestamps (int microseconds, strictly increasing) or a constant frame rate.
    """

    def __init__(self, frames: np.ndarray, *, t_us=None, fps: float | None = None, transfer: str | float = "srgb",
                 white_level: float = 255.0, order: str = "rgb") -> None:
        frames = np.asarray(frames)
        if frames.dtype not in (np.uint8, np.uint16) or frames.ndim not in (3, 4):
            raise TypeError(f"ArrayFrames expects uint8/uint16 (N, H, W[, 3]), found {frames.dtype} {frames.shape}")
        _decode(np.zeros(1), transfer)
        self.frames, self.transfer, self.white_level, self.order = frames, transfer, white_level, order
        self.t_us = _times(len(frames), t_us, fps)
        self.size = SensorSize(*frames.shape[1:3])
        self.n_frames = len(frames)
        self.path = None

    def __iter__(self) -> Iterator[tuple[int, np.ndarray]]:
        for t, frame in zip(self.t_us, self.frames):
            yield int(t), to_radiance(frame, transfer=self.transfer, white_level=self.white_level, order=self.order)


class RadianceFrames:
    """Float HDR radiance frames in memory, (N, H, W), linear, ``>= 0``.

    Values are passed to the simulator as they are (checked there: NaN or negative
    values raise). ``aps``, if given, is an 8-bit (N, H, W) array stored as the APS
    frames instead of :func:`to_uint8` of the radiance.
    """

    def __init__(self, radiance: np.ndarray, *, t_us=None, fps: float | None = None,
                 aps: np.ndarray | None = None) -> None:
        radiance = np.asarray(radiance)
        if radiance.ndim != 3 or not np.issubdtype(radiance.dtype, np.floating):
            raise TypeError(f"RadianceFrames expects float (N, H, W), found {radiance.dtype} {radiance.shape}")
        if aps is not None and (aps.shape != radiance.shape or aps.dtype != np.uint8):
            raise TypeError(f"aps must be uint8 of shape {radiance.shape}, found {aps.dtype} {aps.shape}")
        self.radiance, self.aps = radiance, aps
        self.t_us = _times(len(radiance), t_us, fps)
        self.size = SensorSize(*radiance.shape[1:])
        self.n_frames = len(radiance)
        self.path = None

    def __iter__(self) -> Iterator[tuple]:
        for i, t in enumerate(self.t_us):
            frame = self.radiance[i].astype(np.float32, copy=False)
            if self.aps is None:
                yield int(t), frame
            else:
                yield int(t), frame, self.aps[i]


def open_frames(path, *, fps: float | None = None, timestamps=None, transfer: str | float = "srgb",
                white_level: float = 255.0):
    """A frame source for ``path``: a folder of images, a ``.npy`` / ``.npz`` array
    (uint8 frames or float radiance; an ``.npz`` holds ``frames`` and optionally
    ``t_us``), or a video file."""
    path = Path(path)
    if path.is_dir():
        return ImageFolderFrames(path, timestamps=timestamps, fps=fps, transfer=transfer, white_level=white_level)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file or folder")
    if path.suffix.lower() in (".npy", ".npz"):
        try:
            data = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise EventFormatError(f"not a readable numpy file ({exc})", path=path) from None
        if isinstance(data, np.lib.npyio.NpzFile):
            if "frames" not in data:
                raise EventFormatError(f"expected an array 'frames', found {sorted(data.files)}", path=path)
            frames = data["frames"]
            if timestamps is None and "t_us" in data:
                timestamps = data["t_us"]
        else:
            frames = data
        if isinstance(timestamps, (str, os.PathLike)):
            timestamps = read_timestamps(timestamps)
        if np.issubdtype(frames.dtype, np.floating):
            source = RadianceFrames(frames, t_us=timestamps, fps=fps)
        else:
            source = ArrayFrames(frames, t_us=timestamps, fps=fps, transfer=transfer, white_level=white_level)
        source.path = path
        return source
    return VideoFrames(path, fps=fps, timestamps=timestamps, transfer=transfer, white_level=white_level)


# --------------------------------------------------------------- upsampling
def adaptive_factor(brightness0: np.ndarray, brightness1: np.ndarray, max_step: float, max_factor: int) -> int:
    """Number of sub-intervals so that no pixel's brightness changes by more than ``max_step``."""
    change = float(np.max(np.abs(brightness1 - brightness0))) if brightness0.size else 0.0
    return int(min(max(math.ceil(change / max_step), 1), max_factor))


def interpolate_log(radiance0: np.ndarray, radiance1: np.ndarray, n: int, config: PixelConfig) -> list[np.ndarray]:
    """The ``n - 1`` radiance frames between two frames, linear in brightness ``L``, float32."""
    L0, L1 = lin_log(radiance0, config), lin_log(radiance1, config)
    return [inverse_lin_log(L0 + (k / n) * (L1 - L0), config).astype(np.float32) for k in range(1, n)]


def _flow(radiance0, radiance1, config):
    import cv2

    g0 = to_uint8(radiance0, white_level=config.white_level)
    g1 = to_uint8(radiance1, white_level=config.white_level)
    return cv2.calcOpticalFlowFarneback(g0, g1, None, 0.5, 3, 15, 3, 5, 1.2, 0)


def interpolate_flow(radiance0: np.ndarray, radiance1: np.ndarray, n: int, config: PixelConfig,
                     flow: np.ndarray | None = None) -> list[np.ndarray]:
    """The ``n - 1`` frames between two frames, warped along optical flow, float32.

    With the flow ``f`` from frame 0 to frame 1 (Farneback on the 8-bit frames), the
    frame at fraction ``a`` blends, in brightness space, frame 0 sampled at
    ``x - a f(x)`` and frame 1 sampled at ``x + (1 - a) f(x)`` with weights
    ``1 - a`` and ``a``.
    """
    import cv2

    if flow is None:
        flow = _flow(radiance0, radiance1, config)
    L0 = lin_log(radiance0, config).astype(np.float32)
    L1 = lin_log(radiance1, config).astype(np.float32)
    h, w = L0.shape
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    out = []
    for k in range(1, n):
        a = k / n
        w0 = cv2.remap(L0, gx - a * flow[..., 0], gy - a * flow[..., 1], cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE)
        w1 = cv2.remap(L1, gx + (1 - a) * flow[..., 0], gy + (1 - a) * flow[..., 1], cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE)
        out.append(inverse_lin_log((1 - a) * w0 + a * w1, config).astype(np.float32))
    return out


class Upsampler:
    """Sub-frames between consecutive frames (module notes).

    Parameters
    ----------
    mode
        ``"none"`` (or None), ``"adaptive"`` or ``"flow"``.
    config
        The pixel model (thresholds, lin-log, filter).
    threshold
        The threshold the step is measured against (the smaller nominal one), log units.
    fraction
        Largest brightness change per sub-frame, as a fraction of ``threshold``.
    max_factor
        Most sub-intervals per frame interval (bounds the work at scene cuts).
    max_flow_px
        Largest motion per sub-frame in ``"flow"`` mode, pixels.
    """

    def __init__(self, mode: str | None, config: PixelConfig, threshold: float, *, fraction: float = 0.5,
                 max_factor: int = 64, max_flow_px: float = 1.0) -> None:
        mode = "none" if mode is None else mode
        if mode not in UPSAMPLE_MODES:
            raise ValueError(f"upsample must be one of {', '.join(UPSAMPLE_MODES)} or None, found {mode!r}")
        if not 0 < fraction or max_factor < 1 or not max_flow_px > 0:
            raise ValueError("need fraction > 0, max_factor >= 1 and max_flow_px > 0")
        self.mode, self.config, self.fraction = mode, config, fraction
        self.max_step = fraction * threshold
        self.max_factor, self.max_flow_px = int(max_factor), max_flow_px

    @property
    def active(self) -> bool:
        return self.mode == "flow" or (self.mode == "adaptive" and self.config.cutoff_hz > 0)

    def __call__(self, t0: int, radiance0: np.ndarray, t1: int, radiance1: np.ndarray) -> Sequence[tuple]:
        """``[(t, radiance), ...]`` strictly between ``t0`` and ``t1`` (empty when not needed)."""
        if not self.active or t1 - t0 < 2:
            return []
        limit = min(self.max_factor, t1 - t0)
        n = adaptive_factor(lin_log(radiance0, self.config), lin_log(radiance1, self.config), self.max_step, limit)
        if self.mode == "flow":
            flow = _flow(radiance0, radiance1, self.config)
            speed = float(np.sqrt((flow**2).sum(axis=2)).max()) if flow.size else 0.0
            n = int(min(max(n, math.ceil(speed / self.max_flow_px)), limit))
            frames = interpolate_flow(radiance0, radiance1, n, self.config, flow) if n > 1 else []
        else:
            frames = interpolate_log(radiance0, radiance1, n, self.config) if n > 1 else []
        times = [t0 + int(round(k * (t1 - t0) / n)) for k in range(1, n)]
        return list(zip(times, frames))
