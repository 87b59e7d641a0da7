"""evvpr.viz: rerun recordings of traverses, edges and matches, read back with rerun's own reader."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from evvpr.errors import DestinationExistsError, EventFormatError
from evvpr.events import Events, SensorSize
from evvpr.viz import (
    CORRECT_RGB,
    NO_POSITIVE_RGB,
    OFF_RGB,
    ON_RGB,
    WRONG_RGB,
    event_points,
    map_xy,
    match_colors,
    record,
    subsample,
)
from evvpr.vpr.datasets import SamplingConfig, TraverseError, place_samples, read_gps

METHODS = ("raw", "canny-aps")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A two-traverse synthetic world and an evaluation of it (8 places each)."""
    import torch

    from evvpr.vpr.datasets import synthetic_traverses
    from evvpr.vpr.evaluate import evaluate
    from sim.scenes import WorldSpec, synth

    torch.set_num_threads(1)
    spec = WorldSpec(route_m=220.0, place_spacing_m=20.0, window_us=4000, warmup_us=2000, render_hz=500.0,
                     gps_hz=10.0, conditions=("sunset1", "daytime"))
    root = tmp_path_factory.mktemp("viz")
    synth(root / "world", size=spec, seed=1)
    traverses = synthetic_traverses(root / "world")
    evaluate(traverses["sunset1"], [traverses["daytime"]], root / "eval", methods=METHODS,
             descriptor="netvlad-small", descriptor_options={"input_size": (48, 64)},
             sampling=SamplingConfig(at="frames"), radius_m=25.0, ns=(1, 5), n_examples=1)
    return {"root": root, "folder": root / "world", "eval": root / "eval", "traverses": traverses,
            "places": {n: place_samples(t, SamplingConfig(at="frames")) for n, t in traverses.items()},
            "gps": {n: read_gps(t.path) for n, t in traverses.items()}}


def read_rrd(path):
    """``{entity path: {"static": [record batches], "temporal": [...]}}`` through rerun's reader."""
    from rerun.chunk import RrdReader

    out: dict[str, dict[str, list]] = {}
    for chunk in RrdReader(path).stream():
        kind = "static" if chunk.is_static else "temporal"
        out.setdefault(chunk.entity_path, {"static": [], "temporal": []})[kind].append(chunk.to_record_batch())
    return out


def rows(store, entity, kind="temporal"):
    return sum(b.num_rows for b in store.get(entity, {}).get(kind, []))


def values(store, entity, column, kind="temporal"):
    """Values of ``column`` in time order (temporal rows) or as stored (static)."""
    batches = store[entity][kind]
    vals = [v for b in batches for v in b.column(column).to_pylist()]
    if kind == "temporal":
        t = [v for b in batches for v in b.column("time").to_pylist()]
        vals = [v for _, v in sorted(zip(t, vals), key=lambda p: p[0])]
    return vals


def times_us(store, entity):
    return sorted(int(v.total_seconds() * 1e6 + 0.5) for b in store[entity]["temporal"]
                  for v in b.column("time").to_pylist())


def rgba(rgb):
    r, g, b = rgb
    return (r << 24) | (g << 16) | (b << 8) | 255


def test_helpers():
    assert subsample(5, None).tolist() == [0, 1, 2, 3, 4]
    assert subsample(5, 9).tolist() == [0, 1, 2, 3, 4]
    assert subsample(11, 3).tolist() == [0, 5, 10]
    assert subsample(0, 3).tolist() == []
    with pytest.raises(ValueError, match="positive"):
        subsample(4, 0)
    # 10 m east and 20 m north of the origin: x = +10, y = -20 (north up in a y-down view)
    assert map_xy(np.array([510.0]), np.array([720.0]), (500.0, 700.0)).tolist() == [[10.0, -20.0]]
    size = SensorSize(4, 6)
    ev = Events.from_arrays(np.arange(10), np.arange(10) % 6, np.arange(10) % 4, np.arange(10) % 2, size)
    xy, colors = event_points(ev, 4)
    assert len(xy) == 4 and xy[0].tolist() == [0.5, 0.5]  # pixel centres
    on = ev.p[subsample(10, 4)] > 0
    assert (colors[on] == ON_RGB).all() and (colors[~on] == OFF_RGB).all()
    assert len(event_points(ev, 0)[0]) == 0 and len(event_points(ev, 100)[0]) == 10
    c = match_colors(np.array([True, False, False]), np.array([True, True, False]))
    assert c.tolist() == [list(CORRECT_RGB), list(WRONG_RGB), list(NO_POSITIVE_RGB)]


def test_record_evaluation_logs_traverses_edges_and_matches(world, tmp_path):
    from rerun.chunk import RrdReader

    dst = record(tmp_path / "run.rrd", evaluation=world["eval"], max_events=50)
    assert dst == tmp_path / "run.rrd" and sorted(p.name for p in tmp_path.iterdir()) == ["run.rrd"]
    reader = RrdReader(dst)
    assert [s.application_id for s in reader.recordings()] == ["evvpr"] and len(reader.blueprints()) == 1
    store = read_rrd(dst)
    origin = (world["gps"]["sunset1"].easting_m[0], world["gps"]["sunset1"].northing_m[0])
    for name in ("sunset1", "daytime"):
        places, gps = world["places"][name], world["gps"][name]
        n, t0 = len(places), int(gps.t_us[0])
        assert n == 8
        for entity in ("events/image", "events/points", "frame", "edges/canny-aps", "edges/gt"):
            assert rows(store, f"/traverses/{name}/{entity}") == n, (name, entity)
        assert rows(store, f"/traverses/{name}/info", "static") == 1
        assert times_us(store, f"/traverses/{name}/events/image") == (places.t_us - t0).tolist()
        assert sorted(values(store, f"/traverses/{name}/events/image", "place")) == list(range(n))
        # the event points of each place: min(max_events, the events of its window), ON/OFF colours only
        from evvpr.io.h5 import H5Reader

        dt = SamplingConfig.from_dict(json.loads((world["eval"] / "summary.json").read_text())["settings"]
                                      ["sampling"]).place_dt_us
        assert dt == SamplingConfig().place_dt_us  # frame methods only: the default window
        with H5Reader(places.traverse.path) as r:
            in_window = [np.subtract(*r.find_window(t - dt, t + dt)[::-1]) for t in places.t_us.tolist()]
        points = values(store, f"/traverses/{name}/events/points", "Points2D:positions")
        assert [len(p) for p in points] == [min(50, k) for k in in_window] and min(in_window) > 0
        colours = {c for row in values(store, f"/traverses/{name}/events/points", "Points2D:colors") for c in row}
        assert colours == {rgba(ON_RGB), rgba(OFF_RGB)}
        # the map: every fix in the static trajectory and as a position over time
        (strip,), = values(store, f"/map/{name}/trajectory", "LineStrips2D:strips", "static")
        np.testing.assert_allclose(strip, map_xy(gps.easting_m, gps.northing_m, origin), atol=1e-3)
        assert rows(store, f"/map/{name}/position") == len(gps)
        assert times_us(store, f"/map/{name}/position") == (gps.t_us - t0).tolist()
        pl, = values(store, f"/map/{name}/places", "Points2D:positions", "static")
        assert len(pl) == n
    assert rows(store, "/evaluation/summary", "static") == 1
    stored = json.loads((world["eval"] / "daytime" / "recall.json").read_text())
    q, db = world["places"]["daytime"], world["places"]["sunset1"]
    assert stored["query_t_us"] == q.t_us.tolist() and stored["database_t_us"] == db.t_us.tolist()
    for method in METHODS:
        m = stored["methods"][method]
        best, correct = np.array(m["best_match"]), np.array(m["correct"])
        from evvpr.metrics.retrieval import best_match_correct, ground_truth

        gt = ground_truth(q.xy, db.xy, radius_m=25.0)
        assert correct.tolist() == best_match_correct(best, gt)[0].tolist()
        has = np.array([len(g) > 0 for g in gt])
        assert correct[has].mean() == pytest.approx(m["recall"]["1"])
        base = f"/map/matches/daytime/{method}"
        for part in ("query", "retrieved", "link"):
            assert rows(store, f"{base}/{part}") == len(q)
        retrieved = [row[0] for row in values(store, f"{base}/retrieved", "Points2D:positions")]
        np.testing.assert_allclose(retrieved, map_xy(db.easting_m, db.northing_m, origin)[best], atol=1e-3)
        links = values(store, f"{base}/link", "LineStrips2D:colors")
        expected = [rgba(CORRECT_RGB if c else WRONG_RGB if h else NO_POSITIVE_RGB) for c, h in zip(correct, has)]
        assert [row[0] for row in links] == expected
        sim = [row[0] for row in values(store, f"/similarity/daytime/{method}", "Scalars:scalars")]
        np.testing.assert_allclose(sim, m["best_similarity"])
        assert times_us(store, f"/similarity/daytime/{method}") == (q.t_us - int(world["gps"]["daytime"].t_us[0])
                                                                    ).tolist()


def test_record_recordings_without_evaluation_bounded(world, tmp_path):
    from evvpr.represent import RepresentConfig

    dst = record(tmp_path / "w.rrd", [world["folder"]], sampling=SamplingConfig(at="frames"), max_places=3,
                 max_events=5, representation=RepresentConfig(kind="signed", dt_us=50_000, bins=1))
    store = read_rrd(dst)
    for name in ("sunset1", "daytime"):
        for entity in ("events/image", "events/points", "frame", "edges/gt"):
            assert rows(store, f"/traverses/{name}/{entity}") == 3, (name, entity)
        assert sorted(values(store, f"/traverses/{name}/events/image", "place")) == [0, 4, 7]
        assert all(len(p) == 5 for p in values(store, f"/traverses/{name}/events/points", "Points2D:positions"))
        assert rows(store, f"/map/{name}/position") == len(world["gps"][name])  # positions stay complete
    assert not any(k.startswith(("/map/matches", "/similarity", "/evaluation")) for k in store)
    assert "/traverses/sunset1/edges/canny-aps" not in store


def test_refusals_and_missing_inputs_leave_no_file(world, tmp_path):
    existing = tmp_path / "old.rrd"
    existing.write_bytes(b"keep")
    with pytest.raises(DestinationExistsError, match="old.rrd.*overwrite"):
        record(existing, evaluation=world["eval"])
    assert existing.read_bytes() == b"keep"
    with pytest.raises(TraverseError, match="missing.h5: recording not found"):
        record(tmp_path / "a.rrd", [tmp_path / "missing.h5"])
    with pytest.raises(TraverseError, match="nothing.*no summary.json"):
        record(tmp_path / "a.rrd", evaluation=tmp_path / "nothing")
    with pytest.raises(TraverseError, match="nope.h5: edge file .*'mine' of 'sunset1'.* not found"):
        record(tmp_path / "a.rrd", evaluation=world["eval"], edges={"mine": {"sunset1": tmp_path / "nope.h5"}})
    with pytest.raises(TraverseError, match="'elsewhere', which is not recorded"):
        record(tmp_path / "a.rrd", evaluation=world["eval"], edges={"mine": {"elsewhere": existing}})
    with pytest.raises(EventFormatError, match="sunset1.h5: expected /edges/t_us"):  # a recording is no edge file
        record(tmp_path / "a.rrd", evaluation=world["eval"],
               edges={"mine": {"sunset1": world["traverses"]["sunset1"].path}})
    # an evaluation whose place times no longer match the recordings
    changed = tmp_path / "eval"
    shutil.copytree(world["eval"], changed)
    data = json.loads((changed / "daytime" / "recall.json").read_text())
    data["query_t_us"][0] += 1
    (changed / "daytime" / "recall.json").write_text(json.dumps(data))
    with pytest.raises(TraverseError, match="recall.json: query_t_us .* changed since"):
        record(tmp_path / "a.rrd", evaluation=changed)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eval", "old.rrd"]


def test_interrupted_run_leaves_no_partial_file(world, tmp_path):
    def stop(stage, done, total):
        if done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        record(tmp_path / "x.rrd", evaluation=world["eval"], progress=stop)
    assert list(tmp_path.iterdir()) == []
    existing = tmp_path / "x.rrd"
    existing.write_bytes(b"old")
    with pytest.raises(KeyboardInterrupt):
        record(existing, evaluation=world["eval"], progress=stop, overwrite=True)
    assert existing.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["x.rrd"]
    record(existing, evaluation=world["eval"], overwrite=True, max_places=1, max_events=0)
    assert rows(read_rrd(existing), "/traverses/daytime/events/image") == 1


def test_cli_evaluate_writes_tables_and_the_rerun_file(world, tmp_path, capsys):
    from rerun.chunk import RrdReader

    from evvpr.cli import main

    folder, out, rrd = world["folder"], tmp_path / "eval", tmp_path / "run.rrd"
    args = ["evaluate", "--database", str(folder / "sunset1.h5"), "--queries", str(folder / "daytime.h5"),
            "--out", str(out), "--methods", "raw,canny-aps", "--descriptor", "netvlad-small",
            "--sample-at", "frames", "--radius", "25", "--rerun", str(rrd)]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "Recall@1 (%) within 25 m" in printed and f"wrote {rrd}" in printed
    assert (out / "daytime" / "recall.json").is_file()
    entities = {chunk.entity_path for chunk in RrdReader(rrd).stream()}
    assert {"/map/matches/daytime/raw/link", "/traverses/daytime/edges/canny-aps"} <= entities
    before = rrd.read_bytes()
    args[args.index("--out") + 1] = str(tmp_path / "eval2")
    assert main(args) == 1  # refused before any work
    assert "exists" in capsys.readouterr().err and rrd.read_bytes() == before
    assert not (tmp_path / "eval2").exists()
