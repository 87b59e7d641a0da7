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

import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import argument_parser, load_average, measure_each, pin_one_core, write_report  # noqa: E402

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


def run(version: str, path: Path, size, repeat: int) -> list[dict]:
    """One row per decoder of the tiled ``path``."""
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
    timings = measure_each(decoders, repeat=repeat)  # the warm-up round: numba compilation, page cache
    assert counts["faery"] == counts["evvpr"], counts  # expelliarmus is checked for counts too, not times
    return [t.row(name, group=version, events=counts[name], mev_per_s=counts[name] / t.median_s / 1e6)
            for name, t in timings.items()]


def main() -> None:
    parser = argument_parser(__file__, __doc__)
    parser.add_argument("--events", type=int, default=30_000_000, help="events per tiled file (about)")
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    pin_one_core()
    from evvpr.events import SensorSize
    from evvpr.io.prophesee import open_evt2, open_evt3
    from evvpr.io.source import gather

    results, files, ratios = [], {}, {}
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
            rows = {row["name"]: row for row in run(version, path, size, args.repeat)}
            results.extend(rows.values())
            files[version] = {"sample": name, "copies": copies, "events": rows["evvpr"]["events"],
                              "file_bytes": path.stat().st_size}
            rates = {k: row["mev_per_s"] for k, row in rows.items()}
            for peer in ("faery", "expelliarmus"):
                ratios[f"{version}: evvpr_over_{peer}"] = rates["evvpr"] / rates[peer]
            print(
                f"{version}: {files[version]['events'] / 1e6:.1f} M events, "
                f"{files[version]['file_bytes'] / 2**20:.0f} MiB | "
                + " | ".join(f"{k} {v:.1f} M ev/s" for k, v in rates.items())
                + f" | evvpr/faery {ratios[f'{version}: evvpr_over_faery']:.2f}x, "
                f"evvpr/expelliarmus {ratios[f'{version}: evvpr_over_expelliarmus']:.2f}x"
            )
    write_report(args.out, Path(__file__).stem, packages=("numba", "faery", "expelliarmus"),
                 input={"events_per_file": args.events, "repeat": args.repeat, "threads": 1, "files": files},
                 results=results, ratios=ratios,
                 notes={"timing": "round robin over the decoders after one warm-up round",
                        "load_average": load_average()})


if __name__ == "__main__":
    main()
