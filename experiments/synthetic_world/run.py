"""Contact sheet of the synthetic world: APS frame, event image and ground-truth edges per condition.

    uv run python experiments/synthetic_world/run.py [--size tiny] [--seed 0] [--out OUT] [--place K]

Builds the world with :func:`sim.scenes.synth` (or reuses ``OUT`` if its manifest is
there), then, at a few places, compares the traverses: fraction of saturated and
of dark APS pixels, APS mean, events per window, and the mean correlation between
conditions of APS frames and of event-count images (both blurred by 2 px, as a
place-recognition front end would). Writes ``contact_sheet.png`` (one row per
condition at place ``K``) and ``results.json`` next to this script.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import time
from pathlib import Path

import cv2
import h5py
import numpy as np

from evvpr.io.h5 import H5Reader
from evvpr.provenance import provenance
from sim.scenes import Manifest, synth

HERE = Path(__file__).resolve().parent


def event_counts(reader: H5Reader, t_us: int, window_us: int) -> tuple[np.ndarray, np.ndarray]:
    """ON and OFF counts (H, W) of the window ``[t_us - window_us, t_us)``."""
    ev = reader.window(t_us - window_us, t_us)
    shape = reader.size.shape
    on = np.zeros(shape, np.int32)
    off = np.zeros(shape, np.int32)
    np.add.at(on, (ev.y[ev.p > 0], ev.x[ev.p > 0]), 1)
    np.add.at(off, (ev.y[ev.p < 0], ev.x[ev.p < 0]), 1)
    return on, off


def event_picture(on: np.ndarray, off: np.ndarray) -> np.ndarray:
    """BGR picture: white background, ON events blue, OFF events red (saturating at 3 events)."""
    img = np.full((*on.shape, 3), 255, np.uint8)
    a_on = np.clip(on / 3.0, 0, 1)[..., None]
    a_off = np.clip(off / 3.0, 0, 1)[..., None]
    img = img * (1 - a_on) + np.array([200, 60, 0]) * a_on
    img = img * (1 - a_off) + np.array([0, 30, 220]) * a_off
    return img.astype(np.uint8)


def blurred_corr(a: np.ndarray, b: np.ndarray, sigma: float = 2.0) -> float:
    fa = cv2.GaussianBlur(a.astype(np.float32), (0, 0), sigma).ravel()
    fb = cv2.GaussianBlur(b.astype(np.float32), (0, 0), sigma).ravel()
    fa -= fa.mean()
    fb -= fb.mean()
    den = float(np.sqrt((fa * fa).sum() * (fb * fb).sum()))
    return float((fa * fb).sum() / den) if den > 0 else 0.0


def same_pose_correlations(seed: int, size: str, places=(60.0, 120.0, 220.0)) -> dict:
    """Mean correlation between conditions at one pose and motion per place (30 ms at 10 m/s).

    Isolates what light does: the traverses in the files differ in pose too.
    """
    from evvpr.events import SensorSize
    from sim.pixel import preset
    from sim.scenes import (
        BRISBANE_TRAVERSES,
        Pose,
        Renderer,
        aps_frame,
        auto_exposure,
        get_condition,
        make_world,
        optics,
    )
    from sim.simulator import EventSimulator

    world = make_world(seed, size)
    route = world.route
    aps_c, ev_c = [], []
    for s0 in places:
        aps, ev = {}, {}
        for name in BRISBANE_TRAVERSES:
            renderer = Renderer(world.layout, name, seed=1)
            sim = EventSimulator(SensorSize(260, 346), preset("davis346"), rng=np.random.default_rng(0))
            counts = np.zeros((260, 346))
            for k in range(16):
                s = s0 + 0.02 * k
                xy = route.offset(s, 2.0)
                _, h = route.at(s)
                image = optics(renderer.render(Pose(float(xy[0]), float(xy[1]), float(h), s), 1.0))
                e = sim.step(2000 * k, image * np.float32(25.0))
                np.add.at(counts, (e.y, e.x), 1)
            aps[name] = aps_frame(image, exposure_us=auto_exposure(image, ev=get_condition(name).aps_ev),
                                  rng=np.random.default_rng(1))
            ev[name] = counts
        for a, b in itertools.combinations(BRISBANE_TRAVERSES, 2):
            aps_c.append(blurred_corr(aps[a], aps[b]))
            ev_c.append(blurred_corr(ev[a], ev[b]))
    return {"places_s_m": list(places), "mean_corr_aps": float(np.mean(aps_c)), "mean_corr_events": float(np.mean(ev_c))}


def label(img: np.ndarray, text: str) -> np.ndarray:
    img = img.copy() if img.ndim == 3 else cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    cv2.putText(img, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="tiny")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="world folder (default: a temporary folder)")
    parser.add_argument("--place", type=int, default=2, help="place index shown in the sheet")
    parser.add_argument("--workers", type=int, default=1)
    args = parser.parse_args()
    out = args.out or Path(os.environ.get("TMPDIR", "/tmp")) / f"evvpr_synth_{args.size}_{args.seed}"
    started = time.perf_counter()
    if (out / "manifest.json").exists():
        manifest = Manifest.load(out)
        built = False
    else:
        manifest = synth(out, size=args.size, seed=args.seed, workers=args.workers)
        built = True
    build_s = time.perf_counter() - started
    window = manifest.data["settings"]["window_us"]
    names = manifest.names
    n_places = len(manifest.data["places_s_m"])
    aps, evimg, edges, stats = {}, {}, {}, {}
    for name in names:
        tr = manifest.traverse(name)
        with H5Reader(manifest.file(name)) as reader:
            frames = reader.frames().data
            counts = [event_counts(reader, t, window) for t in tr["sample_t_us"]]
        with h5py.File(manifest.edges_file(name), "r") as f:
            edge = f["edges/data"][()]
        aps[name] = frames
        evimg[name] = [on + off for on, off in counts]
        edges[name] = edge
        stats[name] = {
            "saturated_fraction": float(np.mean(frames == 255)),
            "dark_fraction": float(np.mean(frames <= 10)),
            "aps_mean": float(frames.mean()),
            "events_per_window": float(np.mean([c.sum() for c in evimg[name]])),
            "edge_fraction": float(edge.mean()),
            "mean_exposure_us": float(np.mean(tr["exposure_us"])),
        }
        k = min(args.place, n_places - 1)
        on, off = counts[k]
        stats[name]["_sheet"] = (frames[k], event_picture(on, off), (edge[k] * 255).astype(np.uint8))
    pairs = list(itertools.combinations(names, 2))
    corr = {"aps": {}, "events": {}}
    for a, b in pairs:
        corr["aps"][f"{a}/{b}"] = float(np.mean([blurred_corr(aps[a][k], aps[b][k]) for k in range(n_places)]))
        corr["events"][f"{a}/{b}"] = float(np.mean([blurred_corr(evimg[a][k], evimg[b][k]) for k in range(n_places)]))
    rows = []
    for name in names:
        frame, picture, edge = stats[name].pop("_sheet")
        s = stats[name]
        rows.append(np.hstack([
            label(frame, f"{name}: APS  sat {100 * s['saturated_fraction']:.1f}%  mean {s['aps_mean']:.0f}"),
            label(picture, f"events {s['events_per_window'] / 1000:.1f}k / {window // 1000} ms"),
            label(edge, "ground-truth edges"),
        ]))
    same_pose = same_pose_correlations(args.seed, args.size)
    sheet = np.vstack(rows)
    cv2.imwrite(str(HERE / "contact_sheet.png"), sheet)
    total_s = time.perf_counter() - started
    results = {
        "command": f"uv run python experiments/synthetic_world/run.py --size {args.size} --seed {args.seed}",
        "size": args.size,
        "seed": args.seed,
        "world_built_here": built,
        "build_s": round(build_s, 1),
        "total_s": round(total_s, 1),
        "places": n_places,
        "per_condition": stats,
        "mean_corr_aps": float(np.mean(list(corr["aps"].values()))),
        "mean_corr_events": float(np.mean(list(corr["events"].values()))),
        "pair_corr": corr,
        "same_pose": same_pose,
        "provenance": provenance(("opencv-python-headless", "numba")),
    }
    (HERE / "results.json").write_text(json.dumps(results, indent=1))
    print(f"world: {out} ({'built' if built else 'reused'} in {build_s:.1f} s), {len(names)} traverses x {n_places} places")
    print(f"{'condition':10s} {'sat%':>6s} {'dark%':>6s} {'APS mean':>8s} {'exp ms':>7s} {'events':>8s}")
    for name, s in stats.items():
        print(f"{name:10s} {100 * s['saturated_fraction']:6.1f} {100 * s['dark_fraction']:6.1f} {s['aps_mean']:8.1f} "
              f"{s['mean_exposure_us'] / 1000:7.2f} {s['events_per_window']:8.0f}")
    print(f"mean correlation across traverses (differing poses): APS {results['mean_corr_aps']:.3f}, "
          f"events {results['mean_corr_events']:.3f}")
    print(f"same pose, six conditions: APS {same_pose['mean_corr_aps']:.3f}, "
          f"events {same_pose['mean_corr_events']:.3f}")
    print(f"wrote {HERE / 'contact_sheet.png'} and results.json in {total_s:.1f} s")


if __name__ == "__main__":
    main()
