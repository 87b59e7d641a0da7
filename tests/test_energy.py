"""Energy estimates: KerasSpiking's ModelEnergy reproduced, exact fan-outs, measured mode.

The reference numbers in ``REFERENCE`` were computed once with keras-spiking 0.3.0's
``ModelEnergy`` (tf-keras 2.x on TensorFlow 2.22.0, TF_USE_LEGACY_KERAS=1) by
:func:`_keras_reference` below, on the Keras twin of :func:`_torch_model` with the
weights of :func:`_weights` and the input of :func:`_example_input`. Reproduce with::

    uv run --with keras-spiking==0.3.0 --with tf-keras pytest tests/test_energy.py -k live

which recomputes them and checks both the stored numbers and evvpr against them.
"""

from __future__ import annotations

import json
import math
from collections import OrderedDict
from dataclasses import replace

import numpy as np
import pytest
import torch
from torch import nn

from evvpr.energy import (
    DEVICES,
    Device,
    LayerCount,
    conv_count,
    conv_fan_out,
    conv_transpose_count,
    conv_transpose_fan_out,
    count_torch,
    dense_count,
    estimate,
    format_table,
    rate_hz,
    synaptic_events,
)
from evvpr.errors import RegistryError

DEVICE_NAMES = ("cpu", "gpu", "arm", "loihi", "spinnaker", "spinnaker2")
TIMESTEPS = 10
DT = 0.001

# keras_spiking/model_energy.py (0.3.0), ModelEnergy.devices:
# (spiking, energy_per_synop J, energy_per_neuron J)
KERAS_SPIKING_DEVICES = {
    "cpu": (False, 8.6e-9, 8.6e-9),
    "gpu": (False, 0.3e-9, 0.3e-9),
    "arm": (False, 0.9e-9, 0.9e-9),
    "loihi": (True, (23.6 + 3.5) * 1e-12, 81e-12),
    "spinnaker": (True, 13.3e-9, 26e-9),
    "spinnaker2": (True, 450e-12, 2.19e-9),
}

# ModelEnergy(model, example_data).layer_stats / layer_rates / layer_energy(layer, device,
# timesteps_per_inference=10, dt=0.001) / total_energy(...), keras-spiking 0.3.0 (see module doc).
REFERENCE = {
    "layers": {
        "conv1": {
            "connections": 4608, "neurons": 0, "rate_hz": 0.48777323961257935,
            "energy_j": {
                "cpu": (3.96288e-05, 0.0),
                "gpu": (1.3824e-06, 0.0),
                "arm": (4.1472e-06, 0.0),
                "loihi": (6.091156468102099e-10, 0.0),
                "spinnaker": (2.9893868713770644e-07, 0.0),
                "spinnaker2": (1.0114465709420983e-08, 0.0),
            },
        },
        "relu1": {
            "connections": 0, "neurons": 256, "rate_hz": 1.0346791744232178,
            "energy_j": {
                "cpu": (0.0, 2.2016e-06),
                "gpu": (0.0, 7.68e-08),
                "arm": (0.0, 2.304e-07),
                "loihi": (0.0, 2.0736000000000003e-07),
                "spinnaker": (0.0, 6.656e-05),
                "spinnaker2": (0.0, 5.6064e-06),
            },
        },
        "up": {
            "connections": 9216, "neurons": 0, "rate_hz": 0.69286048412323,
            "energy_j": {
                "cpu": (7.92576e-05, 0.0),
                "gpu": (2.7648e-06, 0.0),
                "arm": (8.2944e-06, 0.0),
                "loihi": (1.7304442323506919e-09, 0.0),
                "spinnaker": (8.49258526613994e-07, 0.0),
                "spinnaker2": (2.8734310930644824e-08, 0.0),
            },
        },
        "relu2": {
            "connections": 0, "neurons": 768, "rate_hz": 0.9679686427116394,
            "energy_j": {
                "cpu": (0.0, 6.6048e-06),
                "gpu": (0.0, 2.304e-07),
                "arm": (0.0, 6.912e-07),
                "loihi": (0.0, 6.2208e-07),
                "spinnaker": (0.0, 0.00019968000000000004),
                "spinnaker2": (0.0, 1.68192e-05),
            },
        },
        "pool": {
            "connections": 0, "neurons": 0, "rate_hz": 0.3416966497898102,
            "energy_j": {
                "cpu": (0.0, 0.0),
                "gpu": (0.0, 0.0),
                "arm": (0.0, 0.0),
                "loihi": (0.0, 0.0),
                "spinnaker": (0.0, 0.0),
                "spinnaker2": (0.0, 0.0),
            },
        },
        "flatten": {
            "connections": 0, "neurons": 0, "rate_hz": 0.3416966497898102,
            "energy_j": {
                "cpu": (0.0, 0.0),
                "gpu": (0.0, 0.0),
                "arm": (0.0, 0.0),
                "loihi": (0.0, 0.0),
                "spinnaker": (0.0, 0.0),
                "spinnaker2": (0.0, 0.0),
            },
        },
        "fc": {
            "connections": 960, "neurons": 0, "rate_hz": 0.3416966497898102,
            "energy_j": {
                "cpu": (8.255999999999999e-06, 0.0),
                "gpu": (2.8800000000000004e-07, 0.0),
                "arm": (8.64e-07, 0.0),
                "loihi": (8.889580040931704e-11, 0.0),
                "spinnaker": (4.362782824516297e-08, 0.0),
                "spinnaker2": (1.47612952709198e-09, 0.0),
            },
        },
    },
    "total_j": {
        "cpu": 0.00013594880000000002,
        "gpu": 4.7424000000000005e-06,
        "arm": 1.42272e-05,
        "loihi": 8.318684556795704e-07,
        "spinnaker": 0.0002674318250419969,
        "spinnaker2": 2.246592490616716e-05,
    },
}


def _weights() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {
        "conv1_w": rng.normal(0, 0.5, (4, 2, 3, 3)).astype(np.float32),
        "conv1_b": rng.normal(0, 0.1, 4).astype(np.float32),
        "up_w": rng.normal(0, 0.5, (4, 3, 2, 2)).astype(np.float32),  # torch (in, out, kh, kw)
        "up_b": rng.normal(0, 0.1, 3).astype(np.float32),
        "fc_w": rng.normal(0, 0.2, (5, 192)).astype(np.float32),
        "fc_b": rng.normal(0, 0.1, 5).astype(np.float32),
    }


def _example_input() -> np.ndarray:
    return np.random.default_rng(1).uniform(0, 1, (4, 2, 8, 8)).astype(np.float32)


def _torch_model(w: dict[str, np.ndarray]) -> nn.Module:
    model = nn.Sequential(OrderedDict(
        conv1=nn.Conv2d(2, 4, 3, padding=1),
        relu1=nn.ReLU(),
        up=nn.ConvTranspose2d(4, 3, 2, stride=2),
        relu2=nn.ReLU(),
        pool=nn.AvgPool2d(2),
        flatten=nn.Flatten(),
        fc=nn.Linear(192, 5),
    ))
    with torch.no_grad():
        for name in ("conv1", "up", "fc"):
            getattr(model, name).weight.copy_(torch.from_numpy(w[f"{name}_w"]))
            getattr(model, name).bias.copy_(torch.from_numpy(w[f"{name}_b"]))
    return model.eval()


def _keras_reference(w: dict[str, np.ndarray], x: np.ndarray) -> dict:
    """ModelEnergy's numbers for the Keras twin of :func:`_torch_model` (needs tf-keras)."""
    import tensorflow as tf
    from keras_spiking import ModelEnergy

    layers = tf.keras.layers
    inp = tf.keras.Input((8, 8, 2))
    conv1 = layers.Conv2D(4, 3, padding="same", name="conv1")
    up = layers.Conv2DTranspose(3, 2, strides=2, name="up")
    fc = layers.Dense(5, name="fc")
    h = layers.Activation("relu", name="relu1")(conv1(inp))
    h = layers.Activation("relu", name="relu2")(up(h))
    h = layers.Flatten(name="flatten")(layers.AveragePooling2D(2, name="pool")(h))
    model = tf.keras.Model(inp, fc(h))
    conv1.set_weights([w["conv1_w"].transpose(2, 3, 1, 0), w["conv1_b"]])
    up.set_weights([w["up_w"].transpose(2, 3, 1, 0), w["up_b"]])  # keras (kh, kw, out, in)
    hwc = np.arange(192).reshape(3, 8, 8).transpose(1, 2, 0).ravel()  # keras flattens (h, w, c)
    fc.set_weights([w["fc_w"][:, hwc].T, w["fc_b"]])
    x_nhwc = x.transpose(0, 2, 3, 1)
    with pytest.warns(UserWarning, match="AveragePooling2D"):
        model_energy = ModelEnergy(model, example_data=x_nhwc)
    out = {"layers": {}, "total_j": {}, "output": model.predict(x_nhwc, verbose=0).tolist()}
    for layer in model.layers[1:]:
        stats = model_energy.layer_stats[layer]
        out["layers"][layer.name] = {
            "connections": int(stats["connections"]),
            "neurons": int(stats["neurons"]),
            "rate_hz": float(model_energy.layer_rates[layer]),
            "energy_j": {
                d: [float(e) for e in model_energy.layer_energy(layer, d, timesteps_per_inference=TIMESTEPS,
                                                               dt=DT)]
                for d in DEVICE_NAMES
            },
        }
    for d in DEVICE_NAMES:
        out["total_j"][d] = float(model_energy.total_energy(d, timesteps_per_inference=TIMESTEPS, dt=DT))
    return out


def _counts(rates_from_reference: bool = False) -> list[LayerCount]:
    w, x = _weights(), _example_input()
    rows = count_torch(_torch_model(w), torch.from_numpy(x))
    if rates_from_reference:
        rows = [replace(r, input_rate_hz=REFERENCE["layers"][r.name]["rate_hz"]) for r in rows]
    return rows


# --------------------------------------------------------------------------- devices


def test_device_table_is_keras_spikings():
    assert set(DEVICE_NAMES) <= set(DEVICES.names())
    for name, (spiking, synop, neuron) in KERAS_SPIKING_DEVICES.items():
        device = DEVICES.get(name)
        got = (device.spiking, device.energy_per_synop_j, device.energy_per_neuron_j)
        assert got == (spiking, synop, neuron)
        assert device.source


def test_unknown_device_lists_the_known_ones():
    with pytest.raises(RegistryError, match="loihi"):
        estimate([], "tpu", timesteps=1)


def test_user_device_and_bad_device():
    mine = Device("mine", 1e-10, 2e-9, spiking=False)
    est = estimate([dense_count("fc", 10, 3)], mine, timesteps=1)
    assert est.total_j == pytest.approx(30 * 1e-10)
    with pytest.raises(ValueError, match="energy_per_synop_j"):
        Device("bad", -1.0, 0.0, spiking=True)


# --------------------------------------------------------------------------- keras-spiking mode


def test_counts_match_keras_spiking():
    rows = {r.name: r for r in _counts()}
    assert list(rows) == list(REFERENCE["layers"])
    for name, ref in REFERENCE["layers"].items():
        assert rows[name].keras_spiking_connections == ref["connections"], name
        assert rows[name].neurons == ref["neurons"], name
        # torch and TensorFlow float32 forward passes agree to float32 rounding
        assert rows[name].input_rate_hz == pytest.approx(ref["rate_hz"], rel=1e-5), name


def test_evvpr_counts_where_keras_spiking_differs():
    rows = {r.name: r for r in _counts()}
    # transposed conv: 4x8x8 inputs, each scattered to 2*2 taps x 3 outputs
    assert rows["up"].connections == 4 * 8 * 8 * 2 * 2 * 3
    assert REFERENCE["layers"]["up"]["connections"] == 16 * 16 * 3 * 2 * 2 * 3
    # average pooling 2x2 over 3x16x16: 3*8*8 outputs of 4 taps; KerasSpiking: none
    assert rows["pool"].connections == 3 * 8 * 8 * 4
    assert REFERENCE["layers"]["pool"]["connections"] == 0


@pytest.mark.parametrize("device", DEVICE_NAMES)
def test_keras_spiking_mode_reproduces_model_energy(device):
    est = estimate(_counts(rates_from_reference=True), device, timesteps=TIMESTEPS, dt=DT)
    for row in est.layers:
        synop, neuron = REFERENCE["layers"][row.name]["energy_j"][device]
        # KerasSpiking multiplies float32 rates, so equality holds to float32 rounding
        assert row.synop_j == pytest.approx(synop, rel=1e-6, abs=0)
        assert row.neuron_j == pytest.approx(neuron, rel=1e-12, abs=0)
    assert est.total_j == pytest.approx(REFERENCE["total_j"][device], rel=1e-6)
    # the rates evvpr measures itself give the same within float32 rounding of the rates
    own = estimate(_counts(), device, timesteps=TIMESTEPS, dt=DT)
    assert own.total_j == pytest.approx(REFERENCE["total_j"][device], rel=1e-5)


def test_keras_spiking_mode_non_spiking_ignores_rates_and_timesteps():
    rows = _counts()
    a = estimate(rows, "gpu", timesteps=1)
    b = estimate([replace(r, input_rate_hz=123.0) for r in rows], "gpu", timesteps=50)
    assert a.total_j == b.total_j
    # one MAC per connection and per neuron update
    assert a.total_j == pytest.approx(0.3e-9 * sum(r.keras_spiking_connections + r.neurons for r in rows))


def test_live_keras_spiking_model_energy(monkeypatch):
    monkeypatch.setenv("TF_USE_LEGACY_KERAS", "1")  # keras-spiking 0.3.0 needs Keras 2 (tf-keras)
    pytest.importorskip("tf_keras")
    pytest.importorskip("keras_spiking")
    w, x = _weights(), _example_input()
    live = _keras_reference(w, x)
    torch_out = _torch_model(w)(torch.from_numpy(x)).detach().numpy()
    np.testing.assert_allclose(live["output"], torch_out, atol=1e-5)  # the twins compute the same
    for name, ref in REFERENCE["layers"].items():
        got = live["layers"][name]
        assert (got["connections"], got["neurons"]) == (ref["connections"], ref["neurons"])
        assert got["rate_hz"] == pytest.approx(ref["rate_hz"], rel=1e-6)
    rows = [replace(r, input_rate_hz=live["layers"][r.name]["rate_hz"]) for r in _counts()]
    for device in DEVICE_NAMES:
        assert live["total_j"][device] == pytest.approx(REFERENCE["total_j"][device], rel=1e-6)
        est = estimate(rows, device, timesteps=TIMESTEPS, dt=DT)
        assert est.total_j == pytest.approx(live["total_j"][device], rel=1e-6)


# --------------------------------------------------------------------------- fan-out


def _autograd_fan_out(layer: nn.Module, in_shape) -> np.ndarray:
    """Fan-out by autograd: with all-ones weights, d sum(out) / d x_i counts i's (output, tap) pairs."""
    with torch.no_grad():
        layer.weight.fill_(1.0)
    x = torch.zeros((1, *in_shape), dtype=torch.float64, requires_grad=True)
    layer.double()(x).sum().backward()
    return x.grad[0].numpy()


@pytest.mark.parametrize(
    "cin, cout, k, stride, padding, dilation, groups",
    [(2, 3, 3, 1, 1, 1, 1), (2, 4, 3, 2, 1, 1, 2), (3, 2, (3, 2), (2, 1), (0, 1), 1, 1),
     (1, 2, 3, 1, 2, 2, 1), (4, 4, 5, 3, 2, 1, 4)],
)
def test_conv_fan_out_matches_autograd(cin, cout, k, stride, padding, dilation, groups):
    in_shape = (cin, 7, 9)
    layer = nn.Conv2d(cin, cout, k, stride=stride, padding=padding, dilation=dilation, groups=groups,
                      bias=False)
    fan = conv_fan_out(in_shape, cout, k, stride=stride, padding=padding, dilation=dilation, groups=groups)
    np.testing.assert_array_equal(fan, _autograd_fan_out(layer, in_shape))
    # every tap of every output is a connection; padding taps reach no input
    out_shape = tuple(layer(torch.zeros((1, *in_shape), dtype=torch.float64)).shape[1:])
    conn = conv_count("c", out_shape, cin, np.broadcast_to(k, 2), groups=groups).connections
    assert fan.sum() <= conn
    if padding == 0:
        assert fan.sum() == conn


@pytest.mark.parametrize(
    "cin, cout, k, stride, padding, output_padding, dilation, groups",
    [(4, 3, 2, 2, 0, 0, 1, 1), (2, 4, 3, 2, 1, 1, 1, 2), (3, 2, (3, 4), (2, 3), (1, 0), (1, 2), 1, 1),
     (2, 2, 3, 1, 0, 0, 2, 1)],
)
def test_conv_transpose_fan_out_matches_autograd(cin, cout, k, stride, padding, output_padding,
                                                 dilation, groups):
    in_shape = (cin, 5, 6)
    layer = nn.ConvTranspose2d(cin, cout, k, stride=stride, padding=padding, output_padding=output_padding,
                               dilation=dilation, groups=groups, bias=False)
    fan = conv_transpose_fan_out(in_shape, cout, k, stride=stride, padding=padding,
                                 output_padding=output_padding, dilation=dilation, groups=groups)
    np.testing.assert_array_equal(fan, _autograd_fan_out(layer, in_shape))
    out_shape = tuple(layer(torch.zeros((1, *in_shape), dtype=torch.float64)).shape[1:])
    conn = conv_transpose_count("t", in_shape, out_shape, np.broadcast_to(k, 2), groups=groups).connections
    assert fan.sum() <= conn
    if padding == 0 and output_padding == 0:
        assert fan.sum() == conn


def test_fan_out_rejects_bad_geometry():
    with pytest.raises(ValueError, match="groups"):
        conv_fan_out((3, 8, 8), 4, 3, groups=2)
    with pytest.raises(ValueError, match="empty output"):
        conv_fan_out((1, 2, 2), 1, 5)
    with pytest.raises(ValueError, match="2 values"):
        conv_fan_out((1, 8, 8), 1, (3, 3, 3))


# --------------------------------------------------------------------------- measured mode


def test_measured_mode_from_simulated_spikes():
    """Spikes from nengo's SpikingRectifiedLinear feed a dense layer: events = spikes x fan-out."""
    import nengo

    n_in, n_out, steps = 30, 7, 200
    rng = np.random.default_rng(3)
    current = rng.uniform(-20, 300, n_in)
    neuron, voltage, out = nengo.SpikingRectifiedLinear(), rng.uniform(0, 1, n_in), np.zeros(n_in)
    counts = np.zeros(n_in)
    events_by_step = 0.0
    weights = rng.normal(size=(n_out, n_in))
    for _ in range(steps):
        neuron.step(DT, current, out, voltage)
        spikes = out * DT
        counts += spikes
        # an event-based chip adds one weight column per input spike
        events_by_step += np.count_nonzero(weights[:, np.repeat(np.arange(n_in), spikes.astype(int))])
    layer = dense_count("fc", n_in, n_out, synaptic_events=synaptic_events(counts, n_out))
    assert layer.synaptic_events == events_by_step
    est = estimate([layer], "loihi", timesteps=steps, mode="measured")
    assert est.layers[0].synop_j == pytest.approx(KERAS_SPIKING_DEVICES["loihi"][1] * events_by_step)
    # a dense layer's fan-out is uniform, so the mean rate gives the same energy in keras-spiking mode
    keras = estimate([replace(layer, input_rate_hz=rate_hz(counts, steps, DT))], "loihi",
                     timesteps=steps, mode="keras-spiking")
    assert keras.total_j == pytest.approx(est.total_j, rel=1e-12)


def test_measured_mode_conv_counts_border_fan_out():
    in_shape, cout = (2, 6, 6), 3
    fan = conv_fan_out(in_shape, cout, 3, padding=1)
    counts = np.zeros(in_shape)
    counts[0, 0, 0] = 5  # a corner pixel reaches only 2x2 of the 3x3 taps
    layer = conv_count("c", (cout, 6, 6), 2, (3, 3), synaptic_events=synaptic_events(counts, fan))
    assert layer.synaptic_events == 5 * 4 * cout
    est = estimate([layer], "spinnaker2", timesteps=4, mode="measured")
    assert est.layers[0].synops == 60


def test_measured_mode_non_spiking_runs_every_step():
    rows = _counts()
    est = estimate(rows, "cpu", timesteps=7, mode="measured")
    assert est.synops == sum(r.connections for r in rows) * 7
    assert est.neuron_updates == sum(r.neurons for r in rows) * 7
    assert est.total_j == pytest.approx(8.6e-9 * (est.synops + est.neuron_updates))


def test_measured_mode_needs_events_on_spiking_devices():
    with pytest.raises(ValueError, match="'fc'.*synaptic_events"):
        estimate([dense_count("fc", 4, 2)], "loihi", timesteps=1, mode="measured")


# --------------------------------------------------------------------------- input checks, output


@pytest.mark.parametrize("kwargs, match", [
    ({"timesteps": 0}, "timesteps"),
    ({"timesteps": 1.5}, "timesteps"),
    ({"timesteps": 1, "dt": 0.0}, "dt"),
    ({"timesteps": 1, "mode": "keras"}, "mode"),
])
def test_estimate_rejects(kwargs, match):
    with pytest.raises(ValueError, match=match):
        estimate([dense_count("fc", 4, 2)], "cpu", **kwargs)


def test_layer_count_rejects_negative_and_nan():
    with pytest.raises(ValueError, match="connections"):
        LayerCount("x", "dense", -1)
    with pytest.raises(ValueError, match="input_rate_hz"):
        LayerCount("x", "dense", 1, input_rate_hz=math.nan)
    with pytest.raises(ValueError, match="spike_counts"):
        synaptic_events([-1.0], 1)


def test_count_torch_warns_on_unknown_module_and_keeps_order():
    model = nn.Sequential(nn.Conv2d(1, 2, 3), nn.BatchNorm2d(2), nn.ReLU(), nn.Upsample(scale_factor=2))
    with pytest.warns(UserWarning, match="BatchNorm2d"):
        rows = count_torch(model, torch.ones(2, 1, 5, 5))
    assert [r.kind for r in rows] == ["conv", "other", "activation", "upsample"]
    assert rows[0].connections == 2 * 3 * 3 * 9 and rows[0].input_rate_hz == 1.0
    assert rows[2].neurons == 2 * 3 * 3
    assert (rows[3].connections, rows[3].keras_spiking_connections) == (2 * 6 * 6, 0)


def test_count_torch_names_repeated_calls():
    relu = nn.ReLU()
    model = nn.Sequential(OrderedDict(a=nn.Linear(4, 4), r=relu))

    class Twice(nn.Module):
        def __init__(self):
            super().__init__()
            self.body = model

        def forward(self, x):
            return self.body(self.body(x))

    rows = count_torch(Twice(), torch.ones(3, 4))
    assert [r.name for r in rows] == ["body.a", "body.r", "body.a#2", "body.r#2"]


def test_table_and_json():
    rows = _counts()
    ests = [estimate(rows, d, timesteps=TIMESTEPS) for d in ("gpu", "loihi")]
    table = format_table(ests)
    assert "up (conv_transpose)" in table and "loihi" in table and table.splitlines()[-1].startswith("total")
    data = json.loads(json.dumps(ests[1].to_dict()))
    assert data["total_j"] == pytest.approx(ests[1].total_j)
    assert [r["name"] for r in data["layers"]] == [r.name for r in rows]
    with pytest.raises(ValueError, match="different layers"):
        format_table([ests[0], estimate(rows[:2], "cpu", timesteps=1)])
