"""Noise of the pixel model: measured rates and distributions match their parameters."""

from __future__ import annotations

import math

import numpy as np
import pytest

from evvpr.events import SensorSize, concatenate
from sim import EventSimulator, preset
from sim.noise import draw_thresholds, leak_rates

SIZE = SensorSize(40, 50)


def run_static(config, radiance: float, seconds: float, *, fps: float = 200.0, seed: int = 0, size=SIZE):
    sim = EventSimulator(size, config, rng=np.random.default_rng(seed))
    frame = np.full(size.shape, radiance, np.float32)
    step = round(1e6 / fps)
    parts = [sim.step(t, frame) for t in range(0, round(seconds * 1e6) + 1, step)]
    return sim, concatenate(parts, size)


def test_thresholds_follow_the_normal_distribution_with_a_floor():
    config = preset("ideal").replace(threshold_on=0.25, threshold_off=0.15, threshold_sigma=0.05, threshold_min=0.1)
    on, off = draw_thresholds((400, 500), config, rng=np.random.default_rng(3))
    n = on.size
    # ON: floor at 0.1 is 3 sigma below the mean: mean and std of the unclipped normal
    assert abs(on.mean() - 0.25) < 4 * 0.05 / math.sqrt(n)
    assert abs(on.std() - 0.05) < 0.002
    # OFF: floor 1 sigma below the mean, so P(clipped) = Phi(-1) = 0.1587
    clipped = np.mean(off == 0.1)
    assert abs(clipped - 0.158655) < 4 * math.sqrt(0.1587 * 0.8413 / n)
    assert off.min() == 0.1


def test_mismatch_gives_per_pixel_event_counts():
    # the same step at every pixel gives floor(d / C_i) events at pixel i
    config = preset("clean")
    size = SensorSize(30, 30)
    sim = EventSimulator(size, config, rng=np.random.default_rng(5))
    sim.step(0, np.full(size.shape, 50.0, np.float32))
    d = 1.37
    events = sim.step(1000, np.full(size.shape, 50.0 * math.exp(d), np.float32))
    counts = np.zeros(size.shape, int)
    np.add.at(counts, (events.y, events.x), 1)
    expected = np.floor(d / sim.threshold_on)
    near = np.abs(d / sim.threshold_on - np.round(d / sim.threshold_on)) < 1e-4
    assert np.array_equal(counts[~near], expected[~near])
    assert len(np.unique(expected)) > 3


def test_leak_rate_matches_its_parameter():
    rate, seconds = 4.0, 2.5
    config = preset("ideal").replace(leak_rate_hz=rate)
    sim, events = run_static(config, 120.0, seconds)
    assert np.all(events.p == 1)  # leak events are ON events
    per_pixel = np.zeros(SIZE.shape, int)
    np.add.at(per_pixel, (events.y, events.x), 1)
    # a still pixel leaks one threshold every 1 / rate seconds from a random phase
    assert per_pixel.min() >= math.floor(rate * seconds) and per_pixel.max() <= math.ceil(rate * seconds)
    assert abs(len(events) / (SIZE.height * SIZE.width * seconds) - rate) < 0.05 * rate


def test_leak_spread_keeps_the_mean_rate():
    config = preset("ideal").replace(leak_rate_hz=2.0, leak_spread_decades=0.3)
    rates, hot = leak_rates((300, 300), config, rng=np.random.default_rng(0))
    s = 0.3 * math.log(10)
    assert abs(rates.mean() - 2.0) < 4 * 2.0 * math.sqrt(math.exp(s * s) - 1) / 300
    assert abs(np.log10(rates).std() - 0.3) < 0.01
    assert not hot.any()


def test_hot_pixels_fire_at_their_rate():
    config = preset("ideal").replace(hot_pixel_fraction=0.01, hot_pixel_rate_hz=80.0)
    sim, events = run_static(config, 90.0, 1.0, fps=1000.0)
    assert sim.hot_pixels.sum() == round(0.01 * SIZE.height * SIZE.width)
    counts = np.zeros(SIZE.shape, int)
    np.add.at(counts, (events.y, events.x), 1)
    assert np.all(counts[~sim.hot_pixels] == 0)
    assert np.all(np.abs(counts[sim.hot_pixels] - 80) <= 1)


@pytest.mark.parametrize("radiance", [0.0, 255.0, 2000.0])
def test_shot_noise_rate_matches_v2e_formula(radiance):
    rate, seconds = 30.0, 1.0
    config = preset("ideal").replace(shot_rate_hz=rate)
    sim, events = run_static(config, radiance, seconds, fps=500.0)
    b = min((radiance + 20) / 275, 1.0)  # v2e: (DN + 20) / (255 + 20), clipped
    expected = rate * (1 + (0.25 - 1) * b) * SIZE.height * SIZE.width * seconds
    assert abs(len(events) - expected) < 4 * math.sqrt(expected)
    n_off, n_on = events.count_by_polarity()
    assert abs(n_on - len(events) / 2) < 4 * math.sqrt(len(events) / 4)
    # a Poisson process: per-pixel counts have variance close to their mean
    counts = np.zeros(SIZE.shape, int)
    np.add.at(counts, (events.y, events.x), 1)
    assert 0.85 < counts.var() / counts.mean() < 1.15


def test_shot_noise_scales_with_the_pixel_threshold():
    # v2e: the rate of a pixel is scaled by nominal / actual threshold
    config = preset("ideal").replace(shot_rate_hz=40.0, threshold_sigma=0.06, threshold_min=0.05)
    size = SensorSize(60, 60)
    sim, events = run_static(config, 0.0, 1.0, fps=200.0, size=size)
    on = events[events.p > 0]
    counts = np.zeros(size.shape, int)
    np.add.at(counts, (on.y, on.x), 1)
    low = sim.threshold_on < 0.17
    high = sim.threshold_on > 0.23
    ratio = counts[low].mean() / counts[high].mean()
    expected = np.mean(0.2 / sim.threshold_on[low]) / np.mean(0.2 / sim.threshold_on[high])
    assert abs(ratio - expected) < 0.15 * expected


def test_noisy_preset_is_reproducible_bit_for_bit():
    rng = np.random.default_rng(9)
    size = SensorSize(24, 32)
    video = rng.uniform(5, 250, (12, *size.shape)).astype(np.float32)

    def run(seed):
        sim = EventSimulator(size, preset("noisy"), rng=np.random.default_rng(seed))
        return concatenate([sim.step(1000 * k, f) for k, f in enumerate(video)], size)

    a, b, c = run(4), run(4), run(5)
    assert len(a) > 100
    for name in ("t_us", "x", "y", "p"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
    assert len(a) != len(c) or not np.array_equal(a.t_us, c.t_us)


def test_alias_table_draws_pixels_by_weight():
    from sim.noise import _alias

    rng = np.random.default_rng(2)
    weights = rng.uniform(0.1, 3.0, 50)
    weights[7] = 40.0  # one outlier, as a very low threshold gives
    prob, alias = _alias(weights)
    # the table's implied probabilities equal the weights exactly (up to rounding)
    implied = prob.copy()
    np.add.at(implied, alias, 1 - prob)
    np.testing.assert_allclose(implied / len(weights), weights / weights.sum(), rtol=1e-9, atol=1e-12)
