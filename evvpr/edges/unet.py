"""Ev-ReconNet-C: the U-Net that turns an event image into an edge map.

Architecture (Ev-ReconNet, CNN half), for ``depth = len(widths)`` levels:

- Encoder level ``i`` (resolution ``H / 2^i``): 3x3 convolution (padding 1) to
  ``widths[i]`` channels, ReLU (its output ``s_i`` is the skip), 2x2 max pooling,
  dropout.
- Decoder level ``i``, from ``depth - 1`` down to 0 (input at ``H / 2^(i+1)``): 3x3
  convolution (padding 1) to ``widths[i]`` channels, ReLU, dropout, 2x2 transposed
  convolution (stride 2) to ``widths[i]`` channels at ``H / 2^i``, concatenated
  with ``s_i`` (``2 widths[i]`` channels). The deepest decoder convolution is the
  bottleneck.
- Head: 3x3 convolution (padding 1) to ``widths[0]`` channels, ReLU, 1x1
  convolution to one channel. The output is a logit; ``sigmoid`` of it is the
  probability that a pixel is an edge.

Every layer is a ``Conv2d``, ``ConvTranspose2d``, ``MaxPool2d``, ``ReLU`` or
``Dropout`` module, plus channel concatenation, so a rate-coded spiking converter
can map each of them. An input of any size is zero-padded on the bottom and right
to a multiple of ``2^depth`` inside :meth:`EdgeUNet.forward` and the output is
cropped back; event images are standardised to zero mean, so zero is their mean
value.

The paper gives neither widths nor a bottleneck size. The default widths
``(8, 16, 32, 64)`` (132 801 parameters, 0.53 MB in float32, about 0.40 GMAC for one
346x260 image) were chosen to train in minutes on two CPU cores; ``benchmarks/
bench_edges.py`` measures them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import nn

from evvpr.errors import EvvprError

__all__ = [
    "UNetConfig",
    "EdgeUNet",
    "InputShapeError",
    "build_unet",
    "init_weights",
    "pad_amounts",
    "count_parameters",
    "layer_summary",
    "macs",
]


class InputShapeError(EvvprError, ValueError):
    """A model input of the wrong rank or channel count."""


@dataclass(frozen=True)
class UNetConfig:
    """Architecture of :class:`EdgeUNet`.

    Parameters
    ----------
    widths
        Channels of encoder levels 0 .. depth-1 (finest first); ``len(widths)`` is the
        depth (the paper's network has 4 levels).
    in_channels
        Input channels: 1 for the event image, 2 for the polarity image.
    dropout
        Dropout probability after each pooling and each decoder convolution (paper: 0.1).
    """

    widths: tuple[int, ...] = (8, 16, 32, 64)
    in_channels: int = 1
    dropout: float = 0.1

    def __post_init__(self) -> None:
        widths = tuple(int(w) for w in self.widths)
        if not widths or min(widths) < 1:
            raise ValueError(f"widths must be positive channel counts, found {self.widths!r}")
        object.__setattr__(self, "widths", widths)
        if int(self.in_channels) < 1:
            raise ValueError(f"in_channels must be positive, found {self.in_channels}")
        object.__setattr__(self, "in_channels", int(self.in_channels))
        if not 0.0 <= float(self.dropout) < 1.0:
            raise ValueError(f"dropout must be in [0, 1), found {self.dropout}")
        object.__setattr__(self, "dropout", float(self.dropout))

    @property
    def depth(self) -> int:
        return len(self.widths)

    @property
    def multiple(self) -> int:
        """Inputs are padded to a multiple of this many pixels: ``2^depth``."""
        return 2**self.depth

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["widths"] = list(self.widths)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> UNetConfig:
        known = {"widths", "in_channels", "dropout"}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown UNetConfig fields {sorted(unknown)}; known: {sorted(known)}")
        return cls(**{k: (tuple(v) if k == "widths" else v) for k, v in d.items()})


def pad_amounts(height: int, width: int, multiple: int) -> tuple[int, int]:
    """Rows and columns of zeros added at the bottom and right: ``(-n) mod multiple``."""
    return (-height) % multiple, (-width) % multiple


class EncoderBlock(nn.Module):
    """conv 3x3 + ReLU (the skip output), then 2x2 max pooling and dropout."""

    def __init__(self, c_in: int, c_out: int, dropout: float) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, 3, padding=1)
        self.relu = nn.ReLU()
        self.pool = nn.MaxPool2d(2)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        skip = self.relu(self.conv(x))
        return self.drop(self.pool(skip)), skip


class DecoderBlock(nn.Module):
    """conv 3x3 + ReLU, dropout, transposed conv 2x2 stride 2; then concatenation with the skip."""

    def __init__(self, c_in: int, c_out: int, dropout: float) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, 3, padding=1)
        self.relu = nn.ReLU()
        self.drop = nn.Dropout(dropout)
        self.up = nn.ConvTranspose2d(c_out, c_out, 2, stride=2)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.up(self.drop(self.relu(self.conv(x)))), skip], dim=1)


class EdgeUNet(nn.Module):
    """Ev-ReconNet-C edge reconstructor (see the module notes).

    Parameters
    ----------
    config
        Architecture.

    Notes
    -----
    ``forward`` takes ``(N, in_channels, H, W)`` float tensors of any ``H, W >= 1`` and
    returns logits of shape ``(N, 1, H, W)``. Submodules: ``encoder[i]``
    (:class:`EncoderBlock`), ``decoder[j]`` (:class:`DecoderBlock`, ``j = 0`` is the
    deepest level) and ``head`` (conv, ReLU, conv).
    """

    def __init__(self, config: UNetConfig = UNetConfig()) -> None:
        super().__init__()
        self.config = config
        w, p = config.widths, config.dropout
        self.encoder = nn.ModuleList(
            EncoderBlock(config.in_channels if i == 0 else w[i - 1], w[i], p) for i in range(config.depth)
        )
        self.decoder = nn.ModuleList(
            DecoderBlock(w[i] if i == config.depth - 1 else 2 * w[i + 1], w[i], p)
            for i in reversed(range(config.depth))
        )
        self.head = nn.Sequential(nn.Conv2d(2 * w[0], w[0], 3, padding=1), nn.ReLU(), nn.Conv2d(w[0], 1, 1))

    def check_input(self, x: torch.Tensor) -> None:
        """Raise :class:`InputShapeError` unless ``x`` is ``(N, in_channels, H, W)``."""
        if x.ndim != 4:
            raise InputShapeError(
                f"expected a batch of shape (N, {self.config.in_channels}, H, W), found {tuple(x.shape)}"
            )
        if x.shape[1] != self.config.in_channels:
            raise InputShapeError(
                f"the model takes {self.config.in_channels} input channel(s), found {x.shape[1]} "
                f"(input shape {tuple(x.shape)})"
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.check_input(x)
        h, w = x.shape[-2:]
        pad_h, pad_w = pad_amounts(h, w, self.config.multiple)
        if pad_h or pad_w:
            x = nn.functional.pad(x, (0, pad_w, 0, pad_h))
        skips = []
        for block in self.encoder:
            x, skip = block(x)
            skips.append(skip)
        for block, skip in zip(self.decoder, reversed(skips)):
            x = block(x, skip)
        return self.head(x)[..., :h, :w]

    @torch.no_grad()
    def predict(self, x: torch.Tensor) -> torch.Tensor:
        """Edge probabilities ``sigmoid(forward(x))`` in eval mode (no dropout), (N, 1, H, W)."""
        was_training = self.training
        self.eval()
        try:
            return torch.sigmoid(self(x))
        finally:
            self.train(was_training)


def init_weights(model: nn.Module, generator: torch.Generator) -> nn.Module:
    """Kaiming-uniform weights (ReLU gain) and zero biases, drawn from ``generator``.

    Returns ``model``, whose parameters were overwritten in place.
    """
    with torch.no_grad():
        for module in model.modules():
            if isinstance(module, (nn.Conv2d, nn.ConvTranspose2d)):
                nn.init.kaiming_uniform_(module.weight, nonlinearity="relu", generator=generator)
                if module.bias is not None:
                    module.bias.zero_()
    return model


def build_unet(config: UNetConfig = UNetConfig(), *, seed: int | None = 0) -> EdgeUNet:
    """An :class:`EdgeUNet` with weights drawn from ``torch.Generator().manual_seed(seed)``.

    ``seed=None`` keeps torch's default initialisation (global random state).
    """
    if seed is None:
        return EdgeUNet(config)
    with torch.random.fork_rng(devices=[]):  # torch's own initialisation draws; keep the caller's state
        model = EdgeUNet(config)
    return init_weights(model, torch.Generator().manual_seed(int(seed)))


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def macs(config: UNetConfig, height: int, width: int) -> int:
    """Multiply-accumulates of one forward pass on an ``height x width`` input (padded size)."""
    ph, pw = pad_amounts(height, width, config.multiple)
    h, w = height + ph, width + pw
    c, total = config.in_channels, 0
    for i, width_i in enumerate(config.widths):
        total += 9 * c * width_i * (h >> i) * (w >> i)
        c = width_i
    for i in reversed(range(config.depth)):
        c_in = config.widths[i] if i == config.depth - 1 else 2 * config.widths[i + 1]
        total += 9 * c_in * config.widths[i] * (h >> (i + 1)) * (w >> (i + 1))
        total += config.widths[i] ** 2 * (h >> i) * (w >> i)  # 2x2 kernel, stride 2: one tap per output
    total += 9 * 2 * config.widths[0] * config.widths[0] * h * w + config.widths[0] * h * w
    return total


def layer_summary(model: EdgeUNet) -> list[tuple[str, str]]:
    """``(name, type)`` of every leaf module, in definition order (what a converter maps)."""
    return [(name, type(m).__name__) for name, m in model.named_modules() if not list(m.children())]

