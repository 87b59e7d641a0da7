"""The chained stages of :mod:`evvpr.pipeline` on small files written here: edge scores against
a world's ground truth, busy windows, energy on each model's own window, the demo's table."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from evvpr import pipeline
from evvpr.edges.canny import CannyAps
from evvpr.edges.data import EmptyRecordingError, read_edges, reconstruct_recording
from evvpr.events import Events, SensorSize, concatenate
from evvpr.inputs import InputSpec
from evvpr.io import h5
from evvpr.io.source import Frames, Recording
from tests.conftest import make_events

SIZE = SensorSize(168, 176)  # MS-SSIM needs sides of 161 pixels
FRAME_T = np.array([100_000, 300_000, 500_000], np.int64)


def blocks(seed: int) -> np.ndarray:
    """uint8 (3, H, W) frames of bright and dark blocks (strong, well-placed edges)."""
    rng = np.random.default_rng(seed)
    cells = rng.integers(0, 2, (3, SIZE.height // 24 + 1, SIZE.width // 24 + 1)) * 200 + 20
    return np.kron(cells, np.ones((24, 24)))[:, : SIZE.height, : SIZE.width].astype(np.uint8)


class Blank:
    """A frame reconstructor that sees no edge at all."""

    name = "blank"
    input = InputSpec("aps")
    settings: dict = {}

    def __call__(self, batch: np.ndarray) -> np.ndarray:
        return np.zeros(np.shape(batch), np.float32)


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    """A synthetic-world folder written by hand: two traverses of events and APS frames, whose
    ground-truth edges are Canny's edges of their own frames."""
    folder = tmp_path_factory.mktemp("world")
    traverses = []
    for k, (name, condition) in enumerate((("day", "daytime"), ("dusk", "sunset1"))):
        frames = blocks(k)
        h5.write(folder / f"{name}.h5", Recording(make_events(20_000, SIZE, seed=k, rate_hz=30e3),
                                                  frames=Frames(FRAME_T, frames)))
        truth = CannyAps()(frames)
        assert 0.01 < truth.mean() < 0.5  # the frames have edges, not only edges
        import h5py

        with h5py.File(folder / f"{name}_edges.h5", "w") as f:
            f["edges/t_us"] = FRAME_T
            f["edges/data"] = truth.astype(np.uint8)
        traverses.append({"name": name, "condition": condition, "file": f"{name}.h5",
                          "edges_file": f"{name}_edges.h5"})
    (folder / "manifest.json").write_text(json.dumps({"traverses": traverses}))
    return folder


# ================================================================ edge scores
def test_edge_scores_know_a_perfect_and_an_empty_reconstructor(world, tmp_path):
    calls = []
    scores = pipeline.edge_scores(world, {"canny": "canny-aps", "blank": Blank()}, tmp_path / "edges",
                                  progress=lambda *a: calls.append(a))
    assert calls == [("edges", 1, 2), ("edges", 2, 2)]
    assert list(scores) == ["day", "dusk"] and scores["dusk"]["condition"] == "sunset1"
    for row in scores.values():
        assert row["canny"] == pytest.approx(1.0, abs=1e-9)  # Canny of the frames is the ground truth
        assert row["blank"] < 0.5
    stored = read_edges(tmp_path / "edges" / "dusk_canny.h5")
    assert np.array_equal(stored["t_us"], FRAME_T) and stored["attrs"]["model"] == "canny-aps"
    files = {m: {n: tmp_path / "edges" / f"{n}_{m}.h5" for n in scores} for m in ("canny", "blank")}
    assert pipeline.score_edge_files(world, files) == scores


def test_score_edge_files_scores_the_traverses_given_and_refuses_times_without_truth(world, tmp_path):
    on = tmp_path / "on.h5"
    reconstruct_recording(world / "day.h5", on, model="canny-aps", times_us=FRAME_T[[2, 0]])
    rows = pipeline.score_edge_files(world, {"canny": {"day": on}})
    assert list(rows) == ["day"] and rows["day"]["canny"] == pytest.approx(1.0, abs=1e-9)
    off = tmp_path / "off.h5"
    reconstruct_recording(world / "day.h5", off, model="canny-aps", times_us=[100_000, 200_000])
    with pytest.raises(ValueError, match="without ground truth"):
        pipeline.score_edge_files(world, {"canny": {"day": off}})


# ================================================================ windows
def burst(t_us: int, n: int, seed: int, *, width_us: int = 4_000) -> Events:
    """``n`` random events within ``[t_us, t_us + width_us)``."""
    rng = np.random.default_rng(seed)
    return Events.from_arrays(np.sort(rng.integers(t_us, t_us + width_us, n)), rng.integers(0, SIZE.width, n),
                              rng.integers(0, SIZE.height, n), rng.integers(0, 2, n), SIZE)


def test_busy_windows_pick_frames_with_events_and_spread_them(tmp_path):
    path = tmp_path / "rec.h5"
    frames = Frames(np.array([100_000, 300_000, 500_000, 900_000], np.int64), np.zeros((4, *SIZE.shape), np.uint8))
    events = concatenate([burst(t, 200, seed=i) for i, t in enumerate((95_000, 300_000, 520_000))])
    h5.write(path, Recording(events, frames=frames))
    with h5.H5Reader(path) as reader:
        assert pipeline.busy_windows(reader, 5, 30_000).tolist() == [100_000, 300_000, 500_000]  # 900 ms: empty
        assert pipeline.busy_windows(reader, 2, 30_000).tolist() == [100_000, 500_000]  # first and last
        assert pipeline.busy_windows(reader, 5, 10_000).tolist() == [100_000, 300_000]  # 520 ms is 20 ms late
    far = tmp_path / "far.h5"
    h5.write(far, Recording(burst(0, 100, seed=0), frames=Frames(frames.t_us[2:3], frames.data[2:3])))
    with h5.H5Reader(far) as reader, pytest.raises(EmptyRecordingError, match="within 30000 us"):
        pipeline.busy_windows(reader, 1, 30_000)


def test_busy_windows_without_frames_are_regular_and_refuse_an_empty_recording(tmp_path):
    path = tmp_path / "rec.h5"
    events = concatenate([burst(0, 100, seed=1), burst(850_000, 100, seed=2), burst(1_250_000, 100, seed=3)])
    h5.write(path, Recording(events))
    t0 = int(events.t_us[0])
    with h5.H5Reader(path) as reader:  # centres t0 + 100 ms, + 300 ms, ... + 1100 ms; two hold events
        assert pipeline.busy_windows(reader, 10, 100_000).tolist() == [t0 + 100_000, t0 + 900_000]
    empty = tmp_path / "empty.h5"
    h5.write(empty, Recording(make_events(0, SIZE)))
    with h5.H5Reader(empty) as reader, pytest.raises(EmptyRecordingError, match="has no events"):
        pipeline.busy_windows(reader, 1, 30_000)


# ================================================================ energy
@pytest.fixture(scope="module")
def cnn():
    from evvpr.edges.registry import load_reconstructor

    return load_reconstructor("evreconnet-c")


@pytest.fixture
def two_bursts(tmp_path) -> Path:
    """Frames at 100 and 300 ms; events 20-24 ms after the first and at the second."""
    path = tmp_path / "rec.h5"
    frames = Frames(np.array([100_000, 300_000], np.int64), np.zeros((2, *SIZE.shape), np.uint8))
    h5.write(path, Recording(concatenate([burst(120_000, 300, seed=3), burst(300_000, 300, seed=4)]), frames=frames))
    return path


def test_energy_is_counted_on_each_models_own_window(two_bursts, cnn, monkeypatch):
    import evvpr.inference_energy

    narrow = cnn.with_input(dt_us=10_000)
    narrow.name = "narrow"
    seen = {}
    real = evvpr.inference_energy.inference_energy

    def spy(network, batch, **options):
        seen[len(seen)] = batch
        return real(network, batch, **options)

    monkeypatch.setattr(evvpr.inference_energy, "inference_energy", spy)
    wide = pipeline.energy_report(two_bursts, models=[cnn], frames=2, modes=["measured"])
    assert wide.times_us.tolist() == [100_000, 300_000]  # both windows of 30 ms hold events
    both = pipeline.energy_report(two_bursts, models=[cnn, narrow], frames=2, modes=["measured"])
    assert both.times_us.tolist() == [300_000]  # the first window of 10 ms is empty
    with h5.H5Reader(two_bursts) as reader:
        for batch, spec in ((seen[1], cnn.input), (seen[2], narrow.input)):
            t = 300_000
            assert np.array_equal(batch[0], spec.represent(reader.window(t - spec.dt_us, t + spec.dt_us), t))
    assert not np.array_equal(seen[1], seen[2])  # the same events in bins of another width
    # A CNN's dense cost does not depend on the window; its rows follow the estimates.
    assert [r["joules_per_inference"] for r in both.rows()] == 2 * [r["joules_per_inference"] for r in wide.rows()]
    assert [(r["model"], r["device"]) for r in both.rows()] == [
        ("evreconnet-c", "cpu"), ("evreconnet-c", "gpu"), ("narrow", "cpu"), ("narrow", "gpu")]
    doc = json.loads(json.dumps(both.to_dict()))
    assert doc["times_us"] == [300_000] and doc["image_size"] == [SIZE.height, SIZE.width]
    assert doc["firing_rates_hz"] == {} and all(r["mean_firing_rate_hz"] is None for r in doc["rows"])


def test_energy_report_refuses_what_it_cannot_count(two_bursts, cnn):
    with pytest.raises(ValueError, match="no model"):
        pipeline.energy_report(two_bursts, models=[])
    with pytest.raises(ValueError, match="reads aps frames"):
        pipeline.energy_report(two_bursts, models=[Blank()])
    with pytest.raises(ValueError, match="frames"):
        pipeline.energy_report(two_bursts, models=[cnn], frames=0)


# ================================================================ the demo's report
def test_demo_report_tables(tmp_path):
    scores = {"day": {"condition": "daytime", "a": 0.5, "b": 0.25}, "dusk": {"condition": "sunset1", "a": 0.7,
                                                                              "b": 0.35}}
    traverses = [{"name": "day", "n_events": 1234, "n_frames": 3, "n_gps": 10}]
    report = pipeline.DemoReport(tmp_path, traverses, scores, None, None, None, 12.4)
    assert report.lines() == [
        f"synthetic world in {tmp_path / 'world'}: 1 traverses",
        "  day          1,234 events    3 APS frames    10 GPS fixes",
        "edge reconstruction, MS-SSIM against the ground-truth edges:",
        "  traverse               a             b",
        "  day                0.500         0.250",
        "  dusk               0.700         0.350",
        "  mean               0.600         0.300",
        f"finished in 12 s; outputs in {tmp_path}",
    ]
