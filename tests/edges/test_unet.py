"""Ev-ReconNet-C U-Net: shapes, layers, padding, overfitting, errors."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from evvpr.edges.unet import (
    EdgeUNet,
    InputShapeError,
    UNetConfig,
    build_unet,
    count_parameters,
    layer_summary,
    macs,
    pad_amounts,
)
from evvpr.errors import EvvprError

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.mark.parametrize("height, width", [(260, 346), (180, 240), (480, 640), (1, 1), (37, 53)])
def test_any_input_size_gives_same_size_logits(height, width):
    model = build_unet(UNetConfig(widths=(4, 4, 4, 4)), seed=0).eval()
    with torch.no_grad():
        out = model(torch.randn(1, 1, height, width))
    assert out.shape == (1, 1, height, width)
    assert torch.isfinite(out).all()


def test_default_model_handles_the_sensor_sizes_of_the_issue():
    model = build_unet(seed=0).eval()
    with torch.no_grad():
        for height, width in [(260, 346), (180, 240), (480, 640)]:
            assert model(torch.randn(2, 1, height, width)).shape == (2, 1, height, width)


def test_padding_is_zero_padding_and_cropped_back():
    """A 260x346 input gives exactly the top-left of the output of its zero-padded 272x352 copy."""
    assert pad_amounts(260, 346, 16) == (12, 6)
    model = build_unet(seed=3).eval()
    x = torch.randn(1, 1, 260, 346)
    with torch.no_grad():
        direct = model(x)
        padded = model(F.pad(x, (0, 6, 0, 12)))
    torch.testing.assert_close(direct, padded[..., :260, :346], rtol=0, atol=0)


def test_only_layers_a_spiking_converter_maps():
    model = build_unet(seed=0)
    allowed = {"Conv2d", "ConvTranspose2d", "MaxPool2d", "ReLU", "Dropout"}
    kinds = {kind for _, kind in layer_summary(model)}
    assert kinds == allowed
    # Paper: 4 encoder blocks (conv 3x3 pad 1, ReLU, pool 2x2, dropout 0.1) and 4 decoder blocks.
    assert len(model.encoder) == 4 and len(model.decoder) == 4
    for block in model.encoder:
        assert block.conv.kernel_size == (3, 3) and block.conv.padding == (1, 1)
        assert block.pool.kernel_size == 2 and block.drop.p == pytest.approx(0.1)
    for block in model.decoder:
        assert block.conv.kernel_size == (3, 3) and block.drop.p == pytest.approx(0.1)
        assert isinstance(block.up, nn.ConvTranspose2d) and block.up.stride == (2, 2)
    convs = [m for m in model.head if isinstance(m, nn.Conv2d)]
    assert len(convs) == 2 and convs[-1].out_channels == 1


def test_parameter_count_and_macs_match_hand_counts():
    model = build_unet(seed=0)
    # Hand count of the default (8, 16, 32, 64) network: weights + biases of each layer.
    conv = lambda ci, co, k: ci * co * k * k + co  # noqa: E731
    expected = (
        conv(1, 8, 3) + conv(8, 16, 3) + conv(16, 32, 3) + conv(32, 64, 3)      # encoder
        + conv(64, 64, 3) + conv(64, 64, 2) + conv(128, 32, 3) + conv(32, 32, 2)  # decoder, deepest first
        + conv(64, 16, 3) + conv(16, 16, 2) + conv(32, 8, 3) + conv(8, 8, 2)
        + conv(16, 8, 3) + conv(8, 1, 1)                                          # head
    )
    assert count_parameters(model) == expected == 132_801
    # MACs of one 16x16 input (no padding) by hand: conv layers at their resolutions.
    c = UNetConfig()
    by_hand = (
        9 * 1 * 8 * 256 + 9 * 8 * 16 * 64 + 9 * 16 * 32 * 16 + 9 * 32 * 64 * 4
        + 9 * 64 * 64 * 1 + 64 * 64 * 4 + 9 * 128 * 32 * 4 + 32 * 32 * 16
        + 9 * 64 * 16 * 16 + 16 * 16 * 64 + 9 * 32 * 8 * 64 + 8 * 8 * 256
        + 9 * 16 * 8 * 256 + 8 * 256
    )
    assert macs(c, 16, 16) == by_hand


def test_same_seed_same_weights_and_different_seed_differs():
    a, b, c = build_unet(seed=7), build_unet(seed=7), build_unet(seed=8)
    for (name, pa), pb, pc in zip(a.state_dict().items(), b.state_dict().values(), c.state_dict().values()):
        assert torch.equal(pa, pb), name
    assert any(not torch.equal(pa, pc) for pa, pc in zip(a.parameters(), c.parameters()))
    # building never touches torch's global random state
    state = torch.get_rng_state()
    build_unet(seed=1)
    assert torch.equal(state, torch.get_rng_state())


def test_tiny_model_overfits_one_batch():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 1, 32, 32, generator=g)
    y = (x > 1.0).float()  # a target the network can represent
    model = build_unet(UNetConfig(widths=(8, 16), dropout=0.0), seed=0)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(60):
        loss = F.binary_cross_entropy_with_logits(model(x), y)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < losses[0] / 10


def test_dropout_is_active_in_training_only():
    model = build_unet(seed=0)
    x = torch.randn(1, 1, 32, 32)
    model.eval()
    with torch.no_grad():
        assert torch.equal(model(x), model(x))
    probs = model.predict(x)
    assert probs.min() >= 0 and probs.max() <= 1
    model.train()
    torch.manual_seed(0)
    with torch.no_grad():
        assert not torch.equal(model(x), model(x))


def test_wrong_channel_count_and_rank_raise_clear_errors():
    model = build_unet(seed=0)
    with pytest.raises(InputShapeError, match=r"takes 1 input channel\(s\), found 2"):
        model(torch.zeros(1, 2, 32, 32))
    with pytest.raises(InputShapeError, match=r"\(N, 1, H, W\), found \(32, 32\)"):
        model(torch.zeros(32, 32))
    assert issubclass(InputShapeError, EvvprError)
    tensor_model = EdgeUNet(UNetConfig(in_channels=10))
    assert tensor_model(torch.zeros(1, 10, 16, 16)).shape == (1, 1, 16, 16)


def test_config_validation_and_round_trip():
    config = UNetConfig(widths=[4, 8, 16], in_channels=2, dropout=0.2)
    assert config.widths == (4, 8, 16) and config.depth == 3 and config.multiple == 8
    assert UNetConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ValueError, match="widths"):
        UNetConfig(widths=())
    with pytest.raises(ValueError, match="dropout"):
        UNetConfig(dropout=1.0)
    with pytest.raises(ValueError, match="unknown UNetConfig fields"):
        UNetConfig.from_dict({"widths": [4], "kernel": 5})
    with pytest.raises(Exception):
        config.widths = (1,)  # frozen


def test_exported_graph_holds_only_mappable_operations():
    """torch.export of the whole forward pass: the same output, and no operation beyond
    convolutions, pooling, ReLU, dropout, concatenation and the pad/crop to 2^depth."""
    model = build_unet(seed=0).eval()
    x = torch.randn(1, 1, 260, 346)
    exported = torch.export.export(model, (x,))
    with torch.no_grad():
        torch.testing.assert_close(exported.module()(x), model(x), rtol=0, atol=0)
    ops = {str(node.target).split(".")[1] for node in exported.graph.nodes if node.op == "call_function"}
    assert ops <= {"conv2d", "conv_transpose2d", "max_pool2d", "relu", "dropout", "cat", "pad", "slice"}
    assert {"conv2d", "conv_transpose2d", "max_pool2d", "relu", "cat"} <= ops
