"""Shared helpers of the benchmarks: one timing helper, one-core pinning, one JSON layout.

Every ``bench_*.py`` times with :func:`measure` (or :func:`measure_each`, round robin)
and writes, through :func:`write_report`, a ``bench_*.json`` beside itself holding

- ``benchmark``: the script's name;
- ``provenance``: :func:`evvpr.provenance.provenance`: git commit and dirty flag, machine;
- ``input``: sizes and settings of the run (events, repeat, threads, ...);
- ``results``: a list of rows, each with ``name`` (and ``group`` where a script measures
  several things), the :class:`Timing` fields of its measurement and what the script
  derives from them (rates, counts);
- ``ratios``: named ratios between rows;
- ``targets``: the issue's targets and whether they are met;
- ``notes``: the rest (load average, checks, skipped parts).

``ratios``, ``targets`` and ``notes`` are ``{}`` when a script has none. Times are in
seconds unless a key's suffix says otherwise (``_ms``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time, "thread": time.thread_time}


@dataclass(frozen=True)
class Timing:
    """Seconds per call of a measured function.

    Attributes
    ----------
    clock
        The clock of ``median_s`` and ``iqr_s``: ``"wall"``, ``"cpu"`` (this process's
        CPU time) or ``"thread"`` (this thread's CPU time). CPU time does not grow when
        other processes share the core; wall time does.
    median_s, iqr_s
        Median and interquartile range of that clock over the timed calls.
    wall_s, cpu_s
        Median wall time, and median CPU time of the process (of the thread where
        ``clock`` is ``"thread"``) divided by the threads the call runs on.
    repeat
        Timed calls, after the untimed warm-up calls.
    """

    clock: str
    median_s: float
    iqr_s: float
    wall_s: float
    cpu_s: float
    repeat: int

    def row(self, name: str, group: str | None = None, **fields: Any) -> dict[str, Any]:
        """A ``results`` row: ``name``, ``group`` (where given), the timing, then ``fields`` (rates, counts)."""
        return {"name": name, **({} if group is None else {"group": group}), **asdict(self), **fields}


def _iqr(values: list[float]) -> float:
    if len(values) < 2:
        return 0.0
    q1, _, q3 = statistics.quantiles(values, n=4, method="inclusive")
    return q3 - q1


def measure_each(fns: Mapping[str, Callable[[], object]], *, repeat: int = 5, warmup: int = 1,
                 clock: str = "wall", threads: int = 1) -> dict[str, Timing]:
    """Time every function of ``fns``, round robin, so that changes in the machine's load
    reach each alike: ``warmup`` untimed rounds, then ``repeat`` timed ones.

    Parameters
    ----------
    fns
        Name to a function of no arguments.
    repeat, warmup
        Timed and untimed calls of each function.
    clock
        The clock of :attr:`Timing.median_s`, one of :data:`CLOCKS`.
    threads
        Threads a call runs on; CPU time is divided by it.

    Returns
    -------
    dict
        Name to its :class:`Timing`.
    """
    if clock not in CLOCKS:
        raise ValueError(f"clock must be one of {sorted(CLOCKS)}, found {clock!r}")
    if repeat < 1:
        raise ValueError(f"repeat must be >= 1, found {repeat}")
    cpu_clock = CLOCKS["thread" if clock == "thread" else "cpu"]
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    wall: dict[str, list[float]] = {name: [] for name in fns}
    cpu: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeat):
        for name, fn in fns.items():
            w0, c0 = time.perf_counter(), cpu_clock()
            fn()
            wall[name].append(time.perf_counter() - w0)
            cpu[name].append((cpu_clock() - c0) / threads)
    out = {}
    for name in fns:
        chosen = wall[name] if clock == "wall" else cpu[name]
        out[name] = Timing(clock, statistics.median(chosen), _iqr(chosen), statistics.median(wall[name]),
                           statistics.median(cpu[name]), repeat)
    return out


def measure(fn: Callable[[], object], *, repeat: int = 5, warmup: int = 1, clock: str = "wall",
            threads: int = 1) -> Timing:
    """:class:`Timing` of ``fn()``: ``warmup`` untimed calls, then ``repeat`` timed ones
    (parameters as :func:`measure_each`)."""
    return measure_each({"fn": fn}, repeat=repeat, warmup=warmup, clock=clock, threads=threads)["fn"]


def pin_one_core() -> None:
    """Run this process (and libraries' thread pools) on one core."""
    for var in ("OMP_NUM_THREADS", "BLOSC_NTHREADS", "NUMBA_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = "1"
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})


def load_average() -> list[float] | None:
    """The 1, 5 and 15 minute load averages (other work on the machine stretches wall time)."""
    return [round(v, 2) for v in os.getloadavg()] if hasattr(os, "getloadavg") else None


def argument_parser(script: str, doc: str) -> argparse.ArgumentParser:
    """The parser of benchmark ``script`` (its ``__file__``), described by the first line of
    ``doc``, with ``--out`` (default: the JSON beside the script)."""
    parser = argparse.ArgumentParser(description=doc.strip().splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(script).with_suffix(".json"), help="results JSON")
    return parser


def report(benchmark: str, *, input: dict[str, Any], results: list[dict[str, Any]],
           ratios: dict[str, Any] | None = None, targets: dict[str, Any] | None = None,
           notes: dict[str, Any] | None = None, packages: tuple[str, ...] = ()) -> dict[str, Any]:
    """The benchmark JSON document (the layout of this module's docstring); ``packages``
    are the versions :func:`evvpr.provenance.provenance` records beside numpy."""
    from evvpr.provenance import provenance

    return {"benchmark": benchmark, "provenance": provenance(("evvpr", *packages)), "input": input,
            "results": results, "ratios": ratios or {}, "targets": targets or {}, "notes": notes or {}}


def write_json(path: str | Path, document: dict[str, Any]) -> None:
    Path(path).write_text(json.dumps(document, indent=2) + "\n")
    print(f"wrote {path}")


def write_report(path: str | Path, benchmark: str, **sections: Any) -> None:
    """:func:`report` written to ``path`` as indented JSON."""
    write_json(path, report(benchmark, **sections))
