"""AEDAT 3.1 and AEDAT 2.0 decoding: evvpr's readers against tonic's on the same files.

Writes a synthetic DAVIS346 recording twice, as AEDAT 3.1 (polarity packets of 4096
events, crossing a timestamp overflow) and as AEDAT 2.0 (jAER DAVIS addresses), and
times decoding each whole file into columns, pinned to one core, median of several
runs after a warm-up. The peers are tonic's ``read_dvs_ibm`` (AEDAT 3.1; it ignores
``eventTSOverflow``, packet types and valid marks, so it does less work) and
``read_davis_346`` (AEDAT 2.0; it decodes every record as a DVS event).

    uv run python benchmarks/bench_aedat_legacy.py [--events 10000000]
"""

from __future__ import annotations

import importlib.util
import struct
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import argument_parser, load_average, measure, pin_one_core, write_report  # noqa: E402

H, W = 260, 346
HEADER31 = b"#!AER-DAT3.1\r\n#Format: RAW\r\n#Source 1: DAVIS346B\r\n#!END-HEADER\r\n"
HEADER2 = b"#!AER-DAT2.0\r\n# AEChip: eu.seebetter.ini.chips.davis.Davis346B\r\n#End Of ASCII Header\r\n"


def synthetic(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    t = 2**31 - 2_000_000 + np.cumsum(rng.exponential(0.5, n)).astype(np.int64)  # 2 M events/s
    return t, rng.integers(0, W, n), rng.integers(0, H, n), rng.integers(0, 2, n)


def write_aedat31(path: Path, t, x, y, p, per_packet: int = 4096) -> None:
    words = np.empty((len(t), 2), "<u4")
    words[:, 0] = (x.astype(np.uint32) << 17) | (y.astype(np.uint32) << 2) | (p.astype(np.uint32) << 1) | 1
    words[:, 1] = (t & 0x7FFFFFFF).astype(np.uint32)
    with open(path, "wb") as f:
        f.write(HEADER31)
        start = 0
        while start < len(t):
            overflow = int(t[start] >> 31)
            stop = min(start + per_packet, len(t))
            stop = start + int(np.count_nonzero((t[start:stop] >> 31) == overflow))
            n = stop - start
            f.write(struct.pack("<hhiiiiii", 1, 1, 8, 4, overflow, n, n, n))
            f.write(words[start:stop].tobytes())
            start = stop


def write_aedat2(path: Path, t, x, y, p) -> None:
    records = np.empty(len(t), [("a", ">u4"), ("t", ">u4")])
    records["a"] = ((H - 1 - y.astype(np.uint32)) << 22) | ((W - 1 - x.astype(np.uint32)) << 12) \
        | (p.astype(np.uint32) << 11)
    records["t"] = (t & 0xFFFFFFFF).astype(np.uint32)
    with open(path, "wb") as f:
        f.write(HEADER2)
        f.write(records.tobytes())


def tonic_io():
    """tonic's ``io.py`` alone (numpy only); its DVS/IBM readers unpack two header values."""
    spec = importlib.util.find_spec("tonic")
    file_spec = importlib.util.spec_from_file_location("tonic_io_standalone", Path(spec.origin).parent / "io.py")
    module = importlib.util.module_from_spec(file_spec)
    file_spec.loader.exec_module(module)
    return module


def main() -> None:
    parser = argument_parser(__file__, __doc__)
    parser.add_argument("--events", type=int, default=10_000_000)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    pin_one_core()
    from evvpr.io.aedat_legacy import Aedat2Reader, Aedat31Reader

    tio = tonic_io()
    header3 = tio.read_aedat_header_from_file
    n = args.events
    t, x, y, p = synthetic(n)
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        f31, f2 = Path(tmp) / "bench31.aedat", Path(tmp) / "bench2.aedat"
        write_aedat31(f31, t, x, y, p)
        write_aedat2(f2, t, x, y, p)

        def evvpr31():
            got = sum(len(c.events) for c in Aedat31Reader(f31).chunks())
            assert got == n

        def tonic31():
            tio.read_aedat_header_from_file = lambda name: header3(name)[:2]
            try:
                _, events = tio.read_dvs_ibm(str(f31))
            finally:
                tio.read_aedat_header_from_file = header3
            assert len(events) == n

        def evvpr2():
            got = sum(len(c.events) for c in Aedat2Reader(f2).chunks())
            assert got == n

        def tonic2():
            _, _, events = tio.read_davis_346(str(f2))
            assert len(events) == n

        for name, fn, size in (("aedat31_evvpr", evvpr31, f31), ("aedat31_tonic", tonic31, f31),
                               ("aedat2_evvpr", evvpr2, f2), ("aedat2_tonic", tonic2, f2)):
            timing = measure(fn, repeat=args.repeat)  # CPU time too: other load stretches wall time
            wall, cpu = timing.wall_s, timing.cpu_s
            rows[name] = timing.row(name, mev_per_s_wall=n / wall / 1e6, mev_per_s_cpu=n / cpu / 1e6,
                                    file_mib=size.stat().st_size / 2**20)
            print(f"{name:15s} wall {wall:6.3f} s ({n / wall / 1e6:6.1f} M events/s)   "
                  f"cpu {cpu:6.3f} s ({n / cpu / 1e6:6.1f} M events/s)")
    ratios = {}
    for fmt in ("aedat31", "aedat2"):
        for clock in ("wall", "cpu"):
            ratio = rows[f"{fmt}_tonic"][f"{clock}_s"] / rows[f"{fmt}_evvpr"][f"{clock}_s"]
            ratios[f"{fmt}_speedup_vs_tonic_{clock}"] = ratio
            print(f"{fmt}: evvpr is {ratio:.2f}x tonic's speed ({clock} time)")
    write_report(args.out, Path(__file__).stem, packages=("tonic", "h5py"),
                 input={"events": n, "sensor": f"{H}x{W}", "repeat": args.repeat},
                 results=list(rows.values()), ratios=ratios, notes={"load_average": load_average()})


if __name__ == "__main__":
    main()
