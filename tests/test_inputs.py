"""InputSpec: validation, round trips, and the arrays it computes."""

from __future__ import annotations

import numpy as np
import pytest

from evvpr.events import SensorSize
from evvpr.inputs import EVENT_INPUT_KINDS, INPUT_KINDS, SHIPPED_INPUT, InputSpec, window_change
from evvpr.represent import (
    RepresentConfig,
    event_image,
    event_tensor,
    polarity_image,
    polarity_tensor,
    represent,
)

from .conftest import make_events


def test_validation():
    assert InputSpec("event_image", 5_000) == InputSpec("event_image", 5_000, 1)  # an image has one bin
    assert InputSpec("aps").dt_us is None and InputSpec("aps").bins is None
    assert InputSpec("event_tensor", np.int64(20_000), np.int32(4)).to_dict() == {
        "kind": "event_tensor", "dt_us": 20_000, "bins": 4}
    with pytest.raises(ValueError, match="input kind must be one of"):
        InputSpec("voxel", 1_000, 5)
    with pytest.raises(ValueError, match="'aps' input has no window"):
        InputSpec("aps", 1_000)
    with pytest.raises(ValueError, match="dt_us of a 'polarity_tensor' input must be an integer >= 1"):
        InputSpec("polarity_tensor", 0, 6)
    with pytest.raises(ValueError, match="bins of a 'event_tensor' input must be an integer >= 1"):
        InputSpec("event_tensor", 1_000)
    with pytest.raises(ValueError, match="dt_us .* found True"):
        InputSpec("event_image", True)
    with pytest.raises(ValueError, match="dt_us .* found 1.5"):
        InputSpec("event_image", 1.5)
    with pytest.raises(ValueError, match="'polarity_image' input has 1 bin, found bins=2"):
        InputSpec("polarity_image", 1_000, 2)
    with pytest.raises(ValueError, match="bins of a 'polarity_tensor'"):
        SHIPPED_INPUT.replace(bins=0)  # replace validates again
    assert set(INPUT_KINDS) == {*EVENT_INPUT_KINDS, "aps"}


def test_round_trip_and_the_flat_training_keys():
    for spec in (InputSpec("aps"), InputSpec("event_image", 7), InputSpec("polarity_image", 30_000),
                 InputSpec("event_tensor", 100_000, 10), SHIPPED_INPUT):
        assert InputSpec.from_dict(spec.to_dict()) == spec
        assert hash(spec) == hash(InputSpec.from_dict(spec.to_dict()))  # frozen: usable as a key
    assert InputSpec.from_dict({"kind": "event_image", "dt_us": 50_000}) == InputSpec("event_image", 50_000, 1)
    with pytest.raises(ValueError, match=r"unknown input-spec keys \['window'\]"):
        InputSpec.from_dict({"kind": "event_image", "window": 5})
    with pytest.raises(ValueError, match="has no 'kind'"):
        InputSpec.from_dict({"dt_us": 5})
    with pytest.raises(ValueError, match="a mapping, found list"):
        InputSpec.from_dict(["event_image"])
    # training configs: bins is read for the tensors only
    assert InputSpec.of("event_image", 30_000, 6) == InputSpec("event_image", 30_000, 1)
    assert InputSpec.of("polarity_tensor", 30_000, 6) == SHIPPED_INPUT
    assert str(SHIPPED_INPUT) == "polarity_tensor of t ± 30 ms in 6 bin(s)"


def test_channels_and_shapes():
    size = SensorSize(12, 10)
    channels = {InputSpec("event_image", 1): 1, InputSpec("polarity_image", 1): 2, InputSpec("event_tensor", 1, 5): 5,
                InputSpec("polarity_tensor", 1, 5): 10, InputSpec("aps"): 1}
    for spec, c in channels.items():
        assert spec.channels == c and spec.shape(size) == (c, 12, 10)
    assert SHIPPED_INPUT.channels == 12
    with pytest.raises(ValueError, match="read from frames"):
        InputSpec("aps").represent_config()


def test_represent_equals_the_representation_functions():
    events = make_events(6000, SensorSize(14, 11), rate_hz=2e5, seed=3)
    t, dt = 15_000, 6_000
    direct = {
        "event_image": event_image(events, t, dt_us=dt)[None],
        "polarity_image": polarity_image(events, t, dt_us=dt),
        "event_tensor": event_tensor(events, t, dt_us=dt, bins=4),
        "polarity_tensor": polarity_tensor(events, t, dt_us=dt, bins=4).reshape(8, 14, 11),
    }
    for kind, expected in direct.items():
        spec = InputSpec(kind, dt, 4 if "tensor" in kind else 1)
        out = spec.represent(events, t)
        assert out.dtype == np.float32 and out.shape == spec.shape(events.size)
        np.testing.assert_array_equal(out, expected)
    # polarity tensor channels: OFF and ON of bin 0, then of bin 1, ...
    tensor = polarity_tensor(events, t, dt_us=dt, bins=4)
    np.testing.assert_array_equal(InputSpec("polarity_tensor", dt, 4).represent(events, t)[3], tensor[1, 1])


def test_evvpr_represent_defaults_to_the_shipped_input(tmp_path):
    from evvpr.cli import build_parser

    events = make_events(4000, SensorSize(9, 13), rate_hz=1e5, seed=1)
    assert SHIPPED_INPUT == InputSpec("polarity_tensor", 30_000, 6)
    args = build_parser().parse_args(["represent", "in.h5", "out.h5", "--every", "1s"])
    assert (args.kind, args.dt, args.bins) == ("polarity-tensor", "0.03s", 6)
    config = RepresentConfig(kind=args.kind, dt_us=30_000, bins=args.bins)
    assert config == SHIPPED_INPUT.represent_config()
    np.testing.assert_array_equal(represent(events, 20_000, config).reshape(12, 9, 13),
                                  SHIPPED_INPUT.represent(events, 20_000))


def test_both_shipped_checkpoints_declare_the_shipped_input():
    from evvpr.edges.checkpoint import read_checkpoint_config
    from evvpr.edges.registry import SHIPPED_WEIGHTS
    from evvpr.snn.checkpoint import read_network_config
    from evvpr.snn.reconstruct import SHIPPED_WEIGHTS as SHIPPED_SNN

    assert InputSpec.from_dict(read_checkpoint_config(SHIPPED_WEIGHTS)["input"]) == SHIPPED_INPUT
    assert InputSpec.from_dict(read_network_config(SHIPPED_SNN)["input"]) == SHIPPED_INPUT


def test_window_change_allows_only_another_window():
    assert window_change(SHIPPED_INPUT, dt_us=15_000, name="net") == InputSpec("polarity_tensor", 15_000, 6)
    assert window_change(SHIPPED_INPUT, InputSpec("polarity_tensor", 5_000, 6), name="net").dt_us == 5_000
    with pytest.raises(ValueError, match="net's weights take the polarity_tensor .* 6 bin.*12 channel.*only the window"):
        window_change(SHIPPED_INPUT, bins=10, name="net")
    with pytest.raises(ValueError, match="cannot read the event_tensor"):
        window_change(SHIPPED_INPUT, InputSpec("event_tensor", 30_000, 6), name="net")
    with pytest.raises(TypeError, match="not both"):
        window_change(SHIPPED_INPUT, SHIPPED_INPUT, dt_us=5, name="net")
    with pytest.raises(TypeError, match="expected an InputSpec"):
        window_change(SHIPPED_INPUT, {"kind": "polarity_tensor"}, name="net")
