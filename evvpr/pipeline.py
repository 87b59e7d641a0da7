"""The one place that chains stages: edge scores on a synthetic world, energy on a
recording, and the demo.

Each function takes plain values (paths, dataclass configs, loaded reconstructors),
never CLI objects, and returns a small report that the CLI prints. With
:mod:`evvpr.cli`, this is the only module of evvpr that builds a world
(:func:`demo` calls :func:`sim.scenes.synth`); reading one needs only its
manifest (:mod:`evvpr.io.manifest`). Conversion and inspection of recordings are
:mod:`evvpr.io.convert`'s.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from evvpr.energy import MODES
from evvpr.io import h5
from evvpr.io.manifest import Manifest

__all__ = ["edge_scores", "score_edge_files", "EnergyReport", "busy_windows", "energy_report", "DEMO_METHODS",
           "DemoReport", "demo"]


def edge_scores(world: str | os.PathLike[str], models: dict[str, Any], work_dir: str | os.PathLike[str], *,
                progress: Callable[[str, int, int], None] | None = None) -> dict[str, dict[str, float]]:
    """MS-SSIM of edge reconstructors against a synthetic world's ground-truth edges.

    Parameters
    ----------
    world
        Folder written by :func:`sim.scenes.synth`.
    models
        Display name -> registry name, checkpoint path or loaded reconstructor.
    work_dir
        Where the edge images are written (``<traverse>_<name>.h5``).

    Returns
    -------
    dict
        Traverse name -> {"condition": ..., model name: mean MS-SSIM over its places}.
    """
    from evvpr.edges import reconstruct_recording

    manifest = Manifest.load(world)
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    files: dict[str, dict[str, Path]] = {label: {} for label in models}
    for k, traverse in enumerate(manifest.traverses):
        name = traverse["name"]
        times = _truth(manifest, name)[0]
        for label, model in models.items():
            dst = work_dir / f"{name}_{label}.h5"
            reconstruct_recording(manifest.file(name), dst, model=model, times_us=times, overwrite=True)
            files[label][name] = dst
        if progress is not None:
            progress("edges", k + 1, len(manifest.traverses))
    return score_edge_files(world, files)


def _truth(manifest, name: str) -> tuple[np.ndarray, np.ndarray]:
    import h5py

    with h5py.File(manifest.edges_file(name), "r") as f:
        return f["edges/t_us"][()], f["edges/data"][()].astype(np.float64)


def score_edge_files(world: str | os.PathLike[str],
                     files: dict[str, dict[str, str | os.PathLike[str]]]) -> dict[str, dict[str, float]]:
    """MS-SSIM of stored edge images against a synthetic world's ground truth.

    Parameters
    ----------
    world
        Folder written by :func:`sim.scenes.synth`.
    files
        Model name -> {traverse name: edge file (:func:`~evvpr.edges.reconstruct_recording`
        output)}; every edge time must be one of the traverse's ground-truth times.

    Returns
    -------
    dict
        Traverse name -> {"condition": ..., model name: mean MS-SSIM over its edge images}.

    Raises
    ------
    ValueError
        If an edge file holds a time without ground truth.
    """
    from evvpr.edges import read_edges
    from evvpr.metrics.ssim import ms_ssim

    manifest = Manifest.load(world)
    rows: dict[str, dict[str, Any]] = {}
    for traverse in manifest.traverses:
        name = traverse["name"]
        if not any(name in per_model for per_model in files.values()):
            continue
        times, truth = _truth(manifest, name)
        row: dict[str, Any] = {"condition": traverse["condition"]}
        for label, per_model in files.items():
            stored = read_edges(per_model[name])
            index = np.searchsorted(times, stored["t_us"])
            index = np.minimum(index, len(times) - 1)
            if not np.array_equal(times[index], stored["t_us"]):
                raise ValueError(f"{per_model[name]}: edge times without ground truth in {name}; "
                                 f"reconstruct at the times of {manifest.edges_file(name).name}")
            edges = stored["data"].astype(np.float64) / 255.0
            row[label] = float(np.mean(ms_ssim(edges, truth[index], data_range=1.0, reduction="none")))
        rows[name] = row
    return rows


@dataclass(frozen=True, eq=False)
class EnergyReport:
    """Energy per inference of edge reconstructors on event windows of one recording.

    Attributes
    ----------
    recording
        The recording the inputs came from.
    image_size
        ``(H, W)`` of one inference, pixels.
    times_us
        Window centres the counts were measured on, microseconds.
    estimates
        Model name -> one :class:`~evvpr.energy.EnergyEstimate` per device and mode.
    firing_rates_hz
        Model name -> mean firing rate per neuron layer, Hz (spiking models only).
    """

    recording: Path
    image_size: tuple[int, int]
    times_us: np.ndarray
    estimates: dict[str, list[Any]]
    firing_rates_hz: dict[str, dict[str, float]]

    def rows(self) -> list[dict[str, Any]]:
        """One JSON-ready row per model, device and mode."""
        out = []
        for model, estimates in self.estimates.items():
            rates = self.firing_rates_hz.get(model)
            for est in estimates:
                out.append({"model": model, "device": est.device.name, "mode": est.mode,
                            "timesteps": est.timesteps, "joules_per_inference": est.total_j,
                            "synops": est.synops, "neuron_updates": est.neuron_updates,
                            "mean_firing_rate_hz": None if rates is None else float(np.mean(list(rates.values())))})
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: recording, window times, image size, :meth:`rows` and firing rates."""
        return {"recording": str(self.recording), "times_us": self.times_us.tolist(),
                "image_size": list(self.image_size), "rows": self.rows(), "firing_rates_hz": self.firing_rates_hz}

    def lines(self) -> list[str]:
        """The table printed by ``evvpr energy``: one line per model, device and mode."""
        h, w = self.image_size
        out = [f"energy per inference ({w}x{h}, {len(self.times_us)} window(s) of {self.recording.name}):",
               f"  {'model':14s}{'device':>12s}{'mode':>15s}{'steps':>7s}{'J/inference':>13s}{'synops':>11s}"
               f"{'rate Hz':>9s}"]
        for r in self.rows():
            rate = "" if r["mean_firing_rate_hz"] is None else f"{r['mean_firing_rate_hz']:.1f}"
            out.append(f"  {r['model']:14s}{r['device']:>12s}{r['mode']:>15s}{r['timesteps']:>7d}"
                       f"{r['joules_per_inference']:>13.3e}{r['synops']:>11.3g}{rate:>9s}")
        return out


def busy_windows(reader: h5.H5Reader, n: int, dt_us: int) -> np.ndarray:
    """``n`` window centres spread evenly over the recording's non-empty windows.

    The candidates are the recording's APS frame times when it has frames (a synthetic
    world is simulated around them), else centres ``2 dt_us`` apart (the middle of a
    recording shorter than one window); a window ``[t - dt_us, t + dt_us)`` without
    events is no candidate.

    Parameters
    ----------
    reader
        An open evvpr HDF5 recording.
    n
        Number of windows (fewer when fewer are non-empty).
    dt_us
        Window half-width, microseconds.

    Returns
    -------
    numpy.ndarray
        int64 (n,) window centres, microseconds, increasing.

    Raises
    ------
    EmptyRecordingError
        If the recording has no events, or no candidate window holds any.
    """
    from evvpr.edges.data import EmptyRecordingError
    from evvpr.sampling import regular_times

    info = reader.info()
    if info.n_events == 0:
        raise EmptyRecordingError("has no events", path=reader.path)
    frames = reader.frames()
    if frames is not None and len(frames.t_us):
        candidates = np.asarray(frames.t_us, np.int64)
    else:
        candidates = regular_times(info.t_first_us, info.t_last_us + 1, max(1, 2 * dt_us), margin_us=dt_us)
        if len(candidates) == 0:  # shorter than one window: its middle
            candidates = np.array([(info.t_first_us + info.t_last_us) // 2], np.int64)
    spans = [reader.find_window(int(t) - dt_us, int(t) + dt_us) for t in candidates]
    busy = candidates[np.array([stop > start for start, stop in spans], bool)]
    if len(busy) == 0:
        raise EmptyRecordingError(f"has no events within {dt_us} us of any sample time", path=reader.path)
    return busy[np.linspace(0, len(busy) - 1, min(n, len(busy))).round().astype(int)]


def energy_report(recording: str | os.PathLike[str], *, models: Sequence[Any] = ("evreconnet-c", "evreconnet-s"),
                  devices: Sequence[str] | None = None, modes: Sequence[str] = MODES,
                  frames: int = 1, times_us: Sequence[int] | None = None,
                  steps_per_bin: int | None = None) -> EnergyReport:
    """Energy per inference of edge reconstructors, counted on real windows of a recording.

    Each model reads its own input (:attr:`~evvpr.edges.registry.Reconstructor.input`)
    at the same window centres, and :func:`evvpr.inference_energy.inference_energy`
    counts and costs it: a CNN (``evreconnet-c``) from one forward pass, a spiking
    network (``evreconnet-s``) simulated with spike counting.

    Parameters
    ----------
    recording
        evvpr HDF5 recording.
    models
        Registry names, checkpoint paths or loaded reconstructors (event inputs).
    devices
        :data:`evvpr.energy.DEVICES` names; None: ``cpu`` and ``gpu`` for CNNs,
        ``loihi`` and ``spinnaker2`` for SNNs.
    modes
        :func:`evvpr.energy.estimate` modes.
    frames
        Number of windows (ignored with ``times_us``), spread over the windows that
        hold events for every model (:func:`busy_windows` at the narrowest model window).
    times_us
        Window centres, microseconds.
    steps_per_bin
        Simulation steps per input bin of spiking models (None: their own).

    Raises
    ------
    EmptyRecordingError
        If the recording has no events.
    RegistryError
        For an unknown model or device (before any work).
    ValueError
        For an unknown mode, no model, a model without event input or ``frames < 1``
        (before any work).
    """
    from evvpr import energy
    from evvpr.edges.registry import load_reconstructor
    from evvpr.inference_energy import inference_energy
    from evvpr.snn.reconstruct import SNNReconstructor

    for mode in modes:
        energy.check_mode(mode)
    for device in devices or ():
        energy.get_device(device)
    loaded = {}
    for model in models:
        recon = model if callable(model) else load_reconstructor(model)
        if steps_per_bin is not None and isinstance(recon, SNNReconstructor):
            recon = recon.with_steps_per_bin(steps_per_bin)
        if not recon.input.is_events:
            raise ValueError(f"{recon.name!r} reads {recon.input}; energy is counted for event networks")
        loaded[recon.name] = recon
    if not loaded:
        raise ValueError("no model given")
    recording = Path(recording)
    if frames < 1:
        raise ValueError(f"frames must be >= 1, found {frames}")
    with h5.H5Reader(recording) as reader:
        info = reader.info()
        if times_us is not None:
            chosen = np.asarray(times_us, np.int64)
        else:
            chosen = busy_windows(reader, frames, min(recon.input.dt_us for recon in loaded.values()))
        estimates: dict[str, list[Any]] = {}
        rates: dict[str, dict[str, float]] = {}
        for name, recon in loaded.items():
            spec = recon.input
            batch = np.stack([spec.represent(reader.window(t - spec.dt_us, t + spec.dt_us), t)
                              for t in chosen.tolist()])
            spiking = isinstance(recon, SNNReconstructor)
            cost = inference_energy(recon.net if spiking else recon.model, batch, devices=devices, modes=modes,
                                    seed=recon.seed if spiking else 0)
            estimates[name] = list(cost.estimates)
            if cost.spiking:
                rates[name] = cost.firing_rates_hz
    return EnergyReport(recording, (info.size.height, info.size.width), chosen, estimates, rates)


DEMO_METHODS = ("raw", "canny-aps", "evreconnet-c", "evreconnet-s")
"""What the demo evaluates: APS frames (the paper's baseline) and three edge reconstructors."""


@dataclass(frozen=True, eq=False)
class DemoReport:
    """What :func:`demo` produced.

    Attributes
    ----------
    outdir
        The output folder.
    traverses
        The world manifest's traverse summaries (:mod:`evvpr.io.manifest`).
    edge_scores
        Traverse name -> {"condition": ..., method: mean MS-SSIM} (:func:`score_edge_files`).
    evaluation
        The :class:`~evvpr.vpr.evaluate.EvaluationReport`; None with one traverse.
    energy
        The networks' :class:`EnergyReport` on the last traverse.
    rerun_file
        The rerun recording, if written.
    seconds
        Wall time.
    """

    outdir: Path
    traverses: list[dict[str, Any]]
    edge_scores: dict[str, dict[str, float]]
    evaluation: Any  # evvpr.vpr.evaluate.EvaluationReport, None with one traverse
    energy: EnergyReport | None
    rerun_file: Path | None
    seconds: float

    def lines(self) -> list[str]:
        """What ``evvpr demo`` prints: the world, the edge scores, Recall@1 and energy tables."""
        out = [f"synthetic world in {self.outdir / 'world'}: {len(self.traverses)} traverses"]
        for t in self.traverses:
            out.append(f"  {t['name']:8s} {t['n_events']:>9,} events  {t['n_frames']:>3} APS frames  "
                       f"{t['n_gps']:>4} GPS fixes")
        models = [k for k in next(iter(self.edge_scores.values()), {}) if k != "condition"]
        out.append("edge reconstruction, MS-SSIM against the ground-truth edges:")
        out.append("  " + f"{'traverse':10s}" + "".join(f"{m:>14s}" for m in models))
        for name, row in self.edge_scores.items():
            out.append("  " + f"{name:10s}" + "".join(f"{row[m]:14.3f}" for m in models))
        means = {m: np.mean([row[m] for row in self.edge_scores.values()]) for m in models}
        out.append("  " + f"{'mean':10s}" + "".join(f"{means[m]:14.3f}" for m in models))
        if self.evaluation is not None:
            out.append(f"place recognition (netvlad-small), database {self.traverses[0]['name']}:")
            out.extend(self.evaluation.lines())
        if self.energy is not None:
            out.extend(self.energy.lines())
        if self.rerun_file is not None:
            out.append(f"rerun recording: {self.rerun_file} (open with `rerun {self.rerun_file}`)")
        out.append(f"finished in {self.seconds:.0f} s; outputs in {self.outdir}")
        return out


def demo(outdir: str | os.PathLike[str], *, seed: int = 0, size: str = "tiny",
         conditions: Sequence[str] | None = None, steps_per_bin: int | None = None, rerun: bool = True,
         progress: Callable[[str, int, int], None] | None = None) -> DemoReport:
    """The built-in end-to-end job on the synthetic world.

    Builds the seeded synthetic world (``outdir/world``, replacing an earlier demo
    run); evaluates place recognition of every other traverse against the first with
    ``netvlad-small`` (clusters fitted on each method's database images) on APS frames
    and on the edges of ``canny-aps`` and of the shipped ``evreconnet-c`` and
    ``evreconnet-s``, writing tables and figures to ``outdir/evaluation``; scores those
    edges against the ground truth (MS-SSIM); costs both networks per inference per
    device on a window of the last traverse; and writes ``outdir/demo.rrd``.

    Parameters
    ----------
    outdir
        Output folder.
    seed
        World seed (the same seed gives the same numbers).
    size
        World size (:func:`sim.scenes.synth`).
    conditions
        Traverse conditions (default: the size's six); the first is the database.
    steps_per_bin
        Simulation steps per input bin of ``evreconnet-s`` (None: its own 10).
    rerun
        Write the rerun recording.
    progress
        Called with ``(stage, done, total)``.
    """
    import time

    from evvpr.edges.registry import load_reconstructor
    from evvpr.vpr.datasets import SamplingConfig
    from evvpr.vpr.evaluate import evaluate
    from sim.scenes import synth

    started = time.perf_counter()
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    spiking = load_reconstructor("evreconnet-s")
    if steps_per_bin is not None:
        spiking = spiking.with_steps_per_bin(steps_per_bin)
    manifest = synth(outdir / "world", size=size, seed=seed, conditions=conditions, overwrite=True,
                     progress=progress)
    files = [manifest.file(t["name"]) for t in manifest.traverses]
    report = None
    evaluation = outdir / "evaluation"
    if len(files) > 1:
        report = evaluate(files[0], files[1:], evaluation, methods=DEMO_METHODS, descriptor="netvlad-small",
                          reconstructors={"evreconnet-s": spiking}, sampling=SamplingConfig(at="frames"),
                          seed=seed, overwrite=True, progress=progress)
        edge_files = {m: {t["name"]: evaluation / "edges" / m / f"{t['name']}.h5" for t in manifest.traverses}
                      for m in DEMO_METHODS if m != "raw"}
        scores = score_edge_files(outdir / "world", edge_files)
    else:
        scores = edge_scores(outdir / "world", {m: spiking if m == "evreconnet-s" else m for m in DEMO_METHODS[1:]},
                             outdir / "edges", progress=progress)
    costs = energy_report(files[-1], models=("evreconnet-c", spiking))
    rrd = None
    if rerun:
        from evvpr.viz import record

        rrd = record(outdir / "demo.rrd", files, evaluation=evaluation if len(files) > 1 else None,
                     overwrite=True, progress=progress)
    return DemoReport(outdir, list(manifest.traverses), scores, report, costs, rrd, time.perf_counter() - started)
