"""Rerun recordings of traverses and place matches: :func:`record`.

``record("run.rrd", [db.h5, query.h5], evaluation="OUT")`` writes one ``.rrd`` file
that ``rerun run.rrd`` opens: per traverse its events, event images, APS frames,
edge maps and GPS trajectory, and per query place of an evaluation
(:func:`evvpr.vpr.evaluate.evaluate`) the database place each method retrieved.

Entity paths (``<name>``: traverse, ``<method>``: evaluation method or edge file label)::

    traverses/<name>/info               TextDocument (static): file, condition, clock offset, counts
    traverses/<name>/events/image       Image: the representation (default: Ev-ReconNet's event
                                        image) of the window [t - dt_us, t + dt_us) of each place
                                        (dt_us: the representation's, by default the place's)
    traverses/<name>/events/points      Points2D: at most max_events events of that window
                                        (evenly strided), ON red, OFF blue, at the pixel centres
    traverses/<name>/frame              Image: the APS frame nearest each place, at its own time
    traverses/<name>/edges/<method>     Image: edge maps (0..255) at the edge file's times
    map/<name>/trajectory               LineStrips2D (static): every GPS fix
    map/<name>/places                   Points2D (static): the place samples
    map/<name>/position                 Points2D: the position at each GPS fix
    map/matches/<query>/<method>/query      Points2D: the query place
    map/matches/<query>/<method>/retrieved  Points2D: the database place retrieved for it
    map/matches/<query>/<method>/link       LineStrips2D: query to retrieved, green when correct,
                                            red when wrong, grey when no database place lies
                                            within the evaluation's radius
    similarity/<query>/<method>         Scalars: the best match's similarity
    evaluation/summary                  TextDocument (static): the evaluation's summary.md

Camera entities are in sensor pixels (x right, y down). Map entities are in metres
from the first GPS fix of the first traverse (the database of an evaluation):
``x = easting - e0``, ``y = n0 - northing``, so north is up in rerun's 2-D view.
All traverses must share one UTM zone.

Timelines: ``time``, a duration since the traverse's first GPS fix (its recording
clock minus the ``t0_us`` given in its info), so traverses recorded days apart play
side by side; ``place``, the index of the place sample (of the query for matches),
on everything logged at a place. With ``max_places`` the images are logged at that
many evenly spaced places (or edge maps); trajectories, positions and matches are
always complete.

The file is written under a temporary name beside the destination and renamed when
complete: an interrupted or failed run leaves no partial ``.rrd``.
"""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from evvpr.errors import EventFormatError
from evvpr.events import Events
from evvpr.io.atomic import atomic_output, refuse_existing
from evvpr.represent import RepresentConfig, preview_image, represent
from evvpr.vpr.datasets import Places, SamplingConfig, Traverse, TraverseError, place_samples, read_gps

__all__ = ["ON_RGB", "OFF_RGB", "CORRECT_RGB", "WRONG_RGB", "NO_POSITIVE_RGB", "APPLICATION_ID",
           "subsample", "map_xy", "event_points", "match_colors", "record"]

APPLICATION_ID = "evvpr"
ON_RGB, OFF_RGB = (230, 40, 40), (40, 90, 230)
CORRECT_RGB, WRONG_RGB, NO_POSITIVE_RGB = (30, 180, 60), (220, 30, 30), (150, 150, 150)
_PALETTE = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (148, 103, 189), (140, 86, 75), (227, 119, 194),
            (23, 190, 207), (188, 189, 34))
_MARKER = 4.0  # map marker radius, UI points


# =================================================================== helpers
def subsample(n: int, at_most: int | None) -> np.ndarray:
    """int64 indices of at most ``at_most`` evenly spaced items of ``n`` (first and last
    included; all of them when ``at_most`` is None or not smaller than ``n``)."""
    if at_most is None or at_most >= n:
        return np.arange(n, dtype=np.int64)
    if at_most < 1:
        raise ValueError(f"at_most must be positive, found {at_most}")
    return np.unique(np.linspace(0, n - 1, int(at_most)).round().astype(np.int64))


def map_xy(easting_m: np.ndarray, northing_m: np.ndarray, origin: tuple[float, float]) -> np.ndarray:
    """float32 (N, 2) map coordinates in metres: ``(easting - e0, n0 - northing)`` for
    ``origin = (e0, n0)`` (north up in a y-down view)."""
    e0, n0 = origin
    return np.stack([np.asarray(easting_m, np.float64) - e0, n0 - np.asarray(northing_m, np.float64)],
                    axis=1).astype(np.float32)


def event_points(events: Events, at_most: int) -> tuple[np.ndarray, np.ndarray]:
    """At most ``at_most`` events, evenly strided in index: float32 (M, 2) pixel-centre
    positions ``(x + 0.5, y + 0.5)`` and uint8 (M, 3) colours (:data:`ON_RGB`, :data:`OFF_RGB`)."""
    pick = subsample(len(events), int(at_most)) if at_most > 0 else np.empty(0, np.int64)
    xy = np.stack([events.x[pick], events.y[pick]], axis=1).astype(np.float32) + 0.5
    colors = np.where((events.p[pick] > 0)[:, None], np.array(ON_RGB, np.uint8), np.array(OFF_RGB, np.uint8))
    return xy, colors.astype(np.uint8)


def match_colors(correct: np.ndarray, has_positive: np.ndarray) -> np.ndarray:
    """uint8 (Q, 3): :data:`CORRECT_RGB`, :data:`WRONG_RGB`, or :data:`NO_POSITIVE_RGB` where
    the query has no database place within the radius."""
    out = np.where(np.asarray(correct, bool)[:, None], np.array(CORRECT_RGB), np.array(WRONG_RGB))
    out[~np.asarray(has_positive, bool)] = NO_POSITIVE_RGB
    return out.astype(np.uint8)


def _png(image: np.ndarray):
    """A uint8 grey (H, W) or RGB (H, W, 3) image as a lossless PNG archetype."""
    import cv2
    import rerun as rr

    a = np.ascontiguousarray(image)
    ok, buf = cv2.imencode(".png", a[..., ::-1] if a.ndim == 3 else a)  # cv2 wants BGR
    if not ok:
        raise ValueError(f"cannot encode an image of shape {a.shape} and dtype {a.dtype} as PNG")
    return rr.EncodedImage(contents=buf.tobytes(), media_type="image/png")


class _Images:
    """Lazily read ``/<group>/t_us`` and ``/<group>/data`` (N, H, W[, 3]) of an HDF5 file."""

    def __init__(self, path: Path, group: str, *, binary: bool = False) -> None:
        import h5py

        try:
            self._file = h5py.File(path, "r")
        except OSError as exc:
            raise EventFormatError(f"not a readable HDF5 file ({exc})", path=path) from None
        g = self._file.get(group)
        if g is None or "t_us" not in g or "data" not in g or g["data"].shape[0] != g["t_us"].shape[0]:
            self._file.close()
            raise EventFormatError(f"expected /{group}/t_us (N,) and /{group}/data (N, H, W)", path=path)
        self.t_us = g["t_us"][()].astype(np.int64)
        self._data, self._binary = g["data"], binary

    def nearest(self, t_us: np.ndarray) -> np.ndarray:
        order = np.argsort(self.t_us, kind="stable")
        s = self.t_us[order]
        right = np.clip(np.searchsorted(s, t_us), 0, len(s) - 1)
        left = np.clip(right - 1, 0, len(s) - 1)
        return order[np.where(np.abs(s[left] - t_us) <= np.abs(s[right] - t_us), left, right)]

    def __getitem__(self, i: int) -> np.ndarray:
        a = self._data[int(i)]
        if self._binary:  # ground-truth edges in {0, 1}
            return np.where(a > 0, 255, 0).astype(np.uint8)
        return a if a.dtype == np.uint8 else np.clip(np.rint(a * 255.0), 0, 255).astype(np.uint8)

    def close(self) -> None:
        self._file.close()


def _edge_images(path: Path) -> _Images:
    """An edge file of :func:`evvpr.edges.reconstruct_recording` (or its folder's
    ``edges.h5``), or a synthetic world's ground-truth ``<traverse>_edges.h5``."""
    import h5py

    path = path / "edges.h5" if path.is_dir() else path
    try:
        with h5py.File(path, "r") as f:
            ground_truth = f.attrs.get("layout") != "evvpr-edges"
    except OSError as exc:
        raise EventFormatError(f"not a readable HDF5 file ({exc})", path=path) from None
    return _Images(path, "edges", binary=ground_truth)


# =================================================================== inputs
@dataclass(frozen=True, eq=False)
class _Matches:
    query: str
    database: str
    method: str
    best: np.ndarray
    similarity: np.ndarray
    correct: np.ndarray
    has_positive: np.ndarray


def _read_json(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise TraverseError(f"cannot read the evaluation's JSON ({exc})", path=path) from None


def _read_evaluation(folder: Path) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """``summary.json`` and every query's ``recall.json`` of an evaluation folder."""
    summary_path = folder / "summary.json"
    if not summary_path.is_file():
        raise TraverseError("no summary.json: expected a folder written by `evvpr evaluate`", path=folder)
    summary = _read_json(summary_path)
    try:
        settings, places = summary["settings"], summary["places"]
        names = [settings["database"], *settings["queries"]]
        missing = [n for n in names if n not in places]
        SamplingConfig.from_dict(settings["sampling"])
    except (KeyError, TypeError, ValueError) as exc:
        raise TraverseError(f"summary lacks or mistypes {exc}", path=summary_path) from None
    if missing:
        raise TraverseError(f"summary has no places of traverse(s) {missing}", path=summary_path)
    recalls = {}
    for q in settings["queries"]:
        if (folder / q / "recall.json").is_file():
            recalls[q] = _read_json(folder / q / "recall.json")
    return summary, recalls


def _traverses(recordings: Sequence[Traverse | str | os.PathLike[str]],
               summary: dict[str, Any] | None) -> dict[str, Traverse]:
    from evvpr.vpr.datasets import synthetic_traverses

    given: dict[str, Traverse] = {}
    for r in recordings:
        if isinstance(r, Traverse):
            given[r.name] = r
        elif Path(r).is_dir():
            given.update(synthetic_traverses(r))
        else:
            t = Traverse.from_path(r)
            given[t.name] = t
    out: dict[str, Traverse] = {}
    if summary is not None:
        s = summary["settings"]
        for name in [s["database"], *s["queries"]]:
            out[name] = given.pop(name, None) or Traverse.from_path(summary["places"][name]["path"], name=name)
    out.update(given)
    if not out:
        raise ValueError("no recording given and no evaluation to take them from")
    return out


def _matches(recalls: Mapping[str, dict[str, Any]], places: Mapping[str, Places], folder: Path) -> list[_Matches]:
    from evvpr.metrics.retrieval import best_match_correct, ground_truth

    out = []
    for q, data in recalls.items():
        path = folder / q / "recall.json"
        try:
            db, radius, methods = data["database"], float(data["radius_m"]), data["methods"]
            qp, dp = places[q], places[db]
        except (KeyError, TypeError, ValueError) as exc:
            raise TraverseError(f"recall file lacks or mistypes {exc}", path=path) from None
        for key, p in (("query_t_us", qp), ("database_t_us", dp)):
            if key in data and not np.array_equal(np.asarray(data[key], np.int64), p.t_us):
                raise TraverseError(f"{key} ({len(data[key])} places) differ from the place samples of "
                                    f"{p.name} ({len(p)} places) at the evaluation's sampling: was "
                                    f"{p.traverse.path} changed since?", path=path)
        has = np.array([len(g) > 0 for g in ground_truth(qp.xy, dp.xy, radius_m=radius)], bool)
        for method, m in methods.items():
            try:
                best = np.asarray(m["best_match"], np.int64)
                sim = np.asarray(m["best_similarity"], np.float64)
            except (KeyError, TypeError, ValueError) as exc:
                raise TraverseError(f"method {method!r} lacks or mistypes {exc}", path=path) from None
            if len(best) != len(qp) or len(sim) != len(qp) or (len(best) and not 0 <= best.min() <= best.max()
                                                                 < len(dp)):
                raise TraverseError(f"method {method!r}: expected {len(qp)} best matches into {len(dp)} database "
                                    f"places, found {len(best)} in [{best.min(initial=0)}, "
                                    f"{best.max(initial=0)}]", path=path)
            correct = (np.asarray(m["correct"], bool) if "correct" in m else
                       best_match_correct(best, ground_truth(qp.xy, dp.xy, radius_m=radius))[0])
            out.append(_Matches(q, db, method, best, sim, correct, has))
    return out


def _edge_files(traverses: Mapping[str, Traverse], edges: Mapping[str, Mapping[str, Any]] | None,
                evaluation: Path | None) -> dict[str, dict[str, Path]]:
    """``{traverse: {label: edge file}}``: the ground truth, the evaluation's and the given ones."""
    out: dict[str, dict[str, Path]] = {name: {} for name in traverses}
    for name, t in traverses.items():
        if t.edges_path is not None and Path(t.edges_path).is_file():
            out[name]["gt"] = Path(t.edges_path)
    if evaluation is not None and (evaluation / "edges").is_dir():
        for folder in sorted(p for p in (evaluation / "edges").iterdir() if p.is_dir()):
            for name in traverses:
                if (folder / f"{name}.h5").is_file():
                    out[name][folder.name] = folder / f"{name}.h5"
    for label, per in (edges or {}).items():
        for name, path in per.items():
            if name not in out:
                raise TraverseError(f"edges {label!r} given for traverse {name!r}, which is not recorded; "
                                    f"recorded: {', '.join(out)}", path=path)
            if not Path(path).exists():
                raise TraverseError(f"edge file ({label!r} of {name!r}) not found", path=path)
            out[name][label] = Path(path)
    for per in out.values():  # readable before any work
        for path in per.values():
            _edge_images(path).close()
    return out


# =================================================================== logging
def _time(rec, t_us: int, t0_us: int, place: int | None) -> None:
    rec.reset_time()
    rec.set_time("time", duration=np.timedelta64(int(t_us) - int(t0_us), "us"))
    if place is not None:
        rec.set_time("place", sequence=int(place))


def _columns(t_us: np.ndarray, t0_us: int, place: np.ndarray | None = None) -> list:
    import rerun as rr

    out = [rr.TimeColumn("time", duration=(np.asarray(t_us, np.int64) - int(t0_us)).astype("timedelta64[us]"))]
    if place is not None:
        out.append(rr.TimeColumn("place", sequence=np.asarray(place, np.int64)))
    return out


def _blueprint(traverses: Mapping[str, Traverse], frames: Mapping[str, bool],
               edge_files: Mapping[str, Mapping[str, Path]], with_matches: bool, with_summary: bool):
    """Map and similarity on the left; per traverse a grid of its camera views (side by side
    for up to three traverses, else in tabs); the time panel on ``time``."""
    import rerun.blueprint as rrb

    left = [rrb.Spatial2DView(origin="map", name="map")]
    if with_matches:
        left.append(rrb.TimeSeriesView(origin="similarity", name="best-match similarity"))
    texts = [rrb.TextDocumentView(origin=f"traverses/{_part(n)}/info", name=n) for n in traverses]
    if with_summary:
        texts.insert(0, rrb.TextDocumentView(origin="evaluation/summary", name="evaluation"))
    grids = []
    for name in traverses:
        root = f"traverses/{_part(name)}"
        views = [rrb.Spatial2DView(origin=f"{root}/events", name=f"{name}: events")]
        if frames[name]:
            views.append(rrb.Spatial2DView(origin=f"{root}/frame", name=f"{name}: APS"))
        views += [rrb.Spatial2DView(origin=f"{root}/edges/{_part(label)}", name=f"{name}: {label}")
                  for label in edge_files[name]]
        grids.append(rrb.Grid(*views, name=name))
    cameras = rrb.Vertical(*grids) if len(grids) <= 3 else rrb.Tabs(*grids)
    return rrb.Blueprint(rrb.Horizontal(rrb.Vertical(*left, rrb.Tabs(*texts)), cameras, column_shares=[2, 3]),
                         rrb.TimePanel(timeline="time"))


def _part(name: str) -> str:
    import rerun as rr

    return rr.escape_entity_path_part(name)


def _has_frames(path: Path) -> bool:
    import h5py

    with h5py.File(path, "r") as f:
        return "frames" in f and "t_us" in f["frames"] and f["frames"]["t_us"].shape[0] > 0


def _log_traverse(rec, t: Traverse, places: Places, gps, origin, color, edge_files: Mapping[str, Path],
                  representation: RepresentConfig, max_places: int | None, max_events: int, frames: bool,
                  progress: Callable[[str, int, int], None] | None) -> None:
    import rerun as rr

    from evvpr.io.h5 import H5Reader

    root, mroot = f"traverses/{_part(t.name)}", f"map/{_part(t.name)}"
    t0 = int(gps.t_us[0])
    rec.log(f"{root}/info", rr.TextDocument(
        f"# {t.name}\n\n- file: `{t.path}`\n- condition: {t.condition or 'unknown'}\n- t0_us (clock of `time` = 0): "
        f"{t0}\n- places: {len(places)} (dropped: {places.skipped or 'none'})\n- GPS fixes: {len(gps)}, UTM "
        f"zone {gps.utm_zone}\n- edges: {', '.join(edge_files) or 'none'}\n", media_type="text/markdown"),
        static=True, strict=True)
    xy = map_xy(gps.easting_m, gps.northing_m, origin)
    rec.log(f"{mroot}/trajectory", rr.LineStrips2D([xy], colors=[color], labels=[t.name]), static=True, strict=True)
    rec.log(f"{mroot}/places", rr.Points2D(map_xy(places.easting_m, places.northing_m, origin), colors=[color],
                                           radii=rr.Radius.ui_points(_MARKER / 2)), static=True, strict=True)
    rec.send_columns(f"{mroot}/position", _columns(gps.t_us, t0), rr.Points2D.columns(
        positions=xy, colors=np.tile(np.array(color, np.uint8), (len(xy), 1)),
        radii=np.full(len(xy), rr.Radius.ui_points(_MARKER * 1.5), np.float32)), strict=True)
    pick = subsample(len(places), max_places)
    images = _Images(t.path, "frames") if frames else None
    try:
        frame_index = images.nearest(places.t_us[pick]) if images is not None else None
        with H5Reader(t.path) as reader:
            for k, i in enumerate(pick.tolist()):
                tp = int(places.t_us[i])
                _time(rec, tp, t0, i)
                events = reader.window(tp - representation.dt_us, tp + representation.dt_us)
                rep = represent(events, tp, representation)
                rec.log(f"{root}/events/image", _png(preview_image(representation, rep)), strict=True)
                pos, colors = event_points(events, max_events)
                rec.log(f"{root}/events/points", rr.Points2D(pos, colors=colors, radii=0.5), strict=True)
                if images is not None:
                    j = int(frame_index[k])
                    _time(rec, int(images.t_us[j]), t0, i)
                    rec.log(f"{root}/frame", _png(images[j]), strict=True)
                if progress is not None:
                    progress(f"{t.name}: places", k + 1, len(pick))
    finally:
        if images is not None:
            images.close()
    for label, path in edge_files.items():
        edges = _edge_images(path)
        try:
            for j in subsample(len(edges.t_us), max_places).tolist():
                te = int(edges.t_us[j])
                at = int(np.searchsorted(places.t_us, te))  # place times increase
                _time(rec, te, t0, at if at < len(places) and places.t_us[at] == te else None)
                rec.log(f"{root}/edges/{_part(label)}", _png(edges[j]), strict=True)
        finally:
            edges.close()


def _log_matches(rec, m: _Matches, places: Mapping[str, Places], origin, t0_us: int) -> None:
    import rerun as rr

    qp, dp = places[m.query], places[m.database]
    q_xy = map_xy(qp.easting_m, qp.northing_m, origin)
    d_xy = map_xy(dp.easting_m, dp.northing_m, origin)[m.best]
    colors = match_colors(m.correct, m.has_positive)
    n = len(qp)
    index = _columns(qp.t_us, t0_us, np.arange(n))
    base = f"map/matches/{_part(m.query)}/{_part(m.method)}"
    radii = np.full(n, rr.Radius.ui_points(_MARKER), np.float32)
    rec.send_columns(f"{base}/query", index, rr.Points2D.columns(positions=q_xy, colors=colors, radii=radii),
                     strict=True)
    rec.send_columns(f"{base}/retrieved", index, rr.Points2D.columns(positions=d_xy, colors=colors, radii=radii),
                     strict=True)
    rec.send_columns(f"{base}/link", index, rr.LineStrips2D.columns(
        strips=list(np.stack([q_xy, d_xy], axis=1)), colors=colors,
        radii=np.full(n, rr.Radius.ui_points(1.5), np.float32)), strict=True)
    series = f"similarity/{_part(m.query)}/{_part(m.method)}"
    rec.log(series, rr.SeriesLines(names=f"{m.query}: {m.method}"), static=True, strict=True)
    rec.send_columns(series, index, rr.Scalars.columns(scalars=m.similarity), strict=True)


def record(
    rrd_path: str | os.PathLike[str],
    recordings: Sequence[Traverse | str | os.PathLike[str]] = (),
    *,
    evaluation: str | os.PathLike[str] | None = None,
    edges: Mapping[str, Mapping[str, str | os.PathLike[str]]] | None = None,
    sampling: SamplingConfig | None = None,
    representation: RepresentConfig | None = None,
    max_places: int | None = None,
    max_events: int = 2000,
    overwrite: bool = False,
    progress: Callable[[str, int, int], None] | None = None,
) -> Path:
    """Write traverses, their edges and an evaluation's matches to a rerun recording.

    Parameters
    ----------
    rrd_path
        Destination ``.rrd`` file (``rerun FILE.rrd`` opens it).
    recordings
        evvpr HDF5 recordings with GPS, :class:`~evvpr.vpr.datasets.Traverse` objects, or
        synthetic world folders (:func:`sim.scenes.synth`). With ``evaluation``, its
        database and queries are recorded too (from the paths in its ``summary.json``
        unless a recording here has the same name).
    evaluation
        Output folder of :func:`evvpr.vpr.evaluate.evaluate`: its matches are logged, its
        sampling is used for the places, and its edge files ``edges/<method>/<traverse>.h5``
        are logged as ``edges/<method>``.
    edges
        Further edge files, ``{label: {traverse name: path}}`` (files of
        :func:`evvpr.edges.reconstruct_recording`, e.g. ``<traverse>_<label>.h5``).
        A synthetic traverse's ground-truth edges are logged as ``edges/gt``.
    sampling
        Place sampling (default: the evaluation's, else :class:`SamplingConfig()`).
    representation
        Event representation logged at each place (default: the Ev-ReconNet event
        image of the place's window, half-width ``sampling.place_dt_us``).
    max_places
        Images per traverse and edge file at most (evenly spaced); None: every place.
    max_events
        Event points per place at most (0: none).
    overwrite
        Replace an existing ``rrd_path``; otherwise it raises
        :class:`~evvpr.errors.DestinationExistsError` before any work.
    progress
        Called as ``progress(stage, done, total)``.

    Returns
    -------
    pathlib.Path
        ``rrd_path``.

    Raises
    ------
    TraverseError
        A recording, edge file or evaluation file is missing or unreadable, a recording has
        no GPS or no place, the traverses lie in different UTM zones, or the evaluation's
        place samples no longer match the recordings.
    EventFormatError
        An edge or frame file lacks its datasets.
    """
    import rerun as rr

    refuse_existing(rrd_path, overwrite)
    if max_places is not None and max_places < 1:
        raise ValueError(f"max_places must be positive or None, found {max_places}")
    if max_events < 0:
        raise ValueError(f"max_events must be >= 0, found {max_events}")
    folder = None if evaluation is None else Path(evaluation)
    summary, recalls = _read_evaluation(folder) if folder is not None else (None, {})
    traverses = _traverses(recordings, summary)
    if sampling is None:
        sampling = SamplingConfig() if summary is None else SamplingConfig.from_dict(summary["settings"]["sampling"])
    representation = representation or RepresentConfig(kind="image", dt_us=sampling.place_dt_us, bins=1)
    edge_files = _edge_files(traverses, edges, folder)
    places = {name: place_samples(t, sampling) for name, t in traverses.items()}
    gps = {name: read_gps(t.path) for name, t in traverses.items()}
    first = next(iter(traverses))
    for name, g in gps.items():
        if g.utm_zone != gps[first].utm_zone:
            raise TraverseError(f"traverse {name!r} is in UTM zone {g.utm_zone}, {first!r} in {gps[first].utm_zone}: "
                                "one map needs one zone", path=traverses[name].path)
    matches = _matches(recalls, places, folder) if folder is not None else []
    frames = {name: _has_frames(t.path) for name, t in traverses.items()}
    origin = (float(gps[first].easting_m[0]), float(gps[first].northing_m[0]))
    with atomic_output(rrd_path, overwrite=overwrite) as tmp:
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4())
        rec.set_log_time_enabled(False)
        summary_md = folder / "summary.md" if folder is not None else None
        with_summary = summary_md is not None and summary_md.is_file()
        rec.save(tmp, default_blueprint=_blueprint(traverses, frames, edge_files, bool(matches), with_summary))
        try:
            rec.send_recording_name(Path(rrd_path).stem)
            if with_summary:
                rec.log("evaluation/summary", rr.TextDocument(summary_md.read_text(), media_type="text/markdown"),
                        static=True, strict=True)
            for k, (name, t) in enumerate(traverses.items()):
                _log_traverse(rec, t, places[name], gps[name], origin, _PALETTE[k % len(_PALETTE)],
                              edge_files[name], representation, max_places, max_events, frames[name], progress)
            for k, m in enumerate(matches):
                _log_matches(rec, m, places, origin, int(gps[m.query].t_us[0]))
                if progress is not None:
                    progress("matches", k + 1, len(matches))
        finally:
            rec.flush()
            rec.disconnect()
        if tmp.stat().st_size == 0:
            raise OSError(f"{rrd_path}: rerun wrote nothing (is logging disabled, e.g. RERUN=off?)")
    return Path(rrd_path)
