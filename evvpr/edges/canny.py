"""Canny edges: the ground truth of training pairs and the ``canny-aps`` baseline.

One definition serves both: :func:`canny_edges` runs scikit-image's Canny detector
(Gaussian smoothing of standard deviation ``sigma``, Sobel gradients, non-maximum
suppression, hysteresis between ``low`` and ``high``) on the intensity scaled to
[0, 1] (uint8 divided by 255). The defaults are those of the synthetic world's
ground-truth edges (:mod:`sim.scenes.camera`), so a Canny map of a clean frame and a
ground-truth map of the synthetic world mean the same thing. Colour images are
converted to grey first (ITU-R BT.601 luma, as OpenCV's ``RGB2GRAY``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from evvpr.inputs import InputSpec, window_change

__all__ = ["CannyConfig", "canny_edges", "canny_batch", "CannyAps"]


@dataclass(frozen=True)
class CannyConfig:
    """Settings of :func:`canny_edges`.

    Parameters
    ----------
    sigma
        Standard deviation of the Gaussian smoothing, pixels.
    low, high
        Hysteresis thresholds on the gradient magnitude of the smoothed image in [0, 1]
        (scikit-image's ``low_threshold`` and ``high_threshold``), ``0 <= low <= high``.
    """

    sigma: float = 1.2
    low: float = 0.03
    high: float = 0.08

    def __post_init__(self) -> None:
        if not self.sigma >= 0:
            raise ValueError(f"sigma must be >= 0, found {self.sigma}")
        if not 0 <= self.low <= self.high:
            raise ValueError(f"need 0 <= low <= high, found low={self.low}, high={self.high}")
        for name in ("sigma", "low", "high"):
            object.__setattr__(self, name, float(getattr(self, name)))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _grey01(image: np.ndarray) -> np.ndarray:
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[-1] == 3:
        a = a.astype(np.float64) @ np.array([0.299, 0.587, 0.114])
        scale = 255.0 if np.asarray(image).dtype == np.uint8 else 1.0
        return a / scale
    if a.ndim != 2:
        raise ValueError(f"expected a grey (H, W) or RGB (H, W, 3) image, found shape {a.shape}")
    if a.dtype == np.uint8:
        return a / 255.0
    if np.issubdtype(a.dtype, np.floating):
        return a.astype(np.float64, copy=False)
    raise TypeError(f"expected uint8 or float (in [0, 1]) pixels, found {a.dtype}")


def canny_edges(image: np.ndarray, *, config: CannyConfig = CannyConfig()) -> np.ndarray:
    """Canny edges of one intensity image.

    Parameters
    ----------
    image
        uint8 (0..255) or float (0..1) grey ``(H, W)``, or RGB ``(H, W, 3)``.
    config
        Smoothing and thresholds.

    Returns
    -------
    numpy.ndarray
        bool (H, W), True on edge pixels. A pixel closer than about ``3 sigma`` to the
        border is never an edge (scikit-image masks the border).
    """
    from skimage.feature import canny

    return canny(_grey01(image), sigma=config.sigma, low_threshold=config.low, high_threshold=config.high)


def canny_batch(frames: np.ndarray, *, config: CannyConfig = CannyConfig()) -> np.ndarray:
    """:func:`canny_edges` of each of ``frames`` (N, H, W[, 3]); bool (N, H, W)."""
    frames = np.asarray(frames)
    if frames.ndim not in (3, 4):
        raise ValueError(f"expected frames (N, H, W) or (N, H, W, 3), found shape {frames.shape}")
    out = np.zeros(frames.shape[:3], dtype=bool)
    for i, frame in enumerate(frames):
        out[i] = canny_edges(frame, config=config)
    return out


class CannyAps:
    """The frame-camera baseline reconstructor: Canny on the APS (or video) frame.

    Calling it on uint8 frames ``(N, H, W)`` gives float32 edge maps ``(N, H, W)`` in
    {0, 1}. It reads ``InputSpec("aps")``: the frame nearest each sample time.
    """

    name = "canny-aps"
    input = InputSpec("aps")

    def __init__(self, config: CannyConfig = CannyConfig()) -> None:
        self.config = config

    @property
    def settings(self) -> dict[str, Any]:
        return {"input": self.input.to_dict(), "canny": self.config.to_dict()}

    def with_input(self, spec: InputSpec | None = None, **changes: Any) -> CannyAps:
        """A copy; frames are its only input, so any other spec raises ValueError."""
        window_change(self.input, spec, name=self.name, **changes)
        return CannyAps(self.config)

    def __call__(self, batch: np.ndarray) -> np.ndarray:
        return canny_batch(batch, config=self.config).astype(np.float32)
