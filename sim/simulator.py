"""Streaming simulation: frames in, :class:`~evvpr.events.Events` out (model in :mod:`sim.pixel`).

:class:`EventSimulator` holds the state of every pixel and turns one frame at a time
into the events of the interval since the previous frame. :func:`simulate` adds
upsampling and yields one chunk per input frame; :func:`simulate_windows` simulates
only around requested sample times. :mod:`sim.files` writes simulations to files.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from evvpr.errors import EventFormatError, EventOrderError, SensorSizeError
from evvpr.events import Events, SensorSize, concatenate
from sim.frames import Upsampler
from sim.noise import draw_thresholds, leak_phase, leak_rates, shot_counts, shot_events, shot_table
from sim.pixel import PixelConfig, compact, crossings, crossings_refractory, lowpass_decay, signal_pass, sort_events

__all__ = ["EventSimulator", "simulate", "simulate_windows", "Windows"]

_NEVER = np.iinfo(np.int64).min // 4
_MAX_INTERVAL_US = np.iinfo(np.int32).max - 1  # event offsets within an interval are int32
_NONE_F32 = np.empty(0, np.float32)
_NONE_F64 = np.empty(0, np.float64)
_NONE_I64 = np.empty(0, np.int64)


class EventSimulator:
    """The pixel array of a simulated DVS, stepped frame by frame.

    Parameters
    ----------
    size
        Sensor size; every radiance frame must have shape ``size.shape``.
    config
        The pixel model.
    rng
        Draws the sensor once here (thresholds, hot pixels, leak rates, in that
        order), then the leak phases at the first frame and shot noise at every step.

    Attributes
    ----------
    threshold_on, threshold_off
        Per-pixel thresholds, float64 (H, W).
    leak_rate_hz
        Per-pixel leak rate (hot pixels included), float64 (H, W), or None.
    hot_pixels
        Boolean (H, W) mask, or None.
    """

    def __init__(self, size: SensorSize, config: PixelConfig, *, rng: np.random.Generator) -> None:
        if not isinstance(size, SensorSize):
            raise SensorSizeError(f"size must be a SensorSize, found {size!r}")
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, found {type(rng).__name__}")
        self.size, self.config, self.rng = size, config, rng
        shape = size.shape
        self.threshold_on, self.threshold_off = draw_thresholds(shape, config, rng=rng)
        self.leak_rate_hz, self.hot_pixels = leak_rates(shape, config, rng=rng)
        self._con = self.threshold_on.reshape(-1)
        self._coff = self.threshold_off.reshape(-1)
        if self.leak_rate_hz is None:
            self._leak = np.empty(0)
        else:
            self._leak = (self.leak_rate_hz * self.threshold_on * 1e-6).reshape(-1)  # log units per us
        if config.shot_rate_hz > 0:
            self._shot_tables = (shot_table(config.threshold_on / self.threshold_on),
                                 shot_table(config.threshold_off / self.threshold_off))
        level = config.lin_log_level
        self._level = np.float32(level if level > 0 else -np.inf)
        self._slope = np.float32(math.log(level) / level if level > 0 else 0.0)
        if config.threshold_sigma == 0:  # one value for all pixels: less memory traffic
            self._con, self._coff = self._con[:1].copy(), self._coff[:1].copy()
        n = size.height * size.width
        self._prev = np.zeros(n, np.float32)
        self._next = np.zeros(n, np.float32)
        self._flag = np.zeros(n, np.bool_)
        self._active = np.empty(n, np.int32)
        self._logs = np.empty(n, np.float32)
        self._decay = np.empty(n, np.float32)
        self._scratch = (np.empty(n, np.int32), np.empty(n), np.empty(n), np.empty(n))
        self._empty = Events.empty(size)
        cap = 1 << 16
        self._off = np.empty(cap, np.int32)
        self._x = np.empty(cap, np.uint16)
        self._y = np.empty(cap, np.uint16)
        self._p = np.empty(cap, np.int8)
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget the brightness state (the sensor itself is kept); the next
        :meth:`step` initialises it again and returns no events."""
        self.t_us: int | None = None
        self.n_frames = 0
        self._ref = None
        self._tblock = _NONE_I64

    @property
    def min_threshold(self) -> float:
        """Smallest ON or OFF threshold of any pixel, log units."""
        return float(min(self.threshold_on.min(), self.threshold_off.min()))

    def _check(self, t_us, radiance, index: int | None = None) -> tuple[int, np.ndarray]:
        index = self.n_frames if index is None else index
        try:
            t = operator.index(t_us)
        except TypeError:
            raise TypeError(f"t_us must be an integer number of microseconds, found {t_us!r}") from None
        frame = np.asarray(radiance)
        if frame.shape != self.size.shape:
            raise SensorSizeError(
                f"frame {index} has shape {frame.shape}, expected {self.size.shape} (sensor {self.size})",
                index=index, unit="frame",
            )
        if not (np.issubdtype(frame.dtype, np.floating) or np.issubdtype(frame.dtype, np.integer)):
            raise TypeError(f"radiance must be a real array, found {frame.dtype}")
        frame = frame.astype(np.float32, copy=False)
        if not (frame.min() >= 0 and frame.max() < np.inf):  # NaN fails too
            self._bad(frame, index)
        if self.t_us is not None and t <= self.t_us:
            raise EventOrderError(
                f"frame times must increase: frame {index} at {t} us after {self.t_us} us", index=index, unit="frame"
            )
        if self.t_us is not None and t - self.t_us > _MAX_INTERVAL_US:
            raise ValueError(f"frame {index} comes {t - self.t_us} us after the previous one; the most is "
                             f"{_MAX_INTERVAL_US} us (35 minutes)")
        return t, frame

    def step(self, t_us: int, radiance: np.ndarray) -> Events:
        """Advance to ``t_us`` with a new radiance frame; the events in ``(t_prev, t_us]``.

        Parameters
        ----------
        t_us
            Frame time, int microseconds, later than the previous frame's.
        radiance
            Linear radiance, (H, W), finite and ``>= 0``.

        Returns
        -------
        Events
            Sorted by time (stable); empty on the first frame, which only sets the state.

        Raises
        ------
        SensorSizeError, EventFormatError, EventOrderError
            For a frame of the wrong shape, with NaN / infinite / negative values, or
            not later than the previous one (``index`` is the frame number). The state
            is unchanged then.
        """
        t, frame = self._check(t_us, radiance)
        return self._advance(t, frame)

    def _advance(self, t: int, frame: np.ndarray) -> Events:
        """:meth:`step` for a frame that passed :meth:`_check`."""
        flat = frame.reshape(-1)
        config = self.config
        first = self.t_us is None
        t0 = t if first else self.t_us
        dt = t - t0
        logs = self._logs
        if self._level > 0:
            np.log(np.maximum(flat, self._level, out=logs), out=logs)
        else:
            np.log(np.add(flat, np.float32(config.log_eps), out=logs), out=logs)
        decay = self._decay if (config.cutoff_hz > 0 and not first) else _NONE_F32
        if decay.size:
            lowpass_decay(flat, dt, config, out=decay)
        if first:
            signal_pass(flat, logs, self._level, self._slope, self._prev, decay, np.zeros(flat.size),
                        self._con, self._coff, _NONE_F64, _NONE_I64, t0, dt, self._next, self._flag)
            self._prev, self._next = self._next, self._prev
            self._ref = self._prev.astype(np.float64)
            if self.leak_rate_hz is not None:
                self._ref -= leak_phase(self.threshold_on, self.leak_rate_hz, rng=self.rng).reshape(-1)
            if config.refractory_us > 0:
                self._tblock = np.full(flat.size, _NEVER, np.int64)
            self.t_us, self.n_frames = t, 1
            return self._empty
        signal_pass(flat, logs, self._level, self._slope, self._prev, decay, self._ref, self._con, self._coff,
                    self._leak, self._tblock, t0, dt, self._next, self._flag)
        count = 0
        n_active = compact(self._flag, self._active)
        if n_active:
            active = self._active[:n_active]
            if config.refractory_us == 0:
                while True:
                    count = crossings(active, self._prev, self._next, self._ref, self._con, self._coff, self._leak,
                                      self.size.width, t0, dt, *self._scratch, self._off, self._x, self._y, self._p)
                    if count >= 0:
                        break
                    self._grow(0, -count)
            else:
                start = 0
                while True:
                    start, count = crossings_refractory(
                        active, self._prev, self._next, self._ref, self._con, self._coff, self._leak, self._tblock,
                        config.refractory_us, self.size.width, t0, dt, self._off, self._x, self._y, self._p,
                        start, count)
                    if start == active.size:
                        break
                    self._grow(count)
        self._prev, self._next = self._next, self._prev
        if config.shot_rate_hz > 0:  # a shot event also resets its pixel's reference (v2e)
            counts = shot_counts(*self._shot_tables, dt, config, rng=self.rng)
            if count + sum(counts) > self._off.size:
                self._grow(count, count + sum(counts))
            count = shot_events(frame, *self._shot_tables, counts, dt, config, rng=self.rng, width=self.size.width,
                                ref=self._ref, signal=self._prev, out_off=self._off, out_x=self._x, out_y=self._y,
                                out_p=self._p, count=count)
        self.t_us = t
        self.n_frames += 1
        if count == 0:
            return self._empty
        return Events(*sort_events(self._off, self._x, self._y, self._p, count, t0, dt), self.size)

    def _bad(self, frame: np.ndarray, index: int):
        bad = ~np.isfinite(frame) | (frame < 0)
        j = int(np.flatnonzero(bad.reshape(-1))[0])
        y, x = divmod(j, self.size.width)
        raise EventFormatError(
            f"frame {index}: radiance must be finite and >= 0, found {frame.reshape(-1)[j]} at x={x}, y={y}",
            index=index, unit="frame",
        )

    def _grow(self, keep: int, need: int = 0) -> None:
        cap = max(2 * self._off.size, need)
        for name in ("_off", "_x", "_y", "_p"):
            old = getattr(self, name)
            new = np.empty(cap, old.dtype)
            new[:keep] = old[:keep]
            setattr(self, name, new)

    def __repr__(self) -> str:
        return f"EventSimulator(size={self.size}, t_us={self.t_us}, frames={self.n_frames})"


# ------------------------------------------------------------------ streaming
def _items(frames: Iterable) -> Iterator[tuple[int, np.ndarray, np.ndarray | None]]:
    for item in frames:
        if len(item) == 3:
            yield item[0], item[1], item[2]
        elif len(item) == 2:
            yield item[0], item[1], None
        else:
            raise TypeError(f"frame items must be (t_us, radiance) or (t_us, radiance, aps), found {len(item)} values")


class _Stepper:
    """A simulator with upsampling between input frames."""

    def __init__(self, size, config, rng, upsample, fraction, max_factor):
        self.sim = EventSimulator(size, config, rng=rng)
        nominal = min(config.threshold_on, config.threshold_off)
        self.upsampler = Upsampler(upsample, config, nominal, fraction=fraction, max_factor=max_factor)
        self.last: tuple[int, np.ndarray] | None = None
        self.steps = 0

    def reset(self) -> None:
        self.sim.reset()
        self.last = None

    def advance(self, t_us: int, radiance: np.ndarray, index: int) -> Events:
        t, frame = self.sim._check(t_us, radiance, index)  # errors name the input frame
        if self.last is None:
            out = self.sim._advance(t, frame)
            self.last = (t, frame)
            self.steps += 1
            return out
        parts = [self.sim._advance(ts, r) for ts, r in self.upsampler(*self.last, t, frame)]
        parts.append(self.sim._advance(t, frame))
        self.steps += len(parts)
        self.last = (t, frame)
        return parts[0] if len(parts) == 1 else concatenate(parts, self.sim.size)


def simulate(
    frames: Iterable[tuple[int, np.ndarray]],
    size: SensorSize,
    config: PixelConfig,
    *,
    rng: np.random.Generator,
    upsample: str | None = "adaptive",
    upsample_fraction: float = 0.5,
    max_upsample: int = 64,
) -> Iterator[Events]:
    """Events of a frame sequence, one :class:`Events` per input frame interval.

    Parameters
    ----------
    frames
        ``(t_us, radiance)`` (or ``(t_us, radiance, aps)``) items, at least two.
    size, config, rng
        As for :class:`EventSimulator`.
    upsample
        ``"adaptive"``, ``"flow"`` or None; see :class:`sim.frames.Upsampler`.
    upsample_fraction, max_upsample
        Largest brightness step per sub-frame (fraction of the smaller nominal
        threshold) and most sub-frames per interval.

    Yields
    ------
    Events
        The events in ``(t_{i-1}, t_i]`` for ``i = 1 .. N - 1``.

    Raises
    ------
    EventFormatError
        Fewer than two frames, or a frame with NaN / negative values.
    EventOrderError, SensorSizeError
        Non-increasing times, or a frame of another size.
    """
    stepper = _Stepper(size, config, rng, upsample, upsample_fraction, max_upsample)
    n = 0
    for t, radiance, _ in _items(frames):
        events = stepper.advance(t, radiance, n)
        if n:
            yield events
        n += 1
    if n < 2:
        raise EventFormatError(f"simulation needs at least two frames, found {n}")


@dataclass(frozen=True)
class Windows:
    """Simulate only ``[t - window_us, t)`` before each sample time ``t``.

    Parameters
    ----------
    sample_times_us
        Sample times, int microseconds, strictly increasing.
    window_us
        Length of the event window before each sample.
    warmup_us
        Simulated, discarded time before each window, so that reference levels
        (and the low-pass filter) settle; a simulation starts at the last frame at
        or before ``t - window_us - warmup_us``.
    """

    sample_times_us: Sequence[int]
    window_us: int = 50_000
    warmup_us: int = 200_000

    def __post_init__(self) -> None:
        t = np.asarray(self.sample_times_us, dtype=np.int64)
        if t.ndim != 1 or (t.size > 1 and np.diff(t).min() <= 0):
            raise EventOrderError("window sample times must be a strictly increasing sequence")
        if self.window_us <= 0 or self.warmup_us < 0:
            raise ValueError(f"need window_us > 0 and warmup_us >= 0, found {self.window_us}, {self.warmup_us}")
        object.__setattr__(self, "sample_times_us", t)

    def spans(self) -> np.ndarray:
        """Merged ``[start, end]`` spans to simulate, int64 (K, 2)."""
        starts = self.sample_times_us - self.window_us - self.warmup_us
        ends = self.sample_times_us
        merged: list[list[int]] = []
        for s, e in zip(starts.tolist(), ends.tolist()):
            if merged and s <= merged[-1][1]:
                merged[-1][1] = max(merged[-1][1], e)
            else:
                merged.append([s, e])
        return np.array(merged, dtype=np.int64).reshape(-1, 2)


def simulate_windows(
    frames: Iterable[tuple[int, np.ndarray]],
    size: SensorSize,
    config: PixelConfig,
    windows: Windows,
    *,
    rng: np.random.Generator,
    upsample: str | None = "adaptive",
    upsample_fraction: float = 0.5,
    max_upsample: int = 64,
) -> Iterator[tuple[int, Events]]:
    """``(sample_time_us, events in [t - window_us, t))`` for each sample time.

    Frame intervals that touch no span of :meth:`Windows.spans` are skipped without
    simulation; the state is reset across such gaps (the sensor is kept). A sample
    time after the last frame gets the events up to the last frame.
    """
    stepper = _Stepper(size, config, rng, upsample, upsample_fraction, max_upsample)
    spans = windows.spans()
    samples = windows.sample_times_us.tolist()
    k = 0  # next sample
    pending: list[Events] = []
    previous: tuple[int, np.ndarray] | None = None
    index = 0

    def emit(upto: int | None):
        nonlocal k, pending
        while k < len(samples) and (upto is None or samples[k] <= upto):
            t_s = samples[k]
            chunk = concatenate(pending, size) if pending else Events.empty(size)
            yield t_s, chunk.window(t_s - windows.window_us, t_s)
            k += 1
            if k < len(samples):
                keep = chunk.window(samples[k] - windows.window_us, np.iinfo(np.int64).max)
                pending = [keep] if len(keep) else []

    for t, radiance, _ in _items(frames):
        t = int(t)
        if previous is not None and t <= previous[0]:
            raise EventOrderError(f"frame times must increase: frame {index} at {t} us after {previous[0]} us",
                                  index=index, unit="frame")
        if previous is not None:
            t0 = previous[0]
            j = int(np.searchsorted(spans[:, 1], t0, side="left")) if len(spans) else 0
            touches = j < len(spans) and spans[j, 0] <= t  # interval [t0, t] meets span j
            if touches:
                if stepper.last is None:
                    stepper.advance(previous[0], previous[1], index - 1)
                events = stepper.advance(t, radiance, index)
                if len(events):
                    pending.append(events)
            elif stepper.last is not None:
                stepper.reset()
        yield from emit(t)
        previous = (t, radiance)
        index += 1
        if k >= len(samples):
            break
    yield from emit(None)
