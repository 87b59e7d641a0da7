"""Event simulator: frames/s and events/s at 346x260 on one core, against plain numpy.

Inputs (decoded to radiance beforehand; decoding is timed apart):

* ``drive``: the real dash-camera video ``../shared/data/real/drive_346x260.mp4``
  (9 frames at 25 fps), played forward and backward to ``--frames`` frames;
* ``translate``: its first frame moving 0.5 pixel per frame (bilinear warp),
  ``--frames`` frames at 1 kHz: a long moving sequence.

Each is simulated by ``sim.EventSimulator`` in ``ideal`` and ``noisy`` (the
pixel core, no upsampling) and, as the in-run baseline, by a plain vectorised numpy
implementation of the same ideal model (ESIM crossings, lin-log brightness, a
stable argsort by time), which must give the same number of events. Times are
medians of ``--repeat`` runs after a warm-up, wall clock, on one pinned core;
CPU time is recorded too because the machine may be shared.

    uv run python benchmarks/bench_sim.py [--frames 300] [--repeat 5]
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import argument_parser, load_average, measure, pin_one_core, write_report  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
VIDEO = ROOT.parent / "shared" / "data" / "real" / "drive_346x260.mp4"
TARGET_FPS, TARGET_MEPS = 1200.0, 20.0  # issue 4: ideal on one core; noisy at least half of it


# ------------------------------------------------------------ numpy baseline
class NumpyESIM:
    """The ideal pixel model in plain vectorised numpy (the baseline a user would write)."""

    def __init__(self, shape, threshold=0.2, level=20.0):
        self.C, self.level = threshold, np.float32(level)
        self.slope = np.float32(math.log(level) / level)
        self.width = shape[1]
        self.L = self.ref = self.t = None

    def brightness(self, radiance):
        return np.where(radiance < self.level, radiance * self.slope,
                        np.log(np.maximum(radiance, self.level))).astype(np.float32).astype(np.float64)

    def step(self, t_us, radiance):
        L1 = self.brightness(radiance).ravel()
        if self.L is None:
            self.L, self.ref, self.t = L1, L1.copy(), t_us
            return np.empty(0, np.int64), np.empty(0, np.int64), np.empty(0, np.int8)
        L0, dt, C = self.L, t_us - self.t, self.C
        D0, D1 = L0 - self.ref, L1 - self.ref
        n_on = np.where(D1 >= C - 1e-9, np.floor((D1 + 1e-9) / C), 0).astype(np.int64)
        n_off = np.where(D1 <= 1e-9 - C, np.floor((1e-9 - D1) / C), 0).astype(np.int64)
        ts, idx, pol = [], [], []
        for sign, n in ((1, n_on), (-1, n_off)):
            pix = np.flatnonzero(n)
            counts = n[pix]
            rep = np.repeat(pix, counts)
            k = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts) + 1
            s = (sign * k * C - D0[rep]) / (D1[rep] - D0[rep])
            ts.append(self.t + np.clip(np.floor(s * dt + 0.5), 1, dt).astype(np.int64))
            idx.append(rep)
            pol.append(np.full(len(rep), sign, np.int8))
            self.ref[pix] += sign * counts * C
        t = np.concatenate(ts)
        order = np.argsort(t, kind="stable")
        i = np.concatenate(idx)[order]
        self.L, self.t = L1, t_us
        return t[order], i, np.concatenate(pol)[order]


# -------------------------------------------------------------------- inputs
def inputs(n_frames: int):
    import cv2

    from sim import VideoFrames

    video = [r for _, r in VideoFrames(VIDEO)]
    start = time.perf_counter()
    for _ in range(5):
        decoded = sum(1 for _ in VideoFrames(VIDEO))
    decode_fps = 5 * decoded / (time.perf_counter() - start)  # OpenCV decode + conversion to radiance
    cycle = list(range(len(video))) + list(range(len(video) - 2, 0, -1))
    drive = [video[cycle[k % len(cycle)]] for k in range(n_frames)]
    base = video[0]
    h, w = base.shape
    translate = [cv2.warpAffine(base, np.float32([[1, 0, -0.5 * k], [0, 1, 0]]), (w, h),
                                flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT) for k in range(n_frames)]
    return {"drive": (drive, 40_000), "translate": (translate, 1_000)}, decode_fps


def run_ours(frames, dt_us, preset_name):
    from evvpr.events import SensorSize
    from sim import EventSimulator, preset

    size = SensorSize(*frames[0].shape)
    sim = EventSimulator(size, preset(preset_name), rng=np.random.default_rng(0))
    n = 0
    for k, frame in enumerate(frames):
        n += len(sim.step(k * dt_us, frame))
    return n


def run_numpy(frames, dt_us):
    base = NumpyESIM(frames[0].shape)
    n = 0
    for k, frame in enumerate(frames):
        n += len(base.step(k * dt_us, frame)[0])
    return n


def main() -> None:
    parser = argument_parser(__file__, __doc__)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    if not VIDEO.is_file():
        sys.exit(f"needs {VIDEO}")
    pin_one_core()
    seqs, decode_fps = inputs(args.frames)
    load = load_average()
    results, ratios = [], {}
    print(f"346x260, {args.frames} frames, one core, median of {args.repeat} (load {load[0]:.1f})")
    for name, (frames, dt) in seqs.items():
        rows = {}
        for label, fn in (("numpy_ideal", lambda f=frames, d=dt: run_numpy(f, d)),
                          ("evvpr_ideal", lambda f=frames, d=dt: run_ours(f, d, "ideal")),
                          ("evvpr_noisy", lambda f=frames, d=dt: run_ours(f, d, "noisy"))):
            n = fn()  # the warm-up (and numba cache load); every run makes the same events
            t = measure(fn, repeat=args.repeat, warmup=0)
            wall, cpu = t.wall_s, t.cpu_s
            rows[label] = r = t.row(label, group=name, events=n, fps=len(frames) / wall, meps=n / wall / 1e6,
                                    fps_cpu=len(frames) / cpu, meps_cpu=n / cpu / 1e6)
            print(f"{name:9s} {label:12s} {n:>10,} events  {r['fps']:8.0f} frames/s  {r['meps']:6.1f} M ev/s"
                  f"   (cpu: {r['fps_cpu']:6.0f} frames/s, {r['meps_cpu']:5.1f} M ev/s)")
        if rows["numpy_ideal"]["events"] != rows["evvpr_ideal"]["events"]:
            raise SystemExit(f"{name}: numpy baseline and evvpr disagree on the event count")
        ideal, noisy, base = rows["evvpr_ideal"], rows["evvpr_noisy"], rows["numpy_ideal"]
        mine = {"ideal_vs_numpy_fps": ideal["fps"] / base["fps"],
                "noisy_vs_numpy_fps": noisy["fps"] / base["fps"],
                "noisy_vs_ideal_fps": noisy["fps"] / ideal["fps"],
                "ideal_fps_vs_target": ideal["fps"] / TARGET_FPS,
                "ideal_meps_vs_target": ideal["meps"] / TARGET_MEPS,
                "noisy_fps_vs_half_target": noisy["fps"] / (TARGET_FPS / 2)}
        print(f"{name:9s} ratios: " + ", ".join(f"{k} {v:.2f}" for k, v in mine.items()))
        ratios.update({f"{name}: {k}": v for k, v in mine.items()})
        results.extend(rows.values())
        if name == "translate":
            targets = {"ideal_fps>=1200": ideal["fps"] >= TARGET_FPS, "ideal_meps>=20": ideal["meps"] >= TARGET_MEPS,
                       "noisy_fps>=600": noisy["fps"] >= TARGET_FPS / 2}
    print("targets (translate): " + ", ".join(f"{k} {v}" for k, v in targets.items()))
    write_report(args.out, Path(__file__).stem, packages=("numba", "opencv-python-headless"),
                 input={"size_hw": [260, 346], "frames": args.frames, "repeat": args.repeat,
                        "video": "drive_346x260.mp4",
                        "sequences": {"drive": "9 real frames forward/backward, 25 fps",
                                      "translate": "first frame moving 0.5 px/frame, 1 kHz"}},
                 results=results, ratios=ratios, targets=targets,
                 notes={"video_decode_fps": decode_fps, "load_average_at_start": load})


if __name__ == "__main__":
    main()
