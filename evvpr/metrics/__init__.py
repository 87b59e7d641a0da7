"""Evaluation metrics: image similarity (:mod:`evvpr.metrics.ssim`) and retrieval scores.

Submodules are imported on first use, so ``import evvpr.metrics`` stays light
(:mod:`evvpr.metrics.ssim` needs torch).
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "ssim": "evvpr.metrics.ssim",
    "ms_ssim": "evvpr.metrics.ssim",
    "ms_ssim_min_size": "evvpr.metrics.ssim",
    "WANG_2003_WEIGHTS": "evvpr.metrics.ssim",
    "ImageShapeError": "evvpr.metrics.ssim",
    **{name: "evvpr.metrics.retrieval" for name in (
        "RecallAtN", "PRCurve", "ground_truth", "recall_at_n", "best_match_correct",
        "pr_curve_threshold", "pr_curve_single_best",
    )},
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'evvpr.metrics' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
