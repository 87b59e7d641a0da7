"""The route and what stands along it: roads, facades, trees, poles, signs.

A route is a smooth polyline in UTM metres (straight legs joined by circular
arcs), sampled densely. A :class:`Layout` places a street canyon along it: a
two-lane road with parking lanes and sidewalks, lots of buildings of varying
width, setback, height and facade style, open lots, cross streets, street trees,
lamp poles and signs, and a backdrop of distant buildings seen through the gaps.
Every choice is drawn from the ``numpy.random.Generator`` passed in, so one seed
gives one world.

Coordinates: ``x`` is easting, ``y`` northing (metres), headings are radians
counter-clockwise from east. The lateral coordinate ``d`` is positive to the left
of the direction of travel; ``s`` is the arc length along the route.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "BRISBANE_LATLON",
    "Route",
    "StreetSpec",
    "Layout",
    "GroundGrid",
    "make_route",
    "make_layout",
    "KIND_WALL",
    "KIND_SIDEWALL",
    "KIND_POLE",
    "KIND_TRUNK",
    "KIND_CROWN",
    "KIND_SIGN",
    "KIND_LAMP",
    "KIND_BACKDROP",
    "KIND_CAR",
]

#: Latitude and longitude (degrees) of the default route origin, in Brisbane (UTM 56J).
BRISBANE_LATLON = (-27.4698, 153.0251)

# Object kinds shared by the layout and the renderer.
KIND_WALL, KIND_SIDEWALL, KIND_POLE, KIND_TRUNK, KIND_CROWN, KIND_SIGN, KIND_LAMP, KIND_BACKDROP, KIND_CAR = range(9)


@dataclass(frozen=True, eq=False)
class Route:
    """A route sampled every ``spacing_m`` metres.

    Parameters
    ----------
    s_m
        Arc length of each sample, float64 (N,), starting at 0.
    xy
        UTM easting and northing of each sample, float64 (N, 2), metres.
    heading
        Direction of travel, radians counter-clockwise from east, unwrapped, (N,).
    corners
        Arc-length intervals ``(s0, s1)`` of the turns, float64 (K, 2).
    zone_number, zone_letter
        UTM zone of ``xy`` (Brisbane: 56, ``"J"``).
    """

    s_m: np.ndarray
    xy: np.ndarray
    heading: np.ndarray
    corners: np.ndarray
    zone_number: int
    zone_letter: str

    @property
    def length_m(self) -> float:
        return float(self.s_m[-1])

    @property
    def utm_zone(self) -> str:
        return f"{self.zone_number}{self.zone_letter}"

    def at(self, s_m: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Position (..., 2) and heading (...) at arc length ``s_m`` (clamped to the route)."""
        s = np.clip(np.asarray(s_m, dtype=np.float64), 0.0, self.length_m)
        x = np.interp(s, self.s_m, self.xy[:, 0])
        y = np.interp(s, self.s_m, self.xy[:, 1])
        return np.stack([x, y], axis=-1), np.interp(s, self.s_m, self.heading)

    def offset(self, s_m: np.ndarray | float, d_m: np.ndarray | float) -> np.ndarray:
        """Points ``d_m`` metres left of the route at arc length ``s_m``, shape (..., 2)."""
        xy, h = self.at(s_m)
        d = np.asarray(d_m, dtype=np.float64)
        return xy + d[..., None] * np.stack([-np.sin(h), np.cos(h)], axis=-1)

    def to_latlon(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """WGS84 latitude and longitude (degrees) of UTM points (..., 2) in this route's zone."""
        import utm

        xy = np.asarray(xy, dtype=np.float64)
        lat, lon = utm.to_latlon(xy[..., 0], xy[..., 1], self.zone_number, self.zone_letter)
        return np.asarray(lat, dtype=np.float64), np.asarray(lon, dtype=np.float64)


def _origin_utm(latlon: tuple[float, float]) -> tuple[float, float, int, str]:
    import utm

    e, n, number, letter = utm.from_latlon(*latlon)
    return float(e), float(n), int(number), str(letter)


def _self_clearance(xy: np.ndarray, spacing_m: float, min_gap_m: float) -> float:
    """Smallest distance between two samples more than ``3 * min_gap_m`` apart along the route."""
    from scipy.spatial import cKDTree

    step = max(1, int(round(5.0 / spacing_m)))
    pts = xy[::step]
    pairs = cKDTree(pts).query_pairs(min_gap_m, output_type="ndarray")
    if not len(pairs):
        return np.inf
    far = np.abs(pairs[:, 0] - pairs[:, 1]) * step * spacing_m > 3 * min_gap_m
    if not far.any():
        return np.inf
    p = pairs[far]
    return float(np.min(np.hypot(*(pts[p[:, 0]] - pts[p[:, 1]]).T)))


def make_route(
    length_m: float,
    *,
    rng: np.random.Generator,
    origin_latlon: tuple[float, float] = BRISBANE_LATLON,
    leg_m: tuple[float, float] = (90.0, 220.0),
    turn_radius_m: float = 14.0,
    spacing_m: float = 0.5,
    min_gap_m: float = 70.0,
) -> Route:
    """A route of straight legs and turns starting at ``origin_latlon``.

    Parameters
    ----------
    length_m
        Route length in metres.
    rng
        Source of every random choice (initial heading, leg lengths, turn angles).
    origin_latlon
        Start of the route, WGS84 degrees; its UTM zone is the route's zone.
    leg_m
        Range of the straight leg lengths, metres.
    turn_radius_m
        Radius of the arcs joining the legs, metres.
    spacing_m
        Sample spacing, metres.
    min_gap_m
        The route never comes back within this distance of itself; draws that
        would are redrawn.

    Returns
    -------
    Route
    """
    if not length_m > 0:
        raise ValueError(f"route length must be positive, found {length_m} m")
    e0, n0, number, letter = _origin_utm(origin_latlon)
    n = int(np.ceil(length_m / spacing_m)) + 1
    for _ in range(50):
        heading0 = float(rng.uniform(0, 2 * np.pi))
        curvature = np.zeros(n)
        corners = []
        s = float(rng.uniform(0.6, 1.0) * leg_m[1])
        while s < length_m - 40:
            angle = float(rng.choice([np.pi / 2, np.pi / 2, np.pi / 3, np.pi / 6])) * float(rng.choice([-1, 1]))
            arc = abs(angle) * turn_radius_m
            i0, i1 = int(s / spacing_m), int((s + arc) / spacing_m)
            curvature[i0:i1] = np.sign(angle) / turn_radius_m
            # Scale so that the integrated heading change equals the angle exactly.
            if i1 > i0:
                curvature[i0:i1] *= abs(angle) / (abs(curvature[i0:i1]).sum() * spacing_m)
            corners.append((i0 * spacing_m, i1 * spacing_m))
            s += arc + float(rng.uniform(*leg_m))
        s_m = np.arange(n) * spacing_m
        heading = heading0 + np.concatenate([[0.0], np.cumsum(curvature[:-1] * spacing_m)])
        mid = heading0 + np.concatenate([[0.0], np.cumsum(curvature[:-1] * spacing_m)]) + 0.5 * curvature * spacing_m
        steps = spacing_m * np.stack([np.cos(mid), np.sin(mid)], axis=1)
        xy = np.vstack([[0.0, 0.0], np.cumsum(steps[:-1], axis=0)]) + [e0, n0]
        if _self_clearance(xy, spacing_m, min_gap_m) >= min_gap_m:
            return Route(s_m, xy, heading, np.asarray(corners, dtype=np.float64).reshape(-1, 2), number, letter)
    raise RuntimeError("could not draw a route that keeps clear of itself; use a longer leg_m or fewer turns")


# ====================================================================== layout
@dataclass(frozen=True)
class StreetSpec:
    """Dimensions of the street canyon, metres.

    Parameters
    ----------
    road_half_m
        Centre line to kerb (two 3.5 m lanes plus a 2.5 m parking lane each side: 6).
    sidewalk_m
        Kerb to property line.
    parking_m
        Width of the parking lane next to each kerb.
    cross_street_every_m
        Mean spacing of cross streets (gaps in the facades with a zebra crossing).
    """

    road_half_m: float = 6.0
    sidewalk_m: float = 3.0
    parking_m: float = 2.5
    cross_street_every_m: float = 170.0
    cross_street_m: float = 14.0
    backdrop_m: float = 75.0


@dataclass(frozen=True, eq=False)
class GroundGrid:
    """Route coordinates ``(s, d)`` on a raster over the world, for ground lookups.

    ``s`` and ``d`` are float32 (ny, nx) with cell ``cell_m`` and lower-left
    corner ``origin``; cells farther than ``reach_m`` from the route hold NaN.
    """

    origin: tuple[float, float]
    cell_m: float
    s: np.ndarray
    d: np.ndarray

    def index(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Fractional (column, row) raster coordinates of points (..., 2)."""
        return (xy[..., 0] - self.origin[0]) / self.cell_m, (xy[..., 1] - self.origin[1]) / self.cell_m

    def sample(self, field: np.ndarray, xy: np.ndarray) -> np.ndarray:
        """Bilinear sample of a raster of this grid at points (..., 2); NaN outside."""
        return bilinear(field, *self.index(xy))


def bilinear(field: np.ndarray, fx: np.ndarray, fy: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of ``field`` (ny, nx) at fractional columns ``fx`` and rows ``fy``
    (cell centres at integers); NaN outside the raster."""
    ny, nx = field.shape
    inside = (fx >= 0) & (fx <= nx - 1) & (fy >= 0) & (fy <= ny - 1)
    fx = np.where(inside, fx, 0.0)
    fy = np.where(inside, fy, 0.0)
    x0 = np.minimum(fx.astype(np.int64), nx - 2)
    y0 = np.minimum(fy.astype(np.int64), ny - 2)
    ax = (fx - x0).astype(np.float32)
    ay = (fy - y0).astype(np.float32)
    f00 = field[y0, x0]
    f01 = field[y0, x0 + 1]
    f10 = field[y0 + 1, x0]
    f11 = field[y0 + 1, x0 + 1]
    out = (f00 * (1 - ax) + f01 * ax) * (1 - ay) + (f10 * (1 - ax) + f11 * ax) * ay
    return np.where(inside, out, np.float32(np.nan))


@dataclass(frozen=True, eq=False)
class Layout:
    """Everything static that stands along a route.

    Objects are rows of one table (arrays indexed by object id). Vertical
    surfaces are 2-D segments ``seg_a``-``seg_b`` extruded from ``z0`` to ``z1``
    (facades, side walls, signs, backdrop); round things are circles of
    ``radius`` around ``center`` (poles, trunks, crowns, lamp heads). Texture
    parameters are per object.

    Attributes
    ----------
    kind
        int8 (M,), one of the ``KIND_*`` constants.
    seg_a, seg_b, center
        float64 (M, 2) UTM metres (segments use a/b, circles use center).
    radius, z0, z1
        float32 (M,) metres.
    u0
        Horizontal texture coordinate at ``seg_a``, metres (continuous along a facade).
    s_m
        Route arc length at the object (for culling), float32 (M,).
    rgb
        Albedo colour, float32 (M, 3) in [0, 1].
    style, seed
        Texture style index and hash seed, int32 (M,).
    floor_m, window_period_m, window_width, window_height
        Facade window grid: floor height, horizontal period (m), window width and
        height as fractions of the period and floor, float32 (M,).
    building_height
        Height of the building a wall belongs to (0 for other objects), float32 (M,).
    footprints
        Building footprints, float64 (B, 4, 2), with heights ``footprint_height`` (B,).
    lamps
        Lamp positions (L, 3), metres, for night lighting.
    grid
        Route coordinates on a raster, for ground texture and shadow maps.
    intersections
        Arc lengths of cross streets and turns (centre), float64 (K,).
    """

    route: Route
    street: StreetSpec
    kind: np.ndarray
    seg_a: np.ndarray
    seg_b: np.ndarray
    center: np.ndarray
    radius: np.ndarray
    z0: np.ndarray
    z1: np.ndarray
    u0: np.ndarray
    s_m: np.ndarray
    rgb: np.ndarray
    style: np.ndarray
    seed: np.ndarray
    floor_m: np.ndarray
    window_period_m: np.ndarray
    window_width: np.ndarray
    window_height: np.ndarray
    building_height: np.ndarray
    footprints: np.ndarray
    footprint_height: np.ndarray
    crowns: np.ndarray
    lamps: np.ndarray
    grid: GroundGrid
    intersections: np.ndarray

    def __len__(self) -> int:
        return len(self.kind)

    def counts(self) -> dict[str, int]:
        """Number of objects of each kind, for summaries."""
        names = ["walls", "side_walls", "poles", "trunks", "crowns", "signs", "lamps", "backdrop"]
        return {name: int(np.count_nonzero(self.kind == k)) for k, name in enumerate(names)}


# Facade palettes (albedo RGB): render, sandstone, brick, concrete, painted, glass-ish.
_PALETTE = np.array(
    [
        [0.62, 0.58, 0.52],
        [0.66, 0.55, 0.38],
        [0.45, 0.22, 0.16],
        [0.42, 0.42, 0.43],
        [0.70, 0.70, 0.66],
        [0.30, 0.36, 0.40],
        [0.55, 0.42, 0.30],
        [0.78, 0.74, 0.62],
    ],
    dtype=np.float32,
)


class _Table:
    """Rows of the object table, collected before they become arrays."""

    fields = (
        "kind", "seg_a", "seg_b", "center", "radius", "z0", "z1", "u0", "s_m", "rgb", "style", "seed",
        "floor_m", "window_period_m", "window_width", "window_height", "building_height",
    )

    def __init__(self) -> None:
        self.rows: list[dict] = []

    def add(self, **row) -> None:
        base = dict(
            seg_a=(np.nan, np.nan), seg_b=(np.nan, np.nan), center=(np.nan, np.nan), radius=0.0, u0=0.0,
            style=0, seed=0, floor_m=3.2, window_period_m=3.0, window_width=0.5, window_height=0.5,
            building_height=0.0,
        )
        base.update(row)
        self.rows.append(base)

    def arrays(self) -> dict[str, np.ndarray]:
        dtypes = {"kind": np.int8, "style": np.int32, "seed": np.int32, "seg_a": np.float64,
                  "seg_b": np.float64, "center": np.float64}
        out = {}
        for name in self.fields:
            values = [row[name] for row in self.rows]
            out[name] = np.asarray(values, dtype=dtypes.get(name, np.float32))
        for name in ("seg_a", "seg_b", "center", "rgb"):
            out[name] = out[name].reshape(-1, 3 if name == "rgb" else 2)
        return out


def _cross_streets(route: Route, street: StreetSpec, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Arc-length intervals kept free of buildings (turns and cross streets), and their centres."""
    free = [(a - street.cross_street_m, b + street.cross_street_m) for a, b in route.corners]
    centres = [0.5 * (a + b) for a, b in route.corners]
    s = float(rng.uniform(0.4, 1.0) * street.cross_street_every_m)
    while s < route.length_m - 30:
        if all(not (a - 40 < s < b + 40) for a, b in free):
            half = 0.5 * street.cross_street_m
            free.append((s - half, s + half))
            centres.append(s)
        s += float(rng.uniform(0.6, 1.4) * street.cross_street_every_m)
    return np.asarray(sorted(free)).reshape(-1, 2), np.sort(np.asarray(centres, dtype=np.float64))


def _is_free(s0: float, s1: float, free: np.ndarray) -> bool:
    return not np.any((free[:, 0] < s1) & (free[:, 1] > s0))


def make_layout(route: Route, *, rng: np.random.Generator, street: StreetSpec = StreetSpec(),
                grid_cell_m: float = 0.5) -> Layout:
    """Place buildings, trees, poles, lamps and signs along ``route``.

    Parameters
    ----------
    route
        The route.
    rng
        Source of every random choice.
    street
        Street dimensions.
    grid_cell_m
        Cell of the ground raster of route coordinates, metres.

    Returns
    -------
    Layout
    """
    table = _Table()
    free, intersections = _cross_streets(route, street, rng)
    footprints, footprint_height, crowns, lamps = [], [], [], []
    front = street.road_half_m + street.sidewalk_m
    n_buildings = 0
    for side in (1.0, -1.0):
        s = -15.0
        u_run = 0.0
        while s < route.length_m + 20:
            width = float(rng.uniform(8.0, 30.0))
            s0, s1 = s, s + width
            s = s1
            if not _is_free(s0, s1, free):
                continue
            u_run += width
            if rng.random() < 0.17:  # an open lot: a low fence and a few trees
                a, b = route.offset(s0, side * front), route.offset(s1, side * front)
                if side < 0:
                    a, b = b, a
                table.add(kind=KIND_WALL, seg_a=a, seg_b=b, z0=0.0, z1=1.1, u0=u_run, s_m=0.5 * (s0 + s1),
                          rgb=(0.35, 0.33, 0.3), style=8, seed=int(rng.integers(1 << 30)), building_height=1.1)
                for st in np.arange(s0 + 3, s1 - 2, float(rng.uniform(5, 9))):
                    _add_tree(table, crowns, route.offset(st, side * (front + rng.uniform(3, 9))), st, rng)
                continue
            setback = float(rng.choice([0.0, 0.0, 0.0, rng.uniform(1.0, 6.0)]))
            d_front = side * (front + setback)
            floors = int(rng.integers(1, 8))
            floor_m = float(rng.uniform(3.0, 3.8))
            height = floors * floor_m + float(rng.uniform(0.3, 1.5))
            style = int(rng.integers(0, 8))
            rgb = np.clip(_PALETTE[style] * rng.uniform(0.8, 1.2, 3), 0.03, 0.9)
            params = dict(
                style=style, seed=int(rng.integers(1 << 30)), rgb=rgb, floor_m=floor_m,
                window_period_m=float(rng.uniform(2.2, 4.5)), window_width=float(rng.uniform(0.35, 0.8)),
                window_height=float(rng.uniform(0.4, 0.7)), building_height=height,
            )
            depth = float(rng.uniform(10.0, 20.0))
            a, b = route.offset(s0, d_front), route.offset(s1, d_front)
            a_back, b_back = route.offset(s0, d_front + side * depth), route.offset(s1, d_front + side * depth)
            if side < 0:  # keep a->b running left to right as seen from the street
                a, b, a_back, b_back = b, a, b_back, a_back
            table.add(kind=KIND_WALL, seg_a=a, seg_b=b, z0=0.0, z1=height, u0=u_run, s_m=0.5 * (s0 + s1), **params)
            side_params = dict(params, style=style + 16)
            table.add(kind=KIND_SIDEWALL, seg_a=a_back, seg_b=a, z0=0.0, z1=height, s_m=s0, **side_params)
            table.add(kind=KIND_SIDEWALL, seg_a=b, seg_b=b_back, z0=0.0, z1=height, s_m=s1, **side_params)
            footprints.append([a, b, b_back, a_back])
            footprint_height.append(height)
            n_buildings += 1
            if floors >= 2 and rng.random() < 0.25:  # a shop sign over the ground floor
                sa, sb = route.offset(s0 + 0.2 * width, d_front - side * 0.05), route.offset(s0 + 0.8 * width, d_front - side * 0.05)
                if side < 0:
                    sa, sb = sb, sa
                table.add(kind=KIND_SIGN, seg_a=sa, seg_b=sb, z0=floor_m * 0.8, z1=floor_m * 0.8 + 0.7,
                          s_m=0.5 * (s0 + s1), rgb=rng.uniform(0.1, 0.9, 3), style=int(rng.integers(0, 4)),
                          seed=int(rng.integers(1 << 30)))
        # Street trees on the kerb, with gaps.
        st = float(rng.uniform(0, 10))
        while st < route.length_m + 10:
            if _is_free(st - 3, st + 3, free) and rng.random() < 0.55:
                _add_tree(table, crowns, route.offset(st, side * (street.road_half_m + 1.0)), st, rng)
            st += float(rng.uniform(7.0, 18.0))
        # Lamp poles, staggered between the sides; the head hangs over the road.
        st = float(rng.uniform(0, 30)) + (15.0 if side < 0 else 0.0)
        while st < route.length_m + 10:
            if _is_free(st - 1, st + 1, free):
                base = route.offset(st, side * (street.road_half_m + 0.4))
                head_xy = route.offset(st, side * (street.road_half_m - 1.6))
                table.add(kind=KIND_POLE, center=base, radius=0.11, z0=0.0, z1=7.4, s_m=st, rgb=(0.4, 0.41, 0.42))
                table.add(kind=KIND_LAMP, center=head_xy, radius=0.35, z0=7.0, z1=7.35, s_m=st, rgb=(0.5, 0.5, 0.5))
                lamps.append([head_xy[0], head_xy[1], 6.95])
                if rng.random() < 0.35:  # a traffic sign on the pole, facing oncoming drivers
                    _add_pole_sign(table, route, st, side, street, rng)
            st += float(rng.uniform(26.0, 36.0))
    _add_backdrop(table, route, street, rng)
    arrays = table.arrays()
    return Layout(
        route=route,
        street=street,
        footprints=np.asarray(footprints, dtype=np.float64).reshape(-1, 4, 2),
        footprint_height=np.asarray(footprint_height, dtype=np.float32),
        crowns=np.asarray(crowns, dtype=np.float64).reshape(-1, 5),
        lamps=np.asarray(lamps, dtype=np.float64).reshape(-1, 3),
        grid=_ground_grid(route, grid_cell_m, street.backdrop_m + 10),
        intersections=intersections,
        **arrays,
    )


def _add_tree(table: _Table, crowns: list, xy: np.ndarray, s_m: float, rng: np.random.Generator) -> None:
    trunk_r = float(rng.uniform(0.12, 0.25))
    crown_r = float(rng.uniform(1.4, 3.0))
    z0 = float(rng.uniform(2.0, 3.2))
    z1 = z0 + float(rng.uniform(2.5, 6.0))
    seed = int(rng.integers(1 << 30))
    green = np.array([0.10, 0.17, 0.06]) * rng.uniform(0.7, 1.4, 3)
    table.add(kind=KIND_TRUNK, center=xy, radius=trunk_r, z0=0.0, z1=z0 + 0.6, s_m=s_m, rgb=(0.16, 0.12, 0.09), seed=seed)
    table.add(kind=KIND_CROWN, center=xy, radius=crown_r, z0=z0, z1=z1, s_m=s_m, rgb=green, seed=seed)
    crowns.append([xy[0], xy[1], crown_r, z0, z1])


def _add_pole_sign(table: _Table, route: Route, st: float, side: float, street: StreetSpec, rng) -> None:
    xy, h = route.at(st - 0.15)
    normal = np.array([-np.sin(h), np.cos(h)])
    tangent = np.array([np.cos(h), np.sin(h)])
    centre = xy + normal * side * (street.road_half_m + 0.4) - tangent * 0.15
    half = float(rng.uniform(0.3, 0.45))
    a, b = centre - normal * half * side, centre + normal * half * side
    if side < 0:
        a, b = b, a
    z0 = float(rng.uniform(2.0, 2.6))
    colour = [(0.75, 0.75, 0.72), (0.7, 0.1, 0.08), (0.05, 0.35, 0.12), (0.85, 0.7, 0.05)][int(rng.integers(4))]
    table.add(kind=KIND_SIGN, seg_a=a, seg_b=b, z0=z0, z1=z0 + 2 * half, s_m=st, rgb=colour,
              style=int(rng.integers(0, 4)), seed=int(rng.integers(1 << 30)))


def _add_backdrop(table: _Table, route: Route, street: StreetSpec, rng: np.random.Generator) -> None:
    """Distant blocks behind the street fronts, so gaps do not open on to an empty horizon."""
    from scipy.spatial import cKDTree

    tree = cKDTree(route.xy[::4])
    for side in (1.0, -1.0):
        s = -60.0
        while s < route.length_m + 60:
            width = float(rng.uniform(15, 40))
            d = side * (street.backdrop_m + rng.uniform(-10, 15))
            a, b = route.offset(s, d), route.offset(s + width, d)
            if side < 0:
                a, b = b, a
            dist, _ = tree.query([a, b, 0.5 * (a + b)])
            if np.min(dist) > 0.8 * street.backdrop_m - 12:
                table.add(kind=KIND_BACKDROP, seg_a=a, seg_b=b, z0=0.0, z1=float(rng.uniform(8, 35)), u0=s,
                          s_m=s + 0.5 * width, rgb=_PALETTE[int(rng.integers(0, 8))] * 0.9,
                          style=int(rng.integers(0, 8)), seed=int(rng.integers(1 << 30)),
                          floor_m=3.3, window_period_m=float(rng.uniform(2.5, 4.0)))
            s += width + float(rng.uniform(0, 8))


def _ground_grid(route: Route, cell_m: float, reach_m: float) -> GroundGrid:
    """Nearest-route coordinates on a raster covering the route plus ``reach_m``."""
    from scipy.spatial import cKDTree

    lo = route.xy.min(axis=0) - reach_m
    hi = route.xy.max(axis=0) + reach_m
    nx, ny = (np.ceil((hi - lo) / cell_m).astype(int) + 1).tolist()
    gx = lo[0] + cell_m * np.arange(nx)
    gy = lo[1] + cell_m * np.arange(ny)
    pts = np.stack(np.meshgrid(gx, gy), axis=-1).reshape(-1, 2)
    dist, idx = cKDTree(route.xy).query(pts, distance_upper_bound=reach_m)
    near = np.isfinite(dist)
    s = np.full(len(pts), np.nan, np.float32)
    d = np.full(len(pts), np.nan, np.float32)
    i = idx[near]
    rel = pts[near] - route.xy[i]
    h = route.heading[i]
    s[near] = route.s_m[i] + rel[:, 0] * np.cos(h) + rel[:, 1] * np.sin(h)
    d[near] = -rel[:, 0] * np.sin(h) + rel[:, 1] * np.cos(h)
    return GroundGrid((float(lo[0]), float(lo[1])), cell_m, s.reshape(ny, nx), d.reshape(ny, nx))
