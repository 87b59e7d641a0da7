"""How much of the ground truth the events can show: an oracle bound for event-to-edge models.

For every place of a synthetic world, the ground-truth edge map is masked to the
pixels within ``r`` pixels of an event of the representation window
``[t - dt, t + dt)`` and scored against the full map with MS-SSIM. A model that
put exactly the true edges on event pixels (and nothing elsewhere) would score this.

With ``--model`` the script also splits that model's shortfall in two: its score with
its false edges removed (the prediction zeroed further than 1 pixel from a true
edge), with the true edges it misses on event pixels added (``max(prediction,
truth on event pixels)``), and with both.

Usage (from the repository root)::

    uv run python experiments/train_evreconnet_c/ceiling.py WORLD [--dt-us 30000] [--model evreconnet-c]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def _by_condition(score: np.ndarray, conditions: list[str]) -> str:
    per = {c: float(np.mean(score[[k for k, ck in enumerate(conditions) if ck == c]])) for c in dict.fromkeys(conditions)}
    return f"MS-SSIM {np.mean(score):.3f} " + " ".join(f"{c} {v:.3f}" for c, v in per.items())


def main() -> None:
    import cv2

    from evvpr.edges.data import PairsConfig, build_pairs
    from evvpr.edges.registry import load_reconstructor
    from evvpr.inputs import InputSpec
    from evvpr.metrics.ssim import ms_ssim
    from sim.scenes import Manifest

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("world", type=Path, help="folder written by sim.scenes.synth")
    parser.add_argument("--dt-us", type=int, default=30_000, help="half-width of the window, microseconds")
    parser.add_argument("--model", default=None, help="also split this reconstructor's shortfall (name or checkpoint)")
    args = parser.parse_args()
    manifest = Manifest.load(args.world)
    files = [manifest.file(t["name"]) for t in manifest.traverses]
    pairs = build_pairs(files, PairsConfig(target="edges", input=InputSpec("event_tensor", args.dt_us, 1)))
    truth = pairs.targets.astype(np.float64)
    seen = pairs.inputs[:, 0] > 0  # pixels with at least one event in the window
    conditions = [manifest.traverses[i]["condition"] for i in pairs.file_index]

    def dilate(masks: np.ndarray, r: int) -> np.ndarray:
        kernel = np.ones((2 * r + 1, 2 * r + 1), np.uint8)
        return np.stack([cv2.dilate(m.astype(np.uint8), kernel) for m in masks]) > 0

    def score(images: np.ndarray) -> np.ndarray:
        return ms_ssim(images, truth, data_range=1.0, reduction="none")

    print(f"{args.world}: {len(pairs)} places, {np.mean(seen):.3f} of the pixels see an event")
    for r in (0, 1, 2):
        near = dilate(seen, r)
        print(f"r = {r} px: {np.sum(truth * near) / np.sum(truth):.3f} of the edge pixels, "
              + _by_condition(score(truth * near), conditions))
    if args.model is None:
        return
    model = load_reconstructor(args.model)
    inputs = build_pairs(files, PairsConfig(target="edges", input=model.input)).inputs
    pred = model(inputs).astype(np.float64)
    near_truth = dilate(truth > 0, 1)
    far = pred * ~dilate(truth > 0, 2)
    print(f"{args.model} (window t +- {model.input.dt_us} us): {np.sum(far) / np.sum(pred):.3f} of its edge mass lies "
          f"further than 2 px from a true edge, {np.sum(pred * ~dilate(seen, 2)) / np.sum(pred):.3f} further "
          "than 2 px from an event")
    for label, images in (
        ("as it is", pred),
        ("false edges removed", pred * near_truth),
        ("missed seen edges added", np.maximum(pred, truth * seen)),
        ("both", np.maximum(pred * near_truth, truth * seen)),
    ):
        print(f"  {label:24s} " + _by_condition(score(images), conditions))


if __name__ == "__main__":
    main()
