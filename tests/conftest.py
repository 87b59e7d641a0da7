"""Shared fixtures: the real recordings in ../shared/data/real/ and small synthetic streams."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from evvpr.events import Events, SensorSize

REAL_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


@pytest.fixture
def one_torch_thread():
    """One torch thread for the test: on a shared 2-core machine more threads only contend,
    and results do not depend on the thread count."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture
def real_file():
    """Path of a file in ../shared/data/real/, or skip when the folder is absent."""

    def get(name: str) -> Path:
        path = REAL_DATA / name
        if not path.is_file():
            pytest.skip(f"real recording {name} not found in {REAL_DATA} (only present in the project's CI)")
        return path

    return get


def make_events(n: int = 10_000, size: SensorSize = SensorSize(260, 346), *, seed: int = 0,
                rate_hz: float = 1e6, t0_us: int = 0) -> Events:
    """Random events at ``rate_hz`` on ``size`` (sorted times, both polarities)."""
    rng = np.random.default_rng(seed)
    t = t0_us + np.cumsum(rng.exponential(1e6 / rate_hz, n)).astype(np.int64)
    return Events.from_arrays(
        t, rng.integers(0, size.width, n), rng.integers(0, size.height, n), rng.integers(0, 2, n), size
    )


@pytest.fixture
def events() -> Events:
    return make_events()
