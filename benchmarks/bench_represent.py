"""Speed of evvpr's event representations and noise filters against tonic and plain numpy.

Same input for every method in one run: ``--events`` events (default 10 million) at
346x260 (DAVIS346), uniformly spread over the Ev-ReconNet window of 2 x 100 ms.
Compared, on one core (the process is pinned to one CPU; numba runs single-threaded):

- event image (|ON - OFF| standardised) and the T = 10 event tensor: evvpr (numba)
  against tonic's ``ToFrame``, a ``numpy.add.at`` baseline and a ``numpy.bincount``
  formulation on a flat int32 index;
- the T = 10 polarity tensor (each bin's OFF and ON counts, the shipped
  ``evreconnet-c``'s input kind): evvpr against tonic's ``ToFrame``, whose frames are
  exactly its counts;
- E2VID voxel grid (10 bins): evvpr against tonic's ``ToVoxelGrid`` and ``numpy.add.at``;
- noise filters on a stream of the same size spread over 10 s (1 M events/s):
  evvpr's hot-pixel removal, refractory filter and background-activity filter, and
  tonic's ``refractory_period_numpy`` / ``denoise_numpy`` (Python loops, so run on
  the first ``--tonic-filter-events`` events of the same stream; rates compared).

Every method's output is checked against evvpr's before timing. Each timing is the
median of ``--repeat`` runs after one warm-up, in CPU seconds of the (single)
benchmark thread, which is robust to other processes sharing the machine; the median
wall time is recorded as well. Rates and ratios use CPU time. Results go to ``bench_represent.json``
next to this script.

Usage::

    uv run python benchmarks/bench_represent.py [--events 10000000] [--repeat 5]
"""

from __future__ import annotations

import os

# One core: set before numpy / numba are imported.
for _var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import sys
from collections.abc import Callable
from pathlib import Path

import numba
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import argument_parser, load_average, measure, pin_one_core, write_report  # noqa: E402

from evvpr.denoise import (
    background_activity_filter,
    find_hot_pixels,
    pixel_event_counts,
    refractory_filter,
    remove_hot_pixels,
)
from evvpr.events import Events, SensorSize
from evvpr.represent import event_image, event_tensor, polarity_tensor, time_bin_counts, voxel_grid_bilinear

SIZE = SensorSize(260, 346)
DT_US = 100_000
BINS = 10
T_US = 1_000_000  # sample time; window [0.9 s, 1.1 s)


def make_stream(n: int, t0: int, span: int, seed: int) -> Events:
    rng = np.random.default_rng(seed)
    t = np.sort(rng.integers(t0, t0 + span, n, dtype=np.int64))
    x = rng.integers(0, SIZE.width, n, dtype=np.uint16)
    y = rng.integers(0, SIZE.height, n, dtype=np.uint16)
    p = (rng.integers(0, 2, n, dtype=np.int8) * 2 - 1).astype(np.int8)
    return Events(t, x, y, p, SIZE)


# ------------------------------------------------------------ baselines
def standardise(a: np.ndarray) -> np.ndarray:
    a = a.astype(np.float64)
    s = a.std()
    return np.zeros(a.shape, np.float32) if s == 0 else ((a - a.mean()) / s).astype(np.float32)


def scale255(c: np.ndarray) -> np.ndarray:
    m = c.max()
    return np.zeros(c.shape, np.float32) if m == 0 else (c * 255.0 / m).astype(np.float32)


def image_add_at(ev: Events, t0: int, t1: int) -> np.ndarray:
    w = ev.window(t0, t1)
    img = np.zeros(SIZE.shape, np.int64)
    np.add.at(img, (w.y, w.x), w.p)
    return standardise(np.abs(img))


def image_bincount(ev: Events, t0: int, t1: int) -> np.ndarray:
    w = ev.window(t0, t1)
    idx = (w.y.astype(np.int32) * SIZE.width + w.x) * 2 + (w.p > 0)
    c = np.bincount(idx, minlength=2 * SIZE.height * SIZE.width).reshape(*SIZE.shape, 2)
    return standardise(np.abs(c[..., 1] - c[..., 0]))


def tensor_add_at(ev: Events, t0: int, t1: int) -> np.ndarray:
    w = ev.window(t0, t1)
    b = (w.t_us - t0) * BINS // (t1 - t0)
    out = np.zeros((BINS, *SIZE.shape), np.int64)
    np.add.at(out, (b, w.y, w.x), 1)
    return scale255(out)


def tensor_bincount(ev: Events, t0: int, t1: int) -> np.ndarray:
    w = ev.window(t0, t1)
    rel = (w.t_us - t0).astype(np.int32)  # the cheapest dtype that holds the window: 2 dt < 2**31 / BINS
    plane = SIZE.height * SIZE.width
    flat = (rel * BINS // (t1 - t0)) * plane + w.y.astype(np.int32) * SIZE.width + w.x
    return scale255(np.bincount(flat, minlength=BINS * plane).reshape(BINS, *SIZE.shape))


def voxel_add_at(ev: Events, t0: int, t1: int) -> np.ndarray:
    w = ev.window(t0, t1)
    ts = (BINS - 1) * (w.t_us - w.t_us[0]).astype(np.float64) / max(1, int(w.t_us[-1] - w.t_us[0]))
    ti = ts.astype(np.int64)
    dts = ts - ti
    pix = w.y.astype(np.int64) * SIZE.width + w.x
    plane = SIZE.height * SIZE.width
    out = np.zeros(BINS * plane)
    ok = ti < BINS
    np.add.at(out, ti[ok] * plane + pix[ok], (w.p * (1 - dts))[ok])
    ok = ti + 1 < BINS
    np.add.at(out, (ti[ok] + 1) * plane + pix[ok], (w.p * dts)[ok])
    return out.reshape(BINS, *SIZE.shape).astype(np.float32)


# ---------------------------------------------------------------- main
def main() -> None:
    parser = argument_parser(__file__, __doc__)
    parser.add_argument("--events", type=int, default=10_000_000)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--tonic-repeat", type=int, default=3)
    parser.add_argument("--tonic-filter-events", type=int, default=200_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    pin_one_core()
    numba.set_num_threads(1)
    import tonic.functional as tf
    from tonic.transforms import ToFrame, ToVoxelGrid

    n = args.events
    t0, t1 = T_US - DT_US, T_US + DT_US
    ev = make_stream(n, t0, t1 - t0, args.seed)
    tonic_size = (SIZE.width, SIZE.height, 2)  # tonic: (W, H, P)
    tonic_dtype = np.dtype([("x", np.int16), ("y", np.int16), ("t", np.int64), ("p", np.int8)])
    structured = ev.to_structured(tonic_dtype)

    frame_image = ToFrame(sensor_size=tonic_size, time_window=2 * DT_US, start_time=t0, end_time=t1)
    frame_tensor = ToFrame(sensor_size=tonic_size, time_window=2 * DT_US // BINS, start_time=t0, end_time=t1)
    to_voxel = ToVoxelGrid(sensor_size=tonic_size, n_time_bins=BINS)

    def tonic_image():
        f = frame_image(structured)[0]
        return standardise(np.abs(f[1].astype(np.int64) - f[0]))

    def tonic_tensor():
        return scale255(frame_tensor(structured).sum(axis=1))

    def tonic_polarity_tensor():
        return scale255(frame_tensor(structured))

    # same results before timing
    reference_image = event_image(ev, T_US, dt_us=DT_US)
    reference_tensor = event_tensor(ev, T_US, dt_us=DT_US, bins=BINS)
    for other in (tonic_image(), image_add_at(ev, t0, t1), image_bincount(ev, t0, t1)):
        np.testing.assert_allclose(other, reference_image, rtol=1e-5, atol=1e-5)
    for other in (tonic_tensor(), tensor_add_at(ev, t0, t1), tensor_bincount(ev, t0, t1)):
        np.testing.assert_array_equal(other, reference_tensor)
    np.testing.assert_array_equal(tonic_polarity_tensor(), polarity_tensor(ev, T_US, dt_us=DT_US, bins=BINS))
    np.testing.assert_allclose(
        voxel_add_at(ev, t0, t1), voxel_grid_bilinear(ev, bins=BINS, t0_us=t0, t1_us=t1), rtol=1e-4, atol=1e-3
    )

    results: dict[str, dict[str, dict]] = {}

    def record(group: str, name: str, fn: Callable[[], object], n_events: int, repeat: int) -> None:
        # Every method runs on this one thread: its thread CPU time is the time it takes on an
        # idle core, and unlike wall time does not grow when other processes share the core.
        t = measure(fn, repeat=repeat, clock="thread")  # the warm-up compiles numba kernels
        results.setdefault(group, {})[name] = t.row(name, group=group, events=n_events,
                                                    mev_per_s=n_events / t.median_s / 1e6)
        print(
            f"{group:13s} {name:24s} {t.median_s * 1e3:9.2f} ms cpu {t.wall_s * 1e3:9.2f} ms wall "
            f"{n_events / t.median_s / 1e6:8.1f} M events/s",
            flush=True,
        )

    r, tr = args.repeat, args.tonic_repeat
    record("image", "evvpr", lambda: event_image(ev, T_US, dt_us=DT_US), n, r)
    record("image", "numpy.bincount", lambda: image_bincount(ev, t0, t1), n, r)
    record("image", "numpy.add.at", lambda: image_add_at(ev, t0, t1), n, tr)
    record("image", "tonic.ToFrame", tonic_image, n, tr)
    record("tensor", "evvpr", lambda: event_tensor(ev, T_US, dt_us=DT_US, bins=BINS), n, r)
    record("tensor", "evvpr counts only", lambda: time_bin_counts(ev, t0_us=t0, t1_us=t1, bins=BINS), n, r)
    record("tensor", "numpy.bincount", lambda: tensor_bincount(ev, t0, t1), n, r)
    record("tensor", "numpy.add.at", lambda: tensor_add_at(ev, t0, t1), n, tr)
    record("tensor", "tonic.ToFrame", tonic_tensor, n, tr)
    record("polarity_tensor", "evvpr", lambda: polarity_tensor(ev, T_US, dt_us=DT_US, bins=BINS), n, r)
    record("polarity_tensor", "tonic.ToFrame", tonic_polarity_tensor, n, tr)
    record("voxel", "evvpr", lambda: voxel_grid_bilinear(ev, bins=BINS, t0_us=t0, t1_us=t1), n, r)
    record("voxel", "numpy.add.at", lambda: voxel_add_at(ev, t0, t1), n, tr)
    record("voxel", "tonic.ToVoxelGrid", lambda: to_voxel(structured), n, tr)

    # noise filters: 1 M events/s over 10 s
    noisy = make_stream(n, 0, 10_000_000, args.seed + 1)
    hot = find_hot_pixels(pixel_event_counts(noisy), top_n=20)
    record("denoise", "evvpr hot-pixel detect", lambda: find_hot_pixels(pixel_event_counts(noisy), top_n=20), n, r)
    record("denoise", "evvpr hot-pixel remove", lambda: remove_hot_pixels(noisy, hot), n, r)
    record("denoise", "evvpr refractory", lambda: refractory_filter(noisy, dead_time_us=1000), n, r)
    record("denoise", "evvpr BAF 8", lambda: background_activity_filter(noisy, window_us=2000), n, r)
    record("denoise", "evvpr BAF 4", lambda: background_activity_filter(noisy, window_us=2000, connectivity=4), n, r)
    m = min(args.tonic_filter_events, n)
    part = noisy[:m]
    part = Events(part.t_us + 2000, part.x, part.y, part.p, SIZE)  # past tonic's start-up window
    tonic_part = part.to_structured()
    np.testing.assert_array_equal(
        refractory_filter(part, dead_time_us=1001, extend=True).events.to_structured(),
        tf.refractory_period_numpy(tonic_part, refractory_period=1000),
    )
    np.testing.assert_array_equal(
        background_activity_filter(part, window_us=2000, connectivity=4).events.to_structured(),
        tf.denoise_numpy(tonic_part, filter_time=2000),
    )
    record("denoise_small", "evvpr refractory", lambda: refractory_filter(part, dead_time_us=1001, extend=True), m, r)
    record("denoise_small", "tonic refractory", lambda: tf.refractory_period_numpy(tonic_part, 1000), m, 1)
    record(
        "denoise_small", "evvpr BAF 4", lambda: background_activity_filter(part, window_us=2000, connectivity=4), m, r
    )
    record("denoise_small", "tonic denoise", lambda: tf.denoise_numpy(tonic_part, filter_time=2000), m, 1)

    def ratio(group: str, a: str, b: str) -> float:
        return results[group][b]["median_s"] / results[group][a]["median_s"]

    ratios = {
        "image: evvpr / tonic.ToFrame": ratio("image", "evvpr", "tonic.ToFrame"),
        "image: evvpr / numpy.add.at": ratio("image", "evvpr", "numpy.add.at"),
        "image: evvpr / numpy.bincount": ratio("image", "evvpr", "numpy.bincount"),
        "tensor: evvpr / tonic.ToFrame": ratio("tensor", "evvpr", "tonic.ToFrame"),
        "tensor: evvpr / numpy.add.at": ratio("tensor", "evvpr", "numpy.add.at"),
        "polarity tensor: evvpr / tonic.ToFrame": ratio("polarity_tensor", "evvpr", "tonic.ToFrame"),
        "tensor: evvpr / numpy.bincount": ratio("tensor", "evvpr", "numpy.bincount"),
        "voxel: evvpr / tonic.ToVoxelGrid": ratio("voxel", "evvpr", "tonic.ToVoxelGrid"),
        "voxel: evvpr / numpy.add.at": ratio("voxel", "evvpr", "numpy.add.at"),
        "refractory: evvpr / tonic": ratio("denoise_small", "evvpr refractory", "tonic refractory"),
        "BAF (4 neighbours): evvpr / tonic denoise": ratio("denoise_small", "evvpr BAF 4", "tonic denoise"),
    }
    print("\nspeed-ups (how many times faster evvpr is):")
    for k, v in ratios.items():
        print(f"  {k:45s} {v:8.1f}x")
    targets = {
        "tensor >= 200 M events/s": results["tensor"]["evvpr"]["mev_per_s"] >= 200,
        "tensor >= 10x tonic.ToFrame": ratios["tensor: evvpr / tonic.ToFrame"] >= 10,
        "filters >= 20 M events/s": min(
            results["denoise"][k]["mev_per_s"] for k in ("evvpr hot-pixel remove", "evvpr refractory", "evvpr BAF 8")
        )
        >= 20,
    }
    print("targets:", ", ".join(f"{k}: {'met' if v else 'MISSED'}" for k, v in targets.items()))

    write_report(
        args.out, Path(__file__).stem, packages=("numba", "tonic"),
        input={
            "events": n,
            "sensor": str(SIZE),
            "window_us": [t0, t1],
            "bins": BINS,
            "denoise_stream_us": 10_000_000,
            "tonic_filter_events": m,
            "repeat": r,
            "tonic_repeat": tr,
            "seed": args.seed,
            "numba_threads": numba.get_num_threads(),
        },
        results=[row for group in results.values() for row in group.values()],
        ratios=ratios,
        targets=targets,
        notes={"load_average": load_average()},
    )


if __name__ == "__main__":
    main()
