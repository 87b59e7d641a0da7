"""Edge reconstructors on real imagery: events simulated from the real videos of
``../shared/data/real/`` (``sim.files``, DAVIS346 pixel model), each edge image
scored with MS-SSIM against the Canny edges of the video frame at its time (the
Brisbane-Event-VPR protocol: ground truth is Canny of the camera's frame, so
``canny-aps`` is the truth itself here and is not scored).

Times are the frames whose whole window ``t +- dt`` lies inside the simulated span.
Besides each model, the r = 0 bound of ``ceiling.py`` (the truth masked to the pixels
that see an event of the window, for each model's window) says how much of the truth
the events show.

Usage (from the repository root)::

    uv run python experiments/train_evreconnet_c/real_video.py [--models evreconnet-c PATH ...]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
REAL = ROOT.parent / "shared" / "data" / "real"
WORK = ROOT / "out" / "train_evreconnet_c" / "real"

#: Video -> simulate_file options. The street clip is already at 536 frames per second;
#: the 25 fps drive needs the simulator's frame interpolation.
VIDEOS = {
    "street_240x180": {"input_path": "street_240x180.avi", "timestamps": "street_240x180_timestamps.txt",
                       "upsample": "none"},
    "drive_346x260": {"input_path": "drive_346x260.mp4", "upsample": "adaptive"},
}


def simulate(name: str) -> Path:
    from sim.files import simulate_file

    options = dict(VIDEOS[name])
    options["input_path"] = REAL / options["input_path"]
    if "timestamps" in options:
        options["timestamps"] = REAL / options["timestamps"]
    dst = WORK / f"{name}.h5"
    if not dst.is_file():
        WORK.mkdir(parents=True, exist_ok=True)
        simulate_file(dst=dst, seed=0, overwrite=True, **options)
    return dst


def score_video(h5: Path, models: list[str]) -> dict:
    from evvpr.edges import read_edges, reconstruct_recording
    from evvpr.edges.canny import canny_edges
    from evvpr.edges.registry import load_reconstructor
    from evvpr.inputs import InputSpec
    from evvpr.io.h5 import H5Reader
    from evvpr.metrics.ssim import ms_ssim

    loaded = {m: load_reconstructor(m) for m in models}
    dt = max(r.input.dt_us for r in loaded.values())
    with H5Reader(h5) as reader:
        frames = reader.frames()
        info = reader.info()
        first, last = info.t_first_us, info.t_last_us
        keep = (frames.t_us - dt >= first) & (frames.t_us + dt <= last)
        times = frames.t_us[keep]
        truth = np.stack([canny_edges(f) for f in frames.data[keep]]).astype(np.float64)
        bound, coverage = {}, {}
        for window in sorted({r.input.dt_us for r in loaded.values()}):
            counts = InputSpec("event_tensor", window, 1)  # events of either polarity per pixel
            seen = np.stack([counts.represent(reader.window(int(t) - window, int(t) + window), int(t))[0] > 0
                             for t in times])
            coverage[window] = float(seen.mean())
            bound[window] = float(np.mean(ms_ssim(truth * seen, truth, data_range=1.0, reduction="none")))
    row = {"frames": len(times), "t_us": times.tolist(), "edge_fraction": float(truth.mean()),
           "event_fraction": coverage, "bound_r0": bound}
    for k, (name, model) in enumerate(loaded.items()):  # numbered: checkpoints are all called best.safetensors
        out = reconstruct_recording(h5, WORK / f"{h5.stem}_model{k}.h5", model=model, times_us=times, overwrite=True)
        images = read_edges(out.path)["data"].astype(np.float64) / 255.0
        row[name] = float(np.mean(ms_ssim(images, truth, data_range=1.0, reduction="none")))
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=["evreconnet-c"], help="registry names or checkpoints")
    parser.add_argument("--out", type=Path, default=HERE / "results_real_video.json")
    args = parser.parse_args()
    if not REAL.is_dir():
        parser.error(f"{REAL}: the real videos are not there")
    from run import machine  # this folder's run.py

    from evvpr.io.atomic import atomic_output

    started = time.perf_counter()
    rows = {}
    for name in VIDEOS:
        rows[name] = score_video(simulate(name), args.models)
        bounds = ", ".join(f"{v:.3f} (t +- {k / 1000:g} ms)" for k, v in rows[name]["bound_r0"].items())
        print(f"{name}: {rows[name]['frames']} frames, r = 0 bound {bounds}; "
              + ", ".join(f"{m} {rows[name][m]:.3f}" for m in args.models), flush=True)
    relative = [os.path.relpath(m, ROOT) if os.path.exists(m) else m for m in args.models]
    text = json.dumps({
        "command": "uv run python experiments/train_evreconnet_c/real_video.py --models " + " ".join(relative),
        "videos": {k: {**v, **rows[k]} for k, v in VIDEOS.items()},
        "seconds": time.perf_counter() - started,
        "machine": machine(),
    }, indent=2) + "\n"
    with atomic_output(args.out, overwrite=True) as tmp:
        tmp.write_text(text)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
