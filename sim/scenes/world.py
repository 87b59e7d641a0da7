"""The synthetic Brisbane-style world, end to end: :func:`synth`.

``synth(outdir, size="tiny", seed=0)`` draws a route and its street (seeded),
drives it once per condition (by default Brisbane-Event-VPR's six traverses),
and writes into ``outdir``:

- ``<traverse>.h5``: events, APS frames (one per place) and GPS, in evvpr's
  native HDF5 layout (:mod:`evvpr.io.h5`);
- ``<traverse>_edges.h5``: ground-truth edges ``/edges/t_us`` (N,) and
  ``/edges/data`` (N, H, W) at the same sample times, and the true poses;
- ``manifest.json``: the seed, size and settings, the route (UTM zone and
  vertices), every condition's parameters and every traverse's files, counts
  and sample times.

Sizes (all at the DAVIS346's 346x260):

======  ========  ==========  ==================  ====================================
size    route     places      events              use
======  ========  ==========  ==================  ====================================
tiny    400 m     every 40 m  t +- 30 ms, 500 Hz  tests and the demo (about a minute)
small   1 km      every 20 m  t +- 30 ms, 1 kHz   quick experiments (minutes)
full    3 km      every 10 m  t +- 50 ms, 1 kHz   experiments
======  ========  ==========  ==================  ====================================

Events are simulated around each place's APS frame at ``t`` (the window is centred
on the frame, as Ev-ReconNet's ``[t - dt, t + dt)`` is), at the render rate given;
the frames integrate the radiance over their exposure (motion blur).

Everything follows from ``seed``: the same seed gives the same files, bit for
bit, on one machine.
"""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from evvpr.errors import DestinationExistsError
from evvpr.io.atomic import atomic_output
from evvpr.io.manifest import Manifest
from sim.scenes.camera import DAVIS346, ApsConfig
from sim.scenes.conditions import BRISBANE_TRAVERSES, get_condition
from sim.scenes.route import Layout, Route, StreetSpec, make_layout, make_route
from sim.scenes.traverse import DriveSettings, TraverseSpec, drive

__all__ = ["WorldSpec", "SIZES", "World", "Manifest", "make_world", "traverse_specs", "drive_settings", "synth",
           "size_spec", "MANIFEST_VERSION"]

MANIFEST_VERSION = 1


@dataclass(frozen=True)
class WorldSpec:
    """How big a world is and how it is sampled.

    Parameters
    ----------
    route_m
        Route length, metres.
    place_spacing_m
        Distance between sampled places, metres.
    first_place_m
        Arc length of the first place.
    ahead_m
        No place within this distance of the route's end (the camera needs a street ahead).
    window_us, warmup_us, render_hz
        Event window per place before its APS frame, discarded warm-up before that,
        rendering rate.
    window_after_us
        Events also simulated this long after each place's frame; None (default): as
        long as ``window_us``, so the events are centred on the frame, as the centred
        representation window ``[t - dt, t + dt)`` expects; 0: events end at the frame.
    gps_hz, gps_sigma_m, gps_bias_m
        GPS rate and noise (white and slowly wandering), metres.
    mean_speed_mps
        Mean speed of the traverses (each varies around it).
    conditions
        Conditions driven by default, one traverse each.
    pixel
        Event pixel preset (:func:`sim.pixel.preset`).
    motion_blur
        APS frames integrate the radiance over their exposure, as a frame camera does
        (:class:`~sim.scenes.camera.ApsConfig`), as far back as ``warmup_us + window_us``
        reaches (default); off: each frame reads one instant.
    """

    route_m: float
    place_spacing_m: float
    window_us: int
    warmup_us: int
    render_hz: float
    gps_hz: float
    first_place_m: float = 20.0
    ahead_m: float = 60.0
    gps_sigma_m: float = 0.5
    gps_bias_m: float = 1.5
    mean_speed_mps: float = 10.0
    conditions: tuple[str, ...] = BRISBANE_TRAVERSES
    pixel: str = "davis346"
    motion_blur: bool = True
    window_after_us: int | None = None

    @property
    def after_us(self) -> int:
        """Events simulated after each frame, microseconds (see ``window_after_us``)."""
        return self.window_us if self.window_after_us is None else int(self.window_after_us)

    def places(self) -> np.ndarray:
        """Arc lengths of the sampled places, metres."""
        last = self.route_m - self.ahead_m
        if last < self.first_place_m:
            raise ValueError(f"a {self.route_m} m route leaves no place between {self.first_place_m} m and "
                             f"{last} m; make it longer than first_place_m + ahead_m")
        return np.arange(self.first_place_m, last + 1e-9, self.place_spacing_m)


SIZES: dict[str, WorldSpec] = {
    "tiny": WorldSpec(route_m=400.0, place_spacing_m=40.0, window_us=30_000, warmup_us=10_000, render_hz=500.0,
                      gps_hz=10.0),
    "small": WorldSpec(route_m=1000.0, place_spacing_m=20.0, window_us=30_000, warmup_us=10_000, render_hz=1000.0,
                       gps_hz=5.0),
    "full": WorldSpec(route_m=3000.0, place_spacing_m=10.0, window_us=50_000, warmup_us=10_000, render_hz=1000.0,
                      gps_hz=5.0),
}


def size_spec(size: str | WorldSpec) -> WorldSpec:
    """The :class:`WorldSpec` of a size name; raises ValueError listing the sizes."""
    if isinstance(size, WorldSpec):
        return size
    try:
        return SIZES[size]
    except (KeyError, TypeError):
        raise ValueError(f"unknown world size {size!r}; available: {', '.join(SIZES)}") from None


@dataclass(frozen=True, eq=False)
class World:
    """A route and its street, drawn from ``seed``."""

    seed: int
    spec: WorldSpec
    route: Route
    layout: Layout


def make_world(seed: int, spec: WorldSpec | str = "tiny") -> World:
    """Draw the route and the street of ``seed`` (independent of the conditions)."""
    spec = size_spec(spec)
    route = make_route(spec.route_m, rng=np.random.default_rng([seed, 0]))
    layout = make_layout(route, rng=np.random.default_rng([seed, 1]), street=StreetSpec())
    return World(int(seed), spec, route, layout)


def traverse_specs(world: World, conditions: Sequence[str]) -> list[TraverseSpec]:
    """One :class:`TraverseSpec` per condition, each with its own offset, jitter, speed and seed."""
    out = []
    for i, name in enumerate(conditions):
        condition = get_condition(name)
        rng = np.random.default_rng([world.seed, 2, i])
        out.append(TraverseSpec(
            name=condition.name,
            condition=condition.name,
            lateral_offset_m=float(rng.uniform(-0.6, 0.6)),
            yaw_jitter_deg=float(rng.uniform(0.5, 1.5)),
            mean_speed_mps=float(world.spec.mean_speed_mps * rng.uniform(0.85, 1.15)),
            speed_variation=float(rng.uniform(0.1, 0.25)),
            seed=int(np.random.default_rng([world.seed, 3, i]).integers(1 << 31)),
        ))
    return out


def drive_settings(spec: WorldSpec) -> DriveSettings:
    return DriveSettings(
        place_s_m=tuple(spec.places().tolist()), window_us=spec.window_us, warmup_us=spec.warmup_us,
        render_hz=spec.render_hz, gps_hz=spec.gps_hz, gps_sigma_m=spec.gps_sigma_m, gps_bias_m=spec.gps_bias_m,
        pixel=spec.pixel, aps=ApsConfig(motion_blur=spec.motion_blur), window_after_us=spec.after_us,
    )


def _write_json(path: Path, data: dict, overwrite: bool) -> None:
    with atomic_output(path, overwrite=overwrite) as tmp:
        tmp.write_text(json.dumps(data, indent=1))


def _drive_job(args):
    world, spec, settings, path, edges_path, overwrite = args
    return drive(world.layout, spec, settings, path, edges_path, overwrite=overwrite)


def synth(
    outdir: str | os.PathLike[str],
    *,
    size: str | WorldSpec = "tiny",
    seed: int = 0,
    conditions: Sequence[str] | None = None,
    progress: Callable[[str, int, int], None] | None = None,
    overwrite: bool = False,
    workers: int = 1,
) -> Manifest:
    """Build the synthetic world of ``seed`` and drive it under each condition.

    Parameters
    ----------
    outdir
        Output folder (created if missing).
    size
        ``"tiny"``, ``"small"`` or ``"full"`` (see the module docstring), or a :class:`WorldSpec`.
    seed
        Seed of everything: route, street, traverses, sensor noise.
    conditions
        Condition names, one traverse each (default: the size's, Brisbane-Event-VPR's six).
    progress
        Called as ``progress(traverse, places_done, places_total)`` (with ``workers=1``
        after every place, otherwise once per finished traverse).
    overwrite
        Replace files of an earlier run; otherwise any existing output file raises
        :class:`~evvpr.errors.DestinationExistsError` before anything is written.
    workers
        Traverses simulated in parallel processes (the output does not depend on it).

    Returns
    -------
    Manifest
    """
    started = time.perf_counter()
    spec = size_spec(size)
    names = list(spec.conditions if conditions is None else conditions)
    if not names:
        raise ValueError("no conditions given; available: " + ", ".join(_condition_names()))
    for name in names:
        get_condition(name)  # unknown names raise, listing the known ones
    if len(set(names)) != len(names):
        raise ValueError(f"each condition may be driven once, found {names}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, found {workers}")
    out = Path(outdir)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"{out}: exists and is not a folder")
    targets = [out / "manifest.json"] + [out / f"{n}{sfx}" for n in names for sfx in (".h5", "_edges.h5")]
    if not overwrite:
        for target in targets:
            if target.exists():
                raise DestinationExistsError("exists; pass overwrite=True (--overwrite) to replace it", path=target)
    settings = drive_settings(spec)  # bad windows raise here, before anything is written
    out.mkdir(parents=True, exist_ok=True)
    world = make_world(seed, spec)
    specs = traverse_specs(world, names)
    jobs = [(world, t, settings, out / f"{t.name}.h5", out / f"{t.name}_edges.h5", overwrite) for t in specs]
    if workers == 1:
        summaries = [drive(world.layout, t, settings, p, e, overwrite=overwrite, progress=progress)
                     for _, t, settings, p, e, overwrite in jobs]
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        summaries = []
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=context) as pool:
            for job, summary in zip(jobs, pool.map(_drive_job, jobs)):
                summaries.append(summary)
                if progress is not None:
                    progress(job[1].name, len(settings.place_s_m), len(settings.place_s_m))
    route = world.route
    step = max(1, int(round(5.0 / (route.s_m[1] - route.s_m[0]))))
    data = {
        "manifest_version": MANIFEST_VERSION,
        "generator": "evvpr sim.scenes.synth",
        "seed": int(seed),
        "size": size if isinstance(size, str) else "custom",
        "spec": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(spec).items()},
        "sensor": {"name": "DAVIS346", "height": DAVIS346.size.height, "width": DAVIS346.size.width,
                   "f_px": DAVIS346.f_px, "cx": DAVIS346.cx, "cy": DAVIS346.cy, "height_m": DAVIS346.height_m},
        "settings": {"window_us": settings.window_us, "window_after_us": settings.window_after_us,
                     "warmup_us": settings.warmup_us,
                     "render_hz": settings.render_hz, "gps_hz": settings.gps_hz, "pixel": settings.pixel,
                     "event_gain": settings.event_gain, "aps": asdict(settings.aps), "edges": asdict(settings.edges)},
        "route": {
            "utm_zone": route.utm_zone,
            "length_m": route.length_m,
            "corners_s_m": route.corners.tolist(),
            "easting_m": route.xy[::step, 0].round(3).tolist(),
            "northing_m": route.xy[::step, 1].round(3).tolist(),
            "s_m": route.s_m[::step].tolist(),
            "objects": world.layout.counts(),
        },
        "places_s_m": list(settings.place_s_m),
        "conditions": {n: get_condition(n).to_dict() for n in names},
        "traverses": summaries,
        "runtime_s": round(time.perf_counter() - started, 2),
        "machine": {"python": platform.python_version(), "platform": platform.platform(),
                    "cpus": os.cpu_count(), "workers": workers},
    }
    path = out / "manifest.json"
    _write_json(path, data, overwrite)
    return Manifest(path, data)


def _condition_names() -> list[str]:
    from sim.scenes.conditions import CONDITIONS

    return CONDITIONS.names()

