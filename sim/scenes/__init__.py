"""The synthetic driving world: a seeded street route driven under Brisbane-Event-VPR's conditions.

:func:`synth` is the entry point (``evvpr synth OUTDIR --size tiny --seed 0``). The
pieces: :mod:`~sim.scenes.route` (route and street layout), :mod:`~sim.scenes.render`
(HDR ray caster), :mod:`~sim.scenes.conditions` (light and weather),
:mod:`~sim.scenes.camera` (DAVIS346 optics, APS frames, ground-truth edges) and
:mod:`~sim.scenes.traverse` (one drive: trajectory, GPS, events, files).
"""

from sim.scenes.camera import (
    DAVIS346,
    ApsConfig,
    EdgeConfig,
    Intrinsics,
    aps_frame,
    auto_exposure,
    exposure_average,
    ground_truth_edges,
    optics,
    tone_map,
)
from sim.scenes.conditions import BRISBANE_TRAVERSES, CONDITIONS, Condition, get_condition
from sim.scenes.render import Cars, Pose, Renderer, make_cars, rain_streaks
from sim.scenes.route import Layout, Route, StreetSpec, make_layout, make_route
from sim.scenes.traverse import DriveSettings, Trajectory, TraverseSpec, drive, make_gps, make_trajectory
from sim.scenes.world import SIZES, Manifest, World, WorldSpec, make_world, size_spec, synth, traverse_specs

__all__ = [
    "synth", "Manifest", "SIZES", "WorldSpec", "World", "make_world", "size_spec", "traverse_specs",
    "Route", "Layout", "StreetSpec", "make_route", "make_layout",
    "Renderer", "Pose", "Cars", "make_cars", "rain_streaks",
    "Condition", "CONDITIONS", "BRISBANE_TRAVERSES", "get_condition",
    "Intrinsics", "DAVIS346", "ApsConfig", "EdgeConfig", "optics", "auto_exposure", "aps_frame", "tone_map",
    "exposure_average", "ground_truth_edges",
    "TraverseSpec", "DriveSettings", "Trajectory", "make_trajectory", "make_gps", "drive",
]
