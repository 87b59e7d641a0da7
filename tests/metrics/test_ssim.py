"""SSIM and MS-SSIM against scikit-image and pytorch-msssim, on random and real images."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from evvpr.errors import EvvprError
from evvpr.metrics.ssim import (
    MSSSIM,
    WANG_2003_WEIGHTS,
    ImageShapeError,
    ms_ssim,
    ms_ssim_jax,
    ms_ssim_min_size,
    ssim,
    ssim_jax,
)

pytorch_msssim = pytest.importorskip("pytorch_msssim")
skimage_metrics = pytest.importorskip("skimage.metrics")
cv2 = pytest.importorskip("cv2")

TOL = 1e-4


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _skimage_ssim(x: np.ndarray, y: np.ndarray, data_range: float) -> float:
    return skimage_metrics.structural_similarity(
        x, y, data_range=data_range, gaussian_weights=True, sigma=1.5, use_sample_covariance=False
    )


def _nchw(a: np.ndarray) -> torch.Tensor:
    """(1, 1, H, W) float32 tensor for pytorch-msssim (float32 keeps the peer fast on CPU)."""
    t = torch.from_numpy(np.asarray(a, np.float32))
    while t.ndim < 4:
        t = t.unsqueeze(0)
    return t


@pytest.fixture(scope="module")
def drive_frames() -> np.ndarray:
    """Grey frames (N, 260, 346) uint8 decoded from the real dash-camera video."""
    from tests.conftest import REAL_DATA

    path = REAL_DATA / "drive_346x260.mp4"
    if not path.is_file():
        pytest.skip(f"real video {path.name} not found in {REAL_DATA}")
    cap = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, bgr = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))
    cap.release()
    assert len(frames) >= 2, "the video must decode to at least two frames"
    return np.stack(frames)


def _noisy_pair(shape, seed, noise=0.2):
    rng = np.random.default_rng(seed)
    x = rng.random(shape)
    y = np.clip(x + noise * rng.standard_normal(shape), 0.0, 1.0)
    return x, y


# ----------------------------------------------------------------- agreement
@pytest.mark.parametrize("shape", [(260, 346), (180, 240), (11, 17), (161, 163)])
@pytest.mark.parametrize("seed", [0, 1])
def test_ssim_matches_skimage_and_pytorch_msssim_on_random_images(shape, seed):
    x, y = _noisy_pair(shape, seed)
    ours = ssim(x, y, data_range=1.0)
    assert abs(ours - _skimage_ssim(x, y, 1.0)) < TOL
    if min(shape) >= 11:
        peer = float(pytorch_msssim.ssim(_nchw(x), _nchw(y), data_range=1.0))
        assert abs(ours - peer) < TOL


@pytest.mark.parametrize("shape", [(260, 346), (180, 240), (161, 161), (175, 203)])
def test_ms_ssim_matches_pytorch_msssim_on_random_images(shape):
    x, y = _noisy_pair(shape, 3, noise=0.1)
    ours = ms_ssim(x, y, data_range=1.0)
    peer = float(pytorch_msssim.ms_ssim(_nchw(x), _nchw(y), data_range=1.0))
    assert abs(ours - peer) < TOL
    assert 0.0 < ours < 1.0


def test_ssim_and_ms_ssim_match_peers_on_real_frames(drive_frames):
    for a, b in zip(drive_frames[:3], drive_frames[1:4]):
        ours = ssim(a, b, data_range=255)
        assert abs(ours - _skimage_ssim(a, b, 255)) < TOL
        assert abs(ours - float(pytorch_msssim.ssim(_nchw(a), _nchw(b), data_range=255))) < TOL
        ours_ms = ms_ssim(a, b, data_range=255)
        assert abs(ours_ms - float(pytorch_msssim.ms_ssim(_nchw(a), _nchw(b), data_range=255))) < TOL
        assert ours_ms < 1.0  # consecutive frames of a moving camera differ


def test_real_frame_against_its_canny_edges(drive_frames):
    """Very different images (low scores): agreement must hold there too."""
    a = drive_frames[0].astype(np.float64) / 255.0
    b = (cv2.Canny(drive_frames[0], 100, 200) > 0).astype(np.float64)
    assert abs(ssim(a, b, data_range=1.0) - _skimage_ssim(a, b, 1.0)) < TOL
    peer = float(pytorch_msssim.ms_ssim(_nchw(a), _nchw(b), data_range=1.0))
    assert abs(ms_ssim(a, b, data_range=1.0) - peer) < TOL


def test_batched_planes_match_pytorch_msssim_per_image():
    rng = np.random.default_rng(5)
    x = rng.random((2, 3, 170, 180))
    y = np.clip(x + 0.1 * rng.standard_normal(x.shape), 0, 1)
    per_plane = ms_ssim(x, y, data_range=1.0, reduction="none")
    assert per_plane.shape == (2, 3)
    # pytorch-msssim averages the channels of each image: so do we, from the planes.
    xt, yt = torch.from_numpy(x).float(), torch.from_numpy(y).float()
    peer = pytorch_msssim.ms_ssim(xt, yt, data_range=1.0, size_average=False)
    np.testing.assert_allclose(per_plane.mean(axis=1), peer.numpy(), atol=TOL)
    assert abs(ms_ssim(x, y, data_range=1.0) - float(peer.mean())) < TOL
    peer_ssim = pytorch_msssim.ssim(xt, yt, data_range=1.0, size_average=False)
    np.testing.assert_allclose(ssim(x, y, data_range=1.0, reduction="none").mean(axis=1), peer_ssim.numpy(), atol=TOL)


# ---------------------------------------------------------------- properties
def test_identity_and_symmetry():
    x, y = _noisy_pair((200, 240), 7)
    assert ms_ssim(x, x, data_range=1.0) == 1.0
    assert ssim(x, x, data_range=1.0) == 1.0
    # Symmetric up to floating-point summation order: the moment planes (x, y, x^2, y^2, xy) are
    # filtered in one batched matrix product, whose kernel may sum a plane in another order when x
    # and y trade places, moving the last bit (0.8544614144797532 against 0.854461414479753).
    assert ms_ssim(x, y, data_range=1.0) == pytest.approx(ms_ssim(y, x, data_range=1.0), rel=1e-12)
    assert ssim(x, y, data_range=1.0) == pytest.approx(ssim(y, x, data_range=1.0), rel=1e-12)


def test_numpy_and_torch_share_one_definition():
    x, y = _noisy_pair((180, 200), 11)
    xt, yt = torch.from_numpy(x), torch.from_numpy(y)
    assert isinstance(ms_ssim(xt, yt, data_range=1.0), torch.Tensor)
    assert float(ms_ssim(xt, yt, data_range=1.0)) == ms_ssim(x, y, data_range=1.0)
    assert float(ssim(xt, yt, data_range=1.0)) == ssim(x, y, data_range=1.0)
    # float32 tensors stay float32 and agree closely
    value32 = ms_ssim(xt.float(), yt.float(), data_range=1.0)
    assert value32.dtype == torch.float32
    assert abs(float(value32) - ms_ssim(x, y, data_range=1.0)) < TOL


def test_torch_version_is_differentiable():
    rng = np.random.default_rng(2)
    # Small window and two scales so that gradcheck (finite differences) stays fast.
    x = torch.tensor(rng.random((1, 1, 12, 13)), requires_grad=True)
    y = torch.tensor(rng.random((1, 1, 12, 13)))
    assert torch.autograd.gradcheck(lambda a: ssim(a, y, data_range=1.0, win_size=5), (x,))
    assert torch.autograd.gradcheck(
        lambda a: ms_ssim(a, y, data_range=1.0, win_size=3, weights=(0.5, 0.5), k2=0.3), (x,)
    )
    # Full default MS-SSIM: the gradient exists and raising the score is a descent direction.
    xa, ya = _noisy_pair((170, 170), 4, noise=0.3)
    a = torch.tensor(xa, requires_grad=True)
    loss = 1 - MSSSIM(data_range=1.0)(a, torch.tensor(ya))
    loss.backward()
    assert torch.isfinite(a.grad).all() and a.grad.abs().sum() > 0
    with torch.no_grad():
        stepped = 1 - ms_ssim(a - 1e-3 * a.grad / a.grad.abs().max(), torch.tensor(ya), data_range=1.0)
    assert stepped < loss


def test_jax_ssim_matches_skimage_and_the_torch_definition(drive_frames):
    import jax
    import jax.numpy as jnp

    x, y = _noisy_pair((3, 64, 70), 5)
    ours = np.asarray(jax.jit(lambda a, b: ssim_jax(a, b, data_range=1.0))(jnp.asarray(x, jnp.float32),
                                                                          jnp.asarray(y, jnp.float32)))
    assert ours.shape == (3,)
    np.testing.assert_allclose(ours, ssim(x, y, data_range=1.0, reduction="none"), atol=1e-5)
    np.testing.assert_allclose(ours, [_skimage_ssim(a, b, 1.0) for a, b in zip(x, y)], atol=1e-5)
    a, b = (jnp.asarray(f, jnp.float32) for f in drive_frames[:2])
    assert abs(float(ssim_jax(a, b, data_range=255)) - _skimage_ssim(drive_frames[0], drive_frames[1], 255)) < 1e-4
    assert float(ssim_jax(a, a, data_range=255)) == pytest.approx(1.0, abs=1e-6)
    # differentiable: a small step along the gradient raises the score
    xj, yj = jnp.asarray(x[0]), jnp.asarray(y[0])
    grad = jax.grad(lambda v: ssim_jax(v, yj, data_range=1.0))(xj)
    assert bool(jnp.all(jnp.isfinite(grad)))
    assert float(ssim_jax(xj + 1e-2 * grad / jnp.abs(grad).max(), yj, data_range=1.0)) > float(
        ssim_jax(xj, yj, data_range=1.0))
    with pytest.raises(ImageShapeError, match="at least 11x11"):
        ssim_jax(jnp.zeros((8, 20)), jnp.zeros((8, 20)), data_range=1.0)
    with pytest.raises(ImageShapeError, match="same shape"):
        ssim_jax(jnp.zeros((20, 20)), jnp.zeros((20, 21)), data_range=1.0)


def test_ms_ssim_jax_is_ms_ssim_and_differentiable(drive_frames):
    import jax
    import jax.numpy as jnp

    for shape in ((2, 176, 176), (181, 203)):  # even sides, and odd ones (zero-padded pooling)
        x, y = _noisy_pair(shape, 6)
        ours = np.asarray(jax.jit(lambda a, b: ms_ssim_jax(a, b, data_range=1.0))(jnp.asarray(x), jnp.asarray(y)))
        np.testing.assert_allclose(ours, ms_ssim(x, y, data_range=1.0, reduction="none"), atol=1e-5)
        peer = [float(pytorch_msssim.ms_ssim(_nchw(a), _nchw(b), data_range=1.0)) for a, b in
                zip(x.reshape(-1, *shape[-2:]), y.reshape(-1, *shape[-2:]))]
        np.testing.assert_allclose(ours.reshape(-1), peer, atol=TOL)
    a, b = (jnp.asarray(f, jnp.float32) for f in drive_frames[:2])
    assert abs(float(ms_ssim_jax(a, b, data_range=255)) - ms_ssim(drive_frames[0], drive_frames[1],
                                                                  data_range=255)) < 1e-4
    xj, yj = jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32)
    grad = jax.grad(lambda v: ms_ssim_jax(v, yj, data_range=1.0))(xj)
    assert bool(jnp.all(jnp.isfinite(grad)))
    assert float(ms_ssim_jax(xj + 1e-2 * grad / jnp.abs(grad).max(), yj, data_range=1.0)) > float(
        ms_ssim_jax(xj, yj, data_range=1.0))
    # an anti-correlated pair clips its contrast terms at 0: the score is 0 and the gradient stays finite
    assert float(ms_ssim_jax(xj, 1 - xj, data_range=1.0)) == 0.0
    assert bool(jnp.all(jnp.isfinite(jax.grad(lambda v: ms_ssim_jax(v, 1 - xj, data_range=1.0))(xj))))
    with pytest.raises(ImageShapeError, match="at least 161x161"):
        ms_ssim_jax(jnp.zeros((160, 200)), jnp.zeros((160, 200)), data_range=1.0)


def test_default_weights_and_min_size():
    assert WANG_2003_WEIGHTS == (0.0448, 0.2856, 0.3001, 0.2363, 0.1333)
    assert ms_ssim_min_size() == 161


# -------------------------------------------------------------------- errors
def test_errors_are_clear():
    x, _ = _noisy_pair((200, 200), 0)
    with pytest.raises(TypeError, match="data_range"):
        ssim(x, x)  # type: ignore[call-arg]
    with pytest.raises(TypeError, match="data_range"):
        ms_ssim(x, x)  # type: ignore[call-arg]
    with pytest.raises(ValueError, match="data_range"):
        ssim(x, x, data_range=0)
    with pytest.raises(ImageShapeError, match=r"same shape.*\(200, 200\).*\(200, 199\)"):
        ssim(x, x[:, :-1], data_range=1.0)
    with pytest.raises(ImageShapeError, match="at least 161x161.*160x200"):
        ms_ssim(x[:160], x[:160], data_range=1.0)
    with pytest.raises(ImageShapeError, match="at least 11x11.*10x200"):
        ssim(x[:10], x[:10], data_range=1.0)
    with pytest.raises(ImageShapeError, match=r"\(\.\.\., H, W\)"):
        ssim(x[0], x[0], data_range=1.0)
    assert issubclass(ImageShapeError, EvvprError)
