"""Fixed-pattern and temporal noise of the pixel model (equations in :mod:`sim.pixel`).

Every function takes the random generator as an argument; the draws happen in a
fixed order, so one seed gives one sensor and one noise sequence, bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from sim.pixel import DARK_OFFSET, PixelConfig

__all__ = ["draw_thresholds", "leak_rates", "leak_phase", "ShotTable", "shot_table", "shot_counts", "shot_events",
           "shot_noise"]


def draw_thresholds(shape: tuple[int, int], config: PixelConfig, *, rng: np.random.Generator):
    """Per-pixel ON and OFF thresholds, ``max(N(C, sigma), C_min)``, float64 ``shape`` each.

    Without mismatch (``threshold_sigma == 0``) nothing is drawn.
    """
    if config.threshold_sigma == 0:
        return (np.full(shape, config.threshold_on), np.full(shape, config.threshold_off))
    on = rng.normal(config.threshold_on, config.threshold_sigma, shape)
    off = rng.normal(config.threshold_off, config.threshold_sigma, shape)
    return np.maximum(on, config.threshold_min), np.maximum(off, config.threshold_min)


def leak_rates(shape: tuple[int, int], config: PixelConfig, *, rng: np.random.Generator):
    """Per-pixel leak event rates in Hz and the hot-pixel mask, or ``(None, None)``.

    Rates are ``leak_rate_hz * exp(z s - s^2 / 2)`` with ``z ~ N(0, 1)`` and
    ``s = leak_spread_decades * ln 10`` (log-normal with mean ``leak_rate_hz``);
    ``round(hot_pixel_fraction * H * W)`` pixels, chosen without replacement, leak at
    ``hot_pixel_rate_hz`` instead.
    """
    n_hot = int(round(config.hot_pixel_fraction * shape[0] * shape[1]))
    if config.leak_rate_hz == 0 and n_hot == 0:
        return None, None
    rates = np.full(shape, float(config.leak_rate_hz))
    if config.leak_rate_hz > 0 and config.leak_spread_decades > 0:
        s = config.leak_spread_decades * math.log(10)
        rates *= np.exp(rng.standard_normal(shape) * s - 0.5 * s * s)
    hot = np.zeros(shape, bool)
    if n_hot:
        hot.flat[rng.choice(hot.size, n_hot, replace=False)] = True
        rates[hot] = config.hot_pixel_rate_hz
    return rates, hot


def leak_phase(thresholds_on: np.ndarray, rates: np.ndarray, *, rng: np.random.Generator) -> np.ndarray:
    """Initial offset of the reference below the signal, ``u * C_on`` with ``u ~ U(0, 1)``
    where the pixel leaks (0 elsewhere), so that leak events start desynchronised."""
    return np.where(rates > 0, rng.random(rates.shape) * thresholds_on, 0.0)


@dataclass(frozen=True, eq=False)
class ShotTable:
    """Walker's alias table for drawing pixels with probability proportional to a weight.

    Attributes
    ----------
    total
        Sum of the weights.
    prob, alias
        Per-cell acceptance probability (float64) and alias pixel (int32); empty
        when all weights are equal (then a pixel is drawn uniformly).
    """

    total: float
    prob: np.ndarray
    alias: np.ndarray


@numba.njit(cache=True, nogil=True)
def _alias(weights):  # pragma: no cover
    """Vose's construction of the alias table of ``weights`` (O(N))."""
    n = weights.size
    scaled = weights * (n / weights.sum())
    prob = np.ones(n)
    alias = np.arange(n).astype(np.int32)
    small = np.empty(n, np.int64)
    large = np.empty(n, np.int64)
    ns = 0
    nl = 0
    for i in range(n):
        if scaled[i] < 1.0:
            small[ns] = i
            ns += 1
        else:
            large[nl] = i
            nl += 1
    while ns > 0 and nl > 0:
        ns -= 1
        s = small[ns]
        g = large[nl - 1]
        prob[s] = scaled[s]
        alias[s] = g
        scaled[g] = (scaled[g] + scaled[s]) - 1.0
        if scaled[g] < 1.0:
            nl -= 1
            small[ns] = g
            ns += 1
    return prob, alias


def shot_table(scale: np.ndarray) -> ShotTable:
    """The :class:`ShotTable` of per-pixel rate scales (``C_nominal / C``)."""
    flat = np.ascontiguousarray(scale, dtype=np.float64).reshape(-1)
    if np.all(flat == flat[0]):
        return ShotTable(float(flat[0]) * flat.size, np.empty(0), np.empty(0, np.int32))
    prob, alias = _alias(flat)
    return ShotTable(float(flat.sum()), prob, alias)


@numba.njit(cache=True, nogil=True)
def _thin(cells, u, prob, alias, radiance, offset, inv_range, bright_factor, dt, polarity, width,
          ref, signal, out_off, out_x, out_y, out_p, count):  # pragma: no cover
    n_pix = radiance.size
    for c in range(cells.size):
        v = cells[c] * n_pix
        k = min(int(v), n_pix - 1)
        if prob.size and v - k >= prob[k]:  # the fraction of the cell draw is a fresh uniform
            k = alias[k]
        b = min((radiance[k] + offset) * inv_range, 1.0)
        if u[c, 0] < 1.0 + (bright_factor - 1.0) * b:
            y = k // width
            out_off[count] = min(1 + int(u[c, 1] * dt), dt)
            out_x[count] = k - y * width
            out_y[count] = y
            out_p[count] = polarity
            count += 1
            if ref.size:
                ref[k] = signal[k]
    return count


def shot_counts(table_on: ShotTable, table_off: ShotTable, frame_interval_us: int, config: PixelConfig, *,
                rng: np.random.Generator) -> tuple[int, int]:
    """Numbers of ON and OFF shot-noise candidates of one frame interval (the first draws of :func:`shot_noise`)."""
    scale = config.shot_rate_hz / 2 * frame_interval_us * 1e-6
    return int(rng.poisson(scale * table_on.total)), int(rng.poisson(scale * table_off.total))


def shot_events(radiance, table_on, table_off, counts, frame_interval_us, config, *, rng, width, ref, signal,
                out_off, out_x, out_y, out_p, count) -> int:
    """The rest of :func:`shot_noise`, written into event buffers from ``count`` on.

    The buffers must hold ``count + sum(counts)`` events. Where ``ref`` is not empty,
    a pixel's reference is reset to ``signal`` at each of its events. Returns the
    new count.
    """
    flat = np.ascontiguousarray(radiance, dtype=np.float32).reshape(-1)
    offset = DARK_OFFSET * config.white_level
    inv_range = 1.0 / (config.white_level + offset)
    for polarity, table, k in ((1, table_on, counts[0]), (-1, table_off, counts[1])):
        # sorted uniforms (normalised exponential spacings) pick the cells in increasing order
        gaps = rng.standard_exponential(k + 1)
        cells = np.cumsum(gaps[:k]) / gaps.sum()
        u = rng.random((k, 2))
        count = _thin(cells, u, table.prob, table.alias, flat, offset, inv_range, config.shot_bright_factor,
                      frame_interval_us, polarity, width, ref, signal, out_off, out_x, out_y, out_p, count)
    return count


def shot_noise(
    radiance: np.ndarray,
    table_on: ShotTable,
    table_off: ShotTable,
    frame_interval_us: int,
    config: PixelConfig,
    *,
    rng: np.random.Generator,
):
    """Shot-noise events of one frame interval of ``frame_interval_us``.

    The rate of polarity ``q`` at pixel ``i`` is
    ``shot_rate_hz / 2 * scale_q[i] * (1 + (shot_bright_factor - 1) * min(b(I_i), 1))``
    with ``scale_q = C_nominal / C_q`` (v2e). Candidates form a Poisson process of
    rate ``shot_rate_hz / 2 * sum(scale_q)``; each gets a pixel drawn with
    probability ``scale_q[i] / sum(scale_q)`` (alias table), a time uniform over
    the offsets ``1..frame_interval_us``, and is kept with the brightness term as probability
    (at least ``shot_bright_factor``, so few are drawn in vain). The draws are: the
    two candidate counts (:func:`shot_counts`); then per polarity exponential
    spacings giving sorted uniforms that pick the alias cells in increasing order
    (the candidates are exchangeable, so the order changes nothing but memory
    traffic; a cell draw's fraction decides the alias) and two uniforms per
    candidate for acceptance and time.

    Parameters
    ----------
    radiance
        The frame at the end of the interval, (H, W).
    table_on, table_off
        :func:`shot_table` of ``scale_on`` and ``scale_off``.

    Returns
    -------
    tuple
        ``(offset_us int32, x uint16, y uint16, polarity int8)``, unsorted.
    """
    if config.shot_rate_hz == 0 or frame_interval_us <= 0:
        return np.empty(0, np.int32), np.empty(0, np.uint16), np.empty(0, np.uint16), np.empty(0, np.int8)
    counts = shot_counts(table_on, table_off, frame_interval_us, config, rng=rng)
    n = sum(counts)
    out = (np.empty(n, np.int32), np.empty(n, np.uint16), np.empty(n, np.uint16), np.empty(n, np.int8))
    m = shot_events(radiance, table_on, table_off, counts, frame_interval_us, config, rng=rng, width=radiance.shape[1],
                    ref=np.empty(0), signal=np.empty(0, np.float32), out_off=out[0], out_x=out[1], out_y=out[2],
                    out_p=out[3], count=0)
    return tuple(column[:m] for column in out)
