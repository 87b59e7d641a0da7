"""Visual place recognition: descriptors, training, datasets, matching and evaluation.

- :mod:`evvpr.vpr.registry`: the descriptor registry (``netvlad``, ``netvlad-small``);
- :mod:`evvpr.vpr.netvlad`: NetVLAD on VGG backbones;
- :mod:`evvpr.vpr.train`: triplet training with GPS positives and hard negatives;
- :mod:`evvpr.vpr.datasets`: traverses and place samples (synthetic world,
  Brisbane-Event-VPR, DDD17);
- :mod:`evvpr.vpr.match`: faiss search;
- :mod:`evvpr.vpr.evaluate`: the Brisbane/DDD17-style evaluation of edge methods.

Submodules are imported on first use, so ``import evvpr.vpr`` does not import torch.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "DESCRIPTORS": "evvpr.vpr.registry",
    "DescriptorSpec": "evvpr.vpr.registry",
    "Descriptor": "evvpr.vpr.registry",
    "load_descriptor": "evvpr.vpr.registry",
    "search": "evvpr.vpr.match",
    "make_index": "evvpr.vpr.match",
    "Matches": "evvpr.vpr.match",
    "Traverse": "evvpr.vpr.datasets",
    "Places": "evvpr.vpr.datasets",
    "SamplingConfig": "evvpr.vpr.datasets",
    "place_samples": "evvpr.vpr.datasets",
    "TrainConfig": "evvpr.vpr.train",
    "train_descriptor": "evvpr.vpr.train",
    "evaluate": "evvpr.vpr.evaluate",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'evvpr.vpr' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
