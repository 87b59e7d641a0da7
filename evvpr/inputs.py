"""The input contract of reconstructors: which representation, of which window.

Every reconstructor declares an :class:`InputSpec`, and both checkpoint kinds (CNN
and SNN) store it under ``"input"``. A spec names

- ``kind``: what the network reads, one of :data:`INPUT_KINDS`;
- ``dt_us``: the **window half-width** in microseconds: a sample at time ``t`` reads
  the events of ``[t - dt_us, t + dt_us)``;
- ``bins``: the **input time bins** the window is cut into (for the tensors; 1 for
  the images).

The arrays come from :data:`evvpr.represent.REPRESENTATIONS` and nowhere else
(:meth:`InputSpec.represent`). The SNN's own "steps" and the simulator's frame
interval are other quantities and have other names.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from evvpr.events import Events, SensorSize
from evvpr.represent import RepresentConfig, represent

__all__ = ["EVENT_INPUT_KINDS", "INPUT_KINDS", "REPRESENTATION_OF", "SHIPPED_INPUT", "InputSpec", "window_change"]

#: Event inputs of a network, float32 (C, H, W): Ev-ReconNet's event image (C = 1),
#: the polarity image (C = 2, OFF then ON), the event tensor (C = bins) and the
#: polarity tensor (C = 2 bins: OFF and ON of bin 0, then of bin 1, ...).
EVENT_INPUT_KINDS = ("event_image", "polarity_image", "event_tensor", "polarity_tensor")
#: What a reconstructor reads: an event input, or intensity frames (N, H, W) uint8.
INPUT_KINDS = (*EVENT_INPUT_KINDS, "aps")
#: The :data:`~evvpr.represent.REPRESENTATIONS` entry of each event input kind.
REPRESENTATION_OF = {
    "event_image": "image",
    "polarity_image": "polarity-image",
    "event_tensor": "tensor",
    "polarity_tensor": "polarity-tensor",
}
_BINNED = ("event_tensor", "polarity_tensor")


@dataclass(frozen=True)
class InputSpec:
    """What a reconstructor reads, and from which window.

    Parameters
    ----------
    kind
        One of :data:`INPUT_KINDS`.
    dt_us
        Window half-width, microseconds (> 0); None for ``"aps"``, which reads the
        frame nearest the sample time.
    bins
        Input time bins of the window (>= 1) of the tensors; 1 (or None, read as 1)
        for the images, None for ``"aps"``.
    """

    kind: str
    dt_us: int | None = None
    bins: int | None = None

    def __post_init__(self) -> None:
        if self.kind not in INPUT_KINDS:
            raise ValueError(f"input kind must be one of {INPUT_KINDS}, found {self.kind!r}")
        if self.kind == "aps":
            if self.dt_us is not None or self.bins is not None:
                raise ValueError(f"an 'aps' input has no window; found dt_us={self.dt_us!r}, bins={self.bins!r}")
            return
        if self.bins is None and self.kind not in _BINNED:
            object.__setattr__(self, "bins", 1)
        for name in ("dt_us", "bins"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} of a {self.kind!r} input must be an integer >= 1, found {value!r}")
            object.__setattr__(self, name, int(value))
        if self.kind not in _BINNED and self.bins != 1:
            raise ValueError(f"a {self.kind!r} input has 1 bin, found bins={self.bins}")

    @property
    def is_events(self) -> bool:
        """True for the event kinds, False for ``"aps"``."""
        return self.kind != "aps"

    @property
    def channels(self) -> int:
        """Channels C of one input (1 for ``"aps"``)."""
        if self.kind in ("event_image", "aps"):
            return 1
        if self.kind == "polarity_image":
            return 2
        return self.bins * (2 if self.kind == "polarity_tensor" else 1)

    def shape(self, size: SensorSize) -> tuple[int, int, int]:
        """Shape (C, H, W) of one input on a sensor of ``size``."""
        return (self.channels, *size.shape)

    def represent_config(self) -> RepresentConfig:
        """The :class:`~evvpr.represent.RepresentConfig` that computes this input."""
        if not self.is_events:
            raise ValueError("an 'aps' input is read from frames, not computed from events")
        return RepresentConfig(kind=REPRESENTATION_OF[self.kind], dt_us=self.dt_us, bins=self.bins)

    def represent(self, events: Events, t_us: int) -> np.ndarray:
        """The input of the window centred at ``t_us``: float32 (C, H, W)."""
        array = represent(events, t_us, self.represent_config())
        return array.reshape(self.channels, *array.shape[-2:])

    @classmethod
    def of(cls, kind: str, dt_us: int | None, bins: int | None) -> InputSpec:
        """The spec of the flat ``input_kind``, ``dt_us``, ``bins`` settings of training
        configs, where ``bins`` is read only for the tensors (the images take 1 whatever
        it says)."""
        return cls(kind, dt_us, bins if kind in _BINNED or kind == "aps" else 1)

    def replace(self, **changes: Any) -> InputSpec:
        """A copy with ``changes`` (e.g. ``dt_us=15_000``), validated again."""
        return replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """``{"kind", "dt_us", "bins"}``, as checkpoints store it."""
        return {"kind": self.kind, "dt_us": self.dt_us, "bins": self.bins}

    @classmethod
    def from_dict(cls, document: dict[str, Any]) -> InputSpec:
        """The spec stored as ``document`` (a checkpoint's ``"input"``); raises
        ValueError naming what is missing or wrong."""
        if not isinstance(document, dict):
            raise ValueError(f"an input spec is a mapping, found {type(document).__name__}")
        unknown = sorted(set(document) - {"kind", "dt_us", "bins"})
        if unknown:
            raise ValueError(f"unknown input-spec keys {unknown}")
        if "kind" not in document:
            raise ValueError("the input spec has no 'kind'")
        return cls(document["kind"], document.get("dt_us"), document.get("bins"))

    def __str__(self) -> str:
        if not self.is_events:
            return "aps frames"
        return f"{self.kind} of t ± {self.dt_us / 1000:g} ms in {self.bins} bin(s)"


#: The input of the shipped ``evreconnet-c`` and ``evreconnet-s`` checkpoints: the
#: polarity tensor of ``t ± 30 ms`` (the span of events the synthetic worlds simulate
#: around each frame) in 6 bins, 12 channels. The default of training pairs and of
#: ``evvpr represent``.
SHIPPED_INPUT = InputSpec("polarity_tensor", 30_000, 6)


def window_change(current: InputSpec, spec: InputSpec | None = None, *, name: str, **changes: Any) -> InputSpec:
    """The new input of a network whose weights take ``current``: ``spec``, or
    ``current`` with ``changes`` (e.g. ``dt_us=15_000``).

    Only the window half-width ``dt_us`` may differ: another kind or number of bins
    means other channels (or other meanings of them) than the weights were trained
    on, and raises ValueError naming the network ``name``.
    """
    if spec is not None and changes:
        raise TypeError("give an InputSpec or changes to the current one, not both")
    new = current.replace(**changes) if spec is None else spec
    if not isinstance(new, InputSpec):
        raise TypeError(f"expected an InputSpec, found {type(new).__name__}")
    if (new.kind, new.bins) != (current.kind, current.bins):
        raise ValueError(f"{name}'s weights take the {current} ({current.channels} channel(s)); it cannot read "
                         f"the {new}: only the window half-width dt_us may change")
    return new
