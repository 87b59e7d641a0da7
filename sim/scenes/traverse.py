"""One drive along the route: trajectory, GPS, events, APS frames and edges.

Each traverse drives the same route in its own way: a lateral offset in the
lane with a slow wander, yaw jitter (steering and body motion), a little pitch
from the road, and a speed profile of its own. The car reaches the same
*places* (arc lengths ``s_k`` along the route) at different times ``t_k``; at
each place the camera gives

- the events of the window ``[t_k - window_us, t_k)``, simulated from the HDR
  luminance (after the lens) with :class:`sim.simulator.EventSimulator`, after a
  warm-up that is simulated and discarded (the sensor is reset before each
  warm-up and kept, so its mismatch stays the same for the whole traverse);
- an APS frame with its exposure centred at ``t_k``;
- ground-truth edges at ``t_k`` (:func:`sim.scenes.camera.ground_truth_edges`);
- the true camera pose.

GPS fixes come at ``gps_hz`` along the whole drive, with a slowly wandering
bias plus white noise, converted to WGS84 in the route's UTM zone.

Files: the events, APS frames and GPS go to ``<name>.h5`` through
:class:`evvpr.io.h5.H5Writer`; the edges and poses go to ``<name>_edges.h5``
(``/edges/t_us`` int64 (N,), ``/edges/data`` uint8 (N, H, W) with 1 on an
edge, ``/poses/...``), written to a temporary file and renamed.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from evvpr.errors import DestinationExistsError
from evvpr.events import Events, concatenate
from evvpr.io.atomic import atomic_output
from evvpr.io.source import Chunk, Frames, Gps
from sim.scenes.camera import (
    DAVIS346,
    ApsConfig,
    EdgeConfig,
    Intrinsics,
    aps_frame,
    auto_exposure,
    exposure_average,
    fixed_pattern,
    ground_truth_edges,
    optics,
)
from sim.scenes.conditions import get_condition
from sim.scenes.render import Pose, Renderer, make_cars, rain_streaks
from sim.scenes.route import Layout, Route

__all__ = ["TraverseSpec", "DriveSettings", "Trajectory", "make_trajectory", "make_gps", "drive", "Sample"]


@dataclass(frozen=True)
class TraverseSpec:
    """How one traverse drives.

    Parameters
    ----------
    name
        Traverse name (file stem).
    condition
        Name of its :class:`~sim.scenes.conditions.Condition`.
    lateral_offset_m
        Offset from the centre of the own lane, metres (left positive).
    yaw_jitter_deg
        RMS of the slow yaw deviation from the direction of travel, degrees.
    mean_speed_mps
        Mean speed, m/s.
    speed_variation
        Relative amplitude of the speed changes.
    seed
        Seed of this traverse's random draws (trajectory, GPS noise, cars, sensor).
    """

    name: str
    condition: str
    lateral_offset_m: float
    yaw_jitter_deg: float
    mean_speed_mps: float
    speed_variation: float
    seed: int


@dataclass(frozen=True)
class DriveSettings:
    """Sampling of a traverse.

    Parameters
    ----------
    place_s_m
        Arc lengths of the places sampled, metres, increasing.
    window_us, warmup_us
        Event window before each sample time, and the discarded warm-up before it.
    window_after_us
        Event window after each sample time (0: the events end at the APS frame; set
        it to centre the events on the frame, as a centred representation window
        ``[t - dt, t + dt)`` expects). The frame and the ground truth stay at ``t``.
    render_hz
        Rate of the rendered radiance frames inside windows.
    gps_hz, gps_sigma_m, gps_bias_m
        GPS rate, white noise and slowly wandering bias (RMS, metres).
    pixel
        Name of the :func:`sim.pixel.preset` of the event pixels.
    event_gain
        Simulator radiance per cd/m^2 (the simulator's 8-bit white, 255, is then
        ``255 / event_gain`` cd/m^2).
    """

    place_s_m: tuple[float, ...]
    window_us: int = 30_000
    warmup_us: int = 10_000
    window_after_us: int = 0
    render_hz: float = 1000.0
    gps_hz: float = 5.0
    gps_sigma_m: float = 0.5
    gps_bias_m: float = 1.5
    pixel: str = "davis346"
    event_gain: float = 25.0
    aps: ApsConfig = ApsConfig()
    edges: EdgeConfig = EdgeConfig()
    intrinsics: Intrinsics = DAVIS346

    def __post_init__(self) -> None:
        if not self.window_us > 0:
            raise ValueError(f"window_us must be > 0 us, found {self.window_us}")
        for name in ("warmup_us", "window_after_us"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0 us, found {getattr(self, name)}")
        if not self.render_hz > 0:
            raise ValueError(f"render_hz must be > 0, found {self.render_hz}")


@dataclass(frozen=True, eq=False)
class Trajectory:
    """The car's path, sampled every ``sample_interval_us`` (:func:`make_trajectory`) on its own clock.

    Arrays (N,): ``t_us`` int64, arc length ``s_m``, lateral offset ``d_m``
    (left of the route), camera position ``xy`` (N, 2) in UTM metres, optical-axis
    ``yaw`` (radians, unwrapped) and ``pitch_px``.
    """

    t_us: np.ndarray
    s_m: np.ndarray
    d_m: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    pitch_px: np.ndarray

    def pose(self, t_us: int, height_m: float = DAVIS346.height_m) -> Pose:
        """The camera pose at ``t_us`` (linear interpolation)."""
        t = float(t_us)
        x = np.interp(t, self.t_us, self.xy[:, 0])
        y = np.interp(t, self.t_us, self.xy[:, 1])
        return Pose(float(x), float(y), float(np.interp(t, self.t_us, self.yaw)),
                    float(np.interp(t, self.t_us, self.s_m)), height_m, float(np.interp(t, self.t_us, self.pitch_px)))

    def time_at(self, s_m: np.ndarray) -> np.ndarray:
        """Times (int64 us) when the car passes arc lengths ``s_m``."""
        return np.rint(np.interp(s_m, self.s_m, self.t_us)).astype(np.int64)

    @property
    def duration_us(self) -> int:
        return int(self.t_us[-1] - self.t_us[0])


def _smooth(t_s: np.ndarray, rng: np.random.Generator, periods: tuple[float, ...]) -> np.ndarray:
    """Zero-mean unit-RMS smooth random signal: random-phase sinusoids of the given periods."""
    out = np.zeros_like(t_s)
    for p in periods:
        out += np.sin(2 * np.pi * t_s / (p * rng.uniform(0.8, 1.25)) + rng.uniform(0, 2 * np.pi))
    return out / np.sqrt(len(periods) / 2)


def make_trajectory(route: Route, spec: TraverseSpec, *, lane_m: float, s_start_m: float, s_end_m: float,
                    rng: np.random.Generator, sample_interval_us: int = 10_000) -> Trajectory:
    """Drive ``route`` from ``s_start_m`` to ``s_end_m`` as ``spec`` says.

    Parameters
    ----------
    route
        The route.
    spec
        Offset, jitter and speed of this traverse.
    lane_m
        Lateral position of the own lane's centre (left of the route centre line, metres).
    s_start_m, s_end_m
        Arc lengths where the drive starts and ends.
    rng
        Source of the speed, wander and jitter phases.
    sample_interval_us
        Time between the trajectory's samples (not the rendered frames' interval).
    """
    v_mean = spec.mean_speed_mps
    n_max = int((s_end_m - s_start_m) / (0.3 * v_mean) / (sample_interval_us * 1e-6)) + 2
    t_s = np.arange(n_max) * (sample_interval_us * 1e-6)
    speed = v_mean * (1 + spec.speed_variation * _smooth(t_s, rng, (25.0, 9.0)))
    speed = np.maximum(speed, 0.3 * v_mean)
    s = s_start_m + np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * sample_interval_us * 1e-6)])
    n = int(np.searchsorted(s, s_end_m)) + 1
    t_s, s = t_s[:n], s[:n]
    d = lane_m + spec.lateral_offset_m + 0.15 * _smooth(t_s, rng, (11.0, 5.0))
    xy = route.offset(s, d)
    _, heading = route.at(s)
    dd_ds = np.gradient(d, s) if len(s) > 1 else np.zeros_like(s)
    yaw = heading + np.arctan(dd_ds) + np.radians(spec.yaw_jitter_deg) * _smooth(t_s, rng, (6.0, 2.5, 1.1))
    pitch = 0.8 * _smooth(t_s, rng, (1.7, 0.6))
    t_us = np.rint(t_s * 1e6).astype(np.int64)
    return Trajectory(t_us, s, d, xy, yaw, pitch)


def make_gps(traj: Trajectory, route: Route, *, rate_hz: float, sigma_m: float, bias_m: float,
             rng: np.random.Generator) -> Gps:
    """GPS fixes at ``rate_hz`` along ``traj`` with noise, in WGS84 and the route's UTM zone.

    The error is a first-order Gauss-Markov bias (RMS ``bias_m``, correlation time
    30 s) plus white noise (RMS ``sigma_m``), independently in easting and
    northing. ``easting_m``/``northing_m`` are the noisy fix; ``lat_deg``/``lon_deg``
    are the same point in WGS84.
    """
    if not rate_hz > 0:
        raise ValueError(f"GPS rate must be positive, found {rate_hz} Hz")
    step = int(round(1e6 / rate_hz))
    t = np.arange(traj.t_us[0], traj.t_us[-1] + 1, step, dtype=np.int64)
    x = np.interp(t, traj.t_us, traj.xy[:, 0])
    y = np.interp(t, traj.t_us, traj.xy[:, 1])
    a = np.exp(-step * 1e-6 / 30.0)
    bias = np.zeros((len(t), 2))
    bias[0] = bias_m * rng.standard_normal(2)
    drive = bias_m * np.sqrt(1 - a * a) * rng.standard_normal((len(t), 2))
    for i in range(1, len(t)):
        bias[i] = a * bias[i - 1] + drive[i]
    e = x + bias[:, 0] + sigma_m * rng.standard_normal(len(t))
    n = y + bias[:, 1] + sigma_m * rng.standard_normal(len(t))
    lat, lon = route.to_latlon(np.stack([e, n], axis=1))
    return Gps(t, lat, lon, e, n, route.utm_zone)


@dataclass(frozen=True)
class Sample:
    """What one place gave: its time, pose and counts."""

    t_us: int
    s_m: float
    x: float
    y: float
    yaw: float
    n_events: int
    exposure_us: int


def _write_edges(path: Path, t_us: np.ndarray, edges: np.ndarray, poses: list[Sample], attrs: dict,
                 overwrite: bool) -> None:
    """Edges and poses into ``path`` via a temporary sibling file and a rename."""
    import h5py

    with atomic_output(path, overwrite=overwrite) as tmp, h5py.File(tmp, "w") as f:
        f.attrs.update(attrs)
        g = f.create_group("edges")
        g.create_dataset("t_us", data=t_us.astype(np.int64))
        g.create_dataset("data", data=edges, chunks=(1, *edges.shape[1:]) if len(edges) else None,
                         compression="gzip", compression_opts=4)
        g.attrs["values"] = "1 on an edge, 0 elsewhere"
        p = f.create_group("poses")
        p.create_dataset("t_us", data=np.array([q.t_us for q in poses], np.int64))
        p.create_dataset("s_m", data=np.array([q.s_m for q in poses], np.float64))
        p.create_dataset("easting_m", data=np.array([q.x for q in poses], np.float64))
        p.create_dataset("northing_m", data=np.array([q.y for q in poses], np.float64))
        p.create_dataset("yaw_rad", data=np.array([q.yaw for q in poses], np.float64))
        p.create_dataset("exposure_us", data=np.array([q.exposure_us for q in poses], np.int64))


def drive(
    layout: Layout,
    spec: TraverseSpec,
    settings: DriveSettings,
    path: str | os.PathLike[str],
    edges_path: str | os.PathLike[str],
    *,
    overwrite: bool = False,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict:
    """Simulate one traverse and write its two files.

    Parameters
    ----------
    layout
        The world.
    spec
        The traverse.
    settings
        Places, windows, rates and the sensor.
    path, edges_path
        Destinations of the events file and of the edges file.
    overwrite
        Replace existing files.
    progress
        Called as ``progress(name, places_done, places_total)``.

    Returns
    -------
    dict
        Summary for the manifest: counts, sample times and arc lengths, duration.
    """
    from evvpr.io.h5 import H5Writer
    from sim.pixel import preset
    from sim.simulator import EventSimulator

    path, edges_path = Path(path), Path(edges_path)
    for p in (path, edges_path):
        if p.exists() and not overwrite:
            raise DestinationExistsError("exists; pass overwrite=True (--overwrite) to replace it", path=p)
    condition = get_condition(spec.condition)
    cam = settings.intrinsics
    size = cam.size
    route = layout.route
    places = np.asarray(settings.place_s_m, dtype=np.float64)
    rng_traj, rng_gps, rng_cars, rng_sensor, rng_aps, rng_rain = (
        np.random.default_rng([spec.seed, k]) for k in range(6))
    lane = 0.5 * (layout.street.road_half_m - layout.street.parking_m)
    s_start = max(places[0] - 15.0, 0.0)
    s_end = min(places[-1] + 5.0, route.length_m)
    traj = make_trajectory(route, spec, lane_m=lane, s_start_m=s_start, s_end_m=s_end, rng=rng_traj)
    gps = make_gps(traj, route, rate_hz=settings.gps_hz, sigma_m=settings.gps_sigma_m, bias_m=settings.gps_bias_m,
                   rng=rng_gps)
    cars = make_cars(layout, condition, rng=rng_cars, duration_s=traj.duration_us * 1e-6,
                     mean_speed_mps=spec.mean_speed_mps)
    renderer = Renderer(layout, condition, intrinsics=cam, cars=cars, seed=spec.seed)
    sim = EventSimulator(size, preset(settings.pixel), rng=rng_sensor)
    gain = fixed_pattern(size, rng=rng_aps, config=settings.aps)
    t_samples = traj.time_at(places)
    if np.any(np.diff(t_samples) <= 0):
        raise ValueError("places must be passed at increasing times; space them further apart")
    dt = int(round(1e6 / settings.render_hz))
    n_warm = int(np.ceil(settings.warmup_us / dt))
    n_win = int(np.ceil(settings.window_us / dt))
    n_after = int(np.ceil(settings.window_after_us / dt))
    edges = np.zeros((len(places), *size.shape), np.uint8)
    frames = np.zeros((len(places), *size.shape), np.uint8)
    samples: list[Sample] = []
    attrs = {"traverse": spec.name, "condition": condition.name, "seed": spec.seed, "pixel_preset": settings.pixel,
             "event_gain": settings.event_gain, "window_us": settings.window_us,
             "window_after_us": settings.window_after_us, "warmup_us": settings.warmup_us,
             "render_hz": settings.render_hz}
    n_events = 0
    edges_written = False
    try:
        with H5Writer(path, size, sensor="DAVIS346 (evvpr synthetic)", source_file=f"evvpr synth {spec.name}",
                      overwrite=overwrite, attrs=attrs) as writer:
            writer.append(Chunk(gps=gps))
            for k, t_k in enumerate(t_samples.tolist()):
                t_win = t_k - settings.window_us
                times = t_k + dt * np.arange(-(n_warm + n_win), n_after + 1, dtype=np.int64)
                sim.reset()
                parts: list[Events] = []
                renders: list[tuple[int, np.ndarray]] = []
                for t in times.tolist():
                    pose = traj.pose(t, cam.height_m)
                    clean = optics(renderer.render(pose, t * 1e-6))
                    seen = clean
                    if condition.rain > 0:
                        seen = rain_streaks(clean, rain=condition.rain, rng=rng_rain,
                                            level=0.15 * condition.sky_horizon_cdm2)
                    if settings.aps.motion_blur and t <= t_k:
                        renders.append((t, seen))
                    if t == t_k:  # the APS frame and the ground truth are taken here
                        clean_k, seen_k = clean, seen
                    events = sim.step(t, seen * np.float32(settings.event_gain))
                    if t > t_win and len(events):
                        parts.append(events)
                t_end = t_k + settings.window_after_us
                window = concatenate(parts, size).window(t_win, t_end) if parts else Events.empty(size)
                exposure = auto_exposure(seen_k, config=settings.aps, ev=condition.aps_ev)
                if settings.aps.motion_blur:
                    seen_k = exposure_average(renders, t_k, exposure)
                frames[k] = aps_frame(seen_k, exposure_us=exposure, rng=rng_aps, config=settings.aps, gain=gain)
                edges[k] = ground_truth_edges(clean_k, config=settings.edges)
                writer.append(Chunk(events=window, frames=Frames(np.array([t_k], np.int64), frames[k:k + 1])))
                n_events += len(window)
                pose = traj.pose(t_k, cam.height_m)
                samples.append(Sample(int(t_k), float(places[k]), pose.x, pose.y, pose.yaw, len(window), exposure))
                if progress is not None:
                    progress(spec.name, k + 1, len(places))
            # The edges file is committed just before the events file, so a finished
            # events file always has its edges beside it.
            _write_edges(edges_path, t_samples, edges, samples, attrs, overwrite)
            edges_written = True
    except BaseException:
        if edges_written:  # the events file failed after its edges were committed
            edges_path.unlink(missing_ok=True)
        raise
    return {
        "name": spec.name,
        "condition": condition.name,
        "file": path.name,
        "edges_file": edges_path.name,
        "seed": spec.seed,
        "lateral_offset_m": spec.lateral_offset_m,
        "yaw_jitter_deg": spec.yaw_jitter_deg,
        "mean_speed_mps": spec.mean_speed_mps,
        "duration_us": traj.duration_us,
        "n_events": n_events,
        "n_frames": len(places),
        "n_gps": len(gps),
        "n_edges": len(places),
        "sample_t_us": t_samples.tolist(),
        "sample_s_m": places.tolist(),
        "exposure_us": [q.exposure_us for q in samples],
        "events_per_sample": [q.n_events for q in samples],
    }
