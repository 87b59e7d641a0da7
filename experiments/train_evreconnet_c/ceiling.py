"""How much of the ground truth the events can show: an oracle bound for event-to-edge models.

For every place of a synthetic world, the ground-truth edge map is masked to the
pixels within ``r`` pixels of an event of the representation window
``[t - dt, t + dt)`` and scored against the full map with MS-SSIM. A model that
put exactly the true edges on event pixels (and nothing elsewhere) would score this.

Usage (from the repository root)::

    uv run python experiments/train_evreconnet_c/ceiling.py WORLD [--dt-us 30000]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def main() -> None:
    import cv2

    from evvpr.edges.data import PairsConfig, build_pairs
    from evvpr.metrics.ssim import ms_ssim
    from sim.scenes import Manifest

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("world", type=Path, help="folder written by sim.scenes.synth")
    parser.add_argument("--dt-us", type=int, default=30_000, help="half-width of the window, microseconds")
    args = parser.parse_args()
    manifest = Manifest.load(args.world)
    pairs = build_pairs([manifest.file(t["name"]) for t in manifest.traverses],
                        PairsConfig(target="edges", input_kind="event_tensor", dt_us=args.dt_us, bins=1))
    truth = pairs.targets.astype(np.float64)
    seen = pairs.inputs[:, 0] > 0  # pixels with at least one event in the window
    conditions = [manifest.traverses[i]["condition"] for i in pairs.file_index]
    print(f"{args.world}: {len(pairs)} places, {np.mean(seen):.3f} of the pixels see an event")
    for r in (0, 1, 2):
        kernel = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
        near = np.stack([cv2.dilate(s.astype(np.uint8), kernel) for s in seen]) > 0
        score = ms_ssim(truth * near, truth, data_range=1.0, reduction="none")
        per = {c: float(np.mean(score[[k for k, ck in enumerate(conditions) if ck == c]])) for c in dict.fromkeys(conditions)}
        print(f"r = {r} px: {np.sum(truth * near) / np.sum(truth):.3f} of the edge pixels, MS-SSIM {np.mean(score):.3f} "
              + " ".join(f"{c} {v:.3f}" for c, v in per.items()))


if __name__ == "__main__":
    main()
