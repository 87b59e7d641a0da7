"""Pixel model against analytic answers: lin-log, ESIM crossings, refractory period, low-pass."""

from __future__ import annotations

import math

import numpy as np
import pytest

from evvpr.events import SensorSize
from sim import EventSimulator, PixelConfig, inverse_lin_log, lin_log, preset
from sim.pixel import PRESETS, lowpass_decay

ONE = SensorSize(1, 1)


def pixel(value: float) -> np.ndarray:
    return np.full((1, 1), value, np.float32)


def near_multiple(d: float, c: float, margin: float = 1e-4) -> bool:
    q = d / c
    return abs(q - round(q)) * c < margin


# ------------------------------------------------------------------ settings
def test_presets_are_v2e_values():
    # v2e's EventEmulator.set_dvs_params('clean' / 'noisy')
    clean, noisy = preset("clean"), preset("noisy")
    assert (clean.threshold_on, clean.threshold_off, clean.threshold_sigma) == (0.2, 0.2, 0.02)
    assert clean.cutoff_hz == clean.leak_rate_hz == clean.shot_rate_hz == 0
    assert (noisy.threshold_sigma, noisy.cutoff_hz, noisy.leak_rate_hz, noisy.shot_rate_hz) == (0.05, 30, 0.1, 5)
    assert noisy.leak_spread_decades == 0.1
    assert preset("ideal").is_ideal and not preset("davis346").is_ideal
    assert set(PRESETS) == {"ideal", "clean", "noisy", "davis346"}


def test_unknown_preset_lists_the_names():
    with pytest.raises(ValueError, match="ideal, clean, noisy, davis346"):
        preset("dvs9000")


@pytest.mark.parametrize(
    "change", [{"threshold_on": 0}, {"threshold_sigma": -0.1}, {"cutoff_hz": float("nan")}, {"lin_log_level": 0.5},
               {"hot_pixel_fraction": 2.0}, {"refractory_us": 1.5}, {"leak_rate_hz": "1"}]
)
def test_config_rejects_bad_values(change):
    with pytest.raises((ValueError, TypeError)):
        PixelConfig(**change)


# ---------------------------------------------------------------- brightness
def test_lin_log_is_linear_below_the_knee_and_log_above():
    config = PixelConfig(lin_log_level=20.0)
    x = np.array([0.0, 1.0, 10.0, 19.999, 20.0, 21.0, 255.0, 1e5])
    L = lin_log(x, config)
    slope = math.log(20) / 20
    np.testing.assert_allclose(L[:4], x[:4] * slope, rtol=1e-15)
    np.testing.assert_allclose(L[4:], np.log(x[4:]), rtol=1e-15)
    assert abs(lin_log(np.array([20 - 1e-9]), config)[0] - math.log(20)) < 1e-9  # continuous at the knee
    np.testing.assert_allclose(inverse_lin_log(L, config), x, rtol=1e-12, atol=1e-12)


def test_pure_log_uses_epsilon():
    config = PixelConfig(lin_log_level=0.0, log_eps=1e-2)
    x = np.array([0.0, 1.0, 100.0])
    np.testing.assert_allclose(lin_log(x, config), np.log(x + 1e-2))
    np.testing.assert_allclose(inverse_lin_log(lin_log(x, config), config), x, atol=1e-12)


# ------------------------------------------------------------------ crossings
@pytest.mark.parametrize("threshold", [0.2, 0.15, 0.31])
@pytest.mark.parametrize("d", [0.05, 0.43, 1.03, 2.77, -0.43, -1.03, -2.77])
def test_log_step_gives_floor_d_over_c_events_at_interpolated_times(d, threshold):
    if near_multiple(abs(d), threshold):
        pytest.skip("float32 brightness is not exact at a multiple of the threshold")
    config = preset("ideal").replace(threshold_on=threshold, threshold_off=threshold)
    sim = EventSimulator(ONE, config, rng=np.random.default_rng(0))
    t0, dt, base = 5_000, 10_000, 1000.0  # stays above the lin-log knee
    assert len(sim.step(t0, pixel(base))) == 0
    events = sim.step(t0 + dt, pixel(base * math.exp(d)))
    n = math.floor(abs(d) / threshold)
    assert len(events) == n
    assert np.all(events.p == (1 if d > 0 else -1))
    expected = [t0 + round(k * threshold / abs(d) * dt) for k in range(1, n + 1)]
    assert events.t_us.tolist() == expected
    assert events.x.tolist() == [0] * n and events.y.tolist() == [0] * n


def test_log_ramp_over_many_frames_keeps_exact_timing():
    # L(t) = L0 + g t sampled at 1 kHz: crossing k is at t = k C / g, across frame boundaries.
    g, C = 7.3, 0.2  # log units per second
    sim = EventSimulator(ONE, preset("ideal"), rng=np.random.default_rng(0))
    times = []
    for t in range(0, 500_001, 1000):
        times += sim.step(t, pixel(40.0 * math.exp(g * t * 1e-6))).t_us.tolist()
    k = np.arange(1, math.floor(g * 0.5 / C) + 1)
    np.testing.assert_allclose(times, k * C / g * 1e6, atol=1.0)  # float32 brightness, 1 us rounding


def test_return_to_a_brightness_gives_back_as_many_events():
    sim = EventSimulator(ONE, preset("ideal"), rng=np.random.default_rng(0))
    sim.step(0, pixel(60.0))
    up = sim.step(10_000, pixel(60.0 * math.exp(1.03)))
    down = sim.step(20_000, pixel(60.0))
    assert len(up) == len(down) == 5
    assert np.all(up.p == 1) and np.all(down.p == -1)
    # OFF crossings at levels 0.8, 0.6, ..., 0.0 above the start, on the way down from 1.03
    expected = [10_000 + round((1.03 - 0.8 + 0.2 * k) / 1.03 * 10_000) for k in range(5)]
    assert down.t_us.tolist() == expected


def test_on_off_symmetry_of_mirrored_steps():
    rng = np.random.default_rng(1)
    size = SensorSize(20, 30)
    d = rng.uniform(-2.5, 2.5, size.shape)
    d[np.abs(d / 0.2 - np.round(d / 0.2)) < 1e-3] = 0.1  # stay away from exact multiples
    base = rng.uniform(300, 2000, size.shape).astype(np.float32)  # above the lin-log knee throughout
    out = []
    for sign in (1, -1):
        sim = EventSimulator(size, preset("ideal"), rng=np.random.default_rng(0))
        sim.step(0, base)
        out.append(sim.step(40_000, (base * np.exp(sign * d)).astype(np.float32)))
    on, off = out
    assert len(on) == len(off) > 1000
    key_on = np.lexsort((on.t_us, on.x, on.y))
    key_off = np.lexsort((off.t_us, off.x, off.y))
    assert np.array_equal(on.x[key_on], off.x[key_off]) and np.array_equal(on.y[key_on], off.y[key_off])
    assert np.array_equal(on.p[key_on], -off.p[key_off])
    assert np.max(np.abs(on.t_us[key_on] - off.t_us[key_off])) <= 1


def test_asymmetric_thresholds():
    config = preset("ideal").replace(threshold_on=0.3, threshold_off=0.1)
    sim = EventSimulator(ONE, config, rng=np.random.default_rng(0))
    sim.step(0, pixel(50.0))
    assert len(sim.step(1000, pixel(50.0 * math.exp(0.95)))) == 3
    assert len(sim.step(2000, pixel(50.0 * math.exp(0.95 - 0.95)))) == 9  # from reference at +0.9


def test_linear_region_below_the_knee():
    # below lin_log_level brightness is I * ln(20) / 20: a change of dI gives floor(dI * slope / C)
    sim = EventSimulator(ONE, preset("ideal"), rng=np.random.default_rng(0))
    slope = math.log(20) / 20
    sim.step(0, pixel(2.0))
    events = sim.step(1000, pixel(9.0))
    assert len(events) == math.floor(7.0 * slope / 0.2)


# ------------------------------------------------------------------ refractory
@pytest.mark.parametrize("refractory_us", [500, 3000])
def test_refractory_period_sets_the_event_period_of_a_ramp(refractory_us):
    # The reference follows the signal while blind, so a ramp of slope g gives one
    # event every T_r + C / g.
    g, C = 40.0, 0.2  # C / g = 5 ms
    config = preset("ideal").replace(refractory_us=refractory_us)
    sim = EventSimulator(ONE, config, rng=np.random.default_rng(0))
    times = []
    for t in range(0, 2_000_001, 250):
        times += sim.step(t, pixel(30.0 * math.exp(g * t * 1e-6))).t_us.tolist()
    gaps = np.diff(times)
    assert gaps.min() >= refractory_us
    np.testing.assert_allclose(gaps.mean(), refractory_us + C / g * 1e6, atol=2.0)


def test_refractory_drops_events_of_a_large_step():
    config = preset("ideal").replace(refractory_us=10_000)
    sim = EventSimulator(ONE, config, rng=np.random.default_rng(0))
    sim.step(0, pixel(50.0))
    events = sim.step(5_000, pixel(50.0 * math.exp(2.1)))  # 10 crossings without refractory period
    assert len(events) == 1
    assert len(sim.step(10_000, pixel(50.0 * math.exp(2.1)))) == 0  # blind, and the reference follows
    assert len(sim.step(20_000, pixel(50.0 * math.exp(2.1)))) == 0  # nothing left to report afterwards


# ------------------------------------------------------------------ low-pass
def test_lowpass_decay_matches_the_cutoff():
    config = preset("ideal").replace(cutoff_hz=50.0)
    white = np.array([255.0], np.float32)
    # at white b = 1: decay = exp(-2 pi f_c dt)
    np.testing.assert_allclose(lowpass_decay(white, 1000, config), math.exp(-2 * math.pi * 50 * 1e-3), rtol=1e-6)
    black = np.array([0.0], np.float32)
    b = 20 / 275  # v2e's (0 + 20) / (255 + 20)
    np.testing.assert_allclose(lowpass_decay(black, 1000, config), math.exp(-2 * math.pi * 50 * b * 1e-3), rtol=1e-6)


def test_lowpass_delays_a_step_like_a_first_order_filter():
    # A step of d at t = 0 with steady radiance after it: the filtered signal is
    # L1 - d exp(-2 pi f t), so crossing k is at t_k = -ln(1 - k C / d) / (2 pi f).
    f_c, d, C = 20.0, 1.1, 0.2
    config = preset("ideal").replace(cutoff_hz=f_c, white_level=255.0)
    sim = EventSimulator(ONE, config, rng=np.random.default_rng(0))
    low, high = 255.0 * math.exp(-d), 255.0  # the filter rate follows the new (white) frame
    sim.step(0, pixel(low))
    times = []
    for t in range(100, 200_001, 100):
        times += sim.step(t, pixel(high)).t_us.tolist()
    k = np.arange(1, math.floor(d / C) + 1)
    expected = -np.log(1 - k * C / d) / (2 * math.pi * f_c) * 1e6
    assert len(times) == len(k)
    np.testing.assert_allclose(times, expected, atol=100)  # within one frame step
