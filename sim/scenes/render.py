"""HDR rendering of the street world: a 2.5-D ray caster (one numba kernel, about 20 ms a frame).

Every image column is one vertical plane through the camera. Its ray is
intersected in 2-D with the vertical surfaces of the :class:`~sim.scenes.route.Layout`
(segments: facades, side walls, signs, car sides; circles: poles, trunks, tree
crowns, lamp heads), each extruded over a height range; the rows of that column
then pick the nearest surface whose height range they cross, else the ground
(rays below the horizon) or the sky. With a level camera (no roll, pitch as a
shift of the principal point) this is exact for vertical surfaces and flat ground.

Shading is photometric. A surface of albedo ``rho`` (luminance-weighted for the
light's colour) has luminance

    L = rho / pi * (E_sun * max(0, n . l) * lit + E_sky * V + E_lamps + E_headlights) + emission

with ``lit`` from a shadow map (the height below which a point is shadowed by
buildings, plus tree-crown shadows on the ground), ``V`` a sky-view factor per
surface kind, lamps and headlights as point sources with inverse-square falloff,
and emission for lamp heads, lit windows, car lights, glass reflecting the sky
and the sky itself. Fog and haze blend towards the horizon luminance with
distance. Textures are hash-based procedural functions of surface coordinates,
box-filtered by each pixel's footprint so distant detail fades to its mean
instead of flickering. Units: luminance in cd/m^2, illuminance in lux.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from sim.scenes.camera import DAVIS346, Intrinsics
from sim.scenes.conditions import Condition, get_condition
from sim.scenes.route import (
    KIND_BACKDROP,
    KIND_CAR,
    KIND_CROWN,
    KIND_LAMP,
    KIND_SIDEWALL,
    KIND_SIGN,
    KIND_TRUNK,
    KIND_WALL,
    Layout,
)

__all__ = ["Pose", "Cars", "make_cars", "Renderer", "rain_streaks"]

_LUMA = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)
_NEAR_M = 0.25
_FAR_M = 400.0


@dataclass(frozen=True)
class Pose:
    """Camera pose on the car.

    Parameters
    ----------
    x, y
        UTM easting and northing of the optical centre, metres.
    yaw
        Optical-axis heading, radians counter-clockwise from east.
    s_m
        Route arc length nearest the camera (culling hint), metres.
    z
        Height of the optical centre, metres.
    pitch_px
        Pitch as a vertical shift of the principal point, pixels (positive: camera
        looks down, the horizon moves up).
    """

    x: float
    y: float
    yaw: float
    s_m: float
    z: float = DAVIS346.height_m
    pitch_px: float = 0.0


@dataclass(frozen=True, eq=False)
class Cars:
    """Cars as boxes driving along the route (``speed_mps`` < 0: oncoming; 0: parked).

    Arrays of shape (N,): start arc length ``s0_m``, lateral offset ``d_m`` (left
    positive), speed, length, width, height (metres), colour ``rgb`` (N, 3).
    """

    s0_m: np.ndarray
    d_m: np.ndarray
    speed_mps: np.ndarray
    length_m: np.ndarray
    width_m: np.ndarray
    height_m: np.ndarray
    rgb: np.ndarray

    def __len__(self) -> int:
        return len(self.s0_m)


def make_cars(layout: Layout, condition: Condition, *, rng: np.random.Generator, duration_s: float,
              mean_speed_mps: float) -> Cars:
    """Parked cars and oncoming traffic for one traverse of ``duration_s`` seconds."""
    street = layout.street
    length = layout.route.length_m
    parts = []
    # Parked cars: one slot every 6.5 m along both kerbs, outside intersections.
    slots = np.arange(5.0, length, 6.5)
    for side in (1.0, -1.0):
        keep = rng.random(len(slots)) < condition.parked_cars
        near = np.min(np.abs(slots[:, None] - np.r_[layout.intersections, -1e9][None, :]), axis=1)
        keep &= near > 0.5 * street.cross_street_m + 6
        s0 = slots[keep] + rng.uniform(-0.8, 0.8, keep.sum())
        parts.append((s0, np.full(len(s0), side * (street.road_half_m - 0.5 * street.parking_m)), np.zeros(len(s0))))
    # Oncoming cars spread over the stretch the own car meets during the traverse.
    span = length + mean_speed_mps * 1.5 * duration_s
    n = rng.poisson(condition.moving_cars * span / 100.0)
    speed = -rng.uniform(8.0, 15.0, n)
    s0 = rng.uniform(0, span, n)
    parts.append((s0, np.full(n, -0.5 * (street.road_half_m - street.parking_m) - rng.uniform(0.8, 1.2, n)), speed))
    s0, d, v = (np.concatenate(x) for x in zip(*parts))
    m = len(s0)
    palette = np.array([[0.8, 0.8, 0.8], [0.08, 0.08, 0.09], [0.5, 0.52, 0.55], [0.6, 0.08, 0.06],
                        [0.1, 0.2, 0.5], [0.85, 0.85, 0.8], [0.3, 0.32, 0.3]], dtype=np.float32)
    return Cars(
        s0.astype(np.float64), d.astype(np.float64), v.astype(np.float64),
        rng.uniform(4.0, 4.9, m), rng.uniform(1.7, 1.9, m), rng.uniform(1.4, 1.7, m),
        palette[rng.integers(0, len(palette), m)] * rng.uniform(0.85, 1.15, (m, 1)).astype(np.float32),
    )


# ------------------------------------------------------------ kernel layout
# Columns of the object table handed to the kernel (one row per surface).
(F_KIND, F_AX, F_AY, F_BX, F_BY, F_CX, F_CY, F_R, F_Z0, F_Z1, F_U0, F_SEED, F_STYLE, F_FLOOR, F_PERIOD, F_WW,
 F_WH, F_BH, F_ASUN, F_ASKY, F_ALAMP, F_X1, F_X2) = range(23)
_NF = 23
# Entries of the condition vector.
(C_SUNX, C_SUNY, C_SUNZ, C_SUNON, C_SUNLUX, C_SKYLUX, C_ZEN, C_HOR, C_DISK, C_CLOUDS, C_LAMPCD, C_HEADCD,
 C_LITWIN, C_WINCDM2, C_VIS, C_RAIN, C_SEED, C_AIR) = range(18)
_NC = 18
_K = 24  # candidate surfaces kept per column
_MASK = np.uint64(0xFFFFFFFF)


@numba.njit(cache=True, inline="always")
def _hash(ix, iy, seed):
    """Integer lattice hash to [0, 1)."""
    h = (np.uint64(ix & 0xFFFFFFFF) * np.uint64(0x8DA6B343)) & _MASK
    h ^= (np.uint64(iy & 0xFFFFFFFF) * np.uint64(0xD8163841)) & _MASK
    h ^= (np.uint64(seed & 0xFFFFFFFF) * np.uint64(0xCB1AB31F)) & _MASK
    h ^= h >> np.uint64(13)
    h = (h * np.uint64(0x85EBCA6B)) & _MASK
    h ^= h >> np.uint64(16)
    return h * (1.0 / 4294967296.0)


@numba.njit(cache=True)
def _vnoise(x, y, seed):
    """Smooth value noise in [0, 1) with unit lattice spacing."""
    fx = math.floor(x)
    fy = math.floor(y)
    ax = x - fx
    ay = y - fy
    ax = ax * ax * (3 - 2 * ax)
    ay = ay * ay * (3 - 2 * ay)
    ix = np.int64(fx)
    iy = np.int64(fy)
    a = _hash(ix, iy, seed)
    b = _hash(ix + 1, iy, seed)
    c = _hash(ix, iy + 1, seed)
    d = _hash(ix + 1, iy + 1, seed)
    top = a + (b - a) * ax
    return top + (c + (d - c) * ax - top) * ay


@numba.njit(cache=True, inline="always")
def _band(x, lo, hi, fp):
    """Fraction of the pixel footprint [x - fp/2, x + fp/2] inside [lo, hi]."""
    v = (min(x + 0.5 * fp, hi) - max(x - 0.5 * fp, lo)) / fp
    return min(max(v, 0.0), 1.0)


@numba.njit(cache=True)
def _pulse(x, period, lo, hi, fp):
    """Footprint-filtered periodic box [lo, hi] repeated every ``period``."""
    xm = x - period * math.floor(x / period)
    cover = _band(xm, lo, hi, fp) + _band(xm, lo - period, hi - period, fp) + _band(xm, lo + period, hi + period, fp)
    blend = min(max(fp / period - 0.5, 0.0), 1.0)
    return cover * (1 - blend) + (hi - lo) / period * blend


@numba.njit(cache=True, inline="always")
def _detail(fp, scale):
    return min(max(1.5 - fp / scale, 0.0), 1.0)


@numba.njit(cache=True)
def _bilinear(field, fx, fy):
    ny, nx = field.shape
    if not (fx >= 0 and fy >= 0 and fx <= nx - 1 and fy <= ny - 1):
        return np.nan
    x0 = min(int(fx), nx - 2)
    y0 = min(int(fy), ny - 2)
    ax = fx - x0
    ay = fy - y0
    top = field[y0, x0] * (1 - ax) + field[y0, x0 + 1] * ax
    bot = field[y0 + 1, x0] * (1 - ax) + field[y0 + 1, x0 + 1] * ax
    return top * (1 - ay) + bot * ay


@numba.njit(cache=True)
def _sky(dx, dy, dz, ox, oy, cond):
    """Sky luminance (cd/m^2) in unit direction (dx, dy, dz)."""
    up = min(max(dz, 0.0), 1.0)
    hor = cond[C_HOR]
    sky = hor + (cond[C_ZEN] - hor) * math.sqrt(up)
    if cond[C_CLOUDS] > 0:
        h = 1500.0 / max(dz, 0.03)
        cx = (ox + dx * h) / 700.0
        cy = (oy + dy * h) / 700.0
        seed = np.int64(cond[C_SEED])
        n = 0.65 * _vnoise(cx, cy, seed + 11) + 0.35 * _vnoise(2.3 * cx, 2.3 * cy, seed + 12)
        cloud = min(max((n - 0.45) * 3.0, 0.0), 1.0) * min(max(dz * 8, 0.0), 1.0)
        sky *= 1 + cond[C_CLOUDS] * (0.8 * cloud - 0.15)
    if cond[C_SUNON] > 0:
        cg = dx * cond[C_SUNX] + dy * cond[C_SUNY] + dz * cond[C_SUNZ]
        gamma = math.acos(min(max(cg, -1.0), 1.0))
        sky += hor * (3.0 * math.exp(-gamma / 0.08) + 0.6 * math.exp(-gamma / 0.5))
        sky += cond[C_DISK] * min(max((0.014 - gamma) / 0.004, 0.0), 1.0)
    return sky


@numba.njit(cache=True)
def _sunlit(x, y, z, nx, ny, ground, gsh, gtree, gox, goy, gcell):
    """Fraction of direct sun at a point lifted 0.5 m off its surface along the normal."""
    fx = (x + 0.5 * nx - gox) / gcell
    fy = (y + 0.5 * ny - goy) / gcell
    h = _bilinear(gsh, fx, fy)
    if h != h:
        h = 0.0
    lit = min(max((z - h) / 0.35 + 0.5, 0.0), 1.0)
    if ground:
        tr = _bilinear(gtree, fx, fy)
        if tr == tr:
            lit *= 1 - 0.85 * tr
    return lit


@numba.njit(cache=True)
def _artificial(px, py, pz, nx, ny, nz, ox, oy, yaw, lamps, cond, retro):
    """Illuminance (lux) from street lamps and the own headlights at a point with a normal."""
    e = 0.0
    if cond[C_LAMPCD] > 0:
        for k in range(lamps.shape[0]):
            dx = lamps[k, 0] - px
            dy = lamps[k, 1] - py
            dz = lamps[k, 2] - pz
            r2 = dx * dx + dy * dy + dz * dz + 0.05
            inv = 1.0 / math.sqrt(r2)
            cn = (dx * nx + dy * ny + dz * nz) * inv
            if cn > 0:
                e += cond[C_LAMPCD] * (0.15 + 0.85 * max(dz * inv, 0.0)) * cn / r2
    if cond[C_HEADCD] > 0:
        dx = px - ox
        dy = py - oy
        dz = pz - 0.7
        cy, sy = math.cos(yaw), math.sin(yaw)
        fwd = dx * cy + dy * sy
        if fwd > 0:
            side = -dx * sy + dy * cy
            r2 = dx * dx + dy * dy + dz * dz + 0.05
            r = math.sqrt(r2)
            ah = math.atan2(side, fwd)
            av = math.atan2(dz, math.hypot(fwd, side))
            beam = math.exp(-((ah / 0.35) ** 2)) * math.exp(-(((av + 0.03) / 0.08) ** 2))
            cn = -(dx * nx + dy * ny + dz * nz) / r
            if cn > 0:
                e += cond[C_HEADCD] * beam * retro * cn / r2
    return e


@numba.njit(cache=True)
def _facade(j, obj, u, z, fpu, fpz, lit_fraction):
    """Grey albedo multiplier, glass coverage and lit-window coverage of a facade point."""
    period = obj[j, F_PERIOD]
    floor_m = obj[j, F_FLOOR]
    seed = np.int64(obj[j, F_SEED])
    backdrop = obj[j, F_KIND] == KIND_BACKDROP
    height = obj[j, F_Z1] if backdrop else obj[j, F_BH]
    if obj[j, F_STYLE] == 8:  # fence
        return 0.6 + 0.6 * _pulse(u, 0.14, 0.0, 0.08, fpu), 0.0, 0.0
    floor_i = math.floor(z / floor_m)
    shop = floor_i == 0 and not backdrop and height > 2 * floor_m
    p_u = 2 * period if shop else period
    w_u = 0.85 if shop else obj[j, F_WW]
    lo_u = 0.5 * (1 - w_u) * p_u
    glass = _pulse(u, p_u, lo_u, p_u - lo_u, fpu)
    if shop:
        lo_z, hi_z = 0.35, 2.7
    else:
        lo_z = (1 - obj[j, F_WH]) * 0.6 * floor_m
        hi_z = lo_z + obj[j, F_WH] * floor_m
    glass *= _pulse(z, floor_m, lo_z, hi_z, fpz)
    if z > height - 0.8:
        glass = 0.0
    band = _pulse(z, floor_m, 0.0, 0.16, fpz) * 0.25
    cornice = _band(z, height - 0.5, height + 1, fpz) * 0.3
    wall = (0.8 + 0.35 * _vnoise(u / 1.7, z / 1.7, seed) * _detail(fpu, 1.0)) * (1 - band + cornice)
    wall *= 0.9 + 0.2 * _vnoise(u / 0.35, z / 3.0, seed + 1) * _detail(fpu, 0.35)
    pane = _hash(np.int64(math.floor(u / p_u)), np.int64(floor_i), seed)
    grey = max(obj[j, F_ASKY], 0.05)
    albedo = wall * (1 - glass) + glass * (0.06 + 0.25 * pane * pane) / grey
    lit = glass if (pane * 7.31) % 1.0 < lit_fraction else 0.0
    return albedo, glass, lit


@numba.njit(cache=True)
def _render_kernel(out, f, cx, cy, ox, oy, oz, yaw, obj, cond, street, gs, gd, gsh, gtree, gox, goy, gcell,
                   inter, lamps):
    H, W = out.shape
    m = obj.shape[0]
    ct = np.empty(_K)
    cz0 = np.empty(_K)
    cz1 = np.empty(_K)
    cu = np.empty(_K)
    cj = np.empty(_K, np.int64)
    road_half, sidewalk, parking, cross_m = street[0], street[1], street[2], street[3]
    hor = cond[C_HOR]
    vis = cond[C_VIS]
    air = cond[C_AIR]
    sun_on = cond[C_SUNON] > 0
    sx, sy, sz = cond[C_SUNX], cond[C_SUNY], cond[C_SUNZ]
    for c in range(W):
        xc = (c + 0.5 - cx) / f
        kc = math.sqrt(1 + xc * xc)
        ang = yaw - math.atan(xc)
        dx = math.cos(ang)
        dy = math.sin(ang)
        # Candidate surfaces of this column, nearest first.
        n = 0
        for j in range(m):
            kind = obj[j, F_KIND]
            if kind <= KIND_SIDEWALL or kind == KIND_SIGN or kind == KIND_BACKDROP or kind == KIND_CAR:
                ex = obj[j, F_BX] - obj[j, F_AX]
                ey = obj[j, F_BY] - obj[j, F_AY]
                den = dx * ey - dy * ex
                if abs(den) < 1e-9:
                    continue
                qx = obj[j, F_AX] - ox
                qy = obj[j, F_AY] - oy
                t = (qx * ey - qy * ex) / den
                uf = (qx * dy - qy * dx) / den
                if uf < 0 or uf > 1 or t <= _NEAR_M:
                    continue
                zlo, zhi = obj[j, F_Z0], obj[j, F_Z1]
                u = uf
            else:
                qx = obj[j, F_CX] - ox
                qy = obj[j, F_CY] - oy
                r = obj[j, F_R]
                tc = qx * dx + qy * dy
                b2 = qx * qx + qy * qy - tc * tc
                if b2 >= r * r:
                    continue
                t = tc - math.sqrt(r * r - b2)
                if t <= _NEAR_M:
                    continue
                zlo, zhi = obj[j, F_Z0], obj[j, F_Z1]
                hx = ox + t * dx - obj[j, F_CX]
                hy = oy + t * dy - obj[j, F_CY]
                u = math.atan2(hy, hx) * r
                if kind == KIND_CROWN:
                    q = math.sqrt(max(1 - b2 / (r * r), 0.0))
                    rag = 0.8 + 0.35 * _vnoise(u / 0.7, 0.0, np.int64(obj[j, F_SEED]))
                    zm = 0.5 * (zlo + zhi)
                    half = 0.5 * (zhi - zlo) * q * rag
                    zlo, zhi = zm - half, zm + half
            if t > _FAR_M:
                continue
            if n < _K:
                i = n
                n += 1
            elif t < ct[_K - 1]:
                i = _K - 1
            else:
                continue
            while i > 0 and ct[i - 1] > t:
                ct[i] = ct[i - 1]
                cz0[i] = cz0[i - 1]
                cz1[i] = cz1[i - 1]
                cu[i] = cu[i - 1]
                cj[i] = cj[i - 1]
                i -= 1
            ct[i] = t
            cz0[i] = zlo
            cz1[i] = zhi
            cu[i] = u
            cj[i] = j
        for r_ in range(H):
            yc = (r_ + 0.5 - cy) / f
            slope = yc / kc
            norm3 = math.sqrt(kc * kc + yc * yc)
            hit = -1
            for k in range(n):
                z = oz - slope * ct[k]
                if z >= cz0[k] and z <= cz1[k]:
                    hit = k
                    break
            if hit < 0 and slope <= 1e-4 or hit < 0 and oz / slope > _FAR_M:
                dz = -yc / norm3
                dxy = kc / norm3
                out[r_, c] = _sky(dx * dxy, dy * dxy, dz, ox, oy, cond)
                continue
            if hit >= 0:
                t = ct[hit]
            else:
                t = oz / slope
            px = ox + t * dx
            py = oy + t * dy
            pz = oz - slope * t
            fp = t * norm3 / kc / f
            dist = fp * f
            if hit >= 0:
                j = cj[hit]
                kind = obj[j, F_KIND]
                albedo = 1.0
                emit = 0.0
                view = 0.55
                retro = 1.0
                a_sun, a_sky, a_lamp = obj[j, F_ASUN], obj[j, F_ASKY], obj[j, F_ALAMP]
                nz = 0.0
                if kind <= KIND_SIDEWALL or kind == KIND_SIGN or kind == KIND_BACKDROP or kind == KIND_CAR:
                    ex = obj[j, F_BX] - obj[j, F_AX]
                    ey = obj[j, F_BY] - obj[j, F_AY]
                    ln = math.hypot(ex, ey)
                    nx = -ey / ln
                    ny = ex / ln
                    cos_i = nx * dx + ny * dy
                    if cos_i > 0:
                        nx, ny = -nx, -ny
                    else:
                        cos_i = -cos_i
                    uf = cu[hit]
                    um = uf * ln + obj[j, F_U0]
                    fpu = fp / max(cos_i, 0.15)
                    if kind == KIND_WALL or kind == KIND_BACKDROP:
                        albedo, glass, lit = _facade(j, obj, um, pz, fpu, fp, cond[C_LITWIN])
                        emit += glass * (0.10 * hor + 0.02 * cond[C_ZEN]) + lit * cond[C_WINCDM2]
                    elif kind == KIND_SIDEWALL:
                        albedo = 0.75 + 0.3 * _vnoise(um / 1.5, pz / 1.5, np.int64(obj[j, F_SEED])) * _detail(fp, 1.5)
                        view = 0.4
                    elif kind == KIND_SIGN:
                        sh = obj[j, F_Z1] - obj[j, F_Z0]
                        vm = pz - obj[j, F_Z0]
                        um = uf * ln
                        bw = 0.06
                        border = max(_band(vm, -1.0, bw, fp), _band(vm, sh - bw, sh + 1, fp),
                                     _band(um, -1.0, bw, fpu), _band(um, ln - bw, ln + 1, fpu))
                        v = vm / sh
                        inner = 1.0
                        if 0.25 < v < 0.75 and _hash(np.int64(math.floor(uf * 7)), np.int64(math.floor(v * 4)),
                                                     np.int64(obj[j, F_SEED])) > 0.55:
                            inner = 0.25
                        albedo = border * 0.8 / max(a_sun, 0.05) + (1 - border) * inner
                        retro = 6.0
                        view = 0.6
                    else:  # car face: style = face (0 front, 1 right, 2 back, 3 left)
                        hgt = obj[j, F_BH]
                        face = obj[j, F_STYLE]
                        zr = pz / hgt
                        lateral = face == 1 or face == 3
                        window = _band(zr, 0.62, 0.93, fp / hgt)
                        if lateral:
                            window *= _band(uf, 0.12, 0.88, fpu / ln)
                        else:
                            window *= _band(uf, 0.1, 0.9, fpu / ln)
                        if lateral and zr < 0.38 and (abs(uf - 0.2) < 0.09 or abs(uf - 0.8) < 0.09):
                            albedo = 0.12
                        else:
                            albedo = 1.0 - 0.93 * window
                        emit += window * 0.08 * hor
                        view = 0.6
                        if obj[j, F_X1] > 0 and (cond[C_HEADCD] > 0 or cond[C_LAMPCD] > 0):
                            if 0.35 < zr < 0.48 and (uf < 0.2 or uf > 0.8) and not lateral:
                                emit += 3e4 if face == 0 else 150.0
                else:  # round things
                    rad = obj[j, F_R]
                    rx = (px - obj[j, F_CX]) / rad
                    ry = (py - obj[j, F_CY]) / rad
                    arc = cu[hit]
                    seed = np.int64(obj[j, F_SEED])
                    if kind == KIND_CROWN:
                        zm = 0.5 * (obj[j, F_Z0] + obj[j, F_Z1])
                        half = 0.5 * (obj[j, F_Z1] - obj[j, F_Z0])
                        vz = min(max((pz - zm) / half, -1.0), 1.0)
                        q = math.sqrt(1 - vz * vz)
                        nx, ny, nz = rx * q, ry * q, vz
                        albedo = 0.55 + 0.9 * _vnoise(arc / 0.35, pz / 0.35, seed) * _detail(fp, 0.35)
                        albedo *= 0.8 + 0.4 * _vnoise(arc / 1.2, pz / 1.2, seed + 5)
                        view = 0.7
                    else:
                        nx, ny = rx, ry
                        view = 0.6
                        if kind == KIND_TRUNK:
                            albedo = 0.8 + 0.4 * _vnoise(arc / 0.1, pz / 0.5, seed) * _detail(fp, 0.1)
                        elif kind == KIND_LAMP and cond[C_LAMPCD] > 0 and pz < obj[j, F_Z0] + 0.12:
                            emit += cond[C_LAMPCD] / 0.25
                e_sun = 0.0
                if sun_on:
                    cn = nx * sx + ny * sy + nz * sz
                    if cn > 0:
                        e_sun = cond[C_SUNLUX] * cn * _sunlit(px, py, pz, nx, ny, False, gsh, gtree, gox, goy, gcell)
                e_art = _artificial(px, py, pz, nx, ny, nz, ox, oy, yaw, lamps, cond, retro)
                lum = albedo / math.pi * (a_sun * e_sun + a_sky * cond[C_SKYLUX] * view + a_lamp * e_art) + emit
            else:  # ground
                s = _bilinear(gs, (px - gox) / gcell, (py - goy) / gcell)
                d = _bilinear(gd, (px - gox) / gcell, (py - goy) / gcell)
                fp_s = fp * max(1.0, t / oz)
                rough = _vnoise(px / 2.0, py / 2.0, 7)
                if d != d:
                    albedo = 0.1
                    ad = 1e9
                else:
                    ad = abs(d)
                    if ad < road_half:
                        fine = _vnoise(px / 0.3, py / 0.3, 8) * _detail(fp_s, 0.3)
                        asphalt = 0.085 * (0.8 + 0.35 * rough) * (0.9 + 0.2 * fine)
                        patch = min(max((_vnoise(px / 5.0, py / 5.0, 9) - 0.72) * 8, 0.0), 1.0)
                        asphalt *= (1 - 0.3 * patch) * (1 - 0.4 * cond[C_RAIN])
                        paint = _band(d, -0.07, 0.07, fp) * _pulse(s, 9.0, 0.0, 3.0, fp_s)
                        lane = road_half - parking
                        paint = max(paint, _band(ad, lane - 0.06, lane + 0.06, fp))
                        if inter.shape[0]:
                            k = np.searchsorted(inter, s)
                            best = 1e9
                            for kk in (k - 1, k):
                                if 0 <= kk < inter.shape[0]:
                                    best = min(best, abs(s - inter[kk]))
                            ds = best - 0.5 * cross_m
                            paint = max(paint, _band(ds, -3.5, -0.5, fp_s) * _pulse(d, 1.0, 0.0, 0.5, fp))
                        albedo = asphalt * (1 - paint) + 0.55 * paint
                    elif ad < road_half + 0.25:
                        albedo = 0.34
                    elif ad < road_half + sidewalk:
                        albedo = 0.26 * (0.85 + 0.3 * rough) * (1 - 0.35 * _pulse(s, 1.2, 0.0, 0.04, fp_s))
                    else:
                        albedo = 0.11 * (0.7 + 0.6 * _vnoise(px / 0.8, py / 0.8, 10) * _detail(fp_s, 0.8))
                e = cond[C_SKYLUX] * 0.85
                if sun_on:
                    e += cond[C_SUNLUX] * max(sz, 0.0) * _sunlit(px, py, 0.0, 0.0, 0.0, True, gsh, gtree, gox, goy, gcell)
                e += _artificial(px, py, 0.0, 0.0, 0.0, 1.0, ox, oy, yaw, lamps, cond, 1.0)
                lum = albedo / math.pi * e
                if ad < road_half:
                    lum += 0.12 * cond[C_RAIN] * hor
            trans = math.exp(-3.0 * dist / vis)
            out[r_, c] = max(lum * trans + air * (1 - trans), 0.0)


@numba.njit(cache=True)
def _march_shadows(heights, crown_lo, crown_hi, iy, ix, ux, uy, tan_e, cell, hmax, reach_m, out_h, out_t):
    """Shadow height and tree shadow of cells (iy, ix) by marching towards the sun."""
    ny, nx = heights.shape
    for n in range(iy.shape[0]):
        best = 0.0
        tree = 0.0
        k = 1
        while True:
            rise = k * cell * tan_e
            if rise > hmax or k * cell > reach_m:
                break
            jx = int(round(ix[n] + k * ux))
            jy = int(round(iy[n] + k * uy))
            if jx < 0 or jy < 0 or jx >= nx or jy >= ny:
                break
            h = heights[jy, jx] - rise
            if h > best:
                best = h
            if crown_lo[jy, jx] <= rise <= crown_hi[jy, jx]:
                tree = 1.0
            k += 1
        out_h[iy[n], ix[n]] = best
        out_t[iy[n], ix[n]] = tree


class Renderer:
    """Renders one layout under one condition.

    Building the renderer computes what stays fixed during a traverse: the
    shadow map for the sun's direction and the per-object albedo under the
    condition's light colours.

    Parameters
    ----------
    layout
        The world.
    condition
        Light and weather (a :class:`Condition` or its name).
    intrinsics
        Camera model.
    cars
        Cars of this traverse, or None.
    seed
        Seed of the condition-specific details (clouds, which windows are lit).
    """

    def __init__(self, layout: Layout, condition: Condition | str, *, intrinsics: Intrinsics = DAVIS346,
                 cars: Cars | None = None, seed: int = 0) -> None:
        self.layout = layout
        self.condition = c = get_condition(condition)
        self.intrinsics = intrinsics
        self.cars = cars
        self.seed = int(seed) & 0x7FFFFFFF
        self._sun_w = _light_weights(c.sun_rgb)
        self._sky_w = _light_weights(c.sky_rgb)
        self._lamp_w = _light_weights((1.0, 0.8, 0.55))
        self.sun_dir = c.sun_direction()
        table = np.zeros((len(layout), _NF))
        table[:, F_KIND] = layout.kind
        table[:, [F_AX, F_AY]] = layout.seg_a
        table[:, [F_BX, F_BY]] = layout.seg_b
        table[:, [F_CX, F_CY]] = layout.center
        for col, name in ((F_R, "radius"), (F_Z0, "z0"), (F_Z1, "z1"), (F_U0, "u0"), (F_SEED, "seed"),
                          (F_STYLE, "style"), (F_FLOOR, "floor_m"), (F_PERIOD, "window_period_m"),
                          (F_WW, "window_width"), (F_WH, "window_height"), (F_BH, "building_height")):
            table[:, col] = getattr(layout, name)
        table[:, F_ASUN] = layout.rgb @ self._sun_w
        table[:, F_ASKY] = layout.rgb @ self._sky_w
        table[:, F_ALAMP] = layout.rgb @ self._lamp_w
        self._table = table
        is_lamp = layout.kind == KIND_LAMP
        self._lamps = np.ascontiguousarray(np.c_[layout.center[is_lamp], np.full(is_lamp.sum(), 6.95)])
        self._lamp_s = layout.s_m[is_lamp]
        self._mid = np.where(np.isnan(layout.center[:, :1]), 0.5 * (layout.seg_a + layout.seg_b), layout.center)
        cond = np.zeros(_NC)
        cond[[C_SUNX, C_SUNY, C_SUNZ]] = self.sun_dir
        cond[C_SUNON] = float(c.sun_up)
        cond[C_SUNLUX] = c.sun_lux
        cond[C_SKYLUX] = c.sky_lux
        cond[C_ZEN] = c.sky_zenith_cdm2
        cond[C_HOR] = c.sky_horizon_cdm2
        cond[C_DISK] = c.sun_disk_cdm2
        cond[C_CLOUDS] = c.clouds
        cond[C_LAMPCD] = c.lamp_cd
        cond[C_HEADCD] = c.headlight_cd
        cond[C_LITWIN] = c.lit_windows
        cond[C_WINCDM2] = c.window_cdm2
        cond[C_VIS] = min(c.fog_visibility_m, 4000.0)
        cond[C_RAIN] = c.rain
        cond[C_SEED] = self.seed % 1_000_003
        cond[C_AIR] = c.sky_horizon_cdm2 * (0.9 if np.isfinite(c.fog_visibility_m) else 0.6)
        self._cond = cond
        st = layout.street
        self._street = np.array([st.road_half_m, st.sidewalk_m, st.parking_m, st.cross_street_m])
        if c.sun_up:
            self._shadow_h, self._tree_shadow = self._shadow_maps()
        else:
            self._shadow_h = self._tree_shadow = np.zeros((2, 2), np.float32)

    def _shadow_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """Height (m) below which a point is in building shadow, and tree shadow on the ground [0, 1]."""
        lay = self.layout
        grid = lay.grid
        ny, nx = grid.s.shape
        cell = grid.cell_m
        heights = np.zeros((ny, nx), np.float32)
        for quad, h in zip(lay.footprints, lay.footprint_height):
            _fill_polygon(heights, quad, h, grid.origin, cell)
        crown_lo = np.full((ny, nx), np.inf, np.float32)
        crown_hi = np.full((ny, nx), -np.inf, np.float32)
        for x, y, r, z0, z1 in lay.crowns:
            _fill_disk(crown_lo, crown_hi, (x, y), r, z0, z1, grid.origin, cell)
        street = lay.street
        corridor = np.abs(np.nan_to_num(grid.d, nan=1e9)) < street.road_half_m + street.sidewalk_m + 30
        iy, ix = np.nonzero(corridor)
        horiz = max(float(np.hypot(*self.sun_dir[:2])), 1e-6)
        tan_e = float(self.sun_dir[2]) / horiz
        ux, uy = float(self.sun_dir[0]) / horiz, float(self.sun_dir[1]) / horiz
        hmax = max(float(heights.max(initial=0.0)), float(lay.crowns[:, 4].max(initial=0.0)))
        out_h = np.zeros((ny, nx), np.float32)
        out_t = np.zeros((ny, nx), np.float32)
        _march_shadows(heights, crown_lo, crown_hi, iy.astype(np.int64), ix.astype(np.int64), ux, uy, tan_e,
                       cell, hmax, 150.0, out_h, out_t)
        return out_h, out_t

    def _objects(self, pose: Pose, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Rows of the object table near ``pose`` (cars placed at ``t_s``), and the nearby lamps."""
        lay = self.layout
        near = np.flatnonzero((lay.s_m > pose.s_m - 40) & (lay.s_m < pose.s_m + 220))
        rel = self._mid[near] - (pose.x, pose.y)
        near = near[np.einsum("ij,ij->i", rel, rel) < 230.0**2]
        rows = [self._table[near]]
        if self.cars is not None and len(self.cars):
            rows.append(self._car_rows(pose, t_s))
        lamps = self._lamps[np.abs(self._lamp_s - pose.s_m) < 90]
        return np.ascontiguousarray(np.concatenate(rows)), np.ascontiguousarray(lamps)

    def _car_rows(self, pose: Pose, t_s: float) -> np.ndarray:
        cars = self.cars
        s = cars.s0_m + cars.speed_mps * t_s
        idx = np.flatnonzero((s > pose.s_m - 30) & (s < pose.s_m + 160))
        route = self.layout.route
        rows = np.zeros((4 * len(idx), _NF))
        if not len(idx):
            return rows
        centre = route.offset(s[idx], cars.d_m[idx])
        _, h = route.at(s[idx])
        h = h + np.where(cars.speed_mps[idx] < 0, np.pi, 0.0)
        fwd = np.stack([np.cos(h), np.sin(h)], 1)
        left = np.stack([-np.sin(h), np.cos(h)], 1)
        hl = (0.5 * cars.length_m[idx])[:, None]
        hw = (0.5 * cars.width_m[idx])[:, None]
        fl, fr = centre + fwd * hl + left * hw, centre + fwd * hl - left * hw
        bl, br = centre - fwd * hl + left * hw, centre - fwd * hl - left * hw
        rgb = cars.rgb[idx]
        for face, (a, b) in enumerate(((fl, fr), (fr, br), (br, bl), (bl, fl))):
            part = rows[face * len(idx):(face + 1) * len(idx)]
            part[:, F_KIND] = KIND_CAR
            part[:, [F_AX, F_AY]] = a
            part[:, [F_BX, F_BY]] = b
            part[:, [F_CX, F_CY]] = np.nan
            part[:, F_Z0] = 0.15
            part[:, F_Z1] = cars.height_m[idx]
            part[:, F_BH] = cars.height_m[idx]
            part[:, F_STYLE] = face
            part[:, F_X1] = cars.speed_mps[idx] != 0
            part[:, F_ASUN] = rgb @ self._sun_w
            part[:, F_ASKY] = rgb @ self._sky_w
            part[:, F_ALAMP] = rgb @ self._lamp_w
        return rows

    def render(self, pose: Pose, t_s: float = 0.0) -> np.ndarray:
        """Scene luminance seen from ``pose`` at time ``t_s`` (seconds; moves the cars).

        Returns
        -------
        numpy.ndarray
            float32 (H, W), cd/m^2, >= 0 (before the lens; see :func:`sim.scenes.camera.optics`).
        """
        cam = self.intrinsics
        grid = self.layout.grid
        obj, lamps = self._objects(pose, t_s)
        out = np.empty(cam.size.shape, np.float32)
        _render_kernel(out, float(cam.f_px), float(cam.cx), float(cam.cy + pose.pitch_px), float(pose.x),
                       float(pose.y), float(pose.z), float(pose.yaw), obj, self._cond, self._street, grid.s, grid.d,
                       self._shadow_h, self._tree_shadow, float(grid.origin[0]), float(grid.origin[1]),
                       float(grid.cell_m), self.layout.intersections, lamps)
        return out

    def sky_luminance(self, direction: np.ndarray, pose: Pose) -> float:
        """Luminance (cd/m^2) of the sky in the unit direction (east, north, up)."""
        return float(_sky(float(direction[0]), float(direction[1]), float(direction[2]), pose.x, pose.y, self._cond))


def _light_weights(rgb) -> np.ndarray:
    """Luminance weights of a light of colour ``rgb`` scaled to unit luminance."""
    rgb = np.asarray(rgb, dtype=np.float64)
    w = _LUMA.astype(np.float64) * rgb
    return w / w.sum()


def _fill_polygon(raster: np.ndarray, quad: np.ndarray, value: float, origin, cell: float) -> None:
    """Set ``raster`` to ``max(raster, value)`` over the cells whose centres fall inside convex ``quad``."""
    ny, nx = raster.shape
    gx = (quad[:, 0] - origin[0]) / cell
    gy = (quad[:, 1] - origin[1]) / cell
    x0, x1 = max(int(np.floor(gx.min())), 0), min(int(np.ceil(gx.max())) + 1, nx)
    y0, y1 = max(int(np.floor(gy.min())), 0), min(int(np.ceil(gy.max())) + 1, ny)
    if x0 >= x1 or y0 >= y1:
        return
    X, Y = np.meshgrid(np.arange(x0, x1), np.arange(y0, y1))
    sign = None
    inside = np.ones(X.shape, bool)
    for k in range(4):
        ax, ay = gx[k], gy[k]
        bx, by = gx[(k + 1) % 4], gy[(k + 1) % 4]
        cross = (bx - ax) * (Y - ay) - (by - ay) * (X - ax)
        if sign is None:
            sign = 1.0 if ((bx - ax) * (gy[(k + 2) % 4] - ay) - (by - ay) * (gx[(k + 2) % 4] - ax)) > 0 else -1.0
        inside &= cross * sign >= 0
    view = raster[y0:y1, x0:x1]
    view[inside] = np.maximum(view[inside], value)


def _fill_disk(lo: np.ndarray, hi: np.ndarray, xy, r: float, z0: float, z1: float, origin, cell: float) -> None:
    ny, nx = lo.shape
    cx, cy = (xy[0] - origin[0]) / cell, (xy[1] - origin[1]) / cell
    rc = r / cell
    x0, x1 = max(int(cx - rc), 0), min(int(cx + rc) + 2, nx)
    y0, y1 = max(int(cy - rc), 0), min(int(cy + rc) + 2, ny)
    if x0 >= x1 or y0 >= y1:
        return
    X, Y = np.meshgrid(np.arange(x0, x1), np.arange(y0, y1))
    inside = (X - cx) ** 2 + (Y - cy) ** 2 <= rc * rc
    lo[y0:y1, x0:x1][inside] = np.minimum(lo[y0:y1, x0:x1][inside], z0)
    hi[y0:y1, x0:x1][inside] = np.maximum(hi[y0:y1, x0:x1][inside], z1)


def rain_streaks(radiance: np.ndarray, *, rain: float, rng: np.random.Generator, level: float) -> np.ndarray:
    """Add falling-rain streaks to a luminance image (a new array; the input is not changed).

    Parameters
    ----------
    radiance
        float32 (H, W) luminance, cd/m^2.
    rain
        Intensity in [0, 1] (streak count scales with it).
    rng
        Source of the streak positions (one draw per frame).
    level
        Luminance added along a streak, cd/m^2 (a fraction of the sky's).
    """
    out = np.array(radiance, dtype=np.float32, copy=True)
    if rain <= 0:
        return out
    H, W = out.shape
    n = int(rng.poisson(rain * 250))
    if n == 0:
        return out
    x0 = rng.uniform(0, W, n)
    y0 = rng.uniform(-20, H, n)
    length = rng.integers(6, 22, n)
    steps = np.arange(22)
    ys = (y0[:, None] + steps[None, :]).astype(np.int64)
    xs = (x0[:, None] + 0.25 * steps[None, :]).astype(np.int64)
    ok = (steps[None, :] < length[:, None]) & (ys >= 0) & (ys < H) & (xs >= 0) & (xs < W)
    np.add.at(out, (ys[ok], xs[ok]), np.float32(level))
    return out
