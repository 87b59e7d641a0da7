"""Prophesee RAW decoding speed: evvpr's EVT 2.0 / 3.0 decoders against faery and expelliarmus.

The real samples in ../shared/data/real/ are repeated to about ``--events`` events
each: the binary body is tiled and the time-high words of each copy are shifted
past the previous copy, so the tiled file is a valid, time-ordered recording with
the sample's mix of words. Every decoder reads the same file from disk, on one
core, with a warm-up run (numba compilation, page cache) before the timed runs,
which go round robin over the decoders; the medians are reported.

    uv run python benchmarks/bench_prophesee.py [--events 30000000] [--repeat 5]

evvpr is timed through its public reader (``open_evt2`` / ``open_evt3``,
iterating the chunks); faery through ``faery.extension.evt.Decoder``;
expelliarmus through ``Wizard.read()`` (the whole file into one array).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine, median_time, pin_one_core, write_json  # noqa: E402

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
SAMPLES = {
    "evt2": ("prophesee_evt2_640x480.raw", (480, 640)),
    "evt3": ("prophesee_evt3_1280x720.raw", (720, 1280)),
}


def tile(src: Path, dst: Path, version: str, copies: int) -> None:
    """Write ``copies`` of ``src``'s body after its header, times shifted copy by copy."""
    from evvpr.io.prophesee import read_header

    header = read_header(src)
    raw = src.read_bytes()
    dtype, shift, mask, kind = (("<u4", 28, 0x0FFFFFFF, 0x8) if version == "evt2" else ("<u2", 12, 0xFFF, 0x8))
    body = np.frombuffer(raw[header.length:], dtype, count=(len(raw) - header.length) // np.dtype(dtype).itemsize)
    is_high = (body >> shift) == kind
    highs = body[is_high].astype(np.int64) & mask
    span = int(highs.max() - highs.min()) + 1
    with open(dst, "wb") as f:
        f.write(raw[: header.length])
        for k in range(copies):
            copy = body.copy()
            copy[is_high] = (kind << shift) | ((highs + k * span) & mask)
            f.write(copy.tobytes())


def run(version: str, path: Path, size, repeat: int) -> dict:
    import faery.extension as fe
    from expelliarmus import Wizard

    from evvpr.events import SensorSize
    from evvpr.io.prophesee import open_evt2, open_evt3

    opener = open_evt2 if version == "evt2" else open_evt3
    sensor = SensorSize(*size)
    counts = {}

    def evvpr_decode():
        n = 0
        for chunk in opener(path, size=sensor).chunks():
            if chunk.events is not None:
                n += len(chunk.events)
        counts["evvpr"] = n

    def faery_decode():
        n = 0
        with fe.evt.Decoder(str(path), (sensor.width, sensor.height), None) as decoder:
            for packet in decoder:
                if "events" in packet:
                    n += len(packet["events"])
        counts["faery"] = n

    def expelliarmus_decode():
        wizard = Wizard(encoding=version)
        wizard.set_file(str(path))
        counts["expelliarmus"] = len(wizard.read())

    decoders = {"evvpr": evvpr_decode, "faery": faery_decode, "expelliarmus": expelliarmus_decode}
    # round robin, so that changes in the machine's load reach every decoder alike
    samples: dict[str, list[float]] = {name: [] for name in decoders}
    for fn in decoders.values():
        fn()  # warm-up: numba compilation, page cache
    for _ in range(repeat):
        for name, fn in decoders.items():
            samples[name].append(median_time(fn, repeat=1, warmup=0))
    times = {name: statistics.median(values) for name, values in samples.items()}
    n = counts["evvpr"]
    assert counts["faery"] == n, counts  # expelliarmus is checked for counts too, not times
    rates = {name: counts[name] / t / 1e6 for name, t in times.items()}
    return {
        "events": n,
        "file_bytes": path.stat().st_size,
        "counts": counts,
        "median_s": times,
        "mev_per_s": rates,
        "evvpr_over_faery": rates["evvpr"] / rates["faery"],
        "evvpr_over_expelliarmus": rates["evvpr"] / rates["expelliarmus"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--events", type=int, default=30_000_000, help="events per tiled file (about)")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--out", type=Path, default=Path(__file__).with_suffix(".json"))
    args = parser.parse_args()
    pin_one_core()
    from evvpr.io.prophesee import open_evt2, open_evt3
    from evvpr.io.source import gather
    from evvpr.events import SensorSize

    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for version, (name, size) in SAMPLES.items():
            src = REAL / name
            if not src.is_file():
                print(f"skip {version}: {src} not found")
                continue
            opener = open_evt2 if version == "evt2" else open_evt3
            per_copy = len(gather(opener(src, size=SensorSize(*size))).events)
            copies = max(1, round(args.events / per_copy))
            path = Path(tmp) / f"{version}.raw"
            tile(src, path, version, copies)
            result = run(version, path, size, args.repeat)
            result.update({"sample": name, "copies": copies})
            results[version] = result
            rates = result["mev_per_s"]
            print(
                f"{version}: {result['events'] / 1e6:.1f} M events, {result['file_bytes'] / 2**20:.0f} MiB | "
                + " | ".join(f"{k} {v:.1f} M ev/s" for k, v in rates.items())
                + f" | evvpr/faery {result['evvpr_over_faery']:.2f}x, "
                f"evvpr/expelliarmus {result['evvpr_over_expelliarmus']:.2f}x"
            )
    write_json(args.out, {
        "benchmark": "prophesee RAW decoding, one core",
        "machine": machine(("numba", "faery", "expelliarmus")),
        "repeat": args.repeat,
        "load_average_1_5_15min": [round(v, 2) for v in os.getloadavg()],  # other work on the machine
        "results": results,
    })


if __name__ == "__main__":
    main()
