"""The experiments' shared pieces: worlds built once and reused, evaluation sets, Recall@1 at a radius, tables."""

from __future__ import annotations

import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from evvpr.vpr.experiment import evaluation_sets, recall_at_1_within, table, world, world_name, world_spec

MINI = {"base": "tiny", "route_m": 220.0, "place_spacing_m": 20.0, "window_us": 4000, "warmup_us": 2000,
        "render_hz": 500.0, "gps_hz": 10.0, "conditions": ["sunset1", "daytime"]}


def config(worlds_dir: str) -> dict:
    return {"worlds_dir": worlds_dir, "dataset": {"kind": "synthetic"},
            "world": {"size": "reduced", "seed": 1, "reduced": MINI},
            "evaluate": {"database": "sunset1", "queries": ["daytime"], "sampling": "frames"}}


def test_world_spec_and_name():
    spec = world_spec("reduced", MINI)
    assert (spec.route_m, spec.window_us, spec.conditions) == (220.0, 4000, ("sunset1", "daytime"))
    assert world_name("reduced", spec, 3) == "r220m_p20m_w4ms_seed3"
    tiny = world_spec("tiny", {"window_us": 50_000, "route_m": 1.0})  # only window and conditions apply
    assert tiny.window_us == 50_000 and tiny.route_m == world_spec("tiny", {}).route_m
    assert world_name("tiny", tiny, 0) == "tiny_w50ms_seed0"


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    base = tmp_path_factory.mktemp("experiment")
    return base, evaluation_sets(config("worlds"), base, time.perf_counter())


def test_evaluation_set_of_a_synthetic_world_is_built_then_reused(sets, capsys):
    base, (found, source) = sets
    (one,) = found
    assert one.name == "synthetic" and one.database.name == "sunset1" and [q.name for q in one.queries] == ["daytime"]
    assert one.sampling.at == "frames"
    folder = base / "worlds" / "r220m_p20m_w4ms_seed1"
    assert Path(source["folder"]) == folder and source["seed"] == 1
    assert source["places_per_traverse"] == len(world_spec("reduced", MINI).places())
    built = (folder / "manifest.json").stat().st_mtime_ns
    capsys.readouterr()
    world(folder, world_spec("reduced", MINI), 1, time.perf_counter())
    assert "reused" in capsys.readouterr().out and (folder / "manifest.json").stat().st_mtime_ns == built


def test_recall_at_1_within_scores_the_reports_matches(sets):
    from evvpr.vpr.datasets import place_samples

    _, (found, _) = sets
    (one,) = found
    n = len(place_samples(one.queries[0], one.sampling).xy)
    right, reversed_ = np.arange(n), np.arange(n)[::-1]
    report = SimpleNamespace(settings={"sampling": one.sampling.to_dict()},  # as evaluate stores it
                             results={"daytime": {"right": SimpleNamespace(best=right),
                                                  "reversed": SimpleNamespace(best=reversed_)}})
    near = recall_at_1_within(report, one.database, one.queries, radius_m=5.0)
    assert near["daytime"]["right"] == 1.0  # the same places of the same route
    assert near["daytime"]["reversed"] <= 1 / n  # only the middle place (if any) is right
    assert recall_at_1_within(report, one.database, one.queries, radius_m=1e4)["daytime"]["reversed"] == 1.0


def test_table_is_markdown_in_percent():
    recall = {"night": {"a": 0.5, "b": 0.25}, "day": {"a": 1.0, "b": 0.0}}
    assert table(recall, ["b", "a"], {"a": "A", "b": "B"}).splitlines() == [
        "| method | night | day |", "|---|---:|---:|", "| B | 25.0 | 0.0 |", "| A | 50.0 | 100.0 |"]
