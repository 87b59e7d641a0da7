"""SSIM and MS-SSIM (Wang et al. 2004; Wang, Simoncelli and Bovik 2003), written once.

The maths is written once, in torch, and serves both array kinds: numpy inputs are
computed in float64 and give numpy results; torch inputs are computed in their own
dtype and device and give (differentiable) tensors. There is no second copy.

Definition
----------
Images are compared plane by plane: every input is ``(..., H, W)`` and each
``(H, W)`` plane of ``x`` is compared with the same plane of ``y``.

SSIM: with a normalised Gaussian window ``g`` (``win_size`` taps, standard
deviation ``sigma``, applied separably and only where it fits inside the image,
i.e. "valid" filtering), local means ``mu = g * x``, variances
``s_xx = g * x^2 - mu_x^2`` and covariance ``s_xy = g * (x y) - mu_x mu_y``
(population moments), ``C1 = (k1 L)^2`` and ``C2 = (k2 L)^2`` for
``L = data_range``::

    cs   = (2 s_xy + C2) / (s_xx + s_yy + C2)
    SSIM = mean over valid pixels of ((2 mu_x mu_y + C1) / (mu_x^2 + mu_y^2 + C1)) * cs

This equals scikit-image's ``structural_similarity(..., gaussian_weights=True,
sigma=1.5, use_sample_covariance=False, data_range=L)`` (which filters the whole
image and then drops the border of half a window) and pytorch-msssim's ``ssim``.

MS-SSIM over ``M = len(weights)`` scales: at scales ``1 .. M-1`` the mean of
``cs`` (clipped at 0) is taken and the image is halved by 2x2 average pooling; at
scale ``M`` the SSIM (clipped at 0); the result is the product of each value raised
to its scale weight. A side of odd length is padded with one zero at each end
before pooling, the zeros counted in the average (torch's ``avg_pool2d`` with
``padding=1``): this is pytorch-msssim's convention, so values agree with it at
every size (Wang's MATLAB code filters with symmetric borders instead; the two
differ only near the border of odd-sized scales). Clipping at 0 keeps the
fractional powers real, as pytorch-msssim does.

Defaults: ``win_size = 11``, ``sigma = 1.5``, ``k1 = 0.01``, ``k2 = 0.03`` and the
five scale weights ``(0.0448, 0.2856, 0.3001, 0.2363, 0.1333)`` of Wang et al. 2003.
Every side must be at least ``win_size`` at the coarsest scale, so MS-SSIM with the
defaults needs images of at least 161 x 161 pixels.

``data_range`` (the span of possible values, e.g. 1.0 for images in [0, 1], 255 for
uint8) is a required keyword: guessing it from the dtype gives silently wrong
scores.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from evvpr.errors import EvvprError

__all__ = [
    "WANG_2003_WEIGHTS",
    "ImageShapeError",
    "ssim",
    "ssim_jax",
    "ms_ssim",
    "ms_ssim_jax",
    "ms_ssim_min_size",
    "SSIM",
    "MSSSIM",
]

#: Scale weights of MS-SSIM, finest scale first (Wang, Simoncelli and Bovik 2003, Table 1).
WANG_2003_WEIGHTS = (0.0448, 0.2856, 0.3001, 0.2363, 0.1333)


class ImageShapeError(EvvprError, ValueError):
    """Images of different shapes, of too few dimensions, or too small for the window."""


# ====================================================================== helpers
def _gaussian(win_size: int, sigma: float, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    coords = torch.arange(win_size, dtype=torch.float64) - (win_size // 2)
    g = torch.exp(-(coords**2) / (2.0 * sigma**2))
    return (g / g.sum()).to(dtype=dtype, device=device)


def _check_options(data_range: float, win_size: int, sigma: float) -> None:
    if isinstance(data_range, torch.Tensor):
        data_range = float(data_range)
    if not isinstance(data_range, (int, float, np.number)) or isinstance(data_range, bool):
        raise TypeError(f"data_range must be a number (e.g. 1.0 or 255), found {data_range!r}")
    if not (math.isfinite(data_range) and data_range > 0):
        raise ValueError(f"data_range must be a positive finite number, found {data_range}")
    if not isinstance(win_size, (int, np.integer)) or win_size < 1 or win_size % 2 == 0:
        raise ValueError(f"win_size must be a positive odd integer, found {win_size!r}")
    if not sigma > 0:
        raise ValueError(f"sigma must be positive, found {sigma}")


def _planes(x: Any, y: Any) -> tuple[torch.Tensor, torch.Tensor, tuple[int, ...], bool]:
    """Both inputs as (P, 1, H, W) tensors of one floating dtype, their batch shape,
    and whether the caller gave numpy (so wants numpy back)."""
    is_torch = isinstance(x, torch.Tensor) or isinstance(y, torch.Tensor)
    if is_torch:
        ref = x if isinstance(x, torch.Tensor) else y
        dtype = ref.dtype if ref.is_floating_point() else torch.float32
        xt = torch.as_tensor(x, device=ref.device)
        yt = torch.as_tensor(y, device=ref.device)
        if xt.is_floating_point() and yt.is_floating_point():
            dtype = torch.promote_types(xt.dtype, yt.dtype)
        xt, yt = xt.to(dtype), yt.to(dtype)
    else:
        xa, ya = np.asarray(x), np.asarray(y)
        for name, a in (("x", xa), ("y", ya)):
            if not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
                raise TypeError(f"{name} must be a numeric array, found dtype {a.dtype}")
        xt = torch.from_numpy(np.asarray(xa, dtype=np.float64))
        yt = torch.from_numpy(np.asarray(ya, dtype=np.float64))
    if xt.shape != yt.shape:
        raise ImageShapeError(
            f"x and y must have the same shape, found {tuple(xt.shape)} and {tuple(yt.shape)}"
        )
    if xt.ndim < 2:
        raise ImageShapeError(f"images must be (..., H, W), found shape {tuple(xt.shape)}")
    batch = tuple(xt.shape[:-2])
    h, w = xt.shape[-2:]
    return xt.reshape(-1, 1, h, w), yt.reshape(-1, 1, h, w), batch, not is_torch


def _band(n: int, g: torch.Tensor) -> torch.Tensor:
    """(n, n - k + 1) matrix whose column j holds ``g`` in rows j .. j + k - 1."""
    k = g.numel()
    m = n - k + 1
    band = g.new_zeros(n, m)
    rows = torch.arange(k, device=g.device).view(-1, 1) + torch.arange(m, device=g.device).view(1, -1)
    cols = torch.arange(m, device=g.device).view(1, -1).expand(k, m)
    band[rows, cols] = g.view(-1, 1).expand(k, m)
    return band


def _filter(stack: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """Separable valid Gaussian filtering of every (H, W) plane of (..., H, W).

    Written as two matrix products with banded matrices, ``B_h^T X B_w``: the same
    sums as a valid convolution, and fast in float64 too (CPU convolutions in
    float64 are an order of magnitude slower than the matrix product).
    """
    h, w = stack.shape[-2:]
    return _band(h, g).T @ stack @ _band(w, g)


def _ssim_cs(
    x: torch.Tensor, y: torch.Tensor, g: torch.Tensor, c1: float, c2: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-plane mean SSIM and mean contrast-structure term, each of shape (P,)."""
    moments = _filter(torch.cat([x, y, x * x, y * y, x * y], dim=1), g)
    mu_x, mu_y, e_xx, e_yy, e_xy = moments.unbind(dim=1)
    mu_xx, mu_yy, mu_xy = mu_x * mu_x, mu_y * mu_y, mu_x * mu_y
    s_xx, s_yy, s_xy = e_xx - mu_xx, e_yy - mu_yy, e_xy - mu_xy
    cs_map = (2 * s_xy + c2) / (s_xx + s_yy + c2)
    ssim_map = (2 * mu_xy + c1) / (mu_xx + mu_yy + c1) * cs_map
    return ssim_map.flatten(1).mean(1), cs_map.flatten(1).mean(1)


def _finish(values: torch.Tensor, batch: tuple[int, ...], reduction: str, to_numpy: bool):
    if reduction == "mean":
        out = values.mean()
        return float(out) if to_numpy else out
    out = values.reshape(batch)
    return out.numpy() if to_numpy else out


def _check_reduction(reduction: str) -> None:
    if reduction not in ("mean", "none"):
        raise ValueError(f"reduction must be 'mean' or 'none', found {reduction!r}")


def ms_ssim_min_size(*, win_size: int = 11, scales: int = len(WANG_2003_WEIGHTS)) -> int:
    """Smallest side (pixels) for which :func:`ms_ssim` is defined: 161 with the defaults."""
    return (win_size - 1) * 2 ** (scales - 1) + 1


# ===================================================================== public
def ssim(
    x: Any,
    y: Any,
    *,
    data_range: float,
    win_size: int = 11,
    sigma: float = 1.5,
    k1: float = 0.01,
    k2: float = 0.03,
    reduction: str = "mean",
):
    """Structural similarity of two images or stacks of images.

    Parameters
    ----------
    x, y
        numpy arrays or torch tensors of one shape ``(..., H, W)``, ``H, W >= win_size``.
        Each ``(H, W)`` plane is compared with the same plane of the other input.
    data_range
        Span of possible pixel values (1.0 for [0, 1], 255 for uint8). Required.
    win_size, sigma
        Gaussian window: taps (odd) and standard deviation in pixels.
    k1, k2
        Stabilising constants, ``C1 = (k1 data_range)^2``, ``C2 = (k2 data_range)^2``.
    reduction
        ``"mean"``: the mean over planes; ``"none"``: one value per plane, shape ``(...)``.

    Returns
    -------
    float or numpy.ndarray or torch.Tensor
        numpy inputs (computed in float64) give a float (``"mean"``) or a float64
        array; torch inputs give a tensor of their dtype that carries gradients.

    Raises
    ------
    ImageShapeError
        If the shapes differ, have fewer than 2 dimensions, or a side is below ``win_size``.
    """
    _check_options(data_range, win_size, sigma)
    _check_reduction(reduction)
    xp, yp, batch, to_numpy = _planes(x, y)
    h, w = xp.shape[-2:]
    if min(h, w) < win_size:
        raise ImageShapeError(f"SSIM needs images of at least {win_size}x{win_size} pixels, found {h}x{w}")
    g = _gaussian(win_size, sigma, xp.dtype, xp.device)
    values, _ = _ssim_cs(xp, yp, g, (k1 * data_range) ** 2, (k2 * data_range) ** 2)
    return _finish(values, batch, reduction, to_numpy)


def ssim_jax(x, y, *, data_range: float, win_size: int = 11, sigma: float = 1.5, k1: float = 0.01,
             k2: float = 0.03):
    """:func:`ssim` for JAX arrays, per plane: differentiable and jittable, for losses.

    The same window, banded filter matrices and moments as :func:`ssim` (the matrices
    are built by its helpers, so the definition is shared); only the arithmetic is
    JAX's, in the inputs' dtype.

    Parameters
    ----------
    x, y
        JAX arrays of one shape ``(..., H, W)``, ``H, W >= win_size``.
    data_range, win_size, sigma, k1, k2
        As for :func:`ssim`.

    Returns
    -------
    jax.Array
        Mean SSIM of every plane, shape ``(...)``.
    """

    _check_options(data_range, win_size, sigma)
    if x.shape != y.shape:
        raise ImageShapeError(f"x and y must have the same shape, found {tuple(x.shape)} and {tuple(y.shape)}")
    if x.ndim < 2 or min(x.shape[-2:]) < win_size:
        raise ImageShapeError(f"SSIM needs (..., H, W) images of at least {win_size}x{win_size} pixels, "
                              f"found shape {tuple(x.shape)}")
    g = _gaussian(win_size, sigma, torch.float64, torch.device("cpu"))
    return _ssim_cs_jax(x, y, g, (k1 * data_range) ** 2, (k2 * data_range) ** 2)[0]


def _ssim_cs_jax(x, y, g: torch.Tensor, c1: float, c2: float):
    """:func:`_ssim_cs` in JAX, per plane of ``(..., H, W)``: mean SSIM and mean contrast-structure term."""
    import jax.numpy as jnp

    bh, bw = (jnp.asarray(_band(n, g).numpy(), dtype=x.dtype) for n in x.shape[-2:])

    def blur(a):
        return bh.T @ a @ bw

    mu_x, mu_y = blur(x), blur(y)
    mu_xx, mu_yy, mu_xy = mu_x * mu_x, mu_y * mu_y, mu_x * mu_y
    s_xx, s_yy, s_xy = blur(x * x) - mu_xx, blur(y * y) - mu_yy, blur(x * y) - mu_xy
    cs_map = (2 * s_xy + c2) / (s_xx + s_yy + c2)
    ssim_map = (2 * mu_xy + c1) / (mu_xx + mu_yy + c1) * cs_map
    return ssim_map.mean(axis=(-2, -1)), cs_map.mean(axis=(-2, -1))


def ms_ssim_jax(x, y, *, data_range: float, win_size: int = 11, sigma: float = 1.5, k1: float = 0.01,
                k2: float = 0.03, weights: Sequence[float] = WANG_2003_WEIGHTS):
    """:func:`ms_ssim` for JAX arrays, per plane: differentiable and jittable, for losses.

    The definition of :func:`ms_ssim` (window and banded filters built by the same
    helpers, 2x2 average pooling with zero padding of odd sides counted in the mean,
    contrast-structure terms clipped at 0), with JAX arithmetic in the inputs' dtype.

    Parameters
    ----------
    x, y
        JAX arrays of one shape ``(..., H, W)``, both sides at least
        :func:`ms_ssim_min_size`.
    data_range, win_size, sigma, k1, k2, weights
        As for :func:`ms_ssim`.

    Returns
    -------
    jax.Array
        MS-SSIM of every plane, shape ``(...)``.
    """
    import jax.numpy as jnp

    _check_options(data_range, win_size, sigma)
    weights = tuple(float(v) for v in weights)
    if not weights:
        raise ValueError("weights must name at least one scale")
    if x.shape != y.shape:
        raise ImageShapeError(f"x and y must have the same shape, found {tuple(x.shape)} and {tuple(y.shape)}")
    need = ms_ssim_min_size(win_size=win_size, scales=len(weights))
    if x.ndim < 2 or min(x.shape[-2:]) < need:
        raise ImageShapeError(f"MS-SSIM with {len(weights)} scales and a {win_size}-pixel window needs (..., H, W) "
                              f"images of at least {need}x{need} pixels, found shape {tuple(x.shape)}")
    g = _gaussian(win_size, sigma, torch.float64, torch.device("cpu"))
    c1, c2 = (k1 * data_range) ** 2, (k2 * data_range) ** 2

    def pool(a):  # torch's avg_pool2d(kernel 2, padding = side % 2), zeros counted
        ph, pw = a.shape[-2] % 2, a.shape[-1] % 2
        a = jnp.pad(a, [(0, 0)] * (a.ndim - 2) + [(ph, ph), (pw, pw)])
        h, w = a.shape[-2] // 2, a.shape[-1] // 2
        a = a[..., :2 * h, :2 * w].reshape(*a.shape[:-2], h, 2, w, 2)
        return a.mean(axis=(-3, -1))

    factors = []
    for level in range(len(weights)):
        value, cs = _ssim_cs_jax(x, y, g, c1, c2)
        if level < len(weights) - 1:
            factors.append(jnp.maximum(cs, 0.0))
            x, y = pool(x), pool(y)
    factors.append(jnp.maximum(value, 0.0))
    out = 1.0
    for f, e in zip(factors, weights):  # 0 ** e without an infinite gradient at 0
        safe = jnp.where(f > 0, f, 1.0)
        out = out * jnp.where(f > 0, safe ** e, 0.0)
    return out


def ms_ssim(
    x: Any,
    y: Any,
    *,
    data_range: float,
    win_size: int = 11,
    sigma: float = 1.5,
    k1: float = 0.01,
    k2: float = 0.03,
    weights: Sequence[float] = WANG_2003_WEIGHTS,
    reduction: str = "mean",
):
    """Multi-scale structural similarity (Wang, Simoncelli and Bovik 2003).

    Parameters
    ----------
    x, y
        numpy arrays or torch tensors of one shape ``(..., H, W)``, both sides at least
        :func:`ms_ssim_min_size` (161 pixels with the defaults).
    data_range
        Span of possible pixel values (1.0 for [0, 1], 255 for uint8). Required.
    win_size, sigma, k1, k2
        As for :func:`ssim`.
    weights
        Exponent of each scale, finest first; their number is the number of scales.
    reduction
        ``"mean"`` over planes or ``"none"`` (one value per plane, shape ``(...)``).

    Returns
    -------
    float or numpy.ndarray or torch.Tensor
        In [0, 1]; see :func:`ssim` for the types.

    Raises
    ------
    ImageShapeError
        If the shapes differ, or a side is too small for the number of scales.
    """
    _check_options(data_range, win_size, sigma)
    _check_reduction(reduction)
    weights = tuple(float(v) for v in weights)
    if not weights:
        raise ValueError("weights must name at least one scale")
    xp, yp, batch, to_numpy = _planes(x, y)
    h, w = xp.shape[-2:]
    need = ms_ssim_min_size(win_size=win_size, scales=len(weights))
    if min(h, w) < need:
        raise ImageShapeError(
            f"MS-SSIM with {len(weights)} scales and a {win_size}-pixel window needs images of at least "
            f"{need}x{need} pixels, found {h}x{w}"
        )
    g = _gaussian(win_size, sigma, xp.dtype, xp.device)
    c1, c2 = (k1 * data_range) ** 2, (k2 * data_range) ** 2
    factors = []
    for level in range(len(weights)):
        value, cs = _ssim_cs(xp, yp, g, c1, c2)
        if level < len(weights) - 1:
            factors.append(torch.relu(cs))
            pad = (xp.shape[-2] % 2, xp.shape[-1] % 2)
            xp = F.avg_pool2d(xp, kernel_size=2, padding=pad)
            yp = F.avg_pool2d(yp, kernel_size=2, padding=pad)
    factors.append(torch.relu(value))
    stacked = torch.stack(factors, dim=0)  # (scales, P)
    exponents = torch.tensor(weights, dtype=stacked.dtype, device=stacked.device).view(-1, 1)
    values = torch.prod(stacked**exponents, dim=0)
    return _finish(values, batch, reduction, to_numpy)


# ============================================================ module twins
class SSIM(torch.nn.Module):
    """:func:`ssim` as a module (fixed settings), for losses and metrics in torch code."""

    def __init__(self, *, data_range: float, **options: Any) -> None:
        super().__init__()
        _check_options(data_range, options.get("win_size", 11), options.get("sigma", 1.5))
        self.data_range = data_range
        self.options = options

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return ssim(x, y, data_range=self.data_range, **self.options)


class MSSSIM(torch.nn.Module):
    """:func:`ms_ssim` as a module (fixed settings)."""

    def __init__(self, *, data_range: float, **options: Any) -> None:
        super().__init__()
        _check_options(data_range, options.get("win_size", 11), options.get("sigma", 1.5))
        self.data_range = data_range
        self.options = options

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return ms_ssim(x, y, data_range=self.data_range, **self.options)
