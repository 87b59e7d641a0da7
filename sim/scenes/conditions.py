"""Named light and weather conditions, after Brisbane-Event-VPR's traverses.

Brisbane-Event-VPR drove one route six times: ``sunset1``, ``sunset2``,
``daytime``, ``morning``, ``sunrise`` and ``night``. Each :class:`Condition`
here sets the sun (compass azimuth, elevation, illuminance, colour), the sky
light, street lamps and lit windows, weather (fog, rain, clouds), moving cars
and the APS auto-exposure bias. Levels are photometric: illuminance in lux,
luminance (the renderer's "radiance") in cd/m^2, so a daytime street is near
10^3-10^4 cd/m^2 and a lamp-lit night street near 1 cd/m^2, as outdoors.

Extra conditions ``fog`` and ``rain`` (daytime light with weather) are
registered too; :data:`CONDITIONS` lists them all and unknown names raise
:class:`evvpr.errors.RegistryError` naming the known ones.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from evvpr.registry import Registry

__all__ = ["Condition", "CONDITIONS", "BRISBANE_TRAVERSES", "get_condition"]


@dataclass(frozen=True)
class Condition:
    """Light and weather of one traverse.

    Parameters
    ----------
    name
        Registry name (also the default traverse name).
    sun_azimuth_deg
        Compass azimuth of the sun, degrees clockwise from north.
    sun_elevation_deg
        Elevation above the horizon, degrees; at or below 0 the sun is off.
    sun_lux
        Direct-sun illuminance on a surface facing the sun, lux.
    sun_rgb
        Relative colour of sunlight (scaled to luminance 1 internally).
    sky_lux
        Diffuse sky illuminance on a horizontal surface, lux.
    sky_rgb
        Relative colour of skylight.
    sky_zenith_cdm2, sky_horizon_cdm2
        Sky luminance at the zenith and at the horizon, cd/m^2.
    sun_disk_cdm2
        Luminance of the sun disk and the glare around it, cd/m^2 (capped, as
        lens glare spreads the real 10^9 cd/m^2 over a larger patch).
    lamp_cd
        Luminous intensity of each street lamp, candela (0: lamps off).
    headlight_cd
        Peak luminous intensity of the own car's headlights, candela.
    lit_windows
        Fraction of windows lit from inside at night.
    window_cdm2
        Luminance of a lit window, cd/m^2.
    fog_visibility_m
        Meteorological visibility, metres (``inf``: clear).
    rain
        Rain intensity in [0, 1]: streaks in the air and a wet, darker road.
    clouds
        Cloud contrast in the sky, [0, 1].
    moving_cars
        Oncoming cars per 100 m of route.
    parked_cars
        Probability that a parking space holds a car.
    aps_ev
        Auto-exposure bias in stops (positive: brighter APS frames, more clipping).
    description
        One line for summaries.
    """

    name: str
    sun_azimuth_deg: float
    sun_elevation_deg: float
    sun_lux: float
    sun_rgb: tuple[float, float, float]
    sky_lux: float
    sky_rgb: tuple[float, float, float]
    sky_zenith_cdm2: float
    sky_horizon_cdm2: float
    sun_disk_cdm2: float = 2e5
    lamp_cd: float = 0.0
    headlight_cd: float = 0.0
    lit_windows: float = 0.0
    window_cdm2: float = 0.0
    fog_visibility_m: float = math.inf
    rain: float = 0.0
    clouds: float = 0.2
    moving_cars: float = 1.0
    parked_cars: float = 0.4
    aps_ev: float = 0.0
    description: str = ""

    def __post_init__(self) -> None:
        for field in ("sun_lux", "sky_lux", "sky_zenith_cdm2", "sky_horizon_cdm2", "lamp_cd", "headlight_cd",
                      "window_cdm2", "moving_cars"):
            if getattr(self, field) < 0:
                raise ValueError(f"condition {self.name}: {field} must be >= 0, found {getattr(self, field)}")
        if not self.fog_visibility_m > 0:
            raise ValueError(f"condition {self.name}: fog_visibility_m must be > 0, found {self.fog_visibility_m}")
        for field in ("rain", "clouds", "lit_windows", "parked_cars"):
            if not 0 <= getattr(self, field) <= 1:
                raise ValueError(f"condition {self.name}: {field} must be in [0, 1], found {getattr(self, field)}")

    @property
    def sun_up(self) -> bool:
        return self.sun_elevation_deg > 0 and self.sun_lux > 0

    def sun_direction(self) -> np.ndarray:
        """Unit vector towards the sun in (east, north, up)."""
        az = math.radians(self.sun_azimuth_deg)
        el = math.radians(self.sun_elevation_deg)
        return np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])

    def to_dict(self) -> dict:
        out = asdict(self)
        out["fog_visibility_m"] = None if math.isinf(self.fog_visibility_m) else self.fog_visibility_m
        return out


CONDITIONS: Registry[Condition] = Registry("condition", "evvpr.sim.conditions")

#: The traverses of Brisbane-Event-VPR, in its order.
BRISBANE_TRAVERSES = ("sunset1", "sunset2", "daytime", "morning", "sunrise", "night")

_WARM = (1.0, 0.72, 0.45)
_DEEP = (1.0, 0.55, 0.28)
_NOON = (1.0, 0.97, 0.92)
_BLUE = (0.75, 0.85, 1.0)

for _c in (
    Condition("sunset1", 285.0, 7.0, 16000.0, _WARM, 5000.0, (0.85, 0.85, 1.0), 1800.0, 3500.0,
              sun_disk_cdm2=3e5, clouds=0.3, moving_cars=1.5, aps_ev=0.3,
              description="late afternoon, low sun in the west, long shadows, glare"),
    Condition("sunset2", 292.0, 2.5, 4000.0, _DEEP, 1500.0, (0.8, 0.8, 1.0), 600.0, 1500.0,
              sun_disk_cdm2=1.5e5, lamp_cd=1500.0, headlight_cd=8000.0, clouds=0.5, moving_cars=1.5, aps_ev=0.3,
              description="sun on the horizon, dusk, lamps coming on"),
    Condition("daytime", 10.0, 62.0, 90000.0, _NOON, 18000.0, _BLUE, 4500.0, 8000.0,
              sun_disk_cdm2=1e6, clouds=0.2, moving_cars=1.0, aps_ev=0.7,
              description="midday, high sun in the north, short hard shadows, over-exposed frames"),
    Condition("morning", 80.0, 28.0, 55000.0, (1.0, 0.9, 0.8), 12000.0, _BLUE, 3000.0, 6000.0,
              sun_disk_cdm2=6e5, clouds=0.35, moving_cars=1.2, aps_ev=0.3,
              description="mid-morning, sun in the east-north-east"),
    Condition("sunrise", 68.0, 3.0, 3000.0, _DEEP, 1200.0, (0.75, 0.8, 1.0), 400.0, 1100.0,
              sun_disk_cdm2=1.2e5, headlight_cd=8000.0, clouds=0.15, moving_cars=0.5, aps_ev=0.0,
              description="just after sunrise, dim, sun low in the east"),
    Condition("night", 0.0, -30.0, 0.0, _NOON, 0.03, (0.6, 0.7, 1.0), 0.004, 0.05,
              lamp_cd=2500.0, headlight_cd=25000.0, lit_windows=0.3, window_cdm2=40.0, clouds=0.0,
              moving_cars=0.8, parked_cars=0.5, aps_ev=0.0,
              description="night, street lamps, headlights and lit windows; noisy dark frames"),
    Condition("fog", 10.0, 45.0, 20000.0, (1.0, 0.98, 0.95), 20000.0, (0.9, 0.9, 0.95), 6000.0, 7000.0,
              sun_disk_cdm2=2e4, fog_visibility_m=120.0, clouds=0.0, moving_cars=1.0,
              description="overcast with fog, visibility 120 m"),
    Condition("rain", 10.0, 45.0, 8000.0, (1.0, 0.98, 0.95), 10000.0, (0.85, 0.88, 0.95), 2500.0, 3500.0,
              sun_disk_cdm2=8e3, fog_visibility_m=600.0, rain=0.7, clouds=0.6, moving_cars=1.2,
              description="overcast with rain streaks and a wet road"),
):
    CONDITIONS.register(_c)


def get_condition(condition: str | Condition) -> Condition:
    """The :class:`Condition` called ``condition`` (a Condition passes through).

    Raises
    ------
    evvpr.errors.RegistryError
        For an unknown name; the message lists the known conditions.
    """
    if isinstance(condition, Condition):
        return condition
    return CONDITIONS.get(condition)
