"""Checkpoints: exact round trips, and clear errors for corrupted or mismatched files."""

from __future__ import annotations

import json

import pytest
import torch

from evvpr.edges.checkpoint import (
    CheckpointError,
    checkpoint_paths,
    export_checkpoint,
    load_checkpoint,
    read_checkpoint_config,
    save_checkpoint,
)
from evvpr.edges.registry import RECONSTRUCTORS, load_reconstructor
from evvpr.edges.unet import UNetConfig, build_unet
from evvpr.errors import EvvprError, RegistryError
from evvpr.inputs import SHIPPED_INPUT, InputSpec

SMALL = UNetConfig(widths=(4, 8))


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture
def saved(tmp_path):
    model = build_unet(SMALL, seed=5)
    path = save_checkpoint(tmp_path / "model", model, config={"input": {"kind": "event_image", "dt_us": 50_000}})
    return model, path


def test_round_trip_is_exact(saved, tmp_path):
    model, path = saved
    assert path == tmp_path / "model.safetensors"
    assert (tmp_path / "model.json").is_file()
    loaded = load_checkpoint(path)
    assert loaded.architecture == SMALL
    original, restored = model.state_dict(), loaded.model.state_dict()
    assert original.keys() == restored.keys()
    for key in original:
        assert torch.equal(original[key], restored[key]), key
    x = torch.randn(1, 1, 40, 56)
    model.eval()
    with torch.no_grad():
        assert torch.equal(model(x), loaded.model(x))
    # any of the three names works, and the JSON keeps what was given plus the bookkeeping
    assert load_checkpoint(tmp_path / "model").path == path
    config = read_checkpoint_config(tmp_path / "model.json")
    assert config["input"]["dt_us"] == 50_000
    assert config["architecture"] == {"widths": [4, 8], "in_channels": 1, "dropout": 0.1}
    assert len(config["sha256"]) == 64 and "commit" in config["git"]


def test_training_state_round_trip(tmp_path):
    model = build_unet(SMALL, seed=1)
    state = {"optim.0.exp_avg": torch.arange(6.0), "rng.torch": torch.get_rng_state()}
    path = save_checkpoint(tmp_path / "last", model, training_state=state)
    loaded = load_checkpoint(path, training_state=True)
    assert loaded.training_state.keys() == state.keys()
    assert all(torch.equal(loaded.training_state[k], v) for k, v in state.items())
    with pytest.raises(ValueError, match="optim."):
        save_checkpoint(tmp_path / "bad", model, training_state={"moments": torch.zeros(1)})
    exported = export_checkpoint(path, tmp_path / "weights", note="shipped")
    assert read_checkpoint_config(exported)["note"] == "shipped"
    with pytest.raises(CheckpointError, match="weights only"):
        load_checkpoint(exported, training_state=True)


def test_corrupted_weights_raise(saved):
    _, path = saved
    data = bytearray(path.read_bytes())
    data[-3] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="corrupted") as info:
        load_checkpoint(path)
    assert info.value.path == str(path)


def test_unreadable_safetensors_raise_even_with_a_matching_checksum(saved):
    import hashlib

    _, path = saved
    path.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json header")
    json_path = checkpoint_paths(path)[1]
    doc = json.loads(json_path.read_text())
    doc["sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    json_path.write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="not a readable safetensors file"):
        load_checkpoint(path)


def test_mismatched_architecture_raises(saved):
    _, path = saved
    with pytest.raises(CheckpointError, match="expected UNetConfig"):
        load_checkpoint(path, expect=UNetConfig(widths=(4, 8, 16)))
    # A JSON that claims another architecture (checksum kept valid): tensors do not fit.
    json_path = checkpoint_paths(path)[1]
    doc = json.loads(json_path.read_text())
    doc["architecture"]["widths"] = [4, 16]
    json_path.write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match=r"tensor '.*' is \(.*\) torch.float32, the architecture needs"):
        load_checkpoint(path)
    doc["architecture"]["widths"] = [4, 8, 16]
    json_path.write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="missing"):
        load_checkpoint(path)


def test_missing_or_foreign_config_raises(saved, tmp_path):
    _, path = saved
    json_path = checkpoint_paths(path)[1]
    json_path.write_text("{\"format\": \"something-else\"}")
    with pytest.raises(CheckpointError, match="expected format 'evvpr-edge-checkpoint'"):
        load_checkpoint(path)
    json_path.write_text("{truncated")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_checkpoint(path)
    json_path.unlink()
    with pytest.raises(CheckpointError, match="JSON config model.json is missing"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "absent")
    assert issubclass(CheckpointError, EvvprError)


def test_a_checkpoint_path_loads_as_a_reconstructor(saved):
    import numpy as np

    model, path = saved
    recon = load_reconstructor(path)
    assert recon.input == InputSpec("event_image", 50_000, 1)  # bins of an image: 1 when not stored
    assert recon.settings["input"] == {"kind": "event_image", "dt_us": 50_000, "bins": 1}
    x = np.random.default_rng(0).standard_normal((3, 1, 24, 40)).astype(np.float32)
    out = recon(x)
    assert out.shape == (3, 24, 40) and out.dtype == np.float32
    with torch.no_grad():
        expected = torch.sigmoid(model.eval()(torch.from_numpy(x)))[:, 0].numpy()
    np.testing.assert_allclose(out, expected, rtol=0, atol=1e-6)  # channels-last layout: float rounding only


def test_shipped_evreconnet_c_loads_by_name():
    import numpy as np

    from evvpr.edges.registry import SHIPPED_WEIGHTS

    assert checkpoint_paths(SHIPPED_WEIGHTS)[0].stat().st_size < 4 * 2**20  # "a few MB" at most
    recon = load_reconstructor("evreconnet-c")
    assert recon.model.config == UNetConfig(in_channels=12)  # 6 time bins x OFF, ON
    config = read_checkpoint_config(SHIPPED_WEIGHTS)
    # the window it was trained on: t +- 30 ms, the span of events the synthetic worlds simulate
    assert recon.input == InputSpec.from_dict(config["input"]) == SHIPPED_INPUT
    assert recon.settings["input"] == {"kind": "polarity_tensor", "dt_us": 30_000, "bins": 6}
    assert config["command"].startswith("uv run python experiments/train_evreconnet_c/run.py")
    assert not config["has_training_state"]
    out = recon(np.zeros((1, 12, 260, 346), np.float32))
    assert out.shape == (1, 260, 346) and 0 <= out.min() <= out.max() <= 1


def test_registry_names_and_unknown_names():
    assert {"evreconnet-c", "canny-aps"} <= set(RECONSTRUCTORS.names())
    assert RECONSTRUCTORS.get("canny-aps").input == load_reconstructor("canny-aps").input == InputSpec("aps")
    assert RECONSTRUCTORS.get("evreconnet-c").input == load_reconstructor("evreconnet-c").input == SHIPPED_INPUT
    assert RECONSTRUCTORS.get("evreconnet-s").input == load_reconstructor("evreconnet-s").input == SHIPPED_INPUT
    with pytest.raises(RegistryError, match="unknown edge reconstructor .e2vid.; available: .*evreconnet-c.*canny-aps"):
        load_reconstructor("e2vid")
