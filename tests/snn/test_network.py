"""The converted network in time: spikes against nengo, spiking -> rate with more steps, counts, bad input."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import nengo
import numpy as np
import pytest
import torch
from torch import nn

from converters import ConvertConfig, convert
from evvpr import energy
from evvpr.edges.unet import UNetConfig, build_unet
from evvpr.inputs import InputSpec
from evvpr.snn.counts import layer_counts
from evvpr.snn.network import TensorShapeError
from evvpr.snn.neurons import RectifiedLinear, RectifiedLinearParams, SpikingRectifiedLinear
from evvpr.snn.presentation import prepare_input
from evvpr.snn.rate import rate_forward
from evvpr.snn.run import Readout
from evvpr.snn.simulation import _spiking_rate_grad, init_state, simulate


def _tensor(shape, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.poisson(1.0, shape) * 40.0).astype(np.float32)


@pytest.fixture(scope="module")
def small_net():
    return convert(build_unet(UNetConfig(widths=(4, 8)), seed=1).eval(),
                   ConvertConfig(presented_bins=3, steps_per_bin=4, readout=Readout(0.01, "mean")))


def test_spikes_match_nengo():
    # one 1x1 identity convolution and ReLU: the neurons see J = s * x exactly
    layer = nn.Conv2d(1, 1, 1)
    with torch.no_grad():
        layer.weight.fill_(1.0)
        layer.bias.zero_()
    cfg = ConvertConfig(presented_bins=4, steps_per_bin=50, input_norm="scale", input_scale=0.01, max_rate=100.0)
    net = convert(nn.Sequential(layer, nn.ReLU()), cfg)
    tensor = np.random.default_rng(0).uniform(0, 200, (1, 4, 3, 5)).astype(np.float32)
    key = jax.random.key(7)
    res = simulate(net, tensor, key=key, count=True)
    v0 = np.asarray(init_state(net, (1, 3, 5), key=key)["1"][0].voltage, np.float64).ravel()
    currents = np.repeat(tensor.reshape(4, -1).astype(np.float64) * 0.01 * 100.0, 50, axis=0)
    neuron, out, voltage, spikes = nengo.SpikingRectifiedLinear(), np.zeros(15), v0.copy(), 0
    for j in currents:
        neuron.step(0.001, j, out, voltage)
        spikes = spikes + out * 0.001
    np.testing.assert_array_equal(np.asarray(res.counts["spikes/1"]).ravel(), spikes)
    rates = energy.rate_hz(spikes, 200)
    assert 0 < rates < 200


def test_rate_loop_without_synapses_is_the_cnn(small_net):
    net = small_net.with_config(synapse_tau=0.0, readout=Readout(0.0, "last"))
    tensor = _tensor((2, 3, 12, 10))
    res = simulate(net, tensor, mode="rate")
    bins = np.asarray(prepare_input(net, tensor))  # (T, N, H, W, 1)
    for i in range(3):
        expected = np.asarray(rate_forward(net, np.transpose(bins[i], (0, 3, 1, 2))))
        np.testing.assert_allclose(np.asarray(res.outputs[i]), expected, atol=1e-5)


def test_standardised_input_averages_to_the_count_image(small_net):
    tensor = _tensor((1, 3, 6, 7), seed=2)
    x = np.asarray(prepare_input(small_net, tensor))[..., 0]
    total = tensor.sum(axis=1)
    np.testing.assert_allclose(x.mean(axis=0), (total - total.mean()) / total.std(), atol=1e-5)


def test_cumulative_presentation_ends_with_the_count_image(small_net):
    tensor = _tensor((2, 3, 6, 7), seed=3)
    net = small_net.with_config(presentation="cumulative")
    x = np.asarray(prepare_input(net, tensor))[..., 0]  # (T, N, H, W)
    total = tensor.sum(axis=1)
    image = (total - total.mean(axis=(1, 2), keepdims=True)) / total.std(axis=(1, 2), keepdims=True)
    np.testing.assert_allclose(x[-1], image, atol=1e-5)  # the last bin: what the CNN sees
    first_two = tensor[:, :2].sum(axis=1) * 3 / 2  # bin 1: the first two bins, at the window's scale
    np.testing.assert_allclose(x[1], (first_two - total.mean(axis=(1, 2), keepdims=True))
                               / total.std(axis=(1, 2), keepdims=True), atol=1e-5)
    scaled = small_net.with_config(presentation="cumulative", input_norm="scale", input_scale=0.5)
    np.testing.assert_allclose(np.asarray(prepare_input(scaled, tensor))[0, ..., 0], tensor[:, 0] * 0.5)
    with pytest.raises(ValueError, match="presentation must be one of"):
        small_net.with_config(presentation="sum")


def test_a_polarity_network_is_presented_off_and_on_and_ends_with_the_polarity_image():
    from evvpr.events import SensorSize
    from evvpr.represent import polarity_image, polarity_tensor
    from evvpr.snn.reconstruct import SNNReconstructor

    from ..conftest import make_events

    cnn = build_unet(UNetConfig(widths=(4, 8), in_channels=2), seed=1).eval()
    net = convert(cnn, ConvertConfig(presented_bins=3, steps_per_bin=4, presentation="cumulative", synapse_tau=0.0,
                                     readout=Readout(0.0, "last")))
    assert net.in_channels == 2
    events = make_events(4000, SensorSize(12, 10), rate_hz=2e5, seed=4)  # 20 ms
    t, dt = 10_000, 9_000
    tensor = polarity_tensor(events, t, dt_us=dt, bins=3)  # (T, 2, H, W)
    flat = tensor.reshape(1, 6, 12, 10)  # OFF, ON of bin 0, then of bin 1, ...
    x = np.asarray(prepare_input(net, flat))  # (T, N, H, W, C)
    assert x.shape == (3, 1, 12, 10, 2)
    image = polarity_image(events, t, dt_us=dt)
    np.testing.assert_allclose(np.transpose(x[-1, 0], (2, 0, 1)), image, atol=1e-5)  # what the CNN sees
    total = tensor[:2].sum(axis=0) * 3 / 2  # bin 1: the first two bins, at the window's scale
    full = tensor.sum(axis=0)
    np.testing.assert_allclose(np.transpose(x[1, 0], (2, 0, 1)), (total - full.mean()) / full.std(), atol=1e-5)
    res = simulate(net, flat, mode="rate")
    with torch.no_grad():
        expected = cnn(torch.from_numpy(image[None])).numpy()
    np.testing.assert_allclose(np.asarray(res.outputs[-1]), expected, atol=1e-5)
    assert SNNReconstructor(net, input=InputSpec("polarity_tensor", dt, 3)).input.channels == 6
    with pytest.raises(ValueError, match="takes the polarity_tensor in 3 bin"):
        SNNReconstructor(net, input=InputSpec("event_tensor", dt, 6))  # 6 channels, but not 2 per bin
    with pytest.raises(TensorShapeError, match="T = 3 bins x 2 channels, found 3"):
        simulate(net, tensor.sum(axis=1)[None])


def test_static_presentation_shows_the_cnn_input_of_a_stacked_tensor_in_every_bin():
    from evvpr.events import SensorSize
    from evvpr.snn.reconstruct import SNNReconstructor

    from ..conftest import make_events

    cnn = build_unet(UNetConfig(widths=(4, 8), in_channels=6), seed=1).eval()  # 3 bins x OFF/ON stacked
    net = convert(cnn, ConvertConfig(presented_bins=4, steps_per_bin=2, presentation="static", input_norm="scale",
                                     synapse_tau=0.0, readout=Readout(0.0, "last")))
    assert (net.in_channels, net.tensor_channels) == (6, 6)
    events = make_events(4000, SensorSize(12, 10), rate_hz=2e5, seed=5)
    image = InputSpec("polarity_tensor", 9_000, 3).represent(events, 10_000)  # (6, H, W)
    x = np.asarray(prepare_input(net, image[None]))  # (T, N, H, W, C): the same image in each of the 4 bins
    assert x.shape == (4, 1, 12, 10, 6)
    for i in range(4):
        np.testing.assert_array_equal(np.transpose(x[i, 0], (2, 0, 1)), image)
    res = simulate(net, image[None], mode="rate")
    with torch.no_grad():
        expected = cnn(torch.from_numpy(image[None])).numpy()
    for i in range(4):
        np.testing.assert_allclose(np.asarray(res.outputs[i]), expected, rtol=1e-5, atol=1e-4)  # inputs up to 255
    standardised = np.asarray(prepare_input(net.with_config(input_norm="standardize"), image[None]))[0, 0]
    np.testing.assert_allclose(np.transpose(standardised, (2, 0, 1)), (image - image.mean()) / image.std(),
                               atol=1e-5)
    recon = SNNReconstructor(net, input=InputSpec("polarity_tensor", 9_000, 3))
    assert recon.input.channels == net.in_channels == 6
    assert recon(image[None]).shape == (1, 12, 10)
    with pytest.raises(ValueError, match="takes its CNN's input of 6 channel"):
        SNNReconstructor(net, input=InputSpec("polarity_tensor", 9_000, 4))
    with pytest.raises(TensorShapeError, match="its CNN's input of 6 channel"):
        prepare_input(net, np.concatenate([image, image])[None])


def test_spiking_output_approaches_rate_output():
    # from 8 steps per bin on, the outputs have left their start-up transient (experiments/evreconnet_s
    # writes the whole curve): the spiking readout's error against the rate twin falls with more steps
    net = convert(build_unet(UNetConfig(widths=(4,)), seed=1).eval(), ConvertConfig(presented_bins=2))
    tensor = _tensor((1, 2, 12, 12), seed=3)
    errors = []
    for k in (8, 128):
        spk = simulate(net, tensor, key=jax.random.key(0), steps_per_bin=k).logits
        rate = simulate(net, tensor, mode="rate", steps_per_bin=k).logits
        errors.append(float(jnp.sqrt(jnp.mean((spk - rate) ** 2))))
    assert errors[1] < 0.6 * errors[0], errors


def test_measured_synaptic_events_against_torch_scatter():
    torch.manual_seed(0)
    model = nn.Sequential(nn.Conv2d(1, 3, 3, padding=1), nn.ReLU(), nn.ConvTranspose2d(3, 2, 2, stride=2), nn.ReLU(),
                          nn.Conv2d(2, 4, 3, padding=1, stride=2))
    net = convert(model.eval(), ConvertConfig(presented_bins=2, steps_per_bin=20))
    res = simulate(net, _tensor((1, 2, 9, 8)), key=jax.random.key(1), count=True)
    rows = {r.name: r for r in layer_counts(net, (9, 8), counts=res.counts, steps=res.steps)}
    # every spike reaches each output its kernel covers: scatter the counts with all-ones kernels in torch
    for src, name, conv in (("spikes/1", "2", lambda c: torch.conv_transpose2d(c, torch.ones(3, 2, 2, 2, dtype=torch.float64), stride=2)),
                            ("spikes/3", "4", lambda c: torch.conv2d(c, torch.ones(4, 2, 3, 3, dtype=torch.float64), padding=1, stride=2))):
        spikes = torch.from_numpy(np.transpose(np.asarray(res.counts[src], np.float64), (0, 3, 1, 2)))
        assert float(spikes.sum()) > 0
        assert rows[name].synaptic_events == pytest.approx(float(conv(spikes).sum()), rel=1e-9)
        np.testing.assert_array_equal(np.asarray(res.counts[name]), np.asarray(res.counts[src]))
    assert rows["1"].neurons == 3 * 9 * 8 and rows["3"].neurons == 2 * 18 * 16
    est = energy.estimate(list(rows.values()), "loihi", timesteps=res.steps, mode="measured")
    assert est.total_j > 0


def test_surrogate_gradient_is_the_rate_derivative():
    step = _spiking_rate_grad(SpikingRectifiedLinear, RectifiedLinear, 0.001)
    x = jnp.array([-1.0, 0.3, 2.0])
    state = SpikingRectifiedLinear.init_state((3,))
    params = RectifiedLinearParams(amplitude=1 / 50.0, gain=50.0)
    grad = jax.grad(lambda v: step(v, state, params)[0].sum())(x)
    np.testing.assert_allclose(grad, [0.0, 1.0, 1.0])  # d/dx (1/s) relu(s x)


def test_bad_input(small_net):
    with pytest.raises(TensorShapeError, match="T = 3 bins, found 10"):
        simulate(small_net, _tensor((1, 10, 8, 8)))
    with pytest.raises(TensorShapeError, match=r"\(N, T, H, W\)"):
        simulate(small_net, np.zeros((1, 1, 3, 8, 8), np.float32))
    with pytest.raises(TensorShapeError, match="1 input channel"):
        rate_forward(small_net, np.zeros((1, 2, 8, 8), np.float32))
    with pytest.raises(ValueError, match="mode"):
        simulate(small_net, _tensor((1, 3, 8, 8)), mode="exact")


def test_load_reconstructor_routes_snn_checkpoints_by_path():
    from evvpr.edges.registry import SHIPPED_WEIGHTS, load_reconstructor
    from evvpr.snn.checkpoint import SNN_FORMAT
    from evvpr.snn.reconstruct import SNNReconstructor

    path = SHIPPED_WEIGHTS.with_name("evreconnet_s")
    assert SNN_FORMAT == "evvpr-snn-checkpoint"  # the name evvpr.edges.registry routes on
    assert isinstance(load_reconstructor(path), SNNReconstructor)
    assert not isinstance(load_reconstructor(SHIPPED_WEIGHTS), SNNReconstructor)


def test_rate_gradients_equal_torch():
    """Gradients through the U-Net's convolutions, max pooling and 2x2 transposed
    convolutions (the reshape paths) equal torch's autograd."""
    model = build_unet(UNetConfig(widths=(4, 8)), seed=2).eval()
    net = convert(model)
    x = np.random.default_rng(5).normal(size=(2, 1, 16, 20)).astype(np.float32)
    xt = torch.from_numpy(x)
    (model(xt) ** 2).mean().backward()

    def loss(params):
        return jnp.mean(rate_forward(dataclasses.replace(net, params=params), x) ** 2)

    grads = jax.grad(loss)(net.params)
    for name in ("encoder.0.conv", "encoder.1.conv", "decoder.0.up", "decoder.1.up", "head.2"):
        ref = dict(model.named_parameters())[f"{name}.bias"].grad.numpy()
        np.testing.assert_allclose(np.asarray(grads[name]["bias"]), ref, rtol=1e-4, atol=1e-6)


def test_unrolled_time_loop_equals_the_scan(small_net):
    tensor = _tensor((2, 3, 10, 12), seed=6)
    key = jax.random.key(2)
    runs = [simulate(small_net, tensor, key=key, count=True, record_steps=True, unroll=u) for u in (False, True)]
    for a, b in zip(jax.tree.leaves(runs[0]), jax.tree.leaves(runs[1])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)

    def loss(params, unroll):
        net = dataclasses.replace(small_net, params=params)
        return jnp.mean(simulate(net, tensor, key=key, mode="surrogate", unroll=unroll).logits ** 2)

    grads = [jax.grad(loss)(small_net.params, u) for u in (False, True)]
    for a, b in zip(jax.tree.leaves(grads[0]), jax.tree.leaves(grads[1])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("presentation", ["bins", "static"])
def test_held_first_layer_equals_evaluating_every_step(small_net, presentation):
    # simulate computes the ops that read the input through no neurons once per bin (once per
    # presentation when static); the cell fed the raw input recomputes them at every step
    from evvpr.snn.run import run
    from evvpr.snn.simulation import _held_ops, make_cell

    net = small_net.with_config(presentation=presentation)
    assert [op.name for op in _held_ops(net.program)] == ["pad", "encoder.0.conv"]
    tensor = _tensor((2, 1 if presentation == "static" else 3, 10, 12), seed=8)
    key = jax.random.key(4)
    held = simulate(net, tensor, key=key, count=True)
    x = prepare_input(net, tensor)
    cell = make_cell(net.program, net.config, "spiking", True)
    raw = run(cell, {"input": x}, init_state(net, x.shape[1:4], key=key), (net.params, net.scales),
              steps_per_bin=net.config.steps_per_bin, readout=net.config.readout, step_s=net.config.step_s,
              select=lambda o: o[0], count=lambda o, s, p: o[1])
    np.testing.assert_allclose(np.asarray(held.outputs), np.transpose(np.asarray(raw.outputs), (0, 1, 4, 2, 3)),
                               rtol=1e-6, atol=1e-6)
    for name, counts in raw.counts.items():
        np.testing.assert_allclose(np.asarray(held.counts[name]), np.asarray(counts), rtol=1e-6, err_msg=name)
