"""Events data model: construction, validation, windows, concatenation, conversions."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from evvpr.errors import EventOrderError, PolarityError, SensorSizeError
from evvpr.events import TONIC_DTYPE, Events, SensorSize, concatenate

from .conftest import make_events

SIZE = SensorSize(4, 5)


def test_sensor_size_parse_is_height_first():
    assert SensorSize.parse("260x346") == SensorSize(height=260, width=346)
    assert SensorSize.parse(" 480 X 640 ").shape == (480, 640)
    assert str(SensorSize(2, 3)) == "2x3"


@pytest.mark.parametrize("text", ["346", "a x b", "0x10", "10x-1", "70000x1"])
def test_sensor_size_parse_rejects(text):
    with pytest.raises(SensorSizeError, match="HxW|must be"):
        SensorSize.parse(text)


def test_from_arrays_maps_polarity_encodings():
    t, x, y = [0, 1, 2], [0, 1, 2], [0, 1, 2]
    for p in ([0, 1, 0], [False, True, False], [-1, 1, -1], np.array([0, 1, 0], np.uint8)):
        e = Events.from_arrays(t, x, y, p, SIZE)
        assert e.p.dtype == np.int8 and e.p.tolist() == [-1, 1, -1]
    assert Events.from_arrays([0], [0], [0], [1], SIZE).p.tolist() == [1]


def test_constructor_requires_exact_dtypes():
    with pytest.raises(TypeError, match="from_arrays"):
        Events(np.zeros(2, np.int32), np.zeros(2, np.uint16), np.zeros(2, np.uint16), np.ones(2, np.int8), SIZE)
    with pytest.raises(ValueError, match="length"):
        Events(np.zeros(2, np.int64), np.zeros(3, np.uint16), np.zeros(2, np.uint16), np.ones(2, np.int8), SIZE)


def test_validation_names_first_unsorted_index():
    with pytest.raises(EventOrderError, match=r"t_us\[2\] = 5, t_us\[3\] = 4") as info:
        Events.from_arrays([1, 2, 5, 4, 3], [0] * 5, [0] * 5, [1] * 5, SIZE)
    assert info.value.index == 3


def test_validation_names_first_coordinate_outside_sensor():
    with pytest.raises(SensorSizeError, match=r"x = 5 is outside the sensor 4x5") as info:
        Events.from_arrays([0, 1, 2], [0, 5, 7], [0, 0, 0], [1, 1, 1], SIZE)
    assert info.value.index == 1
    with pytest.raises(SensorSizeError, match=r"y = 4"):
        Events.from_arrays([0, 1], [0, 0], [3, 4], [1, 1], SIZE)
    with pytest.raises(SensorSizeError, match="0..65535") as info:
        Events.from_arrays([0, 1], [0, -1], [0, 0], [1, 1], SIZE)
    assert info.value.index == 1


def test_validation_rejects_bad_polarity_with_global_index():
    e = Events(np.arange(3, dtype=np.int64), np.zeros(3, np.uint16), np.zeros(3, np.uint16),
               np.array([1, 2, -1], np.int8), SIZE)
    with pytest.raises(PolarityError, match="found 2") as info:
        e.validate(first_index=100, path="rec.raw")
    assert info.value.index == 101 and "rec.raw" in str(info.value)


def test_window_is_half_open_and_a_view(events):
    t0, t1 = int(events.t_us[100]), int(events.t_us[200])
    w = events.window(t0, t1)
    assert w.t_us.min() >= t0 and (len(w) == 0 or w.t_us.max() < t1)
    assert len(w) == np.count_nonzero((events.t_us >= t0) & (events.t_us < t1))
    assert np.shares_memory(w.t_us, events.t_us)
    assert len(events.window(t1, t1)) == 0
    with pytest.raises(ValueError):
        events.window(t1, t0)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.integers(0, 1000), min_size=0, max_size=60), st.integers(-10, 1010), st.integers(0, 300))
def test_window_matches_mask(times, t0, width):
    times = sorted(times)
    n = len(times)
    e = Events.from_arrays(times, [0] * n, [0] * n, [1] * n, SIZE)
    w = e.window(t0, t0 + width)
    expected = [t for t in times if t0 <= t < t0 + width]
    assert w.t_us.tolist() == expected


def test_concatenate_checks_order_and_size(events):
    a, b = events[:500], events[500:]
    joined = concatenate([a, b])
    assert np.array_equal(joined.t_us, events.t_us) and np.array_equal(joined.p, events.p)
    with pytest.raises(EventOrderError) as info:
        concatenate([b, a])
    assert info.value.index == len(b)
    with pytest.raises(SensorSizeError):
        concatenate([a, make_events(10, SensorSize(10, 10))])
    assert len(concatenate([], SIZE)) == 0
    with pytest.raises(SensorSizeError):
        concatenate([])


def test_structured_round_trip_in_tonic_layout(events):
    s = events.to_structured()
    assert s.dtype == TONIC_DTYPE
    assert s["p"].dtype == bool and s["p"].sum() == events.count_by_polarity()[1]
    back = Events.from_structured(s, events.size)
    for name in ("t_us", "x", "y", "p"):
        assert np.array_equal(getattr(back, name), getattr(events, name))


def test_structured_from_tonic_reader_layout():
    tonic_io = pytest.importorskip("tonic.io")
    s = tonic_io.make_structured_array([3, 1], [2, 0], [10, 20], [True, False])
    e = Events.from_structured(s, SIZE)
    assert e.x.tolist() == [3, 1] and e.y.tolist() == [2, 0] and e.p.tolist() == [1, -1]


def test_torch_conversion_shares_memory(events):
    torch = pytest.importorskip("torch")
    cols = events.to_torch()
    assert cols["t_us"].dtype == torch.int64 and cols["p"].dtype == torch.int8
    assert cols["t_us"].data_ptr() == events.t_us.ctypes.data
    back = Events.from_torch(cols, events.size)
    assert np.shares_memory(back.t_us, events.t_us)
    assert np.array_equal(back.x, events.x)


def test_jax_conversion_round_trips(events):
    pytest.importorskip("jax")
    cols = events.to_jax()
    back = Events.from_jax(cols, events.size)
    for name in ("t_us", "x", "y", "p"):
        assert np.array_equal(getattr(back, name), getattr(events, name))
    late = Events.from_arrays([2**40], [0], [0], [1], SIZE)
    import jax

    if not jax.config.jax_enable_x64:
        with pytest.raises(ValueError, match="jax_enable_x64"):
            late.to_jax()


def test_functions_never_modify_inputs(events):
    before = {n: getattr(events, n).copy() for n in ("t_us", "x", "y", "p")}
    events.window(10, 1000)
    events.to_structured()
    concatenate([events[:10], events[10:]])
    Events.from_structured(events.to_structured(), events.size)
    for name, value in before.items():
        assert np.array_equal(getattr(events, name), value)


def test_getitem_rejects_single_integer(events):
    with pytest.raises(TypeError):
        events[3]
    assert len(events[np.array([0, 5, 7])]) == 3
    assert len(events[events.p > 0]) == events.count_by_polarity()[1]
