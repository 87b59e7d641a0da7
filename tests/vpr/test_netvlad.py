"""NetVLAD: the layer against an independent numpy transcription of its definition,
cluster initialisation, PCA-whitening, preprocessing, VGG16 weights and checkpoints."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from evvpr.errors import EvvprError
from evvpr.vpr.netvlad import (
    NetVLAD,
    NotFittedError,
    assignment_alpha,
    build_netvlad,
    build_netvlad_small,
    kmeans_clusters,
    load_netvlad,
    pca_whitening,
    preprocess,
    vgg16_backbone,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def vlad_numpy(x: np.ndarray, centroids: np.ndarray, alpha: float) -> np.ndarray:
    """NetVLAD of one (C, h, w) feature map, from the paper's equations, in float64."""
    f = x.reshape(x.shape[0], -1).T.astype(np.float64)  # N, C
    c = centroids.astype(np.float64)
    d2 = ((f[:, None, :] - c[None]) ** 2).sum(-1)  # N, K
    logits = -alpha * d2
    a = np.exp(logits - logits.max(1, keepdims=True))
    a /= a.sum(1, keepdims=True)
    v = np.einsum("nk,nkc->kc", a, f[:, None, :] - c[None])
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v = v.ravel()
    return v / np.linalg.norm(v)


def test_layer_equals_the_definition():
    rng = np.random.default_rng(0)
    k, c = 8, 16
    x = rng.normal(size=(3, c, 5, 7)).astype(np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    centroids = rng.normal(size=(k, c)).astype(np.float32) * 0.3
    layer = NetVLAD(k, c)
    layer.initialise(centroids, 4.0)
    got = layer(torch.from_numpy(x)).detach().numpy()
    for i in range(3):
        np.testing.assert_allclose(got[i], vlad_numpy(x[i], centroids, 4.0), atol=2e-5)
    np.testing.assert_allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-6)


def test_kmeans_finds_separated_blobs_and_alpha_gives_ratio_100():
    rng = np.random.default_rng(1)
    centres = np.eye(6, 12, dtype=np.float32) * 3
    x = np.concatenate([c + 0.05 * rng.normal(size=(200, 12)).astype(np.float32) for c in centres])
    found = kmeans_clusters(x, 6, rng=rng)
    d = np.linalg.norm(found[:, None] - centres[None], axis=2)
    assert np.all(d.min(0) < 0.05)  # every blob centre recovered
    alpha = assignment_alpha(x, found)
    d2 = np.sort(((x[:, None] - found[None]) ** 2).sum(-1), axis=1)
    # softmax(-alpha d^2): log of nearest/second weight is alpha (d2^2 - d1^2); its mean is ln 100
    assert np.mean(alpha * (d2[:, 1] - d2[:, 0])) == pytest.approx(np.log(100.0), rel=1e-3)
    with pytest.raises(ValueError, match="at least 6"):
        kmeans_clusters(x[:5], 6, rng=rng)


def test_pca_whitening_whitens_and_agrees_with_scikit_learn():
    rng = np.random.default_rng(2)
    mix = rng.normal(size=(40, 40))
    for n, d in ((300, 40), (60, 200)):  # covariance route and Gram-matrix route
        x = (rng.normal(size=(n, 40)) @ mix)[:, :d] if d <= 40 else rng.normal(size=(n, d)) * np.linspace(3, 0.1, d)
        mean, proj = pca_whitening(x, 10)
        y = (x - mean) @ proj.T.astype(np.float64)
        np.testing.assert_allclose(y.mean(0), 0.0, atol=1e-3)
        np.testing.assert_allclose(np.cov(y, rowvar=False), np.eye(10), atol=2e-3)
        decomposition = pytest.importorskip("sklearn.decomposition")
        ref = decomposition.PCA(10, whiten=True, svd_solver="full").fit_transform(x)
        np.testing.assert_allclose(np.abs(y), np.abs(ref), atol=2e-3 * np.abs(ref).max())
    with pytest.raises(ValueError, match="more than 10 training vectors"):
        pca_whitening(rng.normal(size=(10, 50)), 10)


def test_preprocess():
    grey = np.full((2, 20, 30), 255, np.uint8)
    a = preprocess(grey, imagenet_norm=False)
    assert a.shape == (2, 3, 20, 30) and a.dtype == np.float32 and np.all(a == 1.0)
    b = preprocess(np.full((1, 40, 60), 0.5, np.float32), input_size=(20, 32))
    assert b.shape == (1, 3, 20, 32)
    np.testing.assert_allclose(b[0, :, 0, 0], (0.5 - np.array([0.485, 0.456, 0.406])) / [0.229, 0.224, 0.225],
                               rtol=1e-5)
    with pytest.raises(ValueError, match="NaN"):
        preprocess(np.full((1, 20, 20), np.nan, np.float32))
    with pytest.raises(ValueError, match="at least 16x16"):
        preprocess(np.zeros((1, 8, 8), np.uint8))
    with pytest.raises(ValueError, match=r"\(N, H, W\)"):
        preprocess(np.zeros((20, 20), np.uint8))


def test_vgg16_backbone_is_torchvision_to_conv5_3_and_loads_a_weights_file(tmp_path):
    import torchvision

    backbone = vgg16_backbone()
    convs = [m for m in backbone if isinstance(m, torch.nn.Conv2d)]
    assert len(convs) == 13 and isinstance(backbone[-1], torch.nn.Conv2d) and convs[-1].out_channels == 512
    reference = torchvision.models.vgg16(weights=None)
    torch.save(reference.state_dict(), tmp_path / "vgg16.pth")
    d = build_netvlad(tmp_path / "vgg16.pth")
    layers = list(reference.features.children())[:-2]
    assert [type(m) for m in backbone] == [type(m) for m in layers]
    assert [tuple(p.shape) for p in backbone.parameters()] == [tuple(p.shape) for p in torch.nn.Sequential(
        *layers).parameters()]
    own = [m for m in d.model.backbone if isinstance(m, torch.nn.Conv2d)]
    theirs = [m for m in reference.features if isinstance(m, torch.nn.Conv2d)]
    for a, b in zip(own, theirs):
        torch.testing.assert_close(a.weight, b.weight)
    torch.save({"classifier.0.weight": torch.zeros(1)}, tmp_path / "other.pth")
    with pytest.raises(EvvprError, match="features.0.weight"):
        build_netvlad(tmp_path / "other.pth")


def test_not_fitted_seeded_and_checkpoint_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    images = rng.integers(0, 256, (40, 48, 64), dtype=np.uint8)
    d = build_netvlad_small(input_size=(48, 64), pca_dim=16, seed=5)
    with pytest.raises(NotFittedError, match="fit"):
        d(images)
    d.fit(images, rng=np.random.default_rng(0))
    out = d(images[:4])
    assert out.shape == (4, 16)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-5)
    twin = build_netvlad_small(input_size=(48, 64), pca_dim=16, seed=5)
    twin.fit(images, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(twin(images[:4]), out)  # same seeds, same descriptors
    st, js = d.save(tmp_path / "ckpt")
    back = load_netvlad(tmp_path / "ckpt")
    np.testing.assert_array_equal(back(images[:4]), out)
    assert back.dimension == 16 and json.loads(js.read_text())["fitted"]
    with pytest.raises(EvvprError, match="exists"):
        d.save(tmp_path / "ckpt")
    raw = bytearray(st.read_bytes())
    raw[-1] ^= 0xFF
    st.write_bytes(bytes(raw))
    with pytest.raises(EvvprError, match="sha256"):
        load_netvlad(tmp_path / "ckpt")
    few = build_netvlad_small(input_size=(48, 64), pca_dim=64)
    with pytest.raises(ValueError, match="more than 64 training vectors"):
        few.fit(images, rng=rng)
