"""Export: the CNN to ONNX (run by onnxruntime against torch), the spiking network to NIR
(round trip through nir.write / nir.read, weights checked with torch, what NIR cannot express),
and ``evvpr export``."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from torch import nn

from converters import ConvertConfig, convert
from converters.export_common import ExportError
from converters.nir_export import NIRUnsupportedError, to_nir, write_nir
from converters.onnx_export import to_onnx
from evvpr import cli
from evvpr.edges.checkpoint import load_checkpoint, save_checkpoint
from evvpr.edges.registry import SHIPPED_WEIGHTS
from evvpr.edges.unet import UNetConfig, build_unet
from evvpr.errors import DestinationExistsError
from evvpr.inputs import InputSpec
from evvpr.snn.rate import activations, rate_forward

nir = pytest.importorskip("nir")
onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")
pytest.importorskip("onnxscript")

F = torch.nn.functional
UNET_OPS_NIR_CANNOT = {"ConvTranspose", "Concat", "Pool(max)"}


def _images(shape, seed=0):
    return np.random.default_rng(seed).standard_normal(shape).astype(np.float32)


def _torch(model, x):
    with torch.no_grad():
        return model(torch.from_numpy(x)).numpy()


def _nchw(a):
    return np.transpose(np.asarray(a), (0, 3, 1, 2))


# ==================================================================== ONNX


@pytest.fixture(scope="module")
def shipped_onnx(tmp_path_factory):
    model = load_checkpoint(SHIPPED_WEIGHTS).model
    path = tmp_path_factory.mktemp("onnx") / "evreconnet_c.onnx"
    assert to_onnx(model, path) == path
    return model, path


def test_onnx_runs_at_every_size_as_torch(shipped_onnx):
    model, path = shipped_onnx
    onnx.checker.check_model(str(path), full_check=True)
    proto = onnx.load(str(path))

    def dims(info):
        return [d.dim_param or d.dim_value for d in info.type.tensor_type.shape.dim]

    channels = model.config.in_channels  # the shipped network's input (2: the polarity image)
    assert dims(proto.graph.input[0]) == ["batch", channels, "height", "width"]
    assert dims(proto.graph.output[0]) == ["batch", 1, "height", "width"]
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["image"]
    for i, (h, w) in enumerate([(260, 346), (180, 240), (480, 640)]):
        x = _images((2 if i == 1 else 1, channels, h, w), seed=i)
        (out,) = session.run(None, {"image": x})
        assert out.shape == (x.shape[0], 1, h, w)
        np.testing.assert_allclose(out, _torch(model, x), rtol=0, atol=1e-4)


def test_onnx_static_export_and_failures_leave_no_file(tmp_path, monkeypatch):
    class Broken(nn.Module):
        def forward(self, x):
            raise RuntimeError("this model cannot run")

    out = tmp_path / "m.onnx"
    with pytest.raises(ExportError, match="failed for Broken: RuntimeError: this model cannot run"):
        to_onnx(Broken(), out, example_shape=(1, 1, 8, 8))
    assert list(tmp_path.iterdir()) == []

    tiny = build_unet(UNetConfig(widths=(2,)), seed=1).eval()
    assert to_onnx(tiny, out, example_shape=(1, 1, 9, 7), dynamic=False) == out
    dims = onnx.load(str(out)).graph.input[0].type.tensor_type.shape.dim
    assert [d.dim_value for d in dims] == [1, 1, 9, 7]
    x = _images((1, 1, 9, 7), seed=6)
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    np.testing.assert_allclose(session.run(None, {"image": x})[0], _torch(tiny, x), rtol=0, atol=1e-5)
    before = out.read_bytes()

    with pytest.raises(DestinationExistsError):
        to_onnx(tiny, out)

    def reject(*args, **kwargs):
        raise onnx.checker.ValidationError("injected fault")

    monkeypatch.setattr(onnx.checker, "check_model", reject)  # fails after the new file was written
    with pytest.raises(ExportError, match="onnx.checker rejects .*injected fault"):
        to_onnx(tiny, out, example_shape=(1, 1, 5, 5), dynamic=False, overwrite=True)
    assert list(tmp_path.iterdir()) == [out] and out.read_bytes() == before


def test_onnx_bad_arguments(tmp_path):
    out = tmp_path / "m.onnx"
    tiny = build_unet(UNetConfig(widths=(2,)), seed=0)
    with pytest.raises(TypeError, match="torch.nn.Module, found str"):
        to_onnx("evreconnet-c", out)
    with pytest.raises(ExportError, match="four positive integers"):
        to_onnx(tiny, out, example_shape=(1, 1, 0, 8))
    with pytest.raises(ExportError, match="3 channel.*takes 1"):
        to_onnx(tiny, out, example_shape=(1, 3, 8, 8))
    with torch.no_grad():
        tiny.head[2].bias[0] = float("inf")
    with pytest.raises(ExportError, match=r"'head\.2\.bias' has 1 non-finite"):
        to_onnx(tiny, out)
    assert list(tmp_path.iterdir()) == []


# ===================================================================== NIR


def _small_cnn():
    torch.manual_seed(0)
    return nn.Sequential(
        nn.Conv2d(1, 4, 3, padding=1), nn.ReLU(), nn.AvgPool2d(2),
        nn.Conv2d(4, 6, 3, stride=2, padding=1), nn.ReLU(), nn.AvgPool2d(3, stride=1, padding=1),
        nn.Conv2d(6, 1, 1),
    ).eval()


@pytest.fixture(scope="module")
def small_net():
    return convert(_small_cnn(), ConvertConfig(max_rate=200.0))


def _types(graph):
    out = {}
    for node in graph.nodes.values():
        out[type(node).__name__] = out.get(type(node).__name__, 0) + 1
    return out


ARRAYS = ("weight", "bias", "stride", "padding", "dilation", "groups", "input_shape", "r", "v_threshold", "v_reset",
          "tau", "v_leak", "scale", "kernel_size")


def test_nir_export_round_trips(small_net, tmp_path):
    export = to_nir(small_net, image_size=(12, 16))
    assert export.complete and export.unsupported == () and export.skipped == ()
    assert export.input_shape == (1, 12, 16)
    assert _types(export.graph) == {"Input": 1, "Conv2d": 3, "IF": 2, "LI": 3, "AvgPool2d": 1, "SumPool2d": 1,
                                    "Scale": 1, "Output": 1}
    path = tmp_path / "small.nir"
    assert write_nir(export, path) is export
    back = nir.read(str(path))
    assert set(back.nodes) == set(export.graph.nodes)
    assert sorted(map(tuple, back.edges)) == sorted(export.graph.edges)
    compared = 0
    for name, node in export.graph.nodes.items():
        other = back.nodes[name]
        assert type(other) is type(node)
        for field in ARRAYS:
            if hasattr(node, field):
                np.testing.assert_array_equal(np.asarray(getattr(other, field)), np.asarray(getattr(node, field)),
                                              err_msg=f"{name}.{field}")
                compared += 1
    assert compared > 30
    assert back.nodes["1"].metadata["evvpr_reset"] == "subtract"
    assert back.metadata["neuron"] == "spiking_rectified_linear" and bool(back.metadata["complete"])


def test_nir_conv_weights_reproduce_the_network(small_net):
    x = _images((1, 1, 12, 16), seed=3)
    graph = to_nir(small_net, image_size=(12, 16)).graph
    acts = activations(small_net, x)
    convs = [op for op in small_net.program if type(op).__name__ == "Conv"]
    assert len(convs) == 3
    for op in convs:
        node = graph.nodes[op.name]
        assert isinstance(node, nir.Conv2d)
        y = F.conv2d(torch.tensor(_nchw(acts[op.src])), torch.tensor(node.weight), torch.tensor(node.bias),
                     stride=tuple(node.stride), padding=tuple(node.padding),
                     dilation=tuple(node.dilation), groups=int(node.groups))
        np.testing.assert_allclose(y.numpy(), _nchw(acts[op.name]), rtol=0, atol=1e-5)


def _steady_state(graph, x):
    """The graph's response to a constant input once every node has settled, from NIR's equations:
    IF fires at R I / (v_threshold - v_reset) Hz for R I > 0 (never below), LI settles at v_leak + R I."""
    def t(a):
        return torch.tensor(np.asarray(a, np.float32))

    values = {"input": torch.from_numpy(x)}
    pending = list(graph.edges)
    while pending:
        for edge in list(pending):
            src, dst = edge
            if src not in values:
                continue
            node, v = graph.nodes[dst], values[src]
            if isinstance(node, nir.Conv2d):
                v = F.conv2d(v, t(node.weight), t(node.bias), stride=tuple(node.stride),
                             padding=tuple(int(p) for p in node.padding), dilation=tuple(node.dilation),
                             groups=int(node.groups))
            elif isinstance(node, nir.IF):
                v = torch.clamp(t(node.r) * v, min=0) / (t(node.v_threshold) - t(node.v_reset))
            elif isinstance(node, nir.LI):
                v = t(node.v_leak) + t(node.r) * v
            elif isinstance(node, nir.AvgPool2d):
                v = F.avg_pool2d(v, tuple(node.kernel_size), tuple(node.stride), tuple(node.padding))
            elif isinstance(node, nir.SumPool2d):
                v = F.avg_pool2d(v, tuple(node.kernel_size), tuple(node.stride), tuple(node.padding),
                                 divisor_override=1)
            elif isinstance(node, nir.Scale):
                v = t(node.scale) * v
            else:
                assert isinstance(node, nir.Output), type(node)
            values[dst] = v
            pending.remove(edge)
    return values


def test_nir_graph_steady_state_is_the_cnn(small_net):
    x = _images((1, 1, 12, 16), seed=4)
    values = _steady_state(to_nir(small_net, image_size=(12, 16)).graph, x)
    np.testing.assert_allclose(values["output"].numpy(), np.asarray(rate_forward(small_net, x)), rtol=0, atol=1e-4)
    np.testing.assert_allclose(values["output"].numpy(), _torch(_small_cnn(), x), rtol=0, atol=1e-4)


def test_nir_neuron_and_pool_variants():
    cnn = _small_cnn()
    lif = to_nir(convert(cnn, ConvertConfig(neuron="lif", neuron_params=(("tau_rc", 0.03),))), image_size=(8, 8))
    node = lif.graph.nodes["1"]
    assert isinstance(node, nir.LIF)
    np.testing.assert_allclose(node.tau, 0.03)
    np.testing.assert_allclose(node.r, 100.0)
    assert node.metadata["evvpr_tau_ref"] == pytest.approx(0.002)
    assert any("no refractory period (tau_ref = 0.002 s)" in n for n in lif.notes)

    bare = to_nir(convert(cnn, ConvertConfig(synapse_tau=0.0, max_rate=50.0)), image_size=(8, 8)).graph
    assert isinstance(bare.nodes["1.amplitude"], nir.Scale)
    np.testing.assert_allclose(bare.nodes["1.amplitude"].scale, 1 / 50.0)

    with pytest.raises(NIRUnsupportedError, match=r"Neurons\(rectified_linear\) '1', '4': rate neurons") as info:
        to_nir(convert(cnn, ConvertConfig(neuron="rectified_linear")), image_size=(8, 8))
    assert [u.name for u in info.value.unsupported] == ["1", "4"]

    pooled = nn.Sequential(nn.Conv2d(1, 2, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2), nn.Conv2d(2, 1, 1))
    with pytest.raises(NIRUnsupportedError, match=r"Pool\(max\) '2': NIR has no max-pooling node"):
        to_nir(convert(pooled), image_size=(8, 8))
    assert to_nir(convert(pooled, ConvertConfig(pool="avg")), image_size=(8, 8)).complete

    grouped = nn.Sequential(nn.Conv2d(1, 2, 1), nn.ReLU(), nn.Conv2d(2, 2, 3, groups=2))
    with pytest.raises(NIRUnsupportedError, match=r"Conv '2': grouped convolution"):
        to_nir(convert(grouped), image_size=(8, 8))


@pytest.fixture(scope="module")
def unet_net():
    return convert(load_checkpoint(SHIPPED_WEIGHTS).model)


def test_unet_strict_names_every_op_nir_cannot_express(unet_net):
    with pytest.raises(NIRUnsupportedError) as info:
        to_nir(unet_net, image_size=(30, 40))
    kinds = {u.kind for u in info.value.unsupported}
    assert kinds == UNET_OPS_NIR_CANNOT | {"PadTo", "CropTo"}
    message = str(info.value)
    for u in info.value.unsupported:
        assert repr(u.name) in message
    assert "ConvTranspose" in message and "Concat" in message and "Pool(max)" in message
    assert len(info.value.unsupported) == 14 and "\n" not in message
    with pytest.raises(NIRUnsupportedError) as info:  # at a multiple of 16, padding and cropping do nothing
        to_nir(unet_net, image_size=(32, 48))
    assert {u.kind for u in info.value.unsupported} == UNET_OPS_NIR_CANNOT


def test_unet_partial_export(unet_net, tmp_path):
    export = to_nir(unet_net, strict=False, image_size=(30, 40))
    assert not export.complete and export.input_shape == (unet_net.in_channels, 32, 48)
    assert {u.kind for u in export.unsupported} == UNET_OPS_NIR_CANNOT | {"PadTo", "CropTo"}
    assert set(export.graph.nodes) == {"input", "encoder.0.conv", "encoder.0.relu", "encoder.0.relu.synapse",
                                       "output.encoder.0.relu"}
    assert "head.2" in export.skipped and "encoder.1.conv" in export.skipped
    assert any("zero-padded at the bottom and right from 30x40 to 32x48" in n for n in export.notes)
    path = tmp_path / "partial.nir"
    write_nir(export, path)
    assert set(nir.read(str(path)).nodes) == set(export.graph.nodes)

    avg = convert(load_checkpoint(SHIPPED_WEIGHTS).model, ConvertConfig(pool="avg"))
    export = to_nir(avg, strict=False, image_size=(32, 48))
    assert {u.kind for u in export.unsupported} == {"ConvTranspose", "Concat"}
    assert isinstance(export.graph.nodes["encoder.3.pool"], nir.AvgPool2d)
    assert isinstance(export.graph.nodes["decoder.0.relu"], nir.IF)
    assert "output.decoder.0.relu" in export.graph.nodes and "decoder.1.conv" in export.skipped


def test_nir_bad_inputs(small_net, unet_net, tmp_path):
    with pytest.raises(TypeError, match="converters.convert"):
        to_nir(_small_cnn())
    params = {k: dict(v) for k, v in small_net.params.items()}
    params["3"]["weight"] = params["3"]["weight"].at[0, 0, 0, 0].set(np.nan)
    with pytest.raises(ExportError, match=r"layer '3': weight has 1 non-finite"):
        to_nir(dataclasses.replace(small_net, params=params), image_size=(8, 8))
    with pytest.raises(ExportError, match="two positive integers"):
        to_nir(small_net, image_size=(0, 8))
    out = tmp_path / "x.nir"
    with pytest.raises(TypeError, match="NIRExport or an evvpr.snn.network.Network"):
        write_nir("x", out)
    with pytest.raises(NIRUnsupportedError):
        write_nir(unet_net, out, image_size=(16, 16))
    assert list(tmp_path.iterdir()) == []
    write_nir(small_net, out, image_size=(8, 8))
    with pytest.raises(DestinationExistsError):
        write_nir(small_net, out, image_size=(8, 8))
    write_nir(small_net, out, image_size=(12, 16), overwrite=True)
    assert nir.read(str(out)).nodes["input"].input_type["input"].tolist() == [1, 12, 16]


# ===================================================================== CLI


def test_cli_export_onnx_and_partial_nir(tmp_path, capsys):
    tiny = build_unet(UNetConfig(widths=(4, 8)), seed=2).eval()
    checkpoint = save_checkpoint(tmp_path / "tiny", tiny, config={"input": InputSpec("event_image", 30_000)})
    out = tmp_path / "tiny.onnx"  # traced at 20x24, a multiple of 4: no padding there, yet it must run at 33x17
    assert cli.main(["export", str(checkpoint), str(out), "--format", "onnx", "--size", "20x24"]) == 0
    assert f"wrote {out}: ONNX" in capsys.readouterr().out
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    x = _images((1, 1, 33, 17), seed=5)
    np.testing.assert_allclose(session.run(None, {"image": x})[0], _torch(tiny, x), rtol=0, atol=1e-4)

    out = tmp_path / "c.nir"
    assert cli.main(["export", "evreconnet-c", str(out), "--partial", "--size", "30x40"]) == 0
    printed = capsys.readouterr().out
    assert f"wrote {out}: NIR graph" in printed and "partial" in printed
    for line in ("ConvTranspose decoder.0.up, decoder.1.up, decoder.2.up, decoder.3.up: NIR 1.0 has no",
                 "Concat decoder.0.cat, decoder.1.cat", "Pool(max) encoder.0.pool, encoder.1.pool",
                 "left out as they depend on those: encoder.1.conv"):
        assert line in printed
    assert "encoder.0.conv" in nir.read(str(out)).nodes


def test_cli_export_errors_are_one_line(tmp_path, capsys):
    out = tmp_path / "s.nir"
    assert cli.main(["export", "evreconnet-s", str(out), "--format", "nir", "--size", "16x16"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("evvpr: error: cannot express") and "\n" not in err
    assert "ConvTranspose" in err and "Concat" in err and "Pool(max)" in err and "--partial" in err
    assert cli.main(["export", "no-such-model", str(tmp_path / "m.onnx")]) == 1
    err = capsys.readouterr().err.strip()
    assert "unknown edge reconstructor 'no-such-model'" in err and "evreconnet-c" in err and "\n" not in err
    assert cli.main(["export", "evreconnet-s", str(tmp_path / "m.onnx")]) == 1
    assert "spiking network; ONNX export takes the CNN" in capsys.readouterr().err
    assert cli.main(["export", "evreconnet-c", str(tmp_path / "m.txt")]) == 1
    assert "pass --format onnx|nir" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
