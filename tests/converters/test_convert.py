"""Torch CNN -> JAX network: exact weight transfer against torch, the type registry, bad layers."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from converters import CONVERTERS, ConversionError, ConvertConfig, convert
from converters.normalize import data_scales, scale_firing_rates
from evvpr.edges.unet import EdgeUNet, UNetConfig, build_unet
from evvpr.errors import RegistryError
from evvpr.snn.rate import rate_forward


def _torch(model, x):
    with torch.no_grad():
        return model(torch.from_numpy(x)).numpy()


def _images(shape, seed=0):
    return np.random.default_rng(seed).standard_normal(shape).astype(np.float32)


@pytest.mark.parametrize("hw", [(37, 45), (5, 3)])
def test_unet_rate_network_equals_torch(hw):
    model = build_unet(UNetConfig(widths=(4, 8, 8)), seed=3).eval()
    x = _images((2, 1, *hw))
    out = np.asarray(rate_forward(convert(model), x))
    np.testing.assert_allclose(out, _torch(model, x), rtol=0, atol=1e-5)


def test_unet_rate_network_equals_torch_at_sensor_size():
    model = build_unet(UNetConfig(), seed=0).eval()  # the shipped architecture, (8, 16, 32, 64)
    x = _images((1, 1, 260, 346), seed=1)
    ref = _torch(model, x)
    out = np.asarray(rate_forward(convert(model), x))
    assert out.shape == (1, 1, 260, 346)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-5)


@pytest.mark.parametrize(
    "layer",
    [
        nn.Conv2d(3, 4, 3, stride=2, padding=1),
        nn.Conv2d(4, 6, (3, 5), padding=(0, 2), dilation=(2, 1), groups=2, bias=False),
        nn.Conv2d(3, 4, 3, padding="same"),
        nn.ConvTranspose2d(3, 4, 2, stride=2),
        nn.ConvTranspose2d(4, 6, 3, stride=2, padding=1, output_padding=1, groups=2),
        nn.ConvTranspose2d(3, 2, (3, 4), stride=(1, 3), padding=(2, 0), dilation=(1, 2), bias=False),
    ],
    ids=["conv_s2", "conv_group_dil", "conv_same", "convt_2x2", "convt_group_outpad", "convt_croppad_dil"],
)
def test_layer_weights_exact(layer):
    torch.manual_seed(0)
    for p in layer.parameters():
        nn.init.normal_(p)
    model = nn.Sequential(layer)
    x = _images((2, layer.in_channels, 11, 13), seed=2)
    np.testing.assert_allclose(np.asarray(rate_forward(convert(model), x)), _torch(model, x), rtol=1e-5, atol=1e-5)


def test_pooling_relu_dropout_sequential():
    torch.manual_seed(1)
    model = nn.Sequential(nn.Conv2d(1, 4, 3, padding=1), nn.ReLU(), nn.MaxPool2d(3, stride=2, padding=1),
                          nn.Dropout(0.5), nn.Conv2d(4, 2, 1), nn.AvgPool2d(2), nn.Identity())
    model.train()  # dropout is removed by conversion: it equals the eval-mode CNN
    x = _images((2, 1, 12, 14))
    out = np.asarray(rate_forward(convert(model), x))
    np.testing.assert_allclose(out, _torch(model.eval(), x), rtol=0, atol=1e-5)


@pytest.mark.parametrize("pool", [nn.MaxPool2d(2), nn.AvgPool2d(2), nn.MaxPool2d((2, 3))], ids=["max2", "avg2", "max2x3"])
@pytest.mark.parametrize("size", [(12, 18), (11, 13)], ids=["tiles", "remainder"])
def test_pooling_disjoint_windows(pool, size):
    """Disjoint windows take the reshape path, sizes with a remainder the general one."""
    model = nn.Sequential(nn.Conv2d(1, 3, 3, padding=1), nn.ReLU(), pool, nn.Conv2d(3, 2, 1))
    torch.manual_seed(3)
    x = _images((2, 1, *size), seed=4)
    np.testing.assert_allclose(np.asarray(rate_forward(convert(model.eval()), x)), _torch(model, x), rtol=0, atol=1e-5)


def test_max_pool_as_average_pool():
    model = build_unet(UNetConfig(widths=(4, 8)), seed=5).eval()
    twin = build_unet(UNetConfig(widths=(4, 8)), seed=5).eval()
    for block in twin.encoder:
        block.pool = nn.AvgPool2d(2)
    x = _images((1, 1, 20, 24))
    out = np.asarray(rate_forward(convert(model, ConvertConfig(pool="avg")), x))
    np.testing.assert_allclose(out, _torch(twin, x), rtol=0, atol=1e-5)
    assert not np.allclose(out, _torch(model, x), atol=1e-3)  # it is a different network


def test_lookup_follows_the_class_hierarchy():
    class MyConv(nn.Conv2d):
        pass

    class MyUNet(EdgeUNet):  # same forward: converted as an EdgeUNet
        pass

    assert CONVERTERS.lookup(MyConv).layer_type is nn.Conv2d
    model = MyUNet(UNetConfig(widths=(4,)))
    x = _images((1, 1, 6, 7))
    np.testing.assert_allclose(np.asarray(rate_forward(convert(model.eval()), x)), _torch(model, x), atol=1e-5)


def test_unconvertible_layer_is_named():
    model = nn.Sequential(nn.Conv2d(1, 2, 3), nn.Sequential(nn.ReLU(), nn.BatchNorm2d(2)))
    with pytest.raises(ConversionError, match=r"'1\.1' of type BatchNorm2d.*convertible types: .*Conv2d"):
        convert(model)
    with pytest.raises(ConversionError, match="LeakyReLU"):
        convert(nn.Sequential(nn.Conv2d(1, 2, 3), nn.LeakyReLU()))
    with pytest.raises(ConversionError, match="padding_mode='reflect'"):
        convert(nn.Sequential(nn.Conv2d(1, 2, 3, padding=1, padding_mode="reflect")))

    class Changed(EdgeUNet):
        def forward(self, x):
            return super().forward(x) * 2

    with pytest.raises(ConversionError, match="overrides EdgeUNet.forward"):
        convert(Changed(UNetConfig(widths=(4,))))


def test_non_finite_weights_raise():
    model = build_unet(UNetConfig(widths=(4, 8)), seed=0)
    with torch.no_grad():
        model.decoder[0].conv.weight[0, 0, 1, 1] = float("nan")
    with pytest.raises(ConversionError, match=r"'decoder\.0\.conv': weight has 1 non-finite"):
        convert(model)


def test_registry_rules():
    spec = CONVERTERS.lookup(nn.Conv2d)
    assert spec.name in CONVERTERS.names()
    with pytest.raises(RegistryError, match="already registered"):
        CONVERTERS.register(spec)
    with pytest.raises(RegistryError, match="available: .*Conv2d"):
        CONVERTERS.get("no-such-converter")
    assert CONVERTERS.lookup(nn.LSTM) is None


def test_options_validated():
    with pytest.raises(RegistryError, match="unknown neuron model"):
        ConvertConfig(neuron="izhikevich")
    with pytest.raises(ValueError, match="pool"):
        ConvertConfig(pool="min")
    with pytest.raises(ValueError, match="presentation"):
        ConvertConfig(presentation="reversed")
    assert convert(nn.Sequential(nn.Conv2d(1, 1, 1)), ConvertConfig(presentation="cumulative")).config.presentation \
        == "cumulative"
    with pytest.raises(ValueError, match="has no parameters"):
        ConvertConfig(neuron="spiking_rectified_linear", neuron_params=(("tau_rc", 0.02),))
    with pytest.raises(ValueError, match="needs sample"):
        convert(nn.Sequential(nn.Conv2d(1, 1, 1)), ConvertConfig(normalization="data"))


def test_defaults_follow_the_paper():
    net = convert(build_unet(UNetConfig(widths=(4,)), seed=0))
    assert net.config.neuron == "spiking_rectified_linear"
    assert net.config.synapse_tau == 0.010
    assert {float(v) for v in net.scales.values()} == {100.0}
    assert [type(op).__name__ for op in net.program] == [
        "PadTo", "Conv", "Neurons", "Pool", "Conv", "Neurons", "ConvTranspose", "Concat", "Conv", "Neurons",
        "Conv", "CropTo"]


def test_data_normalisation_against_torch_activations():
    model = build_unet(UNetConfig(widths=(4, 8)), seed=2).eval()
    x = _images((3, 1, 24, 20), seed=4)
    acts = {}
    hooks = [m.register_forward_hook(lambda mod, i, o, n=n: acts.__setitem__(n, o.detach().numpy()))
             for n, m in model.named_modules() if isinstance(m, nn.ReLU)]
    _torch(model, x)
    for h in hooks:
        h.remove()
    net = convert(model, ConvertConfig(normalization="data", percentile=99.0, max_rate=250.0), sample=x)
    assert net.config.normalization == "data"
    for name, a in acts.items():
        expected = 250.0 / np.percentile(a[a > 0], 99.0)
        np.testing.assert_allclose(float(net.scales[name]), expected, rtol=1e-4)
    np.testing.assert_allclose(float(net.scales["input"]), 250.0 / np.percentile(np.abs(x), 99.0), rtol=1e-4)
    # rate scaling leaves the rate network's function unchanged (NengoDL's scale_firing_rates)
    np.testing.assert_allclose(np.asarray(rate_forward(net, x)), _torch(model, x), atol=1e-5)
    scaled = scale_firing_rates(net, 1000.0)
    assert {float(v) for v in scaled.scales.values()} == {1000.0}
    np.testing.assert_allclose(np.asarray(rate_forward(scaled, x)), _torch(model, x), atol=1e-5)
    assert data_scales(net, x, percentile=99.0, max_rate=250.0).keys() == net.scales.keys()
