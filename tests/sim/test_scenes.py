"""The synthetic driving world: determinism, GPS, conditions, events, edges, files, bad input."""

from __future__ import annotations

import itertools
import json
from dataclasses import replace

import cv2
import h5py
import numpy as np
import pytest
import utm

from evvpr.errors import DestinationExistsError, RegistryError
from evvpr.events import SensorSize
from evvpr.io.h5 import H5Reader
from sim.scenes import (
    BRISBANE_TRAVERSES,
    ApsConfig,
    Condition,
    Manifest,
    Pose,
    Renderer,
    WorldSpec,
    aps_frame,
    auto_exposure,
    exposure_average,
    get_condition,
    ground_truth_edges,
    make_route,
    make_world,
    optics,
    size_spec,
    synth,
    tone_map,
)

# A world small enough for tests: three places, two conditions, 10 ms windows.
MINI = WorldSpec(route_m=220.0, place_spacing_m=50.0, window_us=10_000, warmup_us=4_000, render_hz=500.0,
                 gps_hz=10.0, conditions=("daytime", "night"))


@pytest.fixture(scope="module")
def world():
    return make_world(0, "tiny")


@pytest.fixture(scope="module")
def mini(tmp_path_factory):
    out = tmp_path_factory.mktemp("mini")
    return synth(out, size=MINI, seed=3)


def _pose(world, s_m: float, d_m: float = 2.0) -> Pose:
    xy = world.route.offset(s_m, d_m)
    _, heading = world.route.at(s_m)
    return Pose(float(xy[0]), float(xy[1]), float(heading), s_m)


def _corr(a: np.ndarray, b: np.ndarray, sigma: float = 2.0) -> float:
    fa = cv2.GaussianBlur(a.astype(np.float32), (0, 0), sigma).ravel()
    fb = cv2.GaussianBlur(b.astype(np.float32), (0, 0), sigma).ravel()
    fa, fb = fa - fa.mean(), fb - fb.mean()
    return float((fa * fb).sum() / np.sqrt((fa * fa).sum() * (fb * fb).sum()))


def _h5_contents(path) -> dict:
    out = {}
    with h5py.File(path, "r") as f:
        out["/"] = dict(f.attrs)

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                out[name] = obj[()]
            out[name + "@"] = dict(obj.attrs)

        f.visititems(visit)
    return out


def _assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        va, vb = a[key], b[key]
        if isinstance(va, dict):
            assert va.keys() == vb.keys(), key
            for k in va:
                assert np.array_equal(np.asarray(va[k]), np.asarray(vb[k])), (key, k)
        else:
            assert va.dtype == vb.dtype and np.array_equal(va, vb), key


# ------------------------------------------------------------- determinism
def test_route_is_seeded_smooth_and_in_brisbane():
    a = make_route(600.0, rng=np.random.default_rng(5))
    b = make_route(600.0, rng=np.random.default_rng(5))
    c = make_route(600.0, rng=np.random.default_rng(6))
    assert np.array_equal(a.xy, b.xy) and not np.array_equal(a.xy, c.xy)
    steps = np.hypot(*np.diff(a.xy, axis=0).T)
    np.testing.assert_allclose(steps, 0.5, atol=1e-3)  # arc-length sampling
    assert len(a.corners) >= 1 and np.ptp(a.heading) > 0.4  # it turns
    assert a.utm_zone == "56J"
    lat, lon = a.to_latlon(a.xy)
    assert -27.6 < lat.min() < lat.max() < -27.3 and 152.9 < lon.min() < lon.max() < 153.2


def test_render_is_deterministic_and_seeded():
    world = make_world(0, MINI)
    pose = _pose(world, 80.0)
    one = Renderer(world.layout, "daytime").render(pose)
    again = Renderer(make_world(0, MINI).layout, "daytime").render(pose)
    other = make_world(1, MINI)
    assert one.dtype == np.float32 and one.shape == (260, 346)
    assert np.array_equal(one, again)
    assert np.isfinite(one).all() and one.min() >= 0
    assert not np.array_equal(one, Renderer(other.layout, "daytime").render(_pose(other, 80.0)))


def test_synth_is_deterministic_and_overwrites_only_when_asked(mini, tmp_path):
    first = {p.name: _h5_contents(p) for p in sorted(mini.folder.glob("*.h5"))}
    assert sorted(first) == ["daytime.h5", "daytime_edges.h5", "night.h5", "night_edges.h5"]
    again = synth(tmp_path, size=MINI, seed=3)
    for name, contents in first.items():
        _assert_same(contents, _h5_contents(tmp_path / name))
    strip = ("runtime_s", "machine")
    assert {k: v for k, v in again.data.items() if k not in strip} == {
        k: v for k, v in mini.data.items() if k not in strip}
    # Existing outputs are not clobbered, and nothing is written.
    before = (tmp_path / "night.h5").read_bytes()
    with pytest.raises(DestinationExistsError, match="overwrite"):
        synth(tmp_path, size=MINI, seed=4)
    assert (tmp_path / "night.h5").read_bytes() == before
    # With overwrite, another seed replaces them.
    synth(tmp_path, size=MINI, seed=4, conditions=["night"], overwrite=True)
    assert (tmp_path / "night.h5").read_bytes() != before
    assert not list(tmp_path.glob(".*part"))  # no temporary files left


# ------------------------------------------------------------------- files
def test_files_hold_what_the_manifest_says(mini):
    manifest = Manifest.load(mini.folder)
    assert manifest.data == json.loads((mini.folder / "manifest.json").read_text())
    assert manifest.names == ["daytime", "night"]
    for tr in manifest.traverses:
        with H5Reader(manifest.file(tr["name"])) as r:
            info = r.info()
            assert info.size == SensorSize(260, 346)
            assert info.n_events == tr["n_events"] > 0
            frames = r.frames()
            assert np.array_equal(frames.t_us, tr["sample_t_us"])
            assert frames.data.shape == (len(tr["sample_t_us"]), 260, 346)
            assert len(r.gps()) == tr["n_gps"]
            before = manifest.data["settings"]["window_us"]
            after = manifest.data["settings"]["window_after_us"]
            assert after == before  # by default centred on the frames
            # Events lie only in the windows [t_k - before, t_k + after], on both sides of t_k.
            t = r.read().t_us
            samples = np.asarray(tr["sample_t_us"])
            k = np.clip(np.searchsorted(samples, t - after, side="left"), 0, len(samples) - 1)
            assert np.all((t >= samples[k] - before) & (t <= samples[k] + after))
            assert np.any(t < samples[k]) and np.any(t > samples[k])
        with h5py.File(manifest.edges_file(tr["name"]), "r") as f:
            assert f["edges/t_us"].dtype == np.int64
            assert np.array_equal(f["edges/t_us"][()], tr["sample_t_us"])
            assert f["edges/data"].dtype == np.uint8 and f["edges/data"].shape == (len(tr["sample_t_us"]), 260, 346)
            assert set(np.unique(f["edges/data"][()])) <= {0, 1}


# --------------------------------------------------------------------- GPS
def test_gps_round_trips_through_utm_and_traverses_overlap(mini):
    fixes = {}
    route = make_world(3, MINI).route
    for name in mini.names:
        with H5Reader(mini.file(name)) as r:
            gps = r.gps()
        assert gps.utm_zone == "56J"
        e, n, number, letter = utm.from_latlon(gps.lat_deg, gps.lon_deg)
        assert (number, letter) == (56, "J")
        np.testing.assert_allclose(e, gps.easting_m, atol=0.01)
        np.testing.assert_allclose(n, gps.northing_m, atol=0.01)
        rate = 1e6 / np.median(np.diff(gps.t_us))
        assert rate == pytest.approx(MINI.gps_hz)
        fixes[name] = np.stack([gps.easting_m, gps.northing_m], 1)
        # Each fix lies near the route (lane offset + GPS noise).
        d = np.min(np.hypot(*(fixes[name][:, None, :] - route.xy[None, ::4, :]).transpose(2, 0, 1)), axis=1)
        assert np.median(d) < 6.0 and d.max() < 15.0
    a, b = fixes["daytime"], fixes["night"]
    nearest = np.min(np.hypot(*(a[:, None, :] - b[None, :, :]).transpose(2, 0, 1)), axis=1)
    assert np.median(nearest) < 10.0


# -------------------------------------------------------------- conditions
def test_conditions_differ_in_aps_frames(world):
    pose = _pose(world, 120.0)
    radiance, frames = {}, {}
    for name in ("daytime", "sunset1", "night"):
        r = optics(Renderer(world.layout, name).render(pose))
        radiance[name] = r
        frames[name] = aps_frame(r, exposure_us=auto_exposure(r, ev=get_condition(name).aps_ev),
                                 rng=np.random.default_rng(0))
    # Global level over decades; APS clipping in the bright conditions, darkness at night.
    assert radiance["daytime"].mean() > 300 * radiance["night"].mean()
    assert radiance["night"].max() / radiance["night"].min() > 1e4  # lamps and dark sky in one frame
    sat = {k: float(np.mean(v == 255)) for k, v in frames.items()}
    assert sat["daytime"] > 0.03 and sat["sunset1"] > 0.03 and sat["night"] < 0.01
    assert frames["night"].mean() < 0.25 * frames["daytime"].mean()
    assert np.mean(frames["night"] <= 20) > 0.5


def test_event_images_agree_across_conditions_more_than_aps_frames(world):
    """Same place, same motion, six conditions: event-count images stay alike, APS frames do not."""
    from sim.pixel import preset
    from sim.simulator import EventSimulator

    places = (60.0, 120.0)
    aps = {s0: {} for s0 in places}
    ev = {s0: {} for s0 in places}
    for name in BRISBANE_TRAVERSES:
        renderer = Renderer(world.layout, name, seed=1)
        sim = EventSimulator(SensorSize(260, 346), preset("davis346"), rng=np.random.default_rng(0))
        for s0 in places:
            sim.reset()
            counts = np.zeros((260, 346))
            for k in range(16):  # 30 ms at 10 m/s, frames every 2 ms
                image = optics(renderer.render(_pose(world, s0 + 0.02 * k), 1.0))
                e = sim.step(2000 * k, image * np.float32(25.0))
                np.add.at(counts, (e.y, e.x), 1)
            aps[s0][name] = aps_frame(image, exposure_us=auto_exposure(image, ev=get_condition(name).aps_ev),
                                      rng=np.random.default_rng(1))
            ev[s0][name] = counts
            assert counts.sum() > 2000
    aps_corr, ev_corr, night_gap = [], [], []
    for s0 in places:
        for a, b in itertools.combinations(BRISBANE_TRAVERSES, 2):
            aps_corr.append(_corr(aps[s0][a], aps[s0][b]))
            ev_corr.append(_corr(ev[s0][a], ev[s0][b]))
            if "night" in (a, b):
                night_gap.append(ev_corr[-1] - aps_corr[-1])
    # Measured: events 0.67-0.80, APS 0.46-0.67 (mean over the 15 pairs); night pairs
    # differ most (APS near 0 or negative, events about 0.5).
    assert np.mean(ev_corr) > np.mean(aps_corr) + 0.08
    assert np.mean(night_gap) > 0.25
    assert np.mean(ev_corr) > 0.5


def test_unknown_names_raise_listing_options(tmp_path):
    with pytest.raises(ValueError, match="tiny, small, full"):
        size_spec("huge")
    with pytest.raises(ValueError, match="tiny, small, full"):
        synth(tmp_path, size="huge")
    with pytest.raises(RegistryError, match="sunset1.*night"):
        get_condition("dusk")
    with pytest.raises(RegistryError, match="available"):
        synth(tmp_path, size=MINI, conditions=["daytime", "dusk"])
    assert not any(tmp_path.iterdir())  # nothing written
    with pytest.raises(ValueError, match="lux"):
        Condition("bad", 0, 10, -1.0, (1, 1, 1), 1.0, (1, 1, 1), 1.0, 1.0)
    with pytest.raises(ValueError, match="once"):
        synth(tmp_path, size=MINI, conditions=["night", "night"])


# ------------------------------------------------------------------ camera
def test_tone_map_is_reinhard_and_scale_invariant():
    rng = np.random.default_rng(0)
    radiance = rng.uniform(1, 1000, (20, 30))
    expected_lw = np.exp(np.mean(np.log(radiance + 1e-6 * radiance.max())))
    scaled = 0.18 * radiance / expected_lw
    np.testing.assert_allclose(tone_map(radiance), scaled / (1 + scaled), rtol=1e-5)
    np.testing.assert_allclose(tone_map(1e-3 * radiance), tone_map(radiance), rtol=1e-4)
    assert tone_map(np.full((4, 4), 1e9)).max() < 1  # never clips


def test_aps_frame_follows_the_exposure_model():
    config = ApsConfig()
    flat = np.full((200, 200), 500.0)
    frame = aps_frame(flat, exposure_us=8000, rng=np.random.default_rng(0), config=config)
    signal = 500.0 * config.qe * 8e-3 / config.full_well_e
    assert frame.mean() == pytest.approx(255 * signal**config.gamma, abs=1.0)
    assert np.all(aps_frame(flat * 100, exposure_us=8000, rng=np.random.default_rng(0)) == 255)
    exposure = auto_exposure(flat, config=config)
    assert exposure * 1e-6 * config.qe * 500.0 == pytest.approx(config.target * config.full_well_e, rel=1e-3)
    assert auto_exposure(flat * 1e-6, config=config) == config.exposure_us[1]


def test_exposure_average_weights_renders_by_their_overlap():
    a, b, c = (np.full((2, 3), v, np.float32) for v in (1.0, 2.0, 4.0))
    renders = [(0, a), (10, b), (20, c)]  # each render stands for the interval since the previous one
    np.testing.assert_allclose(exposure_average(renders, 20, 15), (5 * 2.0 + 10 * 4.0) / 15)
    np.testing.assert_allclose(exposure_average(renders, 20, 100), (10 * 2.0 + 10 * 4.0) / 20)  # what exists
    np.testing.assert_array_equal(exposure_average(renders, 20, 0), c)
    np.testing.assert_array_equal(exposure_average([(5, a)], 5, 10), a)


def test_motion_blur_smears_long_exposures_and_leaves_events_alone(tmp_path):
    spec = replace(MINI, conditions=("night",), window_us=20_000, warmup_us=14_000)
    assert spec.motion_blur  # the default
    sharp = synth(tmp_path / "sharp", size=replace(spec, motion_blur=False), seed=3)
    blurred = synth(tmp_path / "blur", size=replace(spec, motion_blur=True), seed=3)
    with H5Reader(sharp.file("night")) as r0, H5Reader(blurred.file("night")) as r1:
        np.testing.assert_array_equal(r0.read().t_us, r1.read().t_us)  # the event pixels do not see the APS
        f0, f1 = r0.frames().data.astype(np.float32), r1.frames().data.astype(np.float32)
    with h5py.File(sharp.edges_file("night")) as f:
        exposures = f["poses/exposure_us"][()]
    assert exposures.min() >= 20_000  # night: long exposures, over many 2 ms renders

    def sharpness(frames):
        return float(np.mean([np.abs(cv2.Laplacian(cv2.GaussianBlur(x, (0, 0), 1.0), cv2.CV_32F)).mean()
                              for x in frames]))

    assert not np.array_equal(f0, f1) and sharpness(f1) < sharpness(f0)


def test_bad_windows_fail_before_anything_is_written(tmp_path):
    for change, match in (({"window_after_us": -5_000}, "window_after_us must be >= 0 us, found -5000"),
                          ({"window_us": 0}, "window_us must be > 0 us, found 0"),
                          ({"warmup_us": -1}, "warmup_us must be >= 0 us")):
        with pytest.raises(ValueError, match=match):
            synth(tmp_path / "bad", size=replace(MINI, **change), seed=3)
    assert not (tmp_path / "bad").exists()


def test_events_after_the_frame_extend_the_window_only(tmp_path):
    spec = replace(MINI, conditions=("daytime",), window_after_us=0)
    assert replace(spec, window_after_us=None).after_us == spec.window_us  # the default: centred
    before = synth(tmp_path / "before", size=spec, seed=3)
    centred = synth(tmp_path / "centred", size=replace(spec, window_after_us=6_000), seed=3)
    with H5Reader(before.file("daytime")) as r0, H5Reader(centred.file("daytime")) as r1:
        e0, e1 = r0.read(), r1.read()
        f0, f1 = r0.frames(), r1.frames()
        np.testing.assert_array_equal(f0.data, f1.data)  # the frame at t is unchanged
        assert r1.info().attrs["window_after_us"] == 6_000
    t = f0.t_us
    after = np.zeros(len(e1), bool)
    for t_k in t.tolist():
        after |= (e1.t_us >= t_k) & (e1.t_us < t_k + 6_000)
    assert after.any() and not ((e0.t_us >= t[:, None]) & (e0.t_us < t[:, None] + 6_000)).any()
    first = (e1.t_us < t[0]), (e0.t_us < t[0])  # the first place's events before its frame are the same
    np.testing.assert_array_equal(e1.t_us[first[0]], e0.t_us[first[1]])  # (later ones: the noise draws moved on)
    np.testing.assert_array_equal(e1.x[first[0]], e0.x[first[1]])
    with h5py.File(before.edges_file("daytime")) as a, h5py.File(centred.edges_file("daytime")) as b:
        np.testing.assert_array_equal(a["edges/data"][()], b["edges/data"][()])


def test_ground_truth_edges_sit_on_radiance_gradients(world):
    radiance = optics(Renderer(world.layout, "sunset1").render(_pose(world, 100.0)))
    edges = ground_truth_edges(radiance)
    assert edges.dtype == bool and 0.01 < edges.mean() < 0.3
    gy, gx = np.gradient(np.log(radiance))
    magnitude = np.hypot(gx, gy)
    assert magnitude[edges].mean() > 4 * magnitude[~edges].mean()
    # An independent Canny (OpenCV on the 8-bit tone-mapped image) finds the same edges.
    reference = cv2.Canny(np.rint(255 * tone_map(radiance)).astype(np.uint8), 20, 50, L2gradient=True) > 0
    near = cv2.dilate(reference.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert near[edges].mean() > 0.7
