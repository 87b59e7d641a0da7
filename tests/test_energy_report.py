"""Energy per inference of the shipped edge networks on a recording: library and CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from evvpr import energy
from evvpr.cli import main
from evvpr.edges.data import EmptyRecordingError
from evvpr.edges.registry import load_reconstructor
from evvpr.errors import RegistryError
from evvpr.events import SensorSize, concatenate
from evvpr.inputs import SHIPPED_INPUT
from evvpr.io import h5
from evvpr.io.source import Recording
from evvpr.pipeline import energy_report
from tests.conftest import make_events

SIZE = SensorSize(48, 64)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """Two bursts of events 1 s apart with nothing between them (0.4 s of 60 k events each)."""
    first = make_events(60_000, SIZE, seed=1, rate_hz=150e3)
    second = make_events(60_000, SIZE, seed=2, rate_hz=150e3, t0_us=int(first.t_us[-1]) + 1_000_000)
    path = tmp_path_factory.mktemp("energy") / "rec.h5"
    h5.write(path, Recording(concatenate([first, second])))
    return path


def test_report_costs_both_networks_on_busy_windows(recording):
    report = energy_report(recording, frames=3, steps_per_bin=1)
    assert report.image_size == (48, 64) and len(report.times_us) == 3
    dt = SHIPPED_INPUT.dt_us  # both networks read t +- 30 ms
    with h5.H5Reader(recording) as reader:  # every chosen window of the networks' input holds events
        assert all(len(reader.window(int(t) - dt, int(t) + dt)) for t in report.times_us)
    rows = report.rows()
    assert [(r["model"], r["device"], r["mode"]) for r in rows] == [
        (m, d, mode) for m, devices in (("evreconnet-c", ("cpu", "gpu")), ("evreconnet-s", ("loihi", "spinnaker2")))
        for d in devices for mode in ("keras-spiking", "measured")]
    # The CNN rows equal the estimator on an independently built input of the first window.
    cnn = load_reconstructor("evreconnet-c")
    assert cnn.input == SHIPPED_INPUT == load_reconstructor("evreconnet-s").input
    with h5.H5Reader(recording) as reader:
        t = int(report.times_us[0])
        x = SHIPPED_INPUT.represent(reader.window(t - dt, t + dt), t)
    ref = energy.estimate(energy.count_torch(cnn.model, torch.from_numpy(x[None])), "gpu", timesteps=1)
    assert report.estimates["evreconnet-c"][2].total_j == pytest.approx(ref.total_j, rel=1e-12)
    # The SNN runs 10 bins x 1 step, fires, and its cost grows with the device's energy per synop.
    snn = {(r["device"], r["mode"]): r for r in rows if r["model"] == "evreconnet-s"}
    assert all(r["timesteps"] == 10 and r["mean_firing_rate_hz"] > 0 for r in snn.values())
    assert snn["spinnaker2", "measured"]["joules_per_inference"] > snn["loihi", "measured"]["joules_per_inference"]
    assert set(report.firing_rates_hz["evreconnet-s"]) and "evreconnet-c" not in report.firing_rates_hz
    assert any("evreconnet-s" in line and "loihi" in line for line in report.lines())


def test_bad_requests_fail_before_work(recording, tmp_path):
    with pytest.raises(RegistryError, match="tpu"):
        energy_report(recording, devices=["tpu"])
    with pytest.raises(ValueError, match="mode"):
        energy_report(recording, modes=["exact"])
    with pytest.raises(ValueError, match="frames"):
        energy_report(recording, models=["evreconnet-c"], frames=0)
    with pytest.raises(ValueError, match="aps"):
        energy_report(recording, models=["canny-aps"])
    path = tmp_path / "empty.h5"
    h5.write(path, Recording(make_events(0, SIZE)))
    with pytest.raises(EmptyRecordingError, match="empty.h5"):
        energy_report(path, models=["evreconnet-c"])


def test_cli_prints_the_table_and_writes_json(recording, tmp_path, capsys):
    out = tmp_path / "energy.json"
    assert main(["energy", str(recording), "--models", "evreconnet-c", "--modes", "measured", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "evreconnet-c" in printed and "gpu" in printed
    doc = json.loads(out.read_text())
    assert [r["device"] for r in doc["rows"]] == ["cpu", "gpu"] and doc["image_size"] == [48, 64]
    assert np.isfinite([r["joules_per_inference"] for r in doc["rows"]]).all()
    before = out.read_text()
    assert main(["energy", str(recording), "--models", "evreconnet-c", "--json", str(out)]) == 1
    assert "exists" in capsys.readouterr().err and out.read_text() == before
    assert main(["energy", str(recording), "--devices", "tpu"]) == 1
    assert "tpu" in capsys.readouterr().err
