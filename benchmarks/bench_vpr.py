"""Place recognition speed on CPU: descriptor extraction and matching.

Extraction: images per second of 346x260 uint8 images (DAVIS346 APS size) through

- ``netvlad-small`` (narrow VGG-style backbone at 96x128, NetVLAD K = 64, 4096-d;
  the demo's and the tests' descriptor), preprocessing (resize) included;
- ``netvlad`` (VGG16 to conv5_3 at the native 346x260, NetVLAD K = 64, 32768-d);
- the peer: torchvision's VGG16 convolutional layers alone on the same input, the
  floor any VGG16-NetVLAD pays (ratio = NetVLAD time / backbone time).

Random weights (the speed does not depend on them). Torch uses ``--threads`` threads.
Timings are medians of ``--repeat`` runs after a warm-up, in process CPU seconds
divided by the threads used, and wall seconds.

Matching: latency per query against databases of 1k, 100k and 1M descriptors, for
queries searched in batches of ``--queries`` and one at a time:

- 4096-d (the paper's PCA-whitened NetVLAD size) at 1k and 100k (100k x 4096 float32
  is 1.6 GB); 1M x 4096 would be 16 GB, so the 1M database uses 256-d descriptors
  (what a PCA to 256 dimensions gives), as do 1k and 100k for comparison;
- faiss exact (``IndexFlatIP``), its peer numpy brute force (``queries @ db.T`` and
  ``argmax``), and, on the 256-d descriptors, two approximate faiss indices: HNSW
  (M = 32, efSearch = 64; up to 100k, its build time grows too long beyond) and IVF
  (``4 sqrt(N)`` lists, at most 1024, trained on at most 50k vectors, nprobe = 16),
  each with its Recall@1 loss: the fraction of queries whose approximate best match
  differs from the exact one.

The data: clustered unit vectors (1000 centres plus noise, the shape of real
descriptors), queries are noisy copies of database rows. Results go to
``bench_vpr.json`` next to this script.

Usage::

    uv run python benchmarks/bench_vpr.py [--threads 2] [--repeat 5] [--queries 100] [--quick]
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import argument_parser, load_average, measure, write_report  # noqa: E402


def extraction(args) -> tuple[list[dict], dict[str, float]]:
    """Rows of the descriptors and the backbone, and the NetVLAD / backbone time ratio."""
    import torch

    from evvpr.vpr.netvlad import preprocess, vgg16_backbone
    from evvpr.vpr.registry import load_descriptor

    rng = np.random.default_rng(0)
    out = {}
    for name, n in (("netvlad-small", 16), ("netvlad", 4)):
        images = rng.integers(0, 256, (n, 260, 346), dtype=np.uint8)
        d = load_descriptor(name)
        d.fit(images, rng=rng)
        t = measure(lambda: d(images), repeat=args.repeat, threads=args.threads)
        out[name] = t.row(name, group="extraction_346x260", images=n, batch_size=d.batch_size,
                          dimension=d.dimension, input=list(d.config.input_size or (260, 346)),
                          images_per_s_cpu=n / t.cpu_s, images_per_s_wall=n / t.wall_s)
        print(f"{name:14s} {out[name]['images_per_s_wall']:8.2f} images/s (wall), "
              f"{out[name]['images_per_s_cpu']:8.2f} (cpu), d={d.dimension}")
    backbone = vgg16_backbone().eval()
    images = rng.integers(0, 256, (4, 260, 346), dtype=np.uint8)
    x = torch.from_numpy(preprocess(images))

    def bare():
        with torch.inference_mode():
            backbone(x)

    t = measure(bare, repeat=args.repeat, threads=args.threads)
    peer = "vgg16-backbone (peer)"
    out[peer] = t.row(peer, group="extraction_346x260", images=4, images_per_s_cpu=4 / t.cpu_s,
                      images_per_s_wall=4 / t.wall_s)
    ratio = out[peer]["images_per_s_wall"] / out["netvlad"]["images_per_s_wall"]
    print(f"{'vgg16 backbone':14s} {out[peer]['images_per_s_wall']:8.2f} images/s (wall); "
          f"netvlad takes {ratio:.2f}x the backbone alone")
    return list(out.values()), {"extraction: netvlad_over_backbone_wall": ratio}


def clustered(rng, n: int, d: int, centres: np.ndarray, noise: float = 0.3) -> np.ndarray:
    out = np.empty((n, d), np.float32)
    for start in range(0, n, 100_000):
        m = min(100_000, n - start)
        block = centres[rng.integers(0, len(centres), m)] + (noise / np.sqrt(d)) * rng.standard_normal(
            (m, d), dtype=np.float32)
        out[start:start + m] = block / np.linalg.norm(block, axis=1, keepdims=True)
    return out


def matching(args) -> list[dict]:
    """One row per database and method: per-query latency, build time, Recall@1 loss."""
    import faiss

    from evvpr.vpr.match import make_index, search

    rng = np.random.default_rng(1)
    cases = [(4096, 1_000), (4096, 100_000), (256, 1_000), (256, 100_000), (256, 1_000_000)]
    if args.quick:
        cases = [(4096, 1_000), (256, 1_000), (256, 20_000)]
    rows = []
    for d, n in cases:
        centres = rng.standard_normal((1000, d), dtype=np.float32)
        centres /= np.linalg.norm(centres, axis=1, keepdims=True)
        db = clustered(rng, n, d, centres)
        pick = rng.choice(n, args.queries, replace=False)
        q = db[pick] + (0.2 / np.sqrt(d)) * rng.standard_normal((args.queries, d), dtype=np.float32)
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        case = {"group": "matching", "dimension": d, "database": n, "queries": args.queries}
        methods = {}  # each row's timing: the batch of queries, wall time per query
        t0 = time.perf_counter()
        exact_index = make_index(db)
        build = time.perf_counter() - t0
        exact = search(q, exact_index, k=1).best
        reps = max(1, args.repeat if n <= 100_000 else 2)
        t = measure(lambda: search(q, exact_index, k=1), repeat=reps, threads=args.threads)
        single = measure(lambda: search(q[:1], exact_index, k=1), repeat=reps, threads=args.threads)
        methods["faiss exact"] = t.row("faiss exact", **case, build_s=build,
                                       per_query_ms=1e3 * t.wall_s / args.queries,
                                       single_query_ms=1e3 * single.wall_s, recall_at_1_loss=0.0)

        def brute():
            return np.argmax(q @ db.T, axis=1)

        t = measure(brute, repeat=reps, threads=args.threads)
        agree = float(np.mean(brute() == exact))
        methods["numpy brute force (peer)"] = t.row("numpy brute force (peer)", **case,
                                                    per_query_ms=1e3 * t.wall_s / args.queries,
                                                    agreement_with_faiss=agree)
        kinds = []  # approximate indices on the 256-d descriptors (their build at 4096-d takes too long)
        if d <= 256 and n <= 100_000:
            kinds.append(("hnsw", {"hnsw_m": 32, "ef_search": 64}))
        if d <= 256 and n >= 10_000:
            kinds.append(("ivf", {"nlist": min(1024, int(4 * np.sqrt(n))), "nprobe": 16}))
        for kind, params in kinds:
            t0 = time.perf_counter()
            if kind == "ivf" and n > 50_000:  # train the coarse quantiser on a sample
                quantizer = faiss.IndexFlatIP(d)
                index = faiss.IndexIVFFlat(quantizer, d, params["nlist"], faiss.METRIC_INNER_PRODUCT)
                index.train(db[rng.choice(n, 50_000, replace=False)])
                index.add(db)
                index.nprobe = params["nprobe"]
            else:
                index = make_index(db, kind=kind, **params)
            build = time.perf_counter() - t0
            found = search(q, index, k=1).best
            t = measure(lambda: search(q, index, k=1), repeat=reps, threads=args.threads)
            methods[f"faiss {kind}"] = t.row(f"faiss {kind}", **case, params=params, build_s=build,
                                             per_query_ms=1e3 * t.wall_s / args.queries,
                                             recall_at_1_loss=float(np.mean(found != exact)))
        rows.extend(methods.values())
        line = ", ".join(f"{k} {v['per_query_ms']:.3f} ms" + (f" (R@1 loss {v['recall_at_1_loss']:.3f})"
                                                               if "recall_at_1_loss" in v and k != "faiss exact"
                                                               else "")
                         for k, v in methods.items())
        print(f"d={d:5d} N={n:8d}: {line}")
        db = q = exact_index = None  # free the database before the next one
    return rows


def main(argv=None) -> int:
    parser = argument_parser(__file__, __doc__)
    parser.add_argument("--threads", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--queries", type=int, default=100)
    parser.add_argument("--quick", action="store_true", help="small databases only (seconds)")
    args = parser.parse_args(argv)
    import faiss
    import torch

    torch.set_num_threads(args.threads)
    faiss.omp_set_num_threads(args.threads)
    started, load = time.perf_counter(), load_average()
    extracted, ratios = extraction(args)
    matched = matching(args)
    write_report(args.out, Path(__file__).stem, packages=("torch", "torchvision", "faiss-cpu"),
                 input={"threads": args.threads, "repeat": args.repeat, "queries": args.queries, "quick": args.quick},
                 results=extracted + matched, ratios=ratios,
                 notes={"load_average_at_start": load, "runtime_s": round(time.perf_counter() - started, 1)})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
