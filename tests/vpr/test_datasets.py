"""Traverses and place samples: hand-built recordings with known GPS, the Brisbane-Event-VPR
and DDD17 adapters on small files written here in those datasets' layouts."""

from __future__ import annotations

import datetime as dt
import json

import numpy as np
import pytest
import utm

from evvpr.errors import SensorSizeError
from evvpr.events import Events, SensorSize
from evvpr.inputs import SHIPPED_INPUT
from evvpr.io.h5 import H5Reader, H5Writer
from evvpr.io.source import Chunk, Frames, Gps
from evvpr.vpr.datasets import (
    BRISBANE_CONFIG,
    DDD17_SETS,
    SamplingConfig,
    Traverse,
    TraverseError,
    brisbane_traverses,
    check_compatible,
    ddd17_traverses,
    distance_times,
    interpolate_gps,
    load_brisbane_config,
    place_samples,
    synthetic_traverses,
)

SIZE = SensorSize(30, 40)
E0, N0 = 502_000.0, 6_960_000.0  # UTM 56J, Brisbane
SPEED = 10.0  # m/s, due east


def gps_line(t_us: np.ndarray) -> Gps:
    e = E0 + SPEED * (t_us - t_us[0]) / 1e6
    n = np.full(len(t_us), N0)
    lat, lon = utm.to_latlon(e, n, 56, "J")
    return Gps(t_us.astype(np.int64), np.asarray(lat, float), np.asarray(lon, float), e, n, "56J")


def recording(path, *, gps=True, size=SIZE, quiet=(14_000_000, 15_000_000), zone_shift=False):
    """20 s drive at 10 m/s; fixes every 0.1 s with a gap from 8 s to 11 s; events
    everywhere except ``quiet``; a frame every 0.5 s."""
    rng = np.random.default_rng(0)
    fix_t = np.arange(0, 20_000_001, 100_000, dtype=np.int64)
    fix_t = fix_t[(fix_t <= 8_000_000) | (fix_t >= 11_000_000)]
    t = np.sort(rng.integers(0, 20_000_001, 20_000))
    t = t[(t < quiet[0]) | (t >= quiet[1])]
    events = Events.from_arrays(t, rng.integers(0, size.width, len(t)), rng.integers(0, size.height, len(t)),
                                rng.integers(0, 2, len(t)), size)
    frame_t = np.arange(0, 20_000_001, 500_000, dtype=np.int64)
    frames = Frames(frame_t, rng.integers(0, 256, (len(frame_t), *size.shape), dtype=np.uint8))
    with H5Writer(path, size, attrs={"condition": "daytime"}) as w:
        track = gps_line(fix_t)
        if zone_shift:
            track = Gps(track.t_us, track.lat_deg, track.lon_deg, track.easting_m, track.northing_m, "55J")
        w.append(Chunk(events=events, frames=frames, gps=track if gps else None))
    return path


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    return recording(tmp_path_factory.mktemp("rec") / "drive.h5")


def test_places_at_gps_fixes_are_the_fixes(rec):
    p = place_samples(rec, SamplingConfig(at="gps"))
    with H5Reader(rec) as r:
        gps = r.gps()
    kept = (gps.t_us >= p.t_us[0]) & (gps.t_us <= p.t_us[-1])
    np.testing.assert_array_equal(p.t_us, gps.t_us[kept])
    np.testing.assert_allclose(p.easting_m, gps.easting_m[kept])
    np.testing.assert_allclose(p.lat_deg, gps.lat_deg[kept])
    assert p.traverse.name == "drive" and p.traverse.condition == "daytime" and p.utm_zone == "56J"
    assert p.size == SIZE and p.skipped.get("outside_events", 0) == len(gps) - len(p)


def test_places_every_n_metres_skip_the_gps_gap(rec):
    p = place_samples(rec, SamplingConfig(at="distance", every_m=5.0, max_gap_s=1.0))
    # 200 m at 10 m/s: a mark every 0.5 s; the 5 marks strictly inside the 8 s - 11 s gap are dropped
    assert p.skipped["gps_gap"] == 5
    inside = (p.t_us > 8_000_000) & (p.t_us < 11_000_000)
    assert not inside.any()
    np.testing.assert_allclose(np.diff(p.easting_m)[np.diff(p.t_us) == 500_000], 5.0, atol=1e-6)
    np.testing.assert_allclose(p.easting_m, E0 + SPEED * p.t_us / 1e6, atol=1e-6)
    wide = place_samples(rec, SamplingConfig(at="distance", every_m=5.0, max_gap_s=5.0))
    assert "gps_gap" not in wide.skipped and len(wide) == len(p) + 5


def test_places_at_frames_drop_empty_windows(rec):
    p = place_samples(rec, SamplingConfig(at="frames", max_gap_s=1.0, min_events=1, place_dt_us=100_000))
    # frames at 8.5 .. 10.5 s fall in the GPS gap; the one at 14.5 s has no event within 0.1 s
    assert p.skipped == {"gps_gap": 5, "empty_window": 1}
    assert 14_500_000 not in p.t_us and 14_000_000 in p.t_us
    assert len(p) == 41 - 6
    wide = place_samples(rec, SamplingConfig(at="frames", max_gap_s=1.0, min_events=1, place_dt_us=600_000))
    assert wide.skipped == {"gps_gap": 5} and 14_500_000 in wide.t_us  # its window reaches the events


def test_sampling_window_defaults_to_the_shipped_input_and_is_stored_as_dt_us():
    config = SamplingConfig(at="frames")
    assert config.place_dt_us == SHIPPED_INPUT.dt_us == 30_000
    doc = config.to_dict()
    assert list(doc) == ["at", "every_m", "max_gap_s", "dt_us", "min_events"] and doc["dt_us"] == 30_000
    assert SamplingConfig.from_dict(doc) == config
    assert SamplingConfig.from_dict({**doc, "dt_us": 100_000}).place_dt_us == 100_000  # an earlier summary.json
    with pytest.raises(TypeError, match="window"):
        SamplingConfig.from_dict({**doc, "window": 1})
    with pytest.raises(ValueError, match="place_dt_us must be positive"):
        SamplingConfig(place_dt_us=0)


def test_synthetic_traverses_read_the_world_manifest(tmp_path):
    entries = [{"name": "day", "condition": "daytime", "file": "day.h5", "edges_file": "day_edges.h5"},
               {"name": "dusk", "file": "d.h5", "edges_file": "d_edges.h5"}]
    (tmp_path / "manifest.json").write_text(json.dumps({"traverses": entries}))
    traverses = synthetic_traverses(tmp_path)
    assert traverses == {
        "day": Traverse("day", tmp_path / "day.h5", "daytime", "synthetic", tmp_path / "day_edges.h5"),
        "dusk": Traverse("dusk", tmp_path / "d.h5", "dusk", "synthetic", tmp_path / "d_edges.h5"),  # no condition
    }
    with pytest.raises(TraverseError, match="no manifest.json"):
        synthetic_traverses(tmp_path / "elsewhere")


def test_interpolation_and_distance_times_analytic():
    t = np.array([0, 1_000_000, 2_000_000, 6_000_000], np.int64)
    gps = gps_line(t)
    pos, valid = interpolate_gps(gps, np.array([-1, 0, 500_000, 1_500_000, 4_000_000, 6_000_000, 7_000_000]),
                                 max_gap_us=1_500_000)
    assert valid.tolist() == [False, True, True, True, False, True, False]
    np.testing.assert_allclose(pos["easting_m"][valid], E0 + np.array([0, 5, 15, 60]))
    times = distance_times(gps, 15.0)
    np.testing.assert_array_equal(times, [0, 1_500_000, 3_000_000, 4_500_000, 6_000_000])
    still = Gps(np.array([0, 1, 2], np.int64) * 1_000_000, np.zeros(3), np.zeros(3), np.array([0.0, 0.0, 3.0]),
                np.zeros(3), "56J")
    # standing still until 1 s, then 3 m in 1 s: marks at 0, 1, 2, 3 m from where motion starts
    np.testing.assert_array_equal(distance_times(still, 1.0), [1_000_000, 1_333_333, 1_666_667, 2_000_000])
    with pytest.raises(ValueError, match="positive"):
        distance_times(gps, 0)


def test_bad_traverses(tmp_path, rec):
    no_gps = recording(tmp_path / "nogps.h5", gps=False)
    with pytest.raises(TraverseError, match="no GPS"):
        place_samples(no_gps)
    with pytest.raises(TraverseError, match="no place sample left"):
        place_samples(rec, SamplingConfig(at="frames", min_events=10**9))
    with pytest.raises(TraverseError, match="not found"):
        place_samples(tmp_path / "missing.h5")
    db = place_samples(rec)
    other = place_samples(recording(tmp_path / "big.h5", size=SensorSize(60, 80)))
    with pytest.raises(SensorSizeError, match="sensor 60x80|60x80"):
        check_compatible(db, other)
    shifted = place_samples(recording(tmp_path / "zone.h5", zone_shift=True))
    with pytest.raises(TraverseError, match="UTM zone 55J"):
        check_compatible(db, shifted)
    with pytest.raises(ValueError, match="at must be"):
        SamplingConfig(at="time")


def test_shipped_brisbane_config():
    cfg = load_brisbane_config(BRISBANE_CONFIG)
    assert cfg.version == 1 and cfg.database == "sunset1"
    assert cfg.queries == ("sunset2", "daytime", "morning", "sunrise") and cfg.excluded == ("night",)
    assert set(cfg.traverses) == {"sunset1", "sunset2", "daytime", "morning", "sunrise", "night"}
    assert cfg.traverses["sunset1"].bag == "dvs_vpr_2020-04-21-17-03-03.bag"
    assert cfg.traverses["night"].nmea == "20200427_181204-night_concat.nmea"
    assert not any(t.verified for t in cfg.traverses.values())  # not checked against the data


def brisbane_copy(root, store, t0_s: int):
    """A 3 s sunset1 bag (events, frames) and its NMEA log (1 Hz GGA + RMC), in the dataset's names."""
    from evvpr.io.rosbag import EVENT_ARRAY_TYPE
    from tests.io.test_gps import gga, rmc, write_log
    from tests.io.test_rosbag import IMAGE_TYPE, event_array, image_msg, write_bag

    rng = np.random.default_rng(1)
    entries = []
    for i in range(30):  # one EventArray every 0.1 s
        t_ns = (t0_s * 10**9) + i * 100_000_000 + np.sort(rng.integers(0, 100_000_000, 50))
        x, y = rng.integers(0, 346, 50), rng.integers(0, 260, 50)
        msg = event_array(store, t_ns // 10**9, t_ns % 10**9, x, y, rng.integers(0, 2, 50).astype(bool), seq=i)
        entries.append(("/dvs/events", EVENT_ARRAY_TYPE, int(t_ns[-1]), msg))
        if i % 5 == 0:
            pixels = rng.integers(0, 256, (260, 346), dtype=np.uint8)
            entries.append(("/dvs/image_raw", IMAGE_TYPE, int(t_ns[-1]) + 1,
                            image_msg(store, int(t_ns[-1]), pixels, "mono8")))
    (root / "sunset1").mkdir()
    write_bag(root / "dvs_vpr_2020-04-21-17-03-03.bag", store, entries)
    start = dt.datetime(2020, 4, 21, 7, 0, 39, tzinfo=dt.timezone.utc)  # the log's own UTC clock
    lines = []
    for i in range(4):
        when = start + dt.timedelta(seconds=i)
        e, n = E0 + 10.0 * i, N0
        lat, lon = utm.to_latlon(e, n, 56, "J")
        lines += [gga(when.time(), lat, lon), rmc(when, lat, lon)]
    write_log(root / "sunset1" / "20200421_170039-sunset1_concat.nmea", lines)


def test_brisbane_adapter_converts_bag_and_nmea_with_the_configured_clock(tmp_path):
    from evvpr.io.rosbag import dvs_typestore

    root = tmp_path / "brisbane"
    root.mkdir()
    t0 = 1_587_452_582
    brisbane_copy(root, dvs_typestore(), t0)
    cfg_text = BRISBANE_CONFIG.read_text().replace("1587452582.35", f"{t0}.0")
    cfg_path = tmp_path / "brisbane.toml"
    cfg_path.write_text(cfg_text)
    got = brisbane_traverses(root, tmp_path / "cache", names=["sunset1"], config=cfg_path)
    tr = got["sunset1"]
    assert tr.path == tmp_path / "cache" / "sunset1.h5" and tr.dataset == "brisbane-event-vpr"
    with H5Reader(tr.path) as r:
        gps, info, frames = r.gps(), r.info(), r.frames()
    # clock "video": the first fix sits at video_beginning, later ones keep their 1 s spacing
    np.testing.assert_array_equal(gps.t_us, t0 * 1_000_000 + np.arange(4) * 1_000_000)
    np.testing.assert_allclose(gps.easting_m, E0 + 10.0 * np.arange(4), atol=0.01)
    assert info.size == SensorSize(260, 346) and len(frames) == 6
    p = place_samples(tr, SamplingConfig(at="frames"))
    assert len(p) == 6
    np.testing.assert_allclose(p.easting_m, E0 + 10.0 * (p.t_us - t0 * 1_000_000) / 1e6, atol=0.01)
    mtime = tr.path.stat().st_mtime_ns
    brisbane_traverses(root, tmp_path / "cache", names=["sunset1"], config=cfg_path)  # reused, not redone
    assert tr.path.stat().st_mtime_ns == mtime
    with pytest.raises(TraverseError, match="left out by default"):
        brisbane_traverses(root, tmp_path / "cache", names=["night"], config=cfg_path)
    with pytest.raises(TraverseError, match="ROS bag dvs_vpr_2020-04-22-17-24-21.bag not found"):
        brisbane_traverses(root, tmp_path / "cache", names=["sunset2"], config=cfg_path)
    with pytest.raises(TraverseError, match="available: sunset1"):
        brisbane_traverses(root, tmp_path / "cache", names=["dusk"], config=cfg_path)


def test_ddd17_adapter(tmp_path):
    from tests.io.test_ddd import ddd_file, drive, vehicle

    root = tmp_path / "ddd17"
    (root / "run").mkdir(parents=True)
    for k, rec in enumerate(DDD17_SETS["set1"]):
        packets, stream, _, _ = drive(np.random.default_rng(k), n=4000)
        ddd_file(root / "run" / f"{rec}.hdf5", packets, vehicle(int(stream[3][0])))
    pairs = ddd17_traverses(root, tmp_path / "cache", sets=["set1"])
    db, q = pairs["set1"]
    assert (db.name, q.name) == DDD17_SETS["set1"] == ("rec1487350455", "rec1487417411")
    p = place_samples(db, SamplingConfig(at="gps"))
    assert len(p) > 0 and p.size == SensorSize(260, 346) and p.utm_zone == "32T"  # Zurich
    with pytest.raises(TraverseError, match="rec1487779465.hdf5 not found"):
        ddd17_traverses(root, tmp_path / "cache", sets=["set2"])
    with pytest.raises(TraverseError, match="available: set1, set2"):
        ddd17_traverses(root, tmp_path / "cache", sets=["set3"])


def test_traverse_from_path(rec, tmp_path):
    t = Traverse.from_path(rec, name="db")
    assert t.name == "db" and t.edges_path is None
    (tmp_path / "x.h5").write_bytes(b"not hdf5")
    with pytest.raises(TraverseError, match="not a readable HDF5"):
        Traverse.from_path(tmp_path / "x.h5")
